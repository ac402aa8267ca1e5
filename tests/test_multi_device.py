"""Runs split over several devices (``--devices``): same results as one device, sharded state.

JAX fixes the device count when its backend starts, so the checks run in a fresh process
with 2 host CPU devices (:mod:`tests.multi_device_check`); this file asserts on its result.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("multi_device"))
    proc = subprocess.run(
        [sys.executable, "-m", "tests.multi_device_check", root],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    with open(os.path.join(root, "result.json")) as f:
        return json.load(f)


@pytest.mark.slow
def test_split_program_equals_one_device_program(result):
    assert result["devices"] == 2
    program = result["program"]
    # 4 runs: every leaf of the state after 3 chunks, and the chunk metrics.
    assert program["difference"]["exact"]
    assert program["difference"]["float"] < 1e-5
    layout = program["layout"]
    assert layout["agent_devices"] == 2
    assert layout["agent_shard_rows"] == [2, 2] and layout["replay_shard_rows"] == [2, 2]
    assert layout["iteration_replicated"]
    assert layout["iteration"] == 3 * layout["iterations_per_chunk"] > 0
    assert layout["fresh_lowers_as_restored"]  # a resumed run finds its compiled program
    words = np.asarray(layout["words"])
    assert len(set(words.tolist())) == 4  # the runs' keys differ, so the order is checked
    np.testing.assert_allclose(layout["map_all"], 2 * words)
    assert layout["map_all_devices"] == 2
    np.testing.assert_allclose(layout["map_subset"], 2 * words[[0, 1, 3]])


@pytest.mark.slow
def test_cli_on_two_devices_with_resume_matches_one_device(result):
    cli = result["cli"]
    assert cli["codes"] == [0, 0, 0, 0, 0, 0]
    assert cli["num_devices"] == [1, 2] and cli["env_steps"] == [96, 96]
    # Trained 32 steps, checkpointed, resumed to 96 (two chunks, a periodic evaluation
    # between them) on 2 devices == 96 straight on 1.
    np.testing.assert_allclose(cli["loss_two"], cli["loss_one"], rtol=1e-4, atol=1e-6)
    one = np.array(cli["final_one"], dtype=float)
    two = np.array(cli["final_two"], dtype=float)
    np.testing.assert_allclose(two, one, rtol=1e-4, atol=1e-5, equal_nan=True)
    # Runs 1 and 3 are the safety_evaluation ones: they also have the tanh(mu) numbers.
    assert np.isnan(one[[0, 2], 3]).all() and not np.isnan(one[[1, 3], 3]).any()
    # Resumed without buffers: the buffers restart empty (32 transitions per run after
    # the first chunk), the counters go on.
    assert cli["light_steps"] == [32, 64, 96]
    assert cli["light_replay_sizes"] == [32.0, 64.0, 32.0]
    # jaxsafe.evaluate on 2 devices reproduces the final evaluation.
    assert cli["evaluation_devices"] == 2
    np.testing.assert_allclose(
        np.array(cli["evaluation_two"], dtype=float), two[:, :3], rtol=1e-5, atol=1e-6
    )


def test_bad_device_counts_are_named_errors(result):
    errors = result["errors"]
    too_many = errors["too_many_devices"]
    assert too_many["code"] == 1
    assert "devices=3, but this machine has 2 cpu device(s)" in too_many["stderr"]
    uneven = errors["uneven_split"]
    assert uneven["code"] == 1
    assert "3 run(s) cannot be split evenly over 2 devices" in uneven["stderr"]


def test_teacher_student_on_two_devices_matches_one_device(result):
    teacher = result["teacher"]
    assert teacher["codes"] == [0, 0, 0]
    one, two = teacher["one"], teacher["two"]
    assert (one["num_devices"], two["num_devices"]) == (1, 2)
    np.testing.assert_allclose(two["teacher_reward"], one["teacher_reward"], rtol=1e-5)
    np.testing.assert_allclose(two["pr_alpha"], one["pr_alpha"], rtol=1e-5)
    assert max(one["pr_alpha"]) > 0.0  # the reward-based alpha left 0 within the run
    np.testing.assert_allclose(two["final_return"], one["final_return"], rtol=1e-4)
