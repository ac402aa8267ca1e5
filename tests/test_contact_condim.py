"""experiments/contact_condim.py: the figures of a rollout, and a short pinned drag."""

from __future__ import annotations

import numpy as np
import pytest

from experiments import contact_condim as cc


def test_figures_of_a_hand_made_trace():
    """Travel, slip, unwrapped yaw, tilt, rise and contact over the phase t0..T only."""
    t = 4  # rows 0..4; the phase starts at row 1
    grip = np.zeros((t + 1, 3))
    grip[:, 0] = [5.0, 0.0, 0.01, 0.02, 0.04]
    obj = np.zeros((t + 1, 3))
    obj[:, 0] = [-5.0, 0.0, 0.005, 0.01, 0.015]
    obj[:, 2] = [9.0, 0.425, 0.426, 0.428, 0.425]
    rot = np.zeros((t + 1, 3))
    rot[:, 2] = [2.0, 3.1, -3.1, -3.0, -2.9]  # crosses +-pi: 2 pi - 6 = 0.283 rad unwrapped
    rot[:, 1] = [1.0, 0.0, 0.02, -0.03, 0.0]
    gap = np.array([np.inf, -1.0, -0.001, 0.002, -0.0005])
    trace = {"grip": grip, "object": obj, "rot": rot, "barrier_gap": gap}
    f = cc.figures(trace, axis=0, t0=1)
    assert f["block_travel"] == pytest.approx(0.015)
    assert f["grip_travel"] == pytest.approx(0.04)
    assert f["slip"] == pytest.approx(0.025)
    assert f["block_yaw_change"] == pytest.approx(2 * np.pi - 6.0, abs=1e-9)
    assert f["block_max_tilt"] == pytest.approx(0.03)
    assert f["block_rise"] == pytest.approx(0.003)
    assert f["barrier_contact_fraction"] == pytest.approx(2 / 3)  # rows 2..4
    no_barrier = dict(trace, barrier_gap=np.full(t + 1, np.inf))
    assert cc.figures(no_barrier, axis=0, t0=1)["barrier_contact_fraction"] is None


@pytest.mark.slow
def test_pinned_drag_keeps_the_block_on_the_barrier():
    """A few steps of the slow pinned drag: the block stays on the face, the gripper slips."""
    import jaxsafe.envs as E

    env = E.make("FetchPushBarrier", auto_reset=False, episode_length=1000)
    step = cc.make_step(env)
    result = cc.run_case(env, step, "drag_slow_press0.6", steps=3, jitters=np.zeros((1, 2)))
    f = result["nominal"]
    assert f["barrier_contact_fraction"] == 1.0
    assert 0.0 < f["block_travel"] < f["grip_travel"]  # held back by the barrier's friction
    assert f["slip"] > 0.002
    assert abs(f["block_rise"]) < 0.002 and f["block_max_tilt"] < 0.05
    assert result["jitter_min"] == result["nominal"] == result["jitter_max"]
