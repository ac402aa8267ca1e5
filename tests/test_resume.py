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

from jaxsafe import train
from tests.probes import CACHE_ARGS, TINY_CLI_ARGS

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": REPO}
# 1,024 env steps in chunks of 64, each logged; a periodic evaluation (and a checkpoint)
# every 256; no checkpoints by wall-clock time (their steps would depend on the machine).
ARGS = [*TINY_CLI_ARGS, "--no-tensorboard", "--checkpoint-minutes", "0",
        "--total-env-steps", "1024", "--log-interval", "64", "--eval-interval", "256"]
STEPS = list(range(64, 1025, 64))
# Fields that measure time, not what was trained.
TIMING = ("env_steps_per_s", "total_env_steps_per_s", "time/elapsed_s", "time/compile_s",
          "time/eval_s", "time/checkpoint_s", "wall_time_s", "compile_s", "trace_s", "seconds")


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
    assert [r["env_steps"] for r in records] == STEPS
    assert [r["env_steps"] for r in records if "eval/success_rate" in r] == STEPS[3::4]
    return out, records, final


def _resume(out, probe=None) -> subprocess.CompletedProcess:
    return _train(["--out", out, "--resume", "--no-progress", *CACHE_ARGS], probe=probe)


def _logged_steps(out) -> list[int]:
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return [json.loads(line)["env_steps"] for line in f]


@pytest.mark.slow
def test_sigint_sigterm_and_kill_9_then_resume_equal_uninterrupted(straight, tmp_path):
    # One run stopped three times, each stop sent by the OS right after a chunk: SIGINT
    # between evaluations (128), SIGTERM after the evaluation at 256 (whose checkpoint is
    # the stop's), kill -9 after 320 (no checkpoint there: the resume goes back to 256).
    _, records, final = straight
    out = str(tmp_path)
    checkpoints = os.path.join(out, "checkpoints")
    for command, name, step, status in [
        ([*ARGS, "--out", out], "SIGINT", 128, 130),
        (None, "SIGTERM", 256, 143),
    ]:
        stopped = _train(command, probe=(name, step)) if command else _resume(out, (name, step))
        assert stopped.returncode == status, stopped.stderr
        assert f"{name}: stopping after the current chunk with a checkpoint" in stopped.stderr
        assert (f"stopped by {name}: checkpoint saved at env step {step} in {checkpoints}; "
                "continue with --resume") in stopped.stderr
        assert _steps(out)[-1] == step and _logged_steps(out)[-1] == step
        assert not os.path.exists(os.path.join(out, "final.json"))
    killed = _resume(out, ("SIGKILL", 320))
    assert "resumed from " + os.path.join(checkpoints, "256") in killed.stderr
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert _steps(out)[-1] == 256 and _logged_steps(out) == STEPS[:5]
    resumed = _resume(out)
    assert resumed.returncode == 0, resumed.stderr
    assert "resumed from " + os.path.join(checkpoints, "256") in resumed.stderr
    assert _outputs(out) == (records, final)


