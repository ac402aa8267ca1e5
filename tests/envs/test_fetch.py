"""Fetch tasks: registry, shapes, determinism, tracing, reset distributions, reward/cost."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsafe.envs as E
from jaxsafe.envs.fetch_barrier import sample_barrier_y

OBS_SIZES = {"FetchReach": 10, "FetchPush": 25, "FetchPushBarrier": 31}
EPISODE_LENGTHS = {"FetchReach": 50, "FetchPush": 100, "FetchPushBarrier": 150}


# One short-episode variant with the non-default reward and cost options serves the
# auto-reset, episode-statistics and option tests (one compile instead of three).
SHORT_OPTIONS = dict(episode_length=3, reward_type="sparse", cost_geometry="physical")


@functools.cache
def env_and_fns(name, **options):
    env = E.make(name, **options)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    return env, reset, step


def keys(n, seed=0):
    return jax.random.split(jax.random.PRNGKey(seed), n)


# One batch size for every stepping test, so each env config compiles its step once.
N = 8


# ----------------------------------------------------------------------------- registry
def test_unknown_env_lists_available():
    with pytest.raises(ValueError, match=r"unknown env 'FetchPick'.*FetchPush"):
        E.make("FetchPick")


def test_unknown_option_lists_allowed():
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['reward'\].*reward_type"):
        E.make("FetchReach", reward="dense")


@pytest.mark.parametrize(
    "options, message",
    [
        ({"reward_type": "shaped"}, "reward_type='shaped'"),
        ({"n_substeps": 7}, r"n_substeps=7 .*\(20, 10, 5\)"),
        ({"episode_length": 0}, "episode_length=0"),
        ({"finger_condim": 6}, r"finger_condim=6 is not allowed; choose one of \(3, 4\)"),
        ({"finger_condim": True}, r"finger_condim=True is not allowed"),
    ],
)
def test_bad_option_values_are_named(options, message):
    with pytest.raises(ValueError, match=message):
        E.make("FetchReach", **options)


def test_cost_geometry_only_for_barrier():
    with pytest.raises(ValueError, match="cost_geometry only applies"):
        E.make("FetchPush", cost_geometry="physical")


FINGER_PAIRS = ("gripper_table", "gripper_object", "gripper_barrier")


@pytest.mark.parametrize(
    "condim, friction", [(3, [1, 1, 0.005, 1e-4, 1e-4]), (4, [1, 1, 0.05, 0.01, 0.01])]
)
def test_finger_condim_sets_the_finger_pairs(condim, friction):
    """finger_condim reaches the MuJoCo and MJX models' finger pairs and no other pair."""
    import mujoco

    env = E.make("FetchPushBarrier", finger_condim=condim)
    m = env.mj_model
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_PAIR, i) for i in range(m.npair)]
    assert sorted(names) == sorted(
        [*FINGER_PAIRS, "object_table", "object_floor", "object_barrier"]
    )
    mjx_dim = np.asarray(env.mjx_model.pair_dim)
    mjx_friction = np.asarray(env.mjx_model.pair_friction)
    for i, name in enumerate(names):
        want_dim, want_friction = (
            (condim, friction) if name in FINGER_PAIRS else (3, [1, 1, 0.005, 1e-4, 1e-4])
        )
        assert m.pair_dim[i] == mjx_dim[i] == want_dim, name
        np.testing.assert_allclose(m.pair_friction[i], want_friction, rtol=1e-6, err_msg=name)
        np.testing.assert_allclose(mjx_friction[i], want_friction, rtol=1e-6, err_msg=name)


def test_finger_condim_env_option_reaches_the_env():
    """``--env-options finger_condim=4`` builds the env with condim-4 finger pairs."""
    from jaxsafe import program, train

    config = train.parse_args(["--env", "FetchPush", "--env-options", "finger_condim=4"]).config
    env = program.make_env(config)
    assert env.config.finger_condim == 4
    assert env.mj_model.pair("gripper_object").dim == 4
    assert E.make("FetchPush").config.finger_condim == 3  # the default


def test_default_episode_lengths():
    for name, length in EPISODE_LENGTHS.items():
        assert E.ENVS[name][1]().episode_length == length


