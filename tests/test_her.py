"""Hindsight replay and n-step returns (``jaxsafe.her``) on hand-built buffers, in the loop,
through the CLI (checkpoint/resume), bad options, and a sparse FetchReach learning test."""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe import her, loop, sweep, train
from jaxsafe import program as program_lib
from jaxsafe.algos import registry
from jaxsafe.checkpoint import Checkpointer
from jaxsafe.config import TrainConfig
from jaxsafe.types import Transition
from tests.probes import CACHE_ARGS, TINY_CLI_ARGS, PointReach, tiny_train_config
from tests.test_loop import _hparams, assert_trees_close

jax.config.update("jax_compilation_cache_dir", os.path.join("/tmp", "jaxsafe_test_jax_cache"))

G = 3
SCALE = 0.02  # goals encode (env, episode, step + 1) * SCALE; sparse: 0 within 2 steps
ORIGINAL = -50  # third goal entry of every original desired goal (never an achieved one)


def goal_of(env, episode, step):
    """The achieved goal of ``next_obs`` after step ``step`` of an episode."""
    return np.array([env, episode, step + 1], np.float32) * SCALE


def decode(goal):
    """``[..., 3]`` goals -> int ``(env, episode, step)`` of the step that achieved them."""
    ids = np.rint(np.asarray(goal) / SCALE).astype(int)
    return ids[..., 0], ids[..., 1], ids[..., 2] - 1


def reward_fn(achieved, desired):
    """The sparse reward of the Fetch tasks (-(d > 0.05))."""
    return -(jnp.linalg.norm(achieved - desired, axis=-1) > 0.05).astype(jnp.float32)


def example():
    obs = jnp.zeros((2 + 2 * G,), jnp.float32)
    scalar = jnp.zeros((), jnp.float32)
    flag = jnp.zeros((), bool)
    return Transition(obs, jnp.zeros((1,), jnp.float32), scalar, scalar, scalar, flag, flag, obs,
                      episode_step=jnp.zeros((), jnp.int32))  # fmt: skip


def rollout(lengths, terminates, iterations):
    """Transitions of ``E = len(lengths)`` envs with fixed episode lengths, one list per
    iteration, and a record per transition keyed ``(env, episode, step)``."""
    rng = np.random.default_rng(0)
    num_envs = len(lengths)
    episode, step = [0] * num_envs, [0] * num_envs
    batches, records = [], {}
    for _ in range(iterations):
        rows = []
        for env in range(num_envs):
            e, t = episode[env], step[env]
            desired = np.array([env, e, ORIGINAL], np.float32) * SCALE
            head = np.array([env, e], np.float32)
            end = t + 1 == lengths[env]
            row = dict(
                obs=np.concatenate([head, goal_of(env, e, t - 1), desired]),
                next_obs=np.concatenate([head, goal_of(env, e, t), desired]),
                reward=np.float32(rng.normal()),
                cost=np.float32(rng.uniform()),
                teacher_reward=np.float32(rng.uniform()),
                terminated=end and terminates[env],
                truncated=end and not terminates[env],
                episode_step=t,
            )
            rows.append(row)
            records[(env, e, t)] = row
            episode[env], step[env] = (e + 1, 0) if end else (e, t + 1)
        batches.append(rows)
    return batches, records


def transitions(rows):
    def stack(name, dtype):
        return jnp.asarray(np.stack([np.asarray(r[name]) for r in rows]).astype(dtype))

    return Transition(
        obs=stack("obs", np.float32), action=jnp.zeros((len(rows), 1), jnp.float32),
        reward=stack("reward", np.float32), cost=stack("cost", np.float32),
        teacher_reward=stack("teacher_reward", np.float32), terminated=stack("terminated", bool),
        truncated=stack("truncated", bool), next_obs=stack("next_obs", np.float32),
        episode_step=stack("episode_step", np.int32),
    )  # fmt: skip


# Three envs: lengths 4 (truncated), 3 (terminated), 5 (truncated); capacity 20 is no
# multiple of E = 3, and 13 iterations write 39 transitions, so the ring has wrapped,
# the oldest stored episodes have lost their first steps and the newest still run.
LENGTHS, TERMINATES, ITERATIONS, CAPACITY = (4, 3, 5), (False, True, False), 13, 20