def test_truncated_newest_checkpoint_falls_back_on_resume(straight, tmp_path):
    out = str(tmp_path / "run")
    shutil.copytree(straight[0], out)
    assert _steps(out) == [768, 1024]
    newest = os.path.join(out, "checkpoints", "1024")
    for root, _, files in os.walk(os.path.join(newest, "state")):
        if os.path.basename(root) == "d":
            for name in files:
                path = os.path.join(root, name)
                with open(path, "r+b") as f:
                    f.truncate(os.path.getsize(path) // 2)
    resumed = _train(["--out", out, "--resume", "--no-progress", *CACHE_ARGS])
    assert resumed.returncode == 0, resumed.stderr
    assert f"warning: checkpoint step 1024 ({newest}): file {newest}/state/d/" in resumed.stderr
    assert "using checkpoint step 768, the newest readable one (skipped: 1024)" in resumed.stderr
    aside = os.path.join(out, "checkpoints", "unreadable", "1024")
    assert f"note: moved the unreadable checkpoint to {aside}" in resumed.stderr
    assert _outputs(out) == (straight[1], straight[2])  # 768 -> 1024 trained again, identically
    assert _steps(out) == [768, 1024]


@pytest.mark.slow
def test_external_sigterm_mid_run_then_resume(straight, tmp_path):
    # A signal from outside at whatever moment it lands: here once the first record is
    # written, while the chunks go on.
    out = str(tmp_path)
    process = subprocess.Popen([sys.executable, "-m", "jaxsafe.train", *ARGS, "--out", out],
                               cwd=REPO, env=ENV, stderr=subprocess.PIPE, text=True)
    metrics = os.path.join(out, "metrics.jsonl")
    deadline = time.monotonic() + 600
    while not (os.path.exists(metrics) and os.path.getsize(metrics)) and process.poll() is None:
        assert time.monotonic() < deadline
        time.sleep(0.005)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=600)
    assert process.returncode == 143, err
    step = _steps(out)[-1]
    assert 0 < step < 1024, err
    resumed = _train(["--out", out, "--resume", "--no-progress", *CACHE_ARGS])
    assert resumed.returncode == 0, resumed.stderr
    assert _outputs(out) == (straight[1], straight[2])


@pytest.mark.slow
def test_second_sigterm_during_a_long_chunk_exits_at_once(tmp_path):
    # One chunk of 1.6 M env steps (over a minute on the 2-core machine): the first SIGTERM is
    # acknowledged while it computes, and the second ends the process without waiting
    # for it, keeping the (here: no) checkpoint.
    out = str(tmp_path)
    args = [*TINY_CLI_ARGS, "--no-tensorboard", "--total-env-steps", "1600000",
            "--chunk-length", "400000", "--eval-interval", "0", "--out", out]  # fmt: skip
    process = subprocess.Popen([sys.executable, "-m", "jaxsafe.train", *args], cwd=REPO,
                               env=ENV, stderr=subprocess.PIPE, text=True)  # fmt: skip
    lines: list[str] = []
    for line in process.stderr:  # wait until the chunk runs
        lines.append(line)
        if "compiled in" in line:
            break
    time.sleep(1.0)
    process.send_signal(signal.SIGTERM)
    for line in process.stderr:
        lines.append(line)
        if "stopping after the current chunk" in line:
            break
    start = time.monotonic()
    process.send_signal(signal.SIGTERM)
    _, rest = process.communicate(timeout=600)
    seconds = time.monotonic() - start
    err = "".join(lines) + rest
    assert process.returncode == 143, err
    assert "interrupted during a chunk; the last checkpoint (env step None) is kept" in err
    assert seconds < 20, f"exit took {seconds:.1f} s after the second signal"
    assert not os.path.exists(os.path.join(out, "final.json"))


def test_run_directories_are_never_mixed(straight, tmp_path, capsys):
    out = str(tmp_path / "run")
    shutil.copytree(straight[0], out)
    tiny = [*TINY_CLI_ARGS, "--no-tensorboard", "--out", out]  # 96 steps, evaluated at 64
    assert train.main(tiny) == 1
    assert (f"error: {out} already holds a run (config.json, metrics.jsonl, final.json, "
            "checkpoints); continue it with --resume, replace it with --overwrite (deletes "
            "its files), or give another --out") in capsys.readouterr().err
    assert _steps(out) == [768, 1024]
    assert train.main([*tiny, "--overwrite"]) == 0
    assert _steps(out) == [64, 96]  # nothing of the old run is left
    records, final = _outputs(out)
    assert [r["env_steps"] for r in records] == [32, 64, 96] and final["env_steps"] == 96
    typo = str(tmp_path / "tpyo")
    assert train.main(["--out", typo, "--resume", "--no-progress"]) == 1
    assert (f"error: --resume: {typo} does not exist; give the --out of the run to continue"
            in capsys.readouterr().err)
    assert not os.path.exists(typo)
