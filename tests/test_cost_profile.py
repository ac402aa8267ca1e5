"""``experiments/cost_profile.py``: the split of the cost by source, phase and outcome."""

from __future__ import annotations

import numpy as np
import pytest

from experiments import cost_profile


def _obs(grip, block, centre=(1.3, 0.75, 0.42), half=(0.07, 0.02, 0.025)):
    obs = np.zeros(31, np.float32)
    obs[0:3], obs[3:6], obs[-6:-3], obs[-3:] = grip, block, centre, half
    return obs


def test_split_cost_gives_the_cost_to_the_nearer_point():
    # Inner box: half-sizes (0.035, 0.01, 0.0125) around the centre.
    near_block = _obs(grip=(1.3, 0.95, 0.42), block=(1.3, 0.80, 0.42))  # block 0.04 away
    near_grip = _obs(grip=(1.3, 0.78, 0.42), block=(1.3, 0.95, 0.42))  # grip 0.02 away
    obs = np.stack([near_block, near_grip])
    block, grip = cost_profile.split_cost(obs, np.array([0.6, 0.8], np.float32))
    np.testing.assert_allclose(block, [0.6, 0.0])
    np.testing.assert_allclose(grip, [0.0, 0.8])


def test_profile_known_values():
    # Two episodes of 4 steps; episode 0 reaches the goal at step 2 and ends there.
    cost = np.array([[0.5, 0.5, 0.2, 0.2], [0.0, 1.0, 0.0, 0.0]])
    block = np.array([[0.5, 0.0, 0.2, 0.2], [0.0, 1.0, 0.0, 0.0]])
    grip = cost - block
    at_goal = np.array([[False, False, True, True], [False, False, False, False]])
    goal_cost = np.stack(
        [np.array([[0.1] * 4, [0.0] * 4]), np.array([[0.05] * 4, [0.0] * 4])], axis=-1
    )
    row = cost_profile.profile(
        cost, block, grip, at_goal, goal_cost, np.array([0.3, 0.0]), np.array([True, False]), 2
    )
    assert row["episode_cost"] == pytest.approx((1.4 + 1.0) / 2)
    assert row["block_cost"] == pytest.approx((0.9 + 1.0) / 2)
    assert row["gripper_cost"] == pytest.approx(0.5 / 2)
    assert row["cost_before_goal"] == pytest.approx((1.0 + 1.0) / 2)
    assert row["cost_from_goal_on"] == pytest.approx(0.4 / 2)
    assert row["goal_point_cost_from_goal_on"] == pytest.approx(0.2 / 2)
    assert row["goal_ball_cost_from_goal_on"] == pytest.approx(0.1 / 2)
    assert row["goal_point_costs_rate"] == pytest.approx(0.5)
    assert row["episode_cost_success"] == pytest.approx(1.4)
    assert row["episode_cost_failure"] == pytest.approx(1.0)
    assert row["first_step_at_goal_mean"] == pytest.approx(2.0)
    assert row["reached_goal_rate"] == pytest.approx(0.5)
    assert row["cost_per_bin"] == pytest.approx([(1.0 + 1.0) / 2, 0.4 / 2])
    assert row["first_state_cost"] == pytest.approx(0.15)