def filled(strategy="future", ratio=1.0, n_step=1, compute_reward=reward_fn):
    replay = her.make_goal_replay(
        CAPACITY, example(), num_envs=len(LENGTHS), episode_length=max(LENGTHS),
        strategy=strategy, ratio=ratio, n_step=n_step, compute_reward=compute_reward,
    )  # fmt: skip
    batches, records = rollout(LENGTHS, TERMINATES, ITERATIONS)
    state = replay.init()
    for rows in batches:
        state = replay.add(state, transitions(rows))
    written = [(env, *key[1:]) for rows in batches for env, key in enumerate(_keys(rows))]
    stored = set(written[-CAPACITY:])
    return replay, state, records, stored


def _keys(rows):
    return [(int(r["obs"][0]), int(r["obs"][1]), int(r["episode_step"])) for r in rows]


def stored_steps(stored, env, episode):
    return sorted(t for (j, e, t) in stored if (j, e) == (env, episode))


def sample(replay, state, batch_size=4096, gamma=None, seed=0):
    fn = jax.jit(lambda s, k, g: replay.sample(s, k, batch_size, gamma=g))
    batch = fn(state, jax.random.PRNGKey(seed), gamma)
    return jax.tree.map(np.asarray, batch)


def identity(batch):
    """(env, episode, step) of each sampled transition (the relabelling keeps these)."""
    return batch.obs[:, 0].astype(int), batch.obs[:, 1].astype(int), batch.episode_step


def test_the_hand_buffer_has_wrapped_and_has_running_and_cut_episodes():
    _, state, _, stored = filled()
    assert int(state.size) == CAPACITY and len(stored) == CAPACITY
    episodes = {(j, e) for j, e, _ in stored}
    cut = [key for key in episodes if stored_steps(stored, *key)[0] > 0]  # first steps overwritten
    running = [key for key in episodes if stored_steps(stored, *key)[-1] < LENGTHS[key[0]] - 1]
    assert cut and running


@pytest.mark.parametrize("strategy", ["future", "final", "episode"])
def test_relabelled_goal_is_an_achieved_goal_of_the_same_stored_episode(strategy):
    replay, state, _, stored = filled(strategy)
    batch = sample(replay, state)
    env, episode, step = identity(batch)
    goal_env, goal_episode, goal_step = decode(batch.obs[:, -G:])
    np.testing.assert_array_equal(batch.next_obs[:, -G:], batch.obs[:, -G:])
    np.testing.assert_array_equal(goal_env, env)  # never another env's
    np.testing.assert_array_equal(goal_episode, episode)  # never another episode's
    drawn = {}
    for j, e, t, g in zip(env, episode, step, goal_step, strict=True):
        steps = stored_steps(stored, j, e)
        assert (j, e, g) in stored  # never an overwritten slot (wrap) or an unwritten one
        assert g <= steps[-1]  # never past the newest stored step
        if strategy == "future":
            assert g >= t
        if strategy == "final":
            assert g == steps[-1]
        drawn.setdefault((j, e, t), set()).add(int(g))
    # Every allowed step is drawn (4096 draws over 20 slots): the candidates are all used.
    for (j, e, t), goals in drawn.items():
        steps = stored_steps(stored, j, e)
        allowed = {"future": [s for s in steps if s >= t], "final": steps[-1:], "episode": steps}
        assert goals == set(allowed[strategy]), (j, e, t)


def test_future_draws_uniformly_from_the_remaining_steps():
    replay, state, _, stored = filled("future")
    batch = sample(replay, state, batch_size=8192)
    env, episode, step = identity(batch)
    _, _, goal_step = decode(batch.obs[:, -G:])
    last = np.array([stored_steps(stored, j, e)[-1] for j, e in zip(env, episode, strict=True)])
    room = last > step
    position = (goal_step - step)[room] / (last - step)[room]  # uniform over {0, 1/n, ..., 1}
    assert room.sum() > 2000
    assert abs(position.mean() - 0.5) < 0.03


@pytest.mark.parametrize("ratio", [0.0, 0.3, 0.8, 1.0])
def test_relabelled_share_is_round_ratio_times_batch(ratio):
    replay, state, _, _ = filled("future", ratio=ratio)
    batch_size = 257
    batch = sample(replay, state, batch_size)
    relabelled = np.rint(batch.obs[:, -1] / SCALE).astype(int) != ORIGINAL
    assert relabelled.sum() == int(np.floor(ratio * batch_size + 0.5))
    assert relabelled[: relabelled.sum()].all()  # the first ones (indices are i.i.d.)


