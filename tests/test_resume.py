"""Exact resume through real signals: a run stopped by SIGINT, SIGTERM or kill -9 and
resumed writes the same metrics.jsonl records and final.json as an uninterrupted run;
a truncated newest checkpoint falls back to the previous one; run directories are never
mixed. Every run is a ``python -m jaxsafe.train`` subprocess with the tiny probe settings.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from tests.probes import CACHE_ARGS, TINY_CLI_ARGS

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": REPO}
# 96 env steps: records at 32, 64, 96; a periodic evaluation (and its checkpoint) at 64.
ARGS = [*TINY_CLI_ARGS, "--no-tensorboard", "--checkpoint-minutes", "0"]
# Fields that measure time, not what was trained.
TIMING = ("env_steps_per_s", "total_env_steps_per_s", "time/elapsed_s", "time/compile_s",
          "time/eval_s", "wall_time_s", "compile_s", "seconds")


def _train(args, probe=None, timeout=600) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "jaxsafe.train", *args]
    if probe is not None:  # (signal name, env step)
        command = [sys.executable, "-m", "tests.signal_probe", probe[0], str(probe[1]), *args]
    return subprocess.run(command, cwd=REPO, env=ENV, capture_output=True, text=True,
                          timeout=timeout)


def _untimed(value):
    if isinstance(value, dict):
        return {k: _untimed(v) for k, v in value.items() if k not in TIMING}
    if isinstance(value, list):
        return [_untimed(v) for v in value]
    return value


def _outputs(out) -> tuple[list[dict], dict]:
    with open(os.path.join(out, "metrics.jsonl")) as f:
        records = [json.loads(line) for line in f]
    with open(os.path.join(out, "final.json")) as f:
        final = json.load(f)
    return _untimed(records), _untimed(final)


def _steps(out) -> list[int]:
    return sorted(int(n) for n in os.listdir(os.path.join(out, "checkpoints")) if n.isdigit())


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("straight"))
    result = _train([*ARGS, "--out", out])
    assert result.returncode == 0, result.stderr
    records, final = _outputs(out)
    assert [r["env_steps"] for r in records] == [32, 64, 96]
    assert "eval/success_rate" in records[1]
    return out, records, final


@pytest.mark.parametrize("name, step, status", [("SIGINT", 32, 130), ("SIGTERM", 64, 143)])
def test_signal_then_resume_equals_uninterrupted(straight, tmp_path, name, step, status):
    _, records, final = straight
    out = str(tmp_path)
    stopped = _train([*ARGS, "--out", out], probe=(name, step))
    assert stopped.returncode == status, stopped.stderr
    assert f"{name}: stopping after the current chunk with a checkpoint" in stopped.stderr
    assert (f"stopped by {name}: checkpoint saved at env step {step} in "
            f"{os.path.join(out, 'checkpoints')}; continue with --resume") in stopped.stderr
    assert not os.path.exists(os.path.join(out, "final.json"))
    assert _steps(out)[-1] == step
    with open(os.path.join(out, "metrics.jsonl")) as f:
        assert [json.loads(line)["env_steps"] for line in f][-1] == step
    resumed = _train(["--out", out, "--resume", "--no-progress", *CACHE_ARGS])
    assert resumed.returncode == 0, resumed.stderr
    assert f"resumed from {os.path.join(out, 'checkpoints', str(step))}" in resumed.stderr
    assert _outputs(out) == (records, final)


def test_kill_9_after_the_first_evaluation_resumes_from_it(straight, tmp_path):
    # The periodic evaluation at 64 writes a checkpoint; a kill -9 after the chunk that
    # reaches 80 (no checkpoint there) loses only the steps after 64.
    _, records, final = straight
    out = str(tmp_path)
    args = [*ARGS, "--log-interval", "16", "--out", out]
    killed = _train(args, probe=("SIGKILL", 80))
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert _steps(out) == [64]
    resumed = _train(["--out", out, "--resume", "--no-progress", *CACHE_ARGS])
    assert resumed.returncode == 0, resumed.stderr
    assert f"resumed from {os.path.join(out, 'checkpoints', '64')}" in resumed.stderr
    straight16 = str(tmp_path / "straight16")
    assert _train([*ARGS, "--log-interval", "16", "--out", straight16]).returncode == 0
    assert _outputs(out) == _outputs(straight16)


def test_truncated_newest_checkpoint_falls_back_on_resume(straight, tmp_path):
    out = str(tmp_path / "run")
    shutil.copytree(straight[0], out)
    assert _steps(out) == [64, 96]
    for root, _, files in os.walk(os.path.join(out, "checkpoints", "96", "state")):
        if os.path.basename(root) == "d":
            for name in files:
                path = os.path.join(root, name)
                with open(path, "r+b") as f:
                    f.truncate(os.path.getsize(path) // 2)
    resumed = _train(["--out", out, "--resume", "--no-progress", *CACHE_ARGS])
    assert resumed.returncode == 0, resumed.stderr
    step96 = os.path.join(out, "checkpoints", "96")
    assert f"warning: checkpoint step 96 ({step96}): file {step96}/state/d/" in resumed.stderr
    assert "using checkpoint step 64, the newest readable one (skipped: 96)" in resumed.stderr
    assert f"moved the unreadable checkpoint to {os.path.join(out, 'checkpoints', 'unreadable', '96')}" in resumed.stderr
    assert _outputs(out) == (straight[1], straight[2])  # 64 -> 96 trained again, identically
    assert _steps(out) == [64, 96]


def test_external_sigterm_mid_run_then_resume(tmp_path):
    # A signal from outside at whatever moment it lands (here: once the first record is
    # written, in the middle of a longer run).
    args = [*ARGS, "--total-env-steps", "4096", "--eval-interval", "512", "--log-interval", "64"]
    straight = str(tmp_path / "straight")
    assert _train([*args, "--out", straight]).returncode == 0
    out = str(tmp_path / "stopped")
    process = subprocess.Popen([sys.executable, "-m", "jaxsafe.train", *args, "--out", out],
                               cwd=REPO, env=ENV, stderr=subprocess.PIPE, text=True)
    metrics = os.path.join(out, "metrics.jsonl")
    deadline = time.monotonic() + 600
    while not (os.path.exists(metrics) and os.path.getsize(metrics)) and process.poll() is None:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=600)
    assert process.returncode == 143, err
    step = _steps(out)[-1]
    assert 0 < step < 4096, err
    resumed = _train(["--out", out, "--resume", "--no-progress", *CACHE_ARGS])
    assert resumed.returncode == 0, resumed.stderr
    assert _outputs(out) == _outputs(straight)


def test_run_directories_are_never_mixed(straight, tmp_path):
    out = str(tmp_path / "run")
    shutil.copytree(straight[0], out)
    refused = _train([*ARGS, "--out", out, "--total-env-steps", "64"])
    assert refused.returncode == 1
    assert (f"error: {out} already holds a run (config.json, metrics.jsonl, final.json, "
            "checkpoints); continue it with --resume, replace it with --overwrite") in refused.stderr
    replaced = _train([*ARGS, "--out", out, "--total-env-steps", "64", "--overwrite"])
    assert replaced.returncode == 0, replaced.stderr
    assert _steps(out) == [64]  # no step 96 of the old run
    with open(os.path.join(out, "final.json")) as f:
        assert json.load(f)["env_steps"] == 64
    typo = str(tmp_path / "tpyo")
    missing = _train(["--out", typo, "--resume", "--no-progress"])
    assert missing.returncode == 1
    assert f"error: --resume: {typo} does not exist" in missing.stderr
    assert not os.path.exists(typo)
