"""Exploratory behaviour goals (``--explore-goals frontier``, :mod:`jaxsafe.goal_explore`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe import goal_explore, sweep, train
from jaxsafe import program as program_lib
from tests.probes import PointReach, tiny_train_config
from tests.test_loop import _hparams, assert_trees_close


def test_log_density_matches_numpy():
    rng = np.random.default_rng(0)
    refs = rng.normal(size=(50, 3)).astype(np.float32) * np.array([0.1, 0.02, 0.0], np.float32)
    points = rng.normal(size=(7, 3)).astype(np.float32) * 0.1
    got = np.asarray(goal_explore.log_density(jnp.asarray(points), jnp.asarray(refs), 0.3))
    scale = np.sqrt(np.mean(refs.var(axis=0)))  # one scale; the constant z axis adds nothing
    sq = (((points[:, None] - refs[None]) / scale) ** 2).sum(-1) / (2 * 0.3**2)
    top = (-sq).max(-1)
    expected = top + np.log(np.exp(-sq - top[:, None]).sum(-1)) - np.log(50)
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)


def _frontier_inputs(size=300, capacity=512):
    """A dense cluster at the origin, a sparse ring of 12 goals at radius 0.3, and slots
    past ``size`` that hold garbage (they are not filled yet)."""
    rng = np.random.default_rng(1)
    achieved = np.full((capacity, 3), 1e6, np.float32)
    achieved[:size] = 0.0  # the height stays, as an object's on the table
    achieved[:size, :2] = rng.normal(size=(size, 2)) * 0.01
    ring = rng.choice(size, 12, replace=False)
    angle = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    achieved[ring, :2] = 0.3 * np.stack([np.cos(angle), np.sin(angle)], -1)
    return jnp.asarray(achieved), jnp.int32(size)


def test_frontier_goal_is_the_sparsest_of_its_candidates():
    achieved, size = _frontier_inputs()
    key = jax.random.PRNGKey(3)
    # Stored next observations [C, 7 + achieved + desired]: the goals are sliced from them.
    other = jnp.ones((achieved.shape[0], 3), jnp.float32)
    next_obs = jnp.concatenate([other, other * 5, other[:, :1], achieved, -other], -1)
    goals = np.asarray(goal_explore.frontier_goals(key, next_obs, size, 64, 0.2))
    # The same draws by hand: K candidates per env, R references, all in [0, size).
    key_candidates, key_references = jax.random.split(key)
    candidates = np.asarray(
        jax.random.randint(key_candidates, (64, goal_explore.CANDIDATES), 0, int(size))
    )
    references = np.asarray(
        jax.random.randint(key_references, (goal_explore.REFERENCES,), 0, int(size))
    )
    points = np.asarray(achieved)[candidates]
    density = np.asarray(
        goal_explore.log_density(jnp.asarray(points), achieved[references], 0.2)
    )
    expected = points[np.arange(64), density.argmin(-1)]
    np.testing.assert_array_equal(goals, expected)
    assert np.abs(goals).max() < 1.0  # never an unfilled slot
    on_ring = np.isclose(np.linalg.norm(goals[:, :2], axis=-1), 0.3, atol=1e-4)
    drew_ring = (np.linalg.norm(points[..., :2], axis=-1) > 0.29).any(-1)
    np.testing.assert_array_equal(on_ring, drew_ring)  # a sparse goal wins whenever drawn


def test_fetch_with_goal_changes_only_the_goal():
    from jaxsafe.envs import make

    env = make("FetchPush")
    state = env.reset(jax.random.PRNGKey(0))
    same = env.with_goal(state, state.goal)
    assert_trees_close(same, state, rtol=0, atol=0)
    goal = jnp.asarray([1.2, 0.8, 0.43], jnp.float32)
    moved = env.with_goal(state, goal)
    np.testing.assert_array_equal(moved.goal, goal)
    np.testing.assert_array_equal(moved.obs["desired_goal"], goal)
    np.testing.assert_array_equal(moved.data.mocap_pos[1], goal)  # the goal marker
    np.testing.assert_array_equal(moved.final_obs["desired_goal"], state.goal)
    for name in ("observation", "achieved_goal"):
        np.testing.assert_array_equal(moved.obs[name], state.obs[name])
    np.testing.assert_array_equal(moved.data.qpos, state.data.qpos)


EXPLORE_TINY = tiny_train_config(seeds=2, her="future", explore_goals="frontier",
                                 explore_goal_ratio=1.0)  # fmt: skip


def _run(config, chunks=4):
    env = PointReach()
    parts = program_lib.make_train_parts(config, env)
    runs = sweep.make_runs(config)
    program = sweep.make_sweep(parts.init, parts.train_chunk)
    state = program.init(sweep.run_keys(runs), _hparams(config, runs))
    for _ in range(chunks):
        state, _ = program.train_chunk(state)
    return state


def test_new_episodes_aim_at_stored_achieved_goals():
    # 16 iterations of 4 envs: every env started its second episode at iteration 10,
    # with 40 stored transitions, and ratio 1 gives each one a behaviour goal.
    state = _run(EXPLORE_TINY)
    for run in range(2):
        size = int(np.asarray(state.replay.size)[run])
        achieved = np.asarray(state.replay.data.next_obs)[run, :size, -6:-3]
        goals = np.asarray(state.env.goal)[run]
        np.testing.assert_array_equal(np.asarray(state.env.obs["desired_goal"])[run], goals)
        distance = np.abs(goals[:, None] - achieved[None]).max(-1).min(-1)
        np.testing.assert_array_equal(distance, 0.0)
        # The second episodes' transitions (iterations 10 to 15: slots 40 to 63, env-minor)
        # are stored with their behaviour goal and rewarded for it.
        data = jax.tree.map(lambda x, run=run: np.asarray(x)[run, 40:64], state.replay.data)
        assert size == 64 and (data.episode_step.reshape(6, 4) == np.arange(6)[:, None]).all()
        np.testing.assert_array_equal(
            data.obs[:, -3:].reshape(6, 4, 3), np.broadcast_to(goals, (6, 4, 3))
        )
        np.testing.assert_allclose(
            data.reward,
            -np.linalg.norm(data.next_obs[:, -6:-3] - data.next_obs[:, -3:], axis=-1),
            atol=1e-6,
        )


def test_the_compiled_chunk_does_not_copy_the_buffer():
    # Drawing from the buffer before the loop's in-place write of the iteration's
    # transitions made XLA copy the whole buffer every iteration (2 copies of the
    # [seeds, capacity, obs] arrays per chunk here; 1.5x slower per env step on the CPU).
    import re

    parts = program_lib.make_train_parts(EXPLORE_TINY, PointReach())
    runs = sweep.make_runs(EXPLORE_TINY)
    program = sweep.make_sweep(parts.init, parts.train_chunk)
    state = program.init(sweep.run_keys(runs), _hparams(EXPLORE_TINY, runs))
    text = program.train_chunk.lower(state).compile().as_text()
    assert np.asarray(state.replay.data.next_obs).shape == (2, 256, 12)
    copies = [line for line in text.splitlines() if re.search(r"= f32\[2,256,12\]\S* copy\(", line)]
    assert not copies, copies[:2]


def test_ratio_zero_is_the_run_without_exploration():
    plain = _run(tiny_train_config(seeds=2, her="future"), chunks=3)
    off = _run(EXPLORE_TINY.replace(explore_goal_ratio=0.0), chunks=3)
    # Only the window's task bookkeeping is extra: every episode aimed at the task's goal.
    valid = np.arange(100) < np.asarray(off.episodes.count)[:, None]
    assert valid.sum() > 0 and (np.asarray(off.episodes.task)[valid] == 1).all()
    assert not np.asarray(off.episodes.behaviour).any()
    off = off.replace(episodes=off.episodes.replace(task=None, behaviour=None))
    assert_trees_close(off, plain, rtol=0, atol=0)


def test_episode_window_tells_task_episodes_from_behaviour_goal_ones():
    from jaxsafe.train_state import EpisodeWindow

    window = EpisodeWindow.empty(size=3, num_envs=3).replace(behaviour=jnp.array([False, True, False]))
    window = window.record(jnp.array([True, True, False]), jnp.array([1.0, 1.0, 0.0]),
                           jnp.array([-1.0, -2.0, 0.0]), jnp.zeros(3))  # fmt: skip
    window = window.record(jnp.array([False, True, True]), jnp.array([0.0, 1.0, 0.0]),
                           jnp.array([0.0, -4.0, -8.0]), jnp.zeros(3))  # fmt: skip
    # Slots: env 0 (task, success), env 1 (behaviour, success); then the wrap: env 1 again
    # (behaviour, success) over slot 2 and env 2 (task, failure) over slot 0.
    np.testing.assert_array_equal(window.task, [1, 0, 0])
    np.testing.assert_array_equal(window.success, [0, 1, 1])
    metrics = jax.tree.map(float, window.means())
    assert metrics["train/success_rate"] == pytest.approx(2 / 3)
    assert metrics["train/task_success_rate"] == 0.0
    assert metrics["train/task_episodes_in_window"] == 1.0
    assert "train/task_success_rate" not in EpisodeWindow.empty().means()


def test_training_success_of_task_episodes_leaves_out_behaviour_goals():
    # 24 iterations, episodes of 10 steps: each env's first episode (task goal) ended at
    # iteration 9, its second (a behaviour goal, ratio 1) at iteration 19.
    state = _run(EXPLORE_TINY, chunks=6)
    for run in range(2):
        window = jax.tree.map(lambda x, run=run: np.asarray(x)[run], state.episodes)
        assert window.count == 8
        np.testing.assert_array_equal(window.task[:8], [1, 1, 1, 1, 0, 0, 0, 0])
        assert window.behaviour.all()  # the third episodes aim at behaviour goals too
        metrics = jax.tree.map(float, type(state.episodes).means(window))
        assert metrics["train/task_episodes_in_window"] == 4
        np.testing.assert_allclose(metrics["train/task_success_rate"], window.success[:4].mean())
        np.testing.assert_allclose(metrics["train/success_rate"], window.success[:8].mean())


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--explore-goals", "frontier"], "needs hindsight replay"),
        (["--her", "future", "--explore-goal-ratio", "1.5"], "explore_goal_ratio must be in"),
        (["--her", "future", "--explore-bandwidth", "0"], "explore_bandwidth must be > 0"),
    ],
)
def test_bad_explore_options_are_refused(args, message):
    with pytest.raises(ValueError, match=message):
        train.parse_args(args)


def test_coverage_diagnostic_on_a_hand_buffer():
    from types import SimpleNamespace

    from experiments.explore_coverage import coverage

    # 2 envs, 3 steps each (slots env-minor); obs = [barrier xyz (3), achieved (3), desired (3)].
    barrier = np.array([1.3, 0.75, 0.42], np.float32)
    start = np.array([[1.30, 0.85, 0.42], [1.20, 0.85, 0.42]], np.float32)
    path = np.array([  # the next_obs achieved goal of each stored step
        [[1.30, 0.85, 0.42], [1.20, 0.85, 0.42]],
        [[1.31, 0.85, 0.42], [1.10, 0.80, 0.42]],
        [[1.335, 0.85, 0.42], [1.10, 0.70, 0.42]],  # env 1 ends past the barrier's y
    ], np.float32)  # fmt: skip
    achieved_t = np.concatenate([start[None], path[:-1]])  # obs's achieved goal at step t
    obs = np.concatenate(
        [np.broadcast_to(barrier, (3, 2, 3)), achieved_t, np.zeros((3, 2, 3), np.float32)], -1
    ).reshape(6, 9)
    next_obs = np.concatenate(
        [np.broadcast_to(barrier, (3, 2, 3)), path, np.zeros((3, 2, 3), np.float32)], -1
    ).reshape(6, 9)
    pad = lambda x: np.concatenate([x, np.zeros((4,) + x.shape[1:], x.dtype)])  # noqa: E731
    data = SimpleNamespace(
        obs=pad(obs), next_obs=pad(next_obs),
        episode_step=pad(np.repeat(np.arange(3, dtype=np.int32), 2)),
    )  # fmt: skip
    state = SimpleNamespace(data=data, size=np.int32(6))
    got = coverage(state, num_envs=2, barrier_slice=slice(0, 3))
    assert got["stored"] == 6
    assert got["moved"] == pytest.approx(2 / 6)  # env 1 at steps 1 and 2 (>= 5 cm), env 0 never
    assert got["far_side"] == pytest.approx(1 / 6)
    assert got["cells"] == 5
