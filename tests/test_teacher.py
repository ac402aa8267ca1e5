"""The ensemble teacher and the Preference Reward (SPEC D, E): known values of the
confidence, teacher reward and alpha schedules (with the original's order of updates),
member actions equal to each member's own actor, and a teacher loaded from a trained
jaxsafe run acting as that run's agents."""

from __future__ import annotations

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe import networks, teacher, train
from jaxsafe import program as program_lib
from jaxsafe.algos import registry
from jaxsafe.config import FAST_REACH_HPARAMS, SweepConfig
from tests.probes import TINY_CLI_ARGS

jax.config.update("jax_compilation_cache_dir", os.path.join("/tmp", "jaxsafe_test_jax_cache"))


def test_confidence_is_exp_of_minus_the_mean_population_std():
    agree = jnp.tile(jnp.asarray([[0.3, -0.2, 0.9, 0.1]]), (3, 1))
    np.testing.assert_allclose(teacher.confidence(agree), 1.0)
    # Two members at +-1 in every dim: population std 1 (ddof 0; ddof 1 would give 1.41).
    opposite = jnp.asarray([[1.0, 1.0, 1.0, 1.0], [-1.0, -1.0, -1.0, -1.0]])
    np.testing.assert_allclose(teacher.confidence(opposite), np.exp(-1.0), rtol=1e-6)
    # Disagreement in the gripper dim alone still lowers c (SPEC H.2): std (0, 0, 0, 1).
    gripper = jnp.asarray([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, -1.0]])
    np.testing.assert_allclose(teacher.confidence(gripper), np.exp(-0.25), rtol=1e-6)
    three = jnp.asarray([[0.0, 0.0, 0.0, 0.0], [0.3, 0.0, 0.0, 0.0], [0.6, 0.0, 0.0, 0.0]])
    std = np.std([0.0, 0.3, 0.6])
    np.testing.assert_allclose(teacher.confidence(three), np.exp(-std / 4), rtol=1e-6)


