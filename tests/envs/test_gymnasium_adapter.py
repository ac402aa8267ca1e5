"""The Gymnasium adapter: Gymnasium's own checker, equivalence with the pure-JAX env and
with Gymnasium's SyncVectorEnv, goal relabelling, seeding, truncation.

Compile budget: each env configuration compiles its step once (the adapter shares compiled
functions between instances of one configuration, and one vector step serves all autoreset
modes), so the FetchReach tests all use one short sparse configuration.
"""

from __future__ import annotations

import functools
import os
import warnings

import gymnasium as gym
import jax
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env, data_equivalence
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import jaxsafe.envs as E
from jaxsafe.envs import gymnasium_adapter as GA

jax.config.update("jax_compilation_cache_dir", os.path.join("/tmp", "jaxsafe_test_jax_cache"))

L = 3  # episode length of the vector tests
N = 3  # envs per batch
VEC = dict(episode_length=L, reward_type="sparse")
CHECK_OPTIONS = {
    "FetchReach": VEC,  # shares its compiled step with the vector tests' single envs
    "FetchPush": dict(episode_length=L),
    "FetchPushBarrier": dict(episode_length=10),
}
INF_BOX_WARNING = "Box observation space"  # gymnasium-robotics' Fetch spaces warn alike


def actions(steps: int, n: int | None = None, seed: int = 0) -> np.ndarray:
    shape = (steps, 4) if n is None else (steps, n, 4)
    return np.random.default_rng(seed).uniform(-1, 1, shape).astype(np.float32)


# ------------------------------------------------------------------------ registration
def test_ids_registered_for_every_task():
    assert GA.GYMNASIUM_IDS == [f"jaxsafe/{t}-v0" for t in E.ENVS]
    assert all(i in gym.registry for i in GA.GYMNASIUM_IDS)
    assert GA.register_gymnasium_envs() == GA.GYMNASIUM_IDS  # idempotent
    with pytest.raises(ValueError, match="unknown task 'FetchPick'"):
        GA.gymnasium_id("FetchPick")


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="auto_reset is set by the Gymnasium adapter"):
        GA.JaxsafeGoalEnv("FetchReach", auto_reset=True)
    with pytest.raises(ValueError, match="autoreset_mode='Sometimes'"):
        GA.JaxsafeVectorGoalEnv("FetchReach", num_envs=2, autoreset_mode="Sometimes")
    with pytest.raises(ValueError, match="num_envs=0"):
        GA.JaxsafeVectorGoalEnv("FetchReach", num_envs=0)
    with pytest.raises(ValueError, match="disagree"):
        GA.JaxsafeVectorGoalEnv("FetchReach", num_envs=2, max_episode_steps=5, episode_length=7)
    with pytest.raises(ValueError, match=r"seed -1 is not allowed"):
        GA.seed_keys([-1])


def test_seed_keys_are_prng_keys():
    seeds = [0, 1, 123, 2**31, 2**32 - 1]
    expected = np.stack([np.asarray(jax.random.PRNGKey(s)) for s in seeds])
    np.testing.assert_array_equal(GA.seed_keys(seeds), expected)


# ---------------------------------------------------------------------------- checker
@pytest.mark.parametrize("task", list(E.ENVS))
def test_gymnasium_check_env_passes(task):
    env = gym.make(GA.gymnasium_id(task), **CHECK_OPTIONS[task])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # make sets the spec, so the determinism checks run
    other = [str(w.message) for w in caught if INF_BOX_WARNING not in str(w.message)]
    assert other == []
    obs, info = env.reset(seed=0)
    sizes = {"FetchReach": 10, "FetchPush": 25, "FetchPushBarrier": 31}
    assert obs["observation"].shape == (sizes[task],) and obs["desired_goal"].shape == (3,)
    assert obs["observation"].dtype == np.float32 and info == {}
    _, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert isinstance(reward, float) and terminated is False and truncated is False
    assert set(info) == {"is_success", "cost"}


def test_barrier_cost_in_info_and_compute_cost():
    env = gym.make("jaxsafe/FetchPushBarrier-v0", **CHECK_OPTIONS["FetchPushBarrier"])
    obs, _ = env.reset(seed=3)
    costs, infos, goals = [], [], []
    for _ in range(10):
        # Drive the grip site straight at the barrier (observation[25:28]).
        grip, barrier = obs["observation"][:3], obs["observation"][25:28]
        a = np.append(np.clip((barrier - grip) / 0.05, -1, 1), 0.0).astype(np.float32)
        obs, _, _, _, info = env.step(a)
        assert info["cost"] == pytest.approx(float(env.unwrapped.state.cost))
        costs.append(info["cost"])
        infos.append(info)
        goals.append(obs["achieved_goal"])
    assert max(costs) > 0.0 and min(costs) >= 0.0 and max(costs) <= 1.0
    ag = np.stack(goals)
    relabelled = ag[::-1]  # the cost does not depend on the goal
    u = env.unwrapped
    np.testing.assert_allclose(u.compute_cost(ag, relabelled, np.array(infos)), costs, rtol=1e-6)
    np.testing.assert_allclose(u.compute_cost(ag, relabelled, {"cost": np.array(costs)}), costs)
    assert u.compute_cost(ag[0], ag[0], infos[0]) == pytest.approx(costs[0])
    with pytest.raises(ValueError, match="no 'cost' key"):
        u.compute_cost(ag, ag, {})