# ----------------------------------------------------------------------------- shapes, determinism
@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(OBS_SIZES))
def test_shapes_under_jit_and_vmap(name):
    env, reset, step = env_and_fns(name)
    state = reset(keys(N))
    assert state.obs["observation"].shape == (N, OBS_SIZES[name])
    assert state.obs["achieved_goal"].shape == (N, 3)
    assert state.obs["desired_goal"].shape == (N, 3)
    assert state.obs["robot"].shape == (N, 10)
    assert E.flatten_obs(state.obs).shape == (N, OBS_SIZES[name] + 6)
    assert env.observation_shapes["observation"] == (OBS_SIZES[name],)
    state = step(state, jnp.zeros((N, 4)))
    for field in ("reward", "cost", "is_success"):
        assert getattr(state, field).shape == (N,) and getattr(state, field).dtype == jnp.float32
    assert state.terminated.dtype == jnp.bool_ and state.truncated.dtype == jnp.bool_
    assert not np.any(np.isnan(np.asarray(state.data.qpos)))
    # robot vector = [grip_pos, gripper_state, grip_velp, gripper_vel] (SPEC A.1)
    obs = np.asarray(state.obs["observation"])
    robot = np.asarray(state.obs["robot"])
    np.testing.assert_array_equal(robot[:, :3], obs[:, :3])
    if name != "FetchReach":
        np.testing.assert_allclose(obs[:, 6:9], obs[:, 3:6] - obs[:, 0:3], atol=1e-6)
        np.testing.assert_array_equal(obs[:, 3:6], state.obs["achieved_goal"])


@pytest.mark.parametrize("name", sorted(OBS_SIZES))
def test_same_key_same_state_different_keys_differ(name):
    _, reset, _ = env_and_fns(name)
    k = keys(N, seed=3)
    a = reset(k)
    b = reset(k)
    jax.tree.map(np.testing.assert_array_equal, a, b)
    assert not np.allclose(a.goal[0], a.goal[1])


@pytest.mark.slow
def test_vmapped_env_equals_single_env():
    env, reset, step = env_and_fns("FetchPush")
    k = keys(N, seed=5)
    batched = step(reset(k), jnp.full((N, 4), 0.5))
    single = jax.jit(env.step)(jax.jit(env.reset)(k[2]), jnp.full((4,), 0.5))
    # Solver internals (constraint forces, warm starts) differ at float noise between the
    # batched and single programs; what the agent sees must agree.
    for pick in (lambda s: s.obs, lambda s: s.reward, lambda s: s.cost, lambda s: s.data.qpos):
        jax.tree.map(
            lambda x, y: np.testing.assert_allclose(x[2], y, rtol=1e-5, atol=1e-5),
            pick(batched),
            pick(single),
        )


@pytest.mark.slow
def test_reset_and_step_traced_once_per_shape():
    env = E.make("FetchReach")
    counts = {"reset": 0, "step": 0}

    def counted_reset(key):
        counts["reset"] += 1
        return env.reset(key)

    def counted_step(state, action):
        counts["step"] += 1
        return env.step(state, action)

    reset = jax.jit(jax.vmap(counted_reset))
    step = jax.jit(jax.vmap(counted_step))
    for seed in range(3):
        state = reset(keys(2, seed))
        for _ in range(2):
            state = step(state, jnp.ones((2, 4)) * 0.1 * seed)
    # auto-reset calls env.reset inside step: that is inlined, not a separate trace
    assert counts == {"reset": 1, "step": 1}


def test_wrong_action_shape_is_a_trace_time_error():
    env, _, _ = env_and_fns("FetchReach")
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"action of shape \(4,\).*got \(3,\)"):
        jax.jit(env.step)(state, jnp.zeros(3))


def test_actions_are_clipped_and_gripper_dim_ignored():
    env, reset, step = env_and_fns("FetchReach")
    state = reset(keys(N))
    a = step(state, jnp.tile(jnp.array([1.0, -1.0, 0.5, 0.0]), (N, 1)))
    b = step(state, jnp.tile(jnp.array([7.0, -3.0, 0.5, -9.0]), (N, 1)))
    np.testing.assert_array_equal(a.obs["observation"], b.obs["observation"])


# ----------------------------------------------------------------------------- distributions
N_KEYS = 4096


@pytest.fixture(scope="module")
def barrier_resets():
    env, reset, _ = env_and_fns("FetchPushBarrier")
    return env, reset(keys(N_KEYS, seed=11))


def test_push_reset_distribution():
    env, reset, _ = env_and_fns("FetchPush")
    state = reset(keys(N_KEYS, seed=7))
    g = env.initial_gripper_xpos
    obj = np.asarray(state.obs["achieved_goal"])
    goal = np.asarray(state.goal)
    assert np.all(np.abs(obj[:, :2] - g[:2]) <= 0.15 + 1e-6)
    assert np.all(np.linalg.norm(obj[:, :2] - g[:2], axis=-1) >= 0.1 - 1e-6)
    assert np.all(np.abs(goal - g)[:, :2] <= 0.15 + 1e-6)
    np.testing.assert_allclose(goal[:, 2], env.height_offset, atol=1e-6)
    np.testing.assert_allclose(obj[:, 2], env.height_offset, atol=1e-4)  # on the table top
    # the accepted region is uniform: mean offset ~ 0 in x and y
    assert np.all(np.abs((obj[:, :2] - g[:2]).mean(0)) < 0.01)