@pytest.mark.parametrize("reward_type", ["sparse", "dense"])
def test_recomputed_reward_is_the_env_reward_and_cost_is_kept(reward_type):
    from jaxsafe import envs

    env = envs.make("FetchReach", reward_type=reward_type)
    replay, state, records, _ = filled("future", ratio=0.5, compute_reward=env.compute_reward)
    batch = sample(replay, state, batch_size=1024)
    achieved, goal = batch.next_obs[:, -2 * G : -G], batch.obs[:, -G:]
    distance = np.linalg.norm(achieved.astype(np.float64) - goal, axis=-1)
    expected = -(distance > 0.05).astype(float) if reward_type == "sparse" else -distance
    relabelled = np.arange(1024) < 512
    np.testing.assert_allclose(batch.reward[relabelled], expected[relabelled], atol=1e-6)
    env_reward = np.asarray(env.compute_reward(achieved, goal))
    np.testing.assert_allclose(batch.reward[relabelled], env_reward[relabelled], atol=1e-6)
    assert len(set(batch.reward[relabelled].tolist())) > 1  # goals near and far
    stored = [records[key] for key in zip(*identity(batch), strict=True)]
    np.testing.assert_array_equal(batch.cost, [r["cost"] for r in stored])  # cost kept
    stored_reward = np.array([r["reward"] for r in stored])
    np.testing.assert_array_equal(batch.reward[~relabelled], stored_reward[~relabelled])


def n_step_reference(records, stored, key, n_step, gamma, goal=None):
    """Hand computation of one sample's n-step terms, last step and discount."""
    env, episode, t = key
    total = {"reward": 0.0, "cost": 0.0, "teacher_reward": 0.0}
    steps = 0
    while steps < n_step and (env, episode, t + steps) in stored:  # ends at episode ends
        row = records[(env, episode, t + steps)]
        reward = row["reward"]
        if goal is not None:
            reward = float(reward_fn(jnp.asarray(row["next_obs"][-2 * G : -G]), goal))
        for name, value in (("reward", reward), ("cost", row["cost"]),
                            ("teacher_reward", row["teacher_reward"])):  # fmt: skip
            total[name] += gamma**steps * float(value)
        steps += 1
    return total, records[(env, episode, t + steps - 1)], steps