def test_teacher_reward_uses_three_dims_confidence_and_max_mse():
    action = jnp.asarray([1.0, 1.0, 1.0, 0.3])
    opposite = jnp.asarray([-1.0, -1.0, -1.0, -0.9])
    np.testing.assert_allclose(teacher.teacher_reward(action, opposite, 1.0), 1.0)
    np.testing.assert_allclose(teacher.teacher_reward(action, opposite, 0.5), 0.5)
    # Only the gripper dim differs: no teacher reward.
    np.testing.assert_allclose(teacher.teacher_reward(action, action.at[3].set(-1.0), 1.0), 0.0)
    # (0.5^2 + 0 + 1^2) / 3 / 4 with c = 0.8, batched.
    a = jnp.asarray([[0.5, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    b = jnp.zeros((2, 4))
    np.testing.assert_allclose(
        teacher.teacher_reward(a, b, jnp.asarray([0.8, 0.8])), [0.8 * 1.25 / 3 / 4, 0.0], rtol=1e-6
    )
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    x = jax.random.uniform(keys[0], (1000, 4), minval=-1, maxval=1)
    y = jax.random.uniform(keys[1], (1000, 4), minval=-1, maxval=1)
    c = jax.random.uniform(keys[2], (1000,))
    r = teacher.teacher_reward(x, y, c)
    assert float(r.min()) >= 0.0 and float(r.max()) <= 1.0


def test_preference_reward_mixes_env_and_teacher_terms():
    r_env, r_teacher = jnp.asarray(-0.4), jnp.asarray(0.2)
    np.testing.assert_allclose(teacher.preference_reward(r_env, r_teacher, 0.0), -0.4)
    np.testing.assert_allclose(teacher.preference_reward(r_env, r_teacher, 1.0), -0.2)
    np.testing.assert_allclose(
        teacher.preference_reward(r_env, r_teacher, 0.25), 0.75 * -0.4 - 0.25 * 0.2, rtol=1e-6
    )


def test_pick_member_draws_every_member_uniformly():
    actions = jnp.arange(12.0).reshape(3, 4)
    keys = jax.random.split(jax.random.PRNGKey(1), 3000)
    chosen = jax.vmap(teacher.pick_member, in_axes=(None, 0))(actions, keys)
    rows = np.asarray(chosen[:, 0] // 4, int)  # first entries 0, 4, 8 name the member
    np.testing.assert_array_equal(np.asarray(chosen), np.asarray(actions)[rows])
    counts = np.bincount(rows, minlength=3)
    assert np.all(np.abs(counts - 1000) < 100), counts


def test_reward_based_alpha_follows_the_original_order():
    """alpha from the old average, then the average moves: 0, 0, then from episode 1 on."""
    schedule = jax.jit(teacher.alpha_at_episode_end, static_argnames="schedule")
    state = teacher.init_alpha(1, "reward_based", reward_min=-20.0)
    alphas = [float(state.alpha[0])]
    returns = [-10.0, -30.0, -5.0]
    averages = []
    for episode_return in returns:
        state = schedule(
            state, jnp.asarray([True]), jnp.asarray([episode_return]), schedule="reward_based",
            reward_min=-20.0,
        )
        alphas.append(float(state.alpha[0]))
        averages.append(float(state.return_average[0]))
    m2 = 0.01 * -30.0 + 0.99 * -10.0
    np.testing.assert_allclose(averages, [-10.0, m2, 0.01 * -5.0 + 0.99 * m2], rtol=1e-6)
    # Episodes 1 and 2: alpha 0; episode 3: clip(-m1 / 20) = 0.5; episode 4: -m2 / 20.
    np.testing.assert_allclose(alphas, [0.0, 0.0, 0.5, -m2 / 20.0], rtol=1e-6)
    np.testing.assert_allclose(teacher.reward_based_alpha(jnp.asarray(-45.0), -20.0), 1.0)
    np.testing.assert_allclose(teacher.reward_based_alpha(jnp.asarray(3.0), -20.0), 0.0)
    np.testing.assert_allclose(teacher.reward_based_alpha(jnp.asarray(-5.0), -15.0), 1 / 3)


def test_alpha_changes_only_where_an_episode_ended():
    state = teacher.AlphaState(
        alpha=jnp.asarray([0.2, 0.7]), return_average=jnp.asarray([-10.0, -4.0])
    )
    new = teacher.alpha_at_episode_end(
        state, jnp.asarray([False, True]), jnp.asarray([-99.0, -8.0]), "reward_based"
    )
    np.testing.assert_allclose(new.alpha, [0.2, 0.2], rtol=1e-6)  # env 1: -(-4) / 20
    np.testing.assert_allclose(new.return_average, [-10.0, 0.01 * -8.0 + 0.99 * -4.0], rtol=1e-6)


def test_constant_and_steps_based_alpha():
    state = teacher.init_alpha(2, "constant", pr_alpha=0.5)
    np.testing.assert_allclose(state.alpha, [0.5, 0.5])
    state = teacher.alpha_at_episode_end(
        state, jnp.asarray([True, False]), jnp.zeros(2), "constant", pr_alpha=0.5
    )
    np.testing.assert_allclose(state.alpha, [0.5, 0.5])
    state = teacher.init_alpha(2, "steps_based", total_env_steps=1000)
    np.testing.assert_allclose(state.alpha, [1.0, 1.0])
    state = teacher.alpha_at_episode_end(
        state, jnp.asarray([True, False]), jnp.zeros(2), "steps_based",
        env_steps=250, total_env_steps=1000,
    )
    np.testing.assert_allclose(state.alpha, [0.75, 1.0])
    # The last chunk runs past total_env_steps (chunk counts round up): alpha stays at 0
    # instead of going negative (which would reward disagreeing with the teacher).
    state = teacher.alpha_at_episode_end(
        state, jnp.asarray([True, True]), jnp.zeros(2), "steps_based",
        env_steps=1008, total_env_steps=1000,
    )
    np.testing.assert_allclose(state.alpha, [0.0, 0.0])


def test_unknown_alpha_schedule_is_refused():
    with pytest.raises(ValueError, match="unknown alpha schedule 'auto'.*reward_based"):
        teacher.init_alpha(2, "auto")


def _tiny_model(num_members: int, seed: int = 0):
    nets = networks.make_sac_networks(12, 4, preset="modern", feature_dim=8, hidden_dims=(16,))
    keys = jax.random.split(jax.random.PRNGKey(seed), num_members)
    params = [nets.actor.init(k) for k in keys]
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *params)
    model = teacher.TeacherModel(nets.actor.apply, num_members, 12, 4, "PointReach", "test")
    return model, teacher.EnsembleTeacher(actor_params=stacked), nets, params


def test_member_actions_equal_each_members_own_actor():
    model, ensemble, nets, params = _tiny_model(3)
    obs = jax.random.normal(jax.random.PRNGKey(5), (12,))
    actions = teacher.member_actions(model, ensemble, obs)
    assert actions.shape == (3, 4)
    for i, p in enumerate(params):
        mu, _ = nets.actor.apply(p, obs)
        np.testing.assert_allclose(actions[i], jnp.tanh(mu), rtol=1e-6, atol=1e-7)
    r, c, chosen = jax.jit(lambda o, a, k: teacher.teacher_step(model, ensemble, o, a, k))(
        obs, jnp.zeros(4), jax.random.PRNGKey(2)
    )
    assert any(np.allclose(chosen, row) for row in np.asarray(actions))
    np.testing.assert_allclose(c, teacher.confidence(actions), rtol=1e-6)
    np.testing.assert_allclose(r, teacher.teacher_reward(jnp.zeros(4), chosen, c), rtol=1e-6)
    with pytest.raises(ValueError, match="observations of size 12.*got shape \\(31,\\)"):
        teacher.member_actions(model, ensemble, jnp.zeros(31))


@pytest.fixture(scope="module")
def teacher_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("teacher"))
    # Three seeds: the three members (the later --seeds wins); evaluations and checkpoints
    # at 32, 64 and 96 env steps, each run's best actor kept.
    extra = ["--seeds", "3", "--eval-interval", "32", "--checkpoint-interval", "32",
             "--keep-checkpoints", "5", "--save-best-actors", "--out", out]
    assert train.main(TINY_CLI_ARGS + extra) == 0
    return out


def test_loaded_teacher_acts_as_the_runs_agents(teacher_run):
    from jaxsafe.program import restore_run

    model, ensemble = program_lib.load_teacher(teacher_run, env="tests.probes:PointReach")
    assert (model.num_members, model.obs_dim, model.action_dim) == (3, 12, 4)
    restored = restore_run(teacher_run)
    obs = jax.random.normal(jax.random.PRNGKey(3), (12,))
    actions = teacher.member_actions(model, ensemble, obs)
    key = jax.random.PRNGKey(0)
    for i in range(3):
        agent_i = jax.tree.map(lambda leaf, i=i: leaf[i], restored.state.agent)
        expected = restored.parts.agent.act(agent_i, obs, key, True)
        np.testing.assert_allclose(actions[i], expected, rtol=1e-6, atol=1e-7)
    _, pair = program_lib.load_teacher(teacher_run, members=[2, 0])
    np.testing.assert_allclose(teacher.member_actions(model._replace(num_members=2), pair, obs),
                               actions[jnp.asarray([2, 0])], rtol=1e-6, atol=1e-7)


def test_load_teacher_refuses_bad_members_and_another_env(teacher_run):
    with pytest.raises(ValueError, match="distinct run indices.*runs 0..2"):
        program_lib.load_teacher(teacher_run, members=[0, 3])
    with pytest.raises(ValueError, match="distinct run indices"):
        program_lib.load_teacher(teacher_run, members=[1, 1])
    with pytest.raises(ValueError, match="trained on tests.probes:PointReach, not on .*FetchPush"):
        program_lib.load_teacher(teacher_run, env="FetchPush")
    with pytest.raises(FileNotFoundError):
        program_lib.load_teacher(os.path.join(teacher_run, "missing"))


# The teacher inside the compiled training loop.


@functools.cache
def _one_run(config, env):
    """Run 0 of ``config`` on ``env``, two chunks (deterministic, so cached per config)."""
    from jaxsafe import sweep

    parts = program_lib.make_train_parts(config, env)
    runs = sweep.make_runs(config)
    hparams = sweep.make_run_hyperparams(config, runs, registry.get_algo("sac"))
    state = jax.jit(parts.init)(jax.random.PRNGKey(3), jax.tree.map(lambda x: x[0], hparams))
    chunk = jax.jit(parts.train_chunk)
    state, metrics = chunk(state)
    state, metrics = chunk(state)
    return state, metrics


def _alpha(value):
    """The loop tests' hyper-parameters (the fast defaults) with ``pr_alpha`` = value."""
    return dataclasses.replace(FAST_REACH_HPARAMS, pr_alpha=value)


def _student(teacher_run, **overrides):
    from tests.probes import tiny_train_config

    # 12 iterations x 4 envs = 48 transitions (capacity 256: index = iteration * 4 + env).
    base = dict(teacher=teacher_run, chunk_length=6, total_env_steps=48)
    return tiny_train_config(**(base | overrides))


@pytest.mark.slow
def test_stored_teacher_reward_is_the_teachers_for_the_next_state(teacher_run):
    from tests.probes import PointReach

    config = _student(teacher_run, teacher_members=(1,), hparams=_alpha(0.5))
    state, metrics = _one_run(config, PointReach())
    data, size = state.replay.data, int(state.replay.size)
    assert size == 48
    model, one = program_lib.load_teacher(teacher_run, members=[1])
    actions = jax.vmap(lambda o: teacher.member_actions(model, one, o)[0])(data.next_obs[:size])
    # One member: confidence 1, so r_teacher = mean((a - a_1)^2 over xyz) / 4.
    expected = teacher.teacher_reward(data.action[:size], actions, 1.0)
    np.testing.assert_allclose(data.teacher_reward[:size], expected, rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(data.teacher_alpha[:size], 0.5)
    assert float(expected.max()) > 0.0
    np.testing.assert_allclose(metrics["train/pr_alpha"], 0.5)
    np.testing.assert_allclose(metrics["train/teacher_confidence"], 1.0, rtol=1e-6)
    np.testing.assert_allclose(
        metrics["train/teacher_reward"], np.mean(expected[24:]), rtol=1e-5  # second chunk
    )


def test_reward_based_alpha_in_the_loop_uses_each_envs_episode_returns(teacher_run):
    from tests.probes import PointReach

    env = PointReach(episode_length=4)  # 12 iterations: 3 episodes per env
    config = _student(teacher_run, env="tests.probes:PointReach", pr_alpha_schedule="reward_based")
    state, _ = _one_run(config, env)
    data = state.replay.data
    alpha = np.asarray(data.teacher_alpha[:48]).reshape(12, 4)  # [iteration, env]
    reward = np.asarray(data.reward[:48]).reshape(12, 4)
    np.testing.assert_array_equal(alpha[:8], 0.0)  # every env's episodes 1 and 2
    first_return = reward[:4].sum(axis=0)  # cost mode none: r_env = r
    np.testing.assert_allclose(
        alpha[8:], np.tile(np.clip(-first_return / 20.0, 0, 1), (4, 1)), rtol=1e-5
    )
    assert np.all(alpha[8:] > 0.0)
    # After episode 3: m = 0.01 R3 + 0.99 (0.01 R2 + 0.99 R1); episode 4's alpha from m2.
    returns = [reward[i : i + 4].sum(axis=0) for i in (0, 4, 8)]
    m2 = 0.01 * returns[1] + 0.99 * returns[0]
    np.testing.assert_allclose(
        state.teacher.alpha.return_average, 0.01 * returns[2] + 0.99 * m2, rtol=1e-5
    )
    np.testing.assert_allclose(state.teacher.alpha.alpha, np.clip(-m2 / 20.0, 0, 1), rtol=1e-5)
    np.testing.assert_array_equal(state.teacher.episode_r_env, 0.0)  # all episodes just ended


def test_alpha_zero_trains_as_without_teacher_up_to_rounding(teacher_run):
    from tests.probes import PointReach

    with_teacher, _ = _one_run(_student(teacher_run, hparams=_alpha(0.0)), PointReach())
    without, _ = _one_run(_student(None), PointReach())
    # r_pr = 1 r_env - 0 r_teacher = r_env and the same random stream, but not bit for bit:
    # the program with a teacher is another XLA graph, whose fusions may round an update
    # differently (seen: one weight 1 ulp off after 2 chunks on the CPU).
    for a, b in zip(
        jax.tree.leaves(with_teacher.agent), jax.tree.leaves(without.agent), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        with_teacher.replay.data.action, without.replay.data.action, rtol=1e-5, atol=1e-6
    )


def _cli_metrics(out):
    """Per run: every metrics.jsonl record's values and the final evaluation (run i)."""
    import json

    with open(os.path.join(out, "metrics.jsonl")) as f:
        records = [json.loads(line) for line in f]
    with open(os.path.join(out, "final.json")) as f:
        final = json.load(f)["runs"]

    def run(i):  # the metrics (not the timings) of each record
        chunks = [
            {
                k: (v[i] if "per_run" in r else v)
                for k, v in r.get("per_run", r).items()
                if "/" in k and not k.startswith("time/")
            }
            for r in records
        ]
        return chunks, {k: v for k, v in final[i].items() if k.startswith("eval")}

    return run


@pytest.mark.slow
def test_swept_alphas_are_one_program_and_alpha_zero_is_no_teacher(teacher_run, tmp_path):
    """``--sweep.pr-alpha 0 1`` with a teacher: run 0 trains exactly as a student without a
    teacher (same seed), run 1 as a single program with ``--hparams.pr-alpha 1``."""
    common = TINY_CLI_ARGS + ["--seeds", "1"]
    teacher_flags = ["--teacher", teacher_run, "--pr-alpha-schedule", "constant"]
    outs = {name: str(tmp_path / name) for name in ("swept", "none", "one")}
    assert train.main(common + teacher_flags + ["--sweep.pr-alpha", "0", "1",
                                                "--out", outs["swept"]]) == 0  # fmt: skip
    assert train.main(common + ["--out", outs["none"]]) == 0
    assert train.main(common + teacher_flags + ["--hparams.pr-alpha", "1",
                                                "--out", outs["one"]]) == 0  # fmt: skip
    swept = _cli_metrics(outs["swept"])
    (chunks0, final0), (chunks1, final1) = swept(0), swept(1)
    assert [c["train/pr_alpha"] for c in chunks0] == [0.0] * len(chunks0)
    assert [c["train/pr_alpha"] for c in chunks1] == [1.0] * len(chunks1)
    taught = ("train/teacher_reward", "train/teacher_confidence", "train/pr_alpha")

    def same(chunks_a, final_a, chunks_b, final_b):
        assert len(chunks_a) == len(chunks_b) and "eval/success_rate" in final_b
        for got, want in zip(chunks_a, chunks_b, strict=True):
            assert set(got) - set(taught) == set(want) - set(taught)
            for name in set(want) - set(taught):
                np.testing.assert_allclose(got[name], want[name], rtol=1e-4, atol=1e-6,
                                           err_msg=name)  # fmt: skip
        for name, value in final_b.items():
            np.testing.assert_allclose(final_a[name], value, rtol=1e-4, atol=1e-6, err_msg=name)

    # alpha 0: r_pr = 1 r_env - 0 r_teacher = r_env, and the teacher's keys are folded from
    # the loop key: the same actions, updates, losses and evaluations. Up to float rounding
    # only (another XLA graph: its fusions may round an update differently; this CPU run
    # matched bit for bit, test_alpha_zero_trains_exactly_as_without_teacher's is 1 ulp off).
    chunks, final = _cli_metrics(outs["none"])(0)
    same(chunks0, final0, chunks, final)
    assert float(np.mean([c["loss/critic"] for c in chunks])) > 0.0
    # alpha 1 = the single program with --hparams.pr-alpha 1, up to float rounding (also:
    # the teacher's forward pass is batched over the sweep's runs; alpha 1 trains on it).
    same(chunks1, final1, *_cli_metrics(outs["one"])(0))


def test_alpha_one_trains_on_minus_the_teacher_reward(teacher_run):
    """With alpha 1 the critic's reward is -r_teacher: the update sees a different reward."""
    from tests.probes import PointReach

    one, _ = _one_run(_student(teacher_run, hparams=_alpha(1.0)), PointReach())
    zero, _ = _one_run(_student(teacher_run, hparams=_alpha(0.0)), PointReach())
    np.testing.assert_array_equal(one.replay.data.teacher_alpha[:48], 1.0)
    # Random actions before learning starts (init_steps 12: 3 iterations): same transitions.
    np.testing.assert_allclose(
        one.replay.data.teacher_reward[:12], zero.replay.data.teacher_reward[:12], rtol=1e-6
    )
    critic = [np.asarray(x) for x in jax.tree.leaves(one.agent.critic.params)]
    critic0 = [np.asarray(x) for x in jax.tree.leaves(zero.agent.critic.params)]
    assert any(not np.allclose(a, b) for a, b in zip(critic, critic0, strict=True))


def test_teacher_config_errors(teacher_run):
    from tests.probes import tiny_train_config

    with pytest.raises(ValueError, match="--hparams.pr-alpha 1.5: .* must be in \\[0, 1\\]"):
        tiny_train_config(teacher=teacher_run, hparams=_alpha(1.5))
    with pytest.raises(ValueError, match="--sweep.pr-alpha -0.1: .* must be in \\[0, 1\\]"):
        tiny_train_config(teacher=teacher_run, sweep=SweepConfig(pr_alpha=(0.0, -0.1)))
    with pytest.raises(ValueError, match="teacher_members=\\[0\\] needs --teacher"):
        tiny_train_config(teacher_members=(0,))
    with pytest.raises(ValueError, match="pr_reward_min must be < 0"):
        tiny_train_config(pr_reward_min=0.0)


def test_cli_student_with_teacher_logs_and_reevaluates(teacher_run, tmp_path):
    import json

    from jaxsafe import evaluate

    out = str(tmp_path / "student")
    # A relative --teacher is stored as an absolute path (resume/evaluate from anywhere).
    args = TINY_CLI_ARGS + ["--teacher", os.path.relpath(teacher_run), "--pr-alpha-schedule",
                            "reward_based", "--out", out]
    assert train.main(args) == 0
    with open(os.path.join(out, "config.json")) as f:
        config = json.load(f)["config"]
    assert config["teacher"]["run"] == os.path.abspath(teacher_run)
    assert config["teacher"]["pr_alpha_schedule"] == "reward_based"
    with open(os.path.join(out, "metrics.jsonl")) as f:
        records = [json.loads(line) for line in f]
    for name in ("train/teacher_reward", "train/teacher_confidence", "train/pr_alpha"):
        assert all(name in r for r in records), name
    assert 0.0 < records[-1]["train/teacher_confidence"] <= 1.0
    with open(os.path.join(out, "final.json")) as f:
        final = json.load(f)
    assert evaluate.main([out]) == 0  # rebuilds the program, teacher included
    with open(os.path.join(out, "evaluation.json")) as f:
        (setting,) = json.load(f)["settings"]
    assert [r["eval/success_rate"] for r in setting["runs"]] == [
        r["eval/success_rate"] for r in final["runs"]
    ]
    assert [r["eval/episode_return"] for r in setting["runs"]] == [
        r["eval/episode_return"] for r in final["runs"]
    ]


def test_pixel_student_gets_the_teachers_reward_for_the_state_part(teacher_run):
    """DrQ on the pixel probe with a one-member state teacher: the stored r_teacher of the
    newest env step is the teacher's for the state entries of the env's final_obs."""
    from tests.pixel_probes import PixelPointReach, pixel_student_config

    config = pixel_student_config(teacher_run, pr_alpha=0.5)
    # The probe's state part is PointReach's: the state teacher applies (the env names
    # differ, so the teacher is handed over instead of loaded with the name check).
    model, one = program_lib.load_teacher(teacher_run, members=[2])
    env = PixelPointReach(cost_center=None)
    parts = program_lib.make_train_parts(config, env, teacher=(model, one))
    hparams = registry.get_algo("drq", True).make_hyperparams(pr_alpha=0.5)  # traced
    state = jax.jit(parts.init)(jax.random.PRNGKey(0), hparams)
    state, metrics = jax.jit(parts.train_chunk)(state)
    assert float(metrics["train/updates"]) > 0 and np.isfinite(float(metrics["loss/critic"]))
    np.testing.assert_allclose(metrics["train/pr_alpha"], 0.5)
    row = int(state.replay.insert_position) - 1  # the newest env step (one row of 4 envs)
    stored = parts.replay.gather(state.replay, row * 4 + jnp.arange(4))
    np.testing.assert_array_equal(stored.teacher_alpha, 0.5)
    from jaxsafe.envs.base import flatten_obs

    final = flatten_obs(state.env.final_obs)
    taught = jax.vmap(lambda o: teacher.member_actions(model, one, o)[0])(final)
    np.testing.assert_allclose(
        stored.teacher_reward, teacher.teacher_reward(stored.action, taught, 1.0), rtol=1e-5,
        atol=1e-7,
    )


def test_best_actors_are_each_runs_best_evaluation(teacher_run):
    import json

    from jaxsafe.best_actors import BestActors
    from jaxsafe.program import restore_run

    with open(os.path.join(teacher_run, "metrics.jsonl")) as f:
        evals = [r for r in map(json.loads, f) if "eval/success_rate" in r]
    assert [r["env_steps"] for r in evals] == [32, 64, 96]
    returns = np.asarray([r["per_run"]["eval/episode_return"] for r in evals])  # [T, S]
    meta = BestActors(teacher_run).read_meta()
    best = returns.argmax(axis=0)
    assert meta["env_steps"] == [evals[t]["env_steps"] for t in best]
    np.testing.assert_allclose(meta["score"], returns.max(axis=0), rtol=1e-6)
    assert meta["env_steps"] != [96, 96, 96]  # some best actor is not the latest (a real check)
    model, ensemble = program_lib.load_teacher(teacher_run, checkpoint="best")
    for i, step in enumerate(meta["env_steps"]):
        at_best = restore_run(teacher_run, step=step).state.agent.actor.params
        for got, want in zip(
            jax.tree.leaves(ensemble.actor_params), jax.tree.leaves(at_best), strict=True
        ):
            np.testing.assert_array_equal(np.asarray(got)[i], np.asarray(want)[i])


def test_best_teacher_needs_saved_best_actors(teacher_run, tmp_path):
    import shutil

    copy = str(tmp_path / "no_best")
    shutil.copytree(teacher_run, copy, ignore=shutil.ignore_patterns("best_actors"))
    with pytest.raises(FileNotFoundError, match="train with --save-best-actors"):
        program_lib.load_teacher(copy, checkpoint="best")
    with pytest.raises(ValueError, match="save_best_actors needs periodic evaluations"):
        from tests.probes import tiny_train_config

        tiny_train_config(save_best_actors=True, eval_interval=0)


def test_best_teacher_loads_without_checkpoints(teacher_run, tmp_path):
    # A teacher carried as config.json + best_actors/ (no checkpoints, no replay) gives the
    # same ensemble as the full run directory; "latest" still needs a checkpoint.
    import shutil

    copy = str(tmp_path / "best_only")
    shutil.copytree(teacher_run, copy, ignore=shutil.ignore_patterns("checkpoints"))
    full_model, full = program_lib.load_teacher(teacher_run, members=[2, 0], checkpoint="best")
    model, slim = program_lib.load_teacher(copy, members=[2, 0], checkpoint="best")
    assert (model.num_members, model.obs_dim, model.action_dim) == (
        full_model.num_members, full_model.obs_dim, full_model.action_dim)  # fmt: skip
    for got, want in zip(
        jax.tree.leaves(slim.actor_params), jax.tree.leaves(full.actor_params), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    with pytest.raises(FileNotFoundError):
        program_lib.load_teacher(copy, checkpoint="latest")


def test_best_actors_continue_across_a_resume(teacher_run, tmp_path):
    import json

    from jaxsafe.best_actors import BestActors

    out = str(tmp_path / "resumed")
    extra = ["--seeds", "3", "--eval-interval", "32", "--checkpoint-interval", "32",
             "--keep-checkpoints", "5", "--save-best-actors", "--out", out]
    assert train.main(TINY_CLI_ARGS + extra + ["--total-env-steps", "64"]) == 0
    assert train.main(["--out", out, "--resume", "--total-env-steps", "96", "--no-progress"]) == 0
    with open(os.path.join(out, "metrics.jsonl")) as f:
        assert [r["env_steps"] for r in map(json.loads, f) if "eval/success_rate" in r] == [
            32, 64, 96]
    assert BestActors(out).read_meta() == BestActors(teacher_run).read_meta()
    _, straight = program_lib.load_teacher(teacher_run, checkpoint="best")
    _, resumed = program_lib.load_teacher(out, checkpoint="best")
    for a, b in zip(jax.tree.leaves(straight.actor_params), jax.tree.leaves(resumed.actor_params),
                    strict=True):
        np.testing.assert_array_equal(a, b)


def test_evaluate_best_actors_equals_evaluating_each_runs_best_checkpoint(teacher_run, tmp_path):
    """Table 5.1's teacher evaluation: each run acts with its best actor."""
    import json

    from jaxsafe import evaluate
    from jaxsafe.best_actors import BestActors

    def run_metrics(path, *flags):
        assert evaluate.main([teacher_run, "--out", path, *flags]) == 0
        with open(path) as f:
            result = json.load(f)
        return result, [
            {k: v for k, v in r.items() if k.startswith("eval")} for r in result["settings"][0]["runs"]
        ]

    result, best = run_metrics(str(tmp_path / "best.json"), "--best-actors")
    meta = BestActors(teacher_run).read_meta()
    assert result["best_actors"] == meta
    for step in sorted(set(meta["env_steps"])):
        _, at_step = run_metrics(str(tmp_path / f"step{step}.json"), "--step", str(step))
        for i, best_step in enumerate(meta["env_steps"]):
            if best_step == step:
                assert best[i] == at_step[i], (i, step)


def test_evaluate_best_actors_without_checkpoints_equals_the_full_run(teacher_run, tmp_path):
    """A teacher kept as config.json + best_actors/ (as in benchmarks/results/) evaluates
    to the same numbers as its full run directory; the selector needs the critics."""
    import json
    import shutil

    from jaxsafe import evaluate

    copy = str(tmp_path / "best_only")
    shutil.copytree(teacher_run, copy, ignore=shutil.ignore_patterns("checkpoints"))

    def runs(run, path):
        assert evaluate.main([run, "--best-actors", "--out", path]) == 0
        with open(path) as f:
            result = json.load(f)
        return result, [
            {k: v for k, v in r.items() if k.startswith("eval")} for r in result["settings"][0]["runs"]
        ]

    full, full_runs = runs(teacher_run, str(tmp_path / "full.json"))
    slim, slim_runs = runs(copy, str(tmp_path / "slim.json"))
    assert slim_runs == full_runs
    assert slim["checkpoint_step"] is None and slim["best_actors"] == full["best_actors"]
    assert slim["env_steps"] == max(full["best_actors"]["env_steps"])
    config_path = os.path.join(copy, "config.json")
    with open(config_path) as f:
        saved = json.load(f)
    saved["config"]["agent"]["cost"] = "safety_evaluation"
    for row in saved["runs"]:
        row["cost"] = "safety_evaluation"
    with open(config_path, "w") as f:
        json.dump(saved, f)
    with pytest.raises(ValueError, match="needs the critics of a checkpoint"):
        evaluate.evaluate_run(evaluate.EvaluateArgs(run=copy, best_actors=True))


def test_latest_teacher_loads_from_an_evaluation_only_export(teacher_run, tmp_path):
    from jaxsafe import export

    copy = str(tmp_path / "evaluation_only")
    assert export.main([teacher_run, copy, "--evaluation-only"]) == 0
    _, full = program_lib.load_teacher(teacher_run, members=[1, 2])
    _, slim = program_lib.load_teacher(copy, members=[1, 2])
    for got, want in zip(
        jax.tree.leaves(slim.actor_params), jax.tree.leaves(full.actor_params), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    with pytest.raises(FileNotFoundError, match="only the evaluation state"):
        program_lib.load_teacher(copy, step=1)


def test_the_best_actor_score_rules():
    # thesis: the original's best_model, r - c for reward runs and r for the others;
    # return_minus_cost: r - c for every run (a teacher picked for its cost too).
    from types import SimpleNamespace

    from jaxsafe.config import TrainConfig
    from jaxsafe.trainer import eval_scores

    runs = [SimpleNamespace(cost="reward"), SimpleNamespace(cost="safety_training")]
    metrics = [{"eval/episode_return": -10.0, "eval/episode_cost": 2.0},
               {"eval/episode_return": -8.0, "eval/episode_cost": 3.0}]  # fmt: skip
    assert eval_scores(metrics, runs) == [-12.0, -8.0]
    assert eval_scores(metrics, runs, "return_minus_cost") == [-12.0, -11.0]
    config = TrainConfig.from_flat(save_best_actors=True, best_actor_score="return_minus_cost")
    assert config.checkpoint.best_actor_score == "return_minus_cost"
    with pytest.raises(ValueError, match=r"unknown best_actor_score 'r'; choose one of \['thesis'"):
        TrainConfig.from_flat(best_actor_score="r")