# ------------------------------------------------------------ seeding and truncation
def test_seeding_reproduces_episodes_and_truncates_at_episode_length():
    env = gym.make("jaxsafe/FetchReach-v0", **CHECK_OPTIONS["FetchReach"])

    def episodes(seed):
        obs, _ = env.reset(seed=seed)
        out, truncs = [obs], []
        for a in actions(2 * L):
            obs, _, terminated, truncated, _ = env.step(a)
            out.append(obs)
            truncs.append(truncated)
            assert terminated is False
            if truncated:
                obs, _ = env.reset()
                out.append(obs)
        return out, truncs

    first, truncs = episodes(7)
    again, _ = episodes(7)
    other, _ = episodes(8)
    assert truncs == [False] * (L - 1) + [True] + [False] * (L - 1) + [True]
    assert all(data_equivalence(a, b, exact=True) for a, b in zip(first, again, strict=True))
    assert not data_equivalence(first[0], other[0])
    # The second episode starts from the key the first carried, as jaxsafe's auto-reset does.
    assert not data_equivalence(first[0], first[L + 1])


# --------------------------------------------------------- equivalence with pure JAX
STEPS = 2 * L + 1


@functools.cache
def pure_rollout(seed: int = 5, steps: int = STEPS):
    """The pure-JAX env (auto-reset on) reset with PRNGKey(seed + i) and stepped (one compile)."""
    venv = E.vmap_env(E.make("FetchReach", **VEC))
    step = jax.jit(venv.step)
    state = jax.jit(venv.reset)(GA.seed_keys(range(seed, seed + N)))
    first = jax.device_get(state.obs)
    states = []
    for a in actions(steps, N):
        state = step(state, a)
        states.append(jax.device_get(state))
    return first, states


def assert_obs_equal(adapter_obs, jax_obs, index=slice(None)):
    for k in GA.GOAL_KEYS:
        np.testing.assert_allclose(adapter_obs[k], jax_obs[k][index], rtol=0, atol=1e-6)


def test_vector_same_step_equals_pure_jax():
    first, states = pure_rollout()
    envs = gym.make_vec("jaxsafe/FetchReach-v0", num_envs=N, autoreset_mode="SameStep", **VEC)
    assert envs.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    obs, _ = envs.reset(seed=5)
    assert_obs_equal(obs, first)
    for t, (a, s) in enumerate(zip(actions(STEPS, N), states, strict=True)):
        obs, reward, terminated, truncated, info = envs.step(a)
        assert_obs_equal(obs, s.obs)
        np.testing.assert_allclose(reward, s.reward, atol=1e-6)
        np.testing.assert_array_equal(truncated, s.truncated)
        assert truncated.all() == ((t + 1) % L == 0) and not terminated.any()
        if truncated.any():
            assert "is_success" not in info  # every env ended: all info is in final_info
            for i in range(N):
                assert_obs_equal(info["final_obs"][i], s.final_obs, i)
            np.testing.assert_array_equal(info["final_info"]["is_success"], s.is_success)
            np.testing.assert_array_equal(info["final_info"]["cost"], s.cost)
        else:
            np.testing.assert_array_equal(info["is_success"], s.is_success)
            np.testing.assert_array_equal(info["cost"], s.cost)


def test_vector_next_step_equals_pure_jax_one_step_later():
    # NEXT_STEP spends one extra step per episode on the reset (its action is ignored).
    first, states = pure_rollout()
    envs = gym.make_vec("jaxsafe/FetchReach-v0", num_envs=N, **VEC)
    assert envs.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    obs, _ = envs.reset(seed=5)
    assert_obs_equal(obs, first)
    acts = actions(STEPS, N)
    for t, s in enumerate(states):
        obs, reward, _, truncated, info = envs.step(acts[t])
        assert_obs_equal(obs, s.final_obs)
        np.testing.assert_allclose(reward, s.reward, atol=1e-6)
        np.testing.assert_array_equal(truncated, s.truncated)
        np.testing.assert_array_equal(info["is_success"], s.is_success)
        if truncated.any():
            obs, reward, terminated, truncated, info = envs.step(np.full((N, 4), 9.0, np.float32))
            assert_obs_equal(obs, s.obs)  # the fresh episode of the pure-JAX auto-reset
            assert not reward.any() and not terminated.any() and not truncated.any()
            assert info == {}