@pytest.mark.parametrize("relabel", [False, True])
def test_n_step_targets_match_a_hand_computation(relabel):
    n_step, gamma = 3, 0.9
    replay, state, records, stored = filled("future" if relabel else "none", n_step=n_step)
    batch = sample(replay, state, batch_size=512, gamma=jnp.float32(gamma))
    windows = {"terminated": 0, "truncated": 0, "newest": 0, "full": 0}
    for i, key in enumerate(zip(*identity(batch), strict=True)):
        goal = batch.obs[i, -G:] if relabel else None
        total, last, steps = n_step_reference(records, stored, key, n_step, gamma, goal)
        for name, value in total.items():
            np.testing.assert_allclose(getattr(batch, name)[i], value, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(batch.discount[i], gamma**steps, rtol=1e-6)
        assert batch.terminated[i] == last["terminated"]
        assert batch.truncated[i] == last["truncated"]
        expected_next = last["next_obs"].copy()
        if relabel:
            expected_next[-G:] = goal
        np.testing.assert_array_equal(batch.next_obs[i], expected_next)
        if steps == n_step:
            windows["full"] += 1
        elif last["terminated"]:
            windows["terminated"] += 1
        elif last["truncated"]:
            windows["truncated"] += 1
        else:
            windows["newest"] += 1
    assert all(count > 0 for count in windows.values()), windows


def test_n_step_discount_follows_each_runs_traced_gamma():
    replay, state, _, _ = filled("none", n_step=3)
    gammas = jnp.array([0.5, 0.9], jnp.float32)
    fn = jax.vmap(lambda g: replay.sample(state, jax.random.PRNGKey(1), 256, gamma=g))
    batch = fn(gammas)
    n_eff = np.rint(np.log(np.asarray(batch.discount[1])) / np.log(0.9))
    assert set(n_eff.tolist()) == {1.0, 2.0, 3.0}
    np.testing.assert_allclose(batch.discount[0], 0.5**n_eff, rtol=1e-6)
    with pytest.raises(ValueError, match="needs gamma"):
        replay.sample(state, jax.random.PRNGKey(1), 8)


def test_sac_critic_targets_use_the_batch_discount():
    """An n-step batch's ``discount`` d replaces gamma in both critic targets: one update
    with d = 0.5 per sample equals one with hparams.gamma = 0.5 and no discount."""
    from jaxsafe.algos import hyperparams, sac

    agent = sac.make_sac(sac.SACConfig(obs_dim=8, action_dim=2, network="modern",
                                       feature_dim=8, hidden_dims=(16,),
                                       cost_mode="safety_training"))  # fmt: skip
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    batch = Transition(
        obs=jax.random.normal(keys[0], (32, 8)), action=jnp.zeros((32, 2)),
        reward=jax.random.normal(keys[1], (32,)), cost=jax.random.uniform(keys[2], (32,)),
        teacher_reward=jnp.zeros((32,)), terminated=jnp.arange(32) % 4 == 0,
        truncated=jnp.zeros((32,), bool), next_obs=jax.random.normal(keys[3], (32, 8)),
    )  # fmt: skip
    state = agent.init(jax.random.PRNGKey(0), hyperparams.default_hyperparams())
    key, update = jax.random.PRNGKey(5), jax.jit(agent.update)
    with_discount, metrics = update(
        state, batch._replace(discount=jnp.full((32,), 0.5)), hyperparams.default_hyperparams(), key
    )
    with_gamma, expected = update(state, batch, hyperparams.default_hyperparams(gamma=0.5), key)
    assert_trees_close(with_discount, with_gamma, rtol=0, atol=0)
    _, other = update(state, batch, hyperparams.default_hyperparams(), key)
    assert float(other["train/target_q_mean"]) != float(metrics["train/target_q_mean"])
    np.testing.assert_array_equal(metrics["train/target_q_mean"], expected["train/target_q_mean"])


HER_TINY = tiny_train_config(seeds=2, her="future", n_step=2)


@pytest.fixture(scope="module")
def her_program():
    """HER_TINY's parts, swept program, run keys and hyper-parameters (compiled once for
    the loop and resume tests)."""
    parts = program_lib.make_train_parts(HER_TINY, PointReach())
    runs = sweep.make_runs(HER_TINY)
    program = sweep.make_sweep(parts.init, parts.train_chunk)
    return parts, program, sweep.run_keys(runs), _hparams(HER_TINY, runs)


def test_loop_stores_episode_steps_and_relabels_with_the_env_reward(her_program):
    env = PointReach()
    parts, program, keys, hparams = her_program
    state = program.init(keys, hparams)
    for _ in range(4):  # 64 env steps per agent: 6.4 episodes of 10 steps in 4 envs
        state, metrics = program.train_chunk(state)
    assert float(np.asarray(metrics["train/updates"]).min()) > 0
    data = jax.tree.map(lambda x: np.asarray(x[0]), state.replay.data)
    size = int(np.asarray(state.replay.size)[0])
    steps = data.episode_step[:size]
    np.testing.assert_array_equal(data.truncated[:size], steps == env.episode_length - 1)
    np.testing.assert_array_equal(steps[4:], (steps[:-4] + 1) % env.episode_length)  # E = 4
    np.testing.assert_allclose(  # the stored reward is the env's for the episode's goal
        data.reward[:size],
        env.compute_reward(data.next_obs[:size, -6:-3], data.next_obs[:size, -3:]), atol=1e-6,
    )  # fmt: skip
    replay_state = jax.tree.map(lambda x: x[0], state.replay)
    batch = parts.replay.sample(replay_state, jax.random.PRNGKey(0), 64, gamma=jnp.float32(0.9))
    one_step = np.asarray(batch.discount) == np.float32(0.9)
    relabelled = np.arange(64) < round(0.8 * 64)
    achieved_next = np.asarray(batch.next_obs[:, -6:-3])
    expected = env.compute_reward(achieved_next, batch.obs[:, -3:])
    np.testing.assert_allclose(
        np.asarray(batch.reward)[one_step & relabelled], np.asarray(expected)[one_step & relabelled],
        atol=1e-6,
    )  # fmt: skip
    # Each relabelled goal is some stored next_obs's achieved goal.
    goals = np.asarray(batch.obs)[relabelled, -3:]
    distance = np.abs(goals[:, None, :] - data.next_obs[None, :size, -6:-3]).max(axis=-1)
    assert (distance.min(axis=1) == 0).all()


def test_resume_with_her_equals_uninterrupted(her_program, tmp_path):
    _, program, keys, hparams = her_program
    straight = program.init(keys, hparams)
    for _ in range(5):
        straight, straight_metrics = program.train_chunk(straight)
    state = program.init(keys, hparams)
    for _ in range(3):
        state, _ = program.train_chunk(state)
    checkpointer = Checkpointer(str(tmp_path / "ckpt"))
    checkpointer.save(int(state.env_steps.value()), state, {})
    del state
    state, _ = checkpointer.restore(program.abstract_state(keys, hparams))
    for _ in range(2):
        state, metrics = program.train_chunk(state)
    assert_trees_close(state, straight, rtol=0, atol=0)
    for key in straight_metrics:
        np.testing.assert_array_equal(np.asarray(metrics[key]), np.asarray(straight_metrics[key]))


def test_cli_with_her_sweep_and_resume(tmp_path):
    args = TINY_CLI_ARGS + ["--her", "final", "--her-ratio", "0.5", "--n-step", "3",
                            "--sweep.gamma", "0.9", "0.95"]  # fmt: skip
    straight, resumed = str(tmp_path / "straight"), str(tmp_path / "resumed")
    assert train.main(args + ["--out", straight]) == 0
    with open(os.path.join(straight, "config.json")) as f:
        saved = json.load(f)
    replay = saved["config"]["replay"]
    assert replay["her"] == "final" and replay["her_ratio"] == 0.5
    assert replay["n_step"] == 3 and len(saved["runs"]) == 4  # 2 seeds x 2 gammas
    first = args + ["--out", resumed, "--total-env-steps", "64"]
    assert train.main(first) == 0
    assert train.main(args + ["--out", resumed, "--resume"]) == 0
    with open(os.path.join(straight, "final.json")) as f, open(
        os.path.join(resumed, "final.json")
    ) as g:
        a, b = json.load(f), json.load(g)
    assert a["env_steps"] == b["env_steps"] == 96
    assert json.dumps(a["runs"], sort_keys=True) == json.dumps(b["runs"], sort_keys=True)


@pytest.mark.parametrize(
    "fields, message",
    [
        (dict(her="later"), ["unknown her strategy 'later'", "'future'", "'episode'"]),
        (dict(her="future", her_ratio=1.5), ["her_ratio must be in [0, 1], got 1.5"]),
        (dict(her_ratio=-0.1), ["her_ratio must be in [0, 1], got -0.1"]),
        (dict(n_step=0), ["n_step must be an int >= 1", "got 0"]),
        (dict(her="future", teacher="runs/teacher"), ["her='future' with --teacher", "--her none"]),
        (dict(her="final", pixels=True), ["her='final'", "state agents only", "--pixels"]),
        (dict(n_step=3, pixels=True), ["n_step=3", "state agents only"]),
    ],
)
def test_bad_options_are_refused_with_the_allowed_values(fields, message):
    with pytest.raises(ValueError) as error:
        TrainConfig.from_flat(**fields)
    for text in message:
        assert text in str(error.value), str(error.value)


def test_env_without_compute_reward_is_refused():
    @dataclasses.dataclass(frozen=True)
    class NoRewardFn:
        inner: PointReach = PointReach()
        episode_length: int = 10
        action_size: int = 4
        name: str = "NoRewardFn"

        def reset(self, key):
            return self.inner.reset(key)

        def step(self, state, action):
            return self.inner.step(state, action)

    config = tiny_train_config(her="future")
    with pytest.raises(ValueError, match="env 'NoRewardFn' has none. Use --her none"):
        loop.build_replay(config, NoRewardFn(), registry.get_algo("sac"))
    loop.build_replay(tiny_train_config(n_step=2), NoRewardFn(), registry.get_algo("sac"))  # n-step needs no reward fn


def test_cli_lists_the_strategies(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        train.main(["--her", "later", "--out", str(tmp_path), *CACHE_ARGS])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "later" in err and "future" in err and "episode" in err


REACH_ARGS = ["--env", "FetchReach", "--env-options", "reward_type=sparse", "--no-progress",
              "--total-env-steps", "4032", "--eval-interval", "0", "--final-eval-episodes", "200",
              *CACHE_ARGS]  # fmt: skip


@pytest.mark.slow
def test_sparse_fetch_reach_learns_with_her(tmp_path):
    """The default fast Reach setting (16 envs, 8 updates per iteration) with sparse
    reward: with HER it reaches >= 0.9 eval success in 4032 env steps, without it stays
    far below (measured with 1000 final episodes: 1.000 and 0.113)."""
    results = {}
    for name, extra in {"her": ["--her", "future"], "plain": []}.items():
        out = str(tmp_path / name)
        assert train.main(REACH_ARGS + extra + ["--out", out]) == 0
        with open(os.path.join(out, "final.json")) as f:
            results[name] = json.load(f)["mean"]["eval/success_rate"]
    assert results["her"] >= 0.9, results
    assert results["plain"] < results["her"] - 0.3, results