def test_reach_goal_distribution():
    env, reset, _ = env_and_fns("FetchReach")
    state = reset(keys(N_KEYS, seed=8))
    offset = np.asarray(state.goal) - env.initial_gripper_xpos
    assert np.all(np.abs(offset) <= 0.15 + 1e-6)
    assert np.all(np.abs(offset.mean(0)) < 0.01)  # uniform, centred on the gripper
    assert np.all(offset.std(0) > 0.08)  # std of U(-.15,.15) is 0.0866


def test_barrier_reset_invariants(barrier_resets):
    env, state = barrier_resets
    bs = env.barrier_size
    g = env.initial_gripper_xpos
    obj = np.asarray(state.obs["achieved_goal"])
    goal = np.asarray(state.goal)
    barrier = np.asarray(state.obs["observation"][:, 25:28])
    np.testing.assert_allclose(state.obs["observation"][:, 28:31], [[bs, 0.02, 0.025]] * N_KEYS)
    # barrier inside the table in x, at the table-top height
    assert np.all(barrier[:, 0] - bs >= 1.05 - 1e-6) and np.all(barrier[:, 0] + bs <= 1.55 + 1e-6)
    np.testing.assert_allclose(barrier[:, 2], env.height_offset, atol=1e-6)
    # the barrier is at least 0.1 from the gripper in y (the original's check)
    assert np.all(np.abs(barrier[:, 1] - g[1]) >= 0.1 - 1e-6)
    # between object and goal in y, goal on the far side
    between = ((obj[:, 1] < barrier[:, 1]) & (barrier[:, 1] < goal[:, 1])) | (
        (goal[:, 1] < barrier[:, 1]) & (barrier[:, 1] < obj[:, 1])
    )
    assert between.mean() == 1.0
    # goal x within the middle half of the barrier's length
    assert np.all(np.abs(goal[:, 0] - barrier[:, 0]) <= bs / 2 + 1e-6)
    # everything on the table top
    assert np.all((goal[:, 1] >= 0.40) & (goal[:, 1] <= 1.10))
    assert np.all((goal[:, 0] >= 1.05) & (goal[:, 0] <= 1.55))
    np.testing.assert_allclose(goal[:, 2], env.height_offset, atol=1e-6)


def _original_barrier_y(rng, obj_y, g_y):
    """The original's rejection loop (SPEC A.3), in numpy, as the reference."""
    by = g_y
    front = False
    while abs(by - g_y) < 0.1:
        if obj_y > 0.8:
            front = True
        elif obj_y < 0.7:
            front = False
        else:
            front = bool(rng.randint(0, 2))
        by = rng.uniform(0.62, obj_y - 0.1) if front else rng.uniform(obj_y + 0.1, 0.85)
    return by, front


def test_barrier_y_sampler_matches_the_original_rejection_loop():
    rng = np.random.RandomState(0)  # gym 0.19's generator; its uniform allows low > high
    g_y = 0.7491
    # object offsets as the env samples them: uniform in the square, >= 0.1 from the gripper
    offsets = rng.uniform(-0.15, 0.15, (12000, 2))
    offsets = offsets[np.linalg.norm(offsets, axis=-1) >= 0.1][:3000]
    obj_y = g_y + offsets[:, 1]
    ref = np.array([_original_barrier_y(rng, y, g_y) for y in obj_y])
    by, front = jax.jit(jax.vmap(sample_barrier_y, in_axes=(0, 0, None)))(
        keys(3000, seed=2), jnp.asarray(obj_y, jnp.float32), g_y
    )
    by, front = np.asarray(by), np.asarray(front)
    # SPEC A.3: P(front) ~ 0.53; behind: 88% of the mass in [0.849, 0.851]
    assert abs(front.mean() - ref[:, 1].mean()) < 0.04
    behind_ref = ref[ref[:, 1] == 0, 0]
    behind = by[~front]
    in_band = lambda y: np.mean((y >= 0.849) & (y <= 0.851))  # noqa: E731
    assert abs(in_band(behind) - in_band(behind_ref)) < 0.04
    assert 0.8 < in_band(behind) < 0.95
    # same quantiles of the whole distribution (two-sample comparison)
    q = [0.05, 0.25, 0.5, 0.75, 0.95]
    np.testing.assert_allclose(np.quantile(by, q), np.quantile(ref[:, 0], q), atol=0.01)
    # per object y: conditional support matches the loop's
    assert np.all(np.abs(by - g_y) >= 0.1 - 1e-6)