# ------------------------------------------------- equivalence with Gymnasium's own
def run_both(mode: str, steps: int, seed: int = 11):
    ours = GA.JaxsafeVectorGoalEnv("FetchReach", num_envs=N, autoreset_mode=mode, **VEC)
    sync = SyncVectorEnv(
        [lambda: GA.JaxsafeGoalEnv("FetchReach", **VEC) for _ in range(N)], autoreset_mode=mode
    )
    pairs = [(ours.reset(seed=seed), sync.reset(seed=seed))]
    for a in actions(steps, N, seed=1):
        pairs.append((ours.step(a), sync.step(a)))
    return ours, sync, pairs


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
def test_vector_env_matches_sync_vector_env_of_single_envs(mode):
    ours, sync, pairs = run_both(mode, 3 * L + 2)
    # A masked reset mid-episode puts env 1 out of step with the others, so later steps
    # end some envs' episodes but not all (partial autoreset masks).
    mask = np.array([False, True, False])
    pairs.append(
        (
            ours.reset(seed=[None, 99, None], options={"reset_mask": mask}),
            sync.reset(seed=[None, 99, None], options={"reset_mask": mask}),
        )
    )
    partial = False
    for a in actions(2 * L + 1, N, seed=2):
        pairs.append((ours.step(a), sync.step(a)))
        truncated = pairs[-1][0][3]
        partial |= truncated.any() and not truncated.all()
    assert partial
    for a, b in pairs:
        assert data_equivalence(a, b), (a, b)


def test_disabled_mode_and_reset_mask_match_sync_vector_env():
    ours, sync, pairs = run_both("Disabled", L)
    for a, b in pairs:
        assert data_equivalence(a, b)
    with pytest.raises(RuntimeError, match=r"envs \[0, 1, 2\] ended their episode"):
        ours.step(np.zeros((N, 4), np.float32))
    mask = np.array([True, False, True])
    a = ours.reset(seed=[40, None, 42], options={"reset_mask": mask})
    b = sync.reset(seed=[40, None, 42], options={"reset_mask": mask})
    assert data_equivalence(a, b)
    with pytest.raises(RuntimeError, match=r"envs \[1\] ended"):
        ours.step(np.zeros((N, 4), np.float32))


# ------------------------------------------------------------------ goal relabelling
@pytest.mark.parametrize(
    ("task", "reward_type"), [("FetchPush", "dense"), ("FetchReach", "sparse")]
)
def test_compute_reward_equals_env_reward_for_relabelled_goals(task, reward_type):
    env = GA.JaxsafeGoalEnv(task, **CHECK_OPTIONS[task])
    assert env.jaxsafe_env.config.reward_type == reward_type
    rng = np.random.default_rng(0)
    successes = []
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        for radius, a in zip((0.01, 0.1), 0.1 * actions(L - 1, seed=seed), strict=True):
            # Relabel with a goal 1 cm or 10 cm from the achieved goal (small actions move
            # it by at most 5 mm), so sparse rewards see success and failure.
            direction = rng.normal(size=3)
            offset = radius * direction / np.linalg.norm(direction)
            goal = (obs["achieved_goal"] + offset).astype(np.float32)
            env._state = env.state.replace(goal=goal)
            obs, reward, _, _, info = env.step(a)
            np.testing.assert_array_equal(obs["desired_goal"], goal)
            assert env.compute_reward(obs["achieved_goal"], goal, info) == np.float32(reward)
            expected = env.jaxsafe_env.compute_success(obs["achieved_goal"], goal)
            assert info["is_success"] == float(expected)
            successes.append(info["is_success"])
    assert successes == [1.0, 0.0, 1.0, 0.0]


def test_compute_reward_is_vectorised_like_gymnasium_robotics():
    env = GA.JaxsafeVectorGoalEnv("FetchReach", num_envs=N, **VEC)
    obs, _ = env.reset(seed=0)
    ag, dg, rewards = [], [], []
    for a in actions(L - 1, N):
        obs, reward, _, _, _ = env.step(a)
        ag.append(obs["achieved_goal"])
        dg.append(obs["desired_goal"])
        rewards.append(reward)
    ag, dg, rewards = np.stack(ag), np.stack(dg), np.stack(rewards)  # [T, N, 3], [T, N]
    np.testing.assert_array_equal(env.compute_reward(ag, dg, None), rewards)
    # HER's "future" relabelling: goal = a later achieved goal (distance 0 -> success).
    relabelled = np.broadcast_to(ag[-1], ag.shape)
    r = env.compute_reward(ag, relabelled, np.full(ag.shape[:2], {}, dtype=object))
    assert r.shape == (L - 1, N) and r.dtype == np.float32 and (r[-1] == 0).all()
    flat = env.compute_reward(ag.reshape(-1, 3), relabelled.reshape(-1, 3), None)
    np.testing.assert_array_equal(flat.reshape(r.shape), r)
    for n in (1, 5, 7):  # padded batch sizes give the unpadded results
        np.testing.assert_array_equal(
            env.compute_reward(ag.reshape(-1, 3)[:n], relabelled.reshape(-1, 3)[:n]), flat[:n]
        )
    with pytest.raises(ValueError, match=r"achieved_goal must have shape \[\.\.\., 3\]"):
        env.compute_reward(np.zeros((2, 4)), np.zeros((2, 4)))
