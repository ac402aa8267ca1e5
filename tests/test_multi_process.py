"""Two processes on localhost (``jax.distributed``, CPU backend with gloo collectives).

:mod:`tests.multi_process_check` runs the jobs (one CPU device per process, one run per
process) and writes their results; this file asserts on them: the same 2 runs as in one
process (with an ensemble teacher), one run directory written by process 0, resume after
a process died (with 2 processes and with 1), the evaluation CLI, and bounded stops when a
process dies or hangs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tests.multi_process_check import HEARTBEAT_S

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

pytestmark = pytest.mark.slow  # 6 to 12 min on a shared 2-core CPU (process 1 always compiles)


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("multi_process"))
    proc = subprocess.run(
        [sys.executable, "-m", "tests.multi_process_check", root],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=2400,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    with open(os.path.join(root, "result.json")) as f:
        return json.load(f)


def test_two_processes_train_the_runs_of_one(result):
    assert result["teacher_code"] == 0 and result["one_code"] == 0
    assert [p["code"] for p in result["resume"]] == [0, 0]
    runs = result["runs"]
    one, two = runs["one"], runs["two"]
    assert (one["num_processes"], two["num_processes"]) == (1, 2)
    assert result["config_processes"] == [1, 1]  # one CPU device per process
    # Trained to 64 by 2 processes, crashed, resumed to 96 by 2 processes == 96 in one.
    assert one["env_steps"] == two["env_steps"] == 96
    assert one["checkpoint_step"] == two["checkpoint_step"] == 96
    assert result["param_difference_two"] < 1e-5
    np.testing.assert_allclose(two["final"], one["final"], rtol=1e-5, atol=1e-6)
    # metrics.jsonl holds both runs' values, from both processes, at every log step.
    assert one["steps"] == two["steps"] == [32, 64, 96]
    np.testing.assert_allclose(two["critic_loss"], one["critic_loss"], rtol=1e-4, atol=1e-6)
    assert np.asarray(one["critic_loss"]).shape == (3, 2)
    # The ensemble teacher (loaded whole by every process) acts in both runs alike.
    np.testing.assert_allclose(two["teacher_reward"], one["teacher_reward"], rtol=1e-5)
    assert np.all(np.asarray(one["teacher_reward"]) != 0.0)


def test_checkpoint_is_written_by_both_processes(result):
    files = result["crash_files"]
    assert "ocdbt.process_0" in files and "ocdbt.process_1" in files
    assert result["crash_steps"] == [32, 64]  # the last checkpoint before the crash is there


def test_resume_with_another_process_count(result):
    # orbax re-shards: the 2-process checkpoint at 64, resumed by a single process.
    assert result["to_one_code"] == 0
    one, to_one = result["runs"]["one"], result["runs"]["to_one"]
    assert to_one["env_steps"] == 96 and to_one["num_processes"] == 1
    assert result["param_difference_to_one"] < 1e-5
    np.testing.assert_allclose(to_one["final"], one["final"], rtol=1e-5, atol=1e-6)


def test_evaluate_with_two_processes(result):
    assert [p["code"] for p in result["evaluate"]] == [0, 0]
    assert result["evaluation_processes"] == 2
    np.testing.assert_allclose(
        result["evaluation"], result["runs"]["two"]["final"], rtol=1e-5, atol=1e-6
    )


def test_a_dead_process_stops_the_other(result):
    survivor, dead = result["crash"]
    assert dead["code"] == 9 and dead["failed_at"] is not None
    assert survivor["code"] == 1
    assert "error (process 0 of 2)" in survivor["log"]
    assert "another process probably failed" in survivor["log"]
    assert survivor["seconds"] - dead["seconds"] < HEARTBEAT_S + 30


def test_a_hung_process_is_stopped_by_the_heartbeat(result):
    survivor, hung = result["hang"]
    assert hung["failed_at"] is not None and hung["seconds"] is None  # killed afterwards
    assert survivor["code"] not in (0, None)
    waited = survivor["seconds"] - hung["failed_at"]
    assert HEARTBEAT_S * 0.5 < waited < HEARTBEAT_S + 30, waited
    assert "heartbeat" in survivor["log"]


def test_sigterm_to_one_process_stops_all_with_a_checkpoint(result):
    # The stop request is agreed after the chunk: every process saves the same state.
    assert [p["code"] for p in result["term"]] == [143, 143]
    step = result["term_steps"][-1]
    assert 64 <= step < 640
    assert "ocdbt.process_0" in result["term_files"] and "ocdbt.process_1" in result["term_files"]
    assert result["term_logged"][-1] == step and not result["term_final"]
    survivor, signalled = (p["log"] for p in result["term"])
    assert f"stopped by SIGTERM: checkpoint saved at env step {step}" in signalled
    assert f"stopped by another process: checkpoint saved at env step {step}" in survivor


def test_processes_with_different_flags_refuse_to_start(result):
    for pid, process in enumerate(result["mismatch"]):
        assert process["code"] == 1
        expected = f"error (process {pid} of 2): the flags (config, --out, --devices, --resume)"
        assert expected + " of process(es) [1] differ from process 0's" in process["log"]