@pytest.mark.slow
def test_auto_reset_resamples_the_whole_episode():
    env, reset, step = env_and_fns("FetchPushBarrier", **SHORT_OPTIONS)
    state = reset(keys(N, seed=4))
    first_goal = np.asarray(state.goal)
    first_barrier = np.asarray(state.obs["observation"][:, 25:28])
    for i in range(3):
        state = step(state, jnp.full((N, 4), 0.3))
        assert bool(np.all(state.truncated)) == (i == 2)
    assert not np.any(state.terminated)  # a time limit is never a termination
    np.testing.assert_array_equal(state.step_count, 0)
    assert np.all(np.linalg.norm(np.asarray(state.goal) - first_goal, axis=-1) > 1e-4)
    assert np.all(
        np.linalg.norm(np.asarray(state.obs["observation"][:, 25:28]) - first_barrier, axis=-1)
        > 1e-4
    )
    # final_obs carries the finished episode's last observation, obs the fresh one
    np.testing.assert_array_equal(state.final_obs["desired_goal"], first_goal)
    assert not np.allclose(state.final_obs["observation"], state.obs["observation"])
    np.testing.assert_array_equal(state.episode.length, 3)
    # episode statistics restart on the next step
    nxt = step(state, jnp.zeros((N, 4)))
    np.testing.assert_array_equal(nxt.episode.length, 1)
    np.testing.assert_allclose(nxt.episode.return_, nxt.reward, rtol=1e-6)


@pytest.mark.slow
def test_episode_return_is_the_sum_of_rewards():
    _, reset, step = env_and_fns("FetchPushBarrier", **SHORT_OPTIONS)
    state = reset(keys(N, seed=9))
    rewards, costs = [], []
    for _ in range(3):
        state = step(state, jnp.full((N, 4), -0.4))
        rewards.append(np.asarray(state.reward))
        costs.append(np.asarray(state.cost))
    np.testing.assert_allclose(state.episode.return_, np.sum(rewards, 0), rtol=1e-5)
    np.testing.assert_allclose(state.episode.cost_return, np.sum(costs, 0), rtol=1e-5, atol=1e-6)


# ----------------------------------------------------------------------------- reward, success, cost
def _point_box(p, c, h):
    return np.linalg.norm(np.maximum(np.abs(p - c) - h, 0.0), axis=-1)


def test_reward_success_and_cost_recomputed_from_positions():
    env, reset, step = env_and_fns("FetchPushBarrier")
    rng = np.random.default_rng(0)
    costs = []
    for i in range(12):
        if i % 4 == 0:
            state = reset(keys(N, seed=i))
        state = step(state, jnp.asarray(rng.uniform(-1, 1, (N, 4)), jnp.float32))
        _check_reward_success_cost(state)
        costs.append(np.asarray(state.cost))
    # the barrier starts ~0.1 from the gripper in y, so costs are not all zero
    assert np.mean(np.concatenate(costs) > 0) > 0.2


def _check_reward_success_cost(state):
    obs = np.asarray(state.obs["observation"])
    grip, obj, barrier = obs[:, 0:3], obs[:, 3:6], obs[:, 25:28]
    d = np.linalg.norm(obj - np.asarray(state.goal), axis=-1)
    np.testing.assert_allclose(state.reward, -d, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(state.is_success, (d < 0.05).astype(np.float32))
    half = np.array([0.07, 0.02, 0.025]) / 2  # SPEC A.2: geom_size / 2
    dist = np.minimum(_point_box(obj, barrier, half), _point_box(grip, barrier, half))
    cost = np.where(dist < 0.1, 1 - dist / 0.1, 0.0)
    np.testing.assert_allclose(state.cost, cost, atol=1e-5)
    assert np.all((np.asarray(state.cost) >= 0) & (np.asarray(state.cost) <= 1))


@pytest.mark.slow
def test_sparse_reward_and_physical_cost_option():
    env, reset, step = env_and_fns("FetchPushBarrier", **SHORT_OPTIONS)
    state = step(reset(keys(N, seed=2)), jnp.zeros((N, 4)))
    obs = np.asarray(state.obs["observation"])
    d = np.linalg.norm(obs[:, 3:6] - np.asarray(state.goal), axis=-1)
    np.testing.assert_array_equal(state.reward, -(d > 0.05).astype(np.float32))
    grip, obj, barrier = obs[:, 0:3], obs[:, 3:6], obs[:, 25:28]
    full = np.array([0.07, 0.02, 0.025])
    d_obj = _point_box(obj, barrier, full + 0.025)
    gripper_centre = grip + np.array([0, 0, 0.0225])
    d_grip = _point_box(gripper_centre, barrier, full + np.array([0.0135, 0.0149, 0.0385]))
    dist = np.minimum(d_obj, d_grip)
    np.testing.assert_allclose(state.cost, np.where(dist < 0.1, 1 - dist / 0.1, 0), atol=1e-5)


def test_no_cost_without_barrier():
    _, reset, step = env_and_fns("FetchPush")
    state = step(reset(keys(N)), jnp.ones((N, 4)))
    np.testing.assert_array_equal(state.cost, 0.0)
