"""Run safety without training: run directories, file errors, stop signals, quiet imports,
progress lines."""

from __future__ import annotations

import io
import logging
import os
import signal
import subprocess
import sys
import time

import pytest

from jaxsafe import rundir
from jaxsafe.logging import MetricsWriter, Progress, RunFileError, read_json, read_jsonl
from jaxsafe.signals import StopRequests

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _fake_run(out) -> None:
    os.makedirs(os.path.join(out, "checkpoints", "96"))
    os.makedirs(os.path.join(out, "tb"))
    for name in ("config.json", "final.json", "metrics.jsonl", "config.json.tmp"):
        with open(os.path.join(out, name), "w") as f:
            f.write("{}\n")
    with open(os.path.join(out, "notes.txt"), "w") as f:
        f.write("mine\n")


def test_new_run_into_a_run_directory_is_refused(tmp_path):
    out = str(tmp_path / "run")
    assert rundir.prepare(out, resume=False, overwrite=False) == []  # missing: fine
    os.makedirs(os.path.join(out, "checkpoints"))
    assert rundir.prepare(out, resume=False, overwrite=False) == []  # nothing written: fine
    _fake_run(out)
    with pytest.raises(rundir.RunDirError) as error:
        rundir.prepare(out, resume=False, overwrite=False)
    assert str(error.value) == (
        f"{out} already holds a run (config.json, metrics.jsonl, final.json, checkpoints); "
        "continue it with --resume, replace it with --overwrite (deletes its files), or give "
        "another --out"
    )
    assert os.path.exists(os.path.join(out, "final.json"))  # nothing touched


def test_overwrite_removes_the_old_runs_files_only(tmp_path):
    out = str(tmp_path)
    _fake_run(out)
    removed = rundir.prepare(out, resume=False, overwrite=True)
    assert sorted(os.path.basename(p) for p in removed) == [
        "checkpoints", "config.json", "config.json.tmp", "final.json", "metrics.jsonl", "tb"]
    assert sorted(os.listdir(out)) == ["notes.txt"]
    assert not rundir.holds_run(out)


def test_resume_needs_a_run(tmp_path):
    missing = str(tmp_path / "typo")
    with pytest.raises(rundir.RunDirError, match=f"--resume: {missing} does not exist"):
        rundir.prepare(missing, resume=True, overwrite=False)
    with pytest.raises(rundir.RunDirError, match=r"holds no run \(no config.json\)"):
        rundir.prepare(str(tmp_path), resume=True, overwrite=False)
    _fake_run(str(tmp_path))
    assert rundir.prepare(str(tmp_path), resume=True, overwrite=False) == []
    with pytest.raises(rundir.RunDirError, match="give one of them"):
        rundir.prepare(str(tmp_path), resume=True, overwrite=True)
    with pytest.raises(rundir.RunDirError, match="is a file"):
        rundir.prepare(os.path.join(str(tmp_path), "notes.txt"), resume=False, overwrite=False)


def test_broken_json_files_give_one_line_naming_the_file(tmp_path):
    config = tmp_path / "config.json"
    config.write_text('{\n  "config": {\n    "env": "FetchReach",\n')
    with pytest.raises(RunFileError) as error:
        read_json(str(config))
    message = str(error.value)
    assert message.startswith(f"{config} is not valid JSON (")
    assert "line 4 column 1" in message and "\n" not in message
    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text('{"env_steps": 32}\n{"env_steps": 6\n{"env_steps": 96}\n')
    with pytest.raises(RunFileError, match=rf"^{metrics} line 2 is not valid JSON \("):
        read_jsonl(str(metrics))
    metrics.write_text('{"env_steps": 32}\n[1, 2]\n')
    with pytest.raises(RunFileError, match="line 2 is not a JSON object"):
        read_jsonl(str(metrics))


def test_resumed_metrics_drop_a_line_cut_by_a_kill(tmp_path):
    # kill -9 while a record is written leaves a last line without its newline.
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"env_steps": 32, "a": 0.1}\n{"env_steps": 64, "a": 0.2}\n{"env_ste')
    with pytest.raises(RunFileError):
        read_jsonl(str(path))
    assert [r["env_steps"] for r in read_jsonl(str(path), drop_cut_last=True)] == [32, 64]
    writer = MetricsWriter(str(tmp_path), tensorboard=False, resume_step=32)
    writer.write({"env_steps": 64, "a": 0.25})
    writer.close()
    assert path.read_text() == '{"env_steps": 32, "a": 0.1}\n{"env_steps": 64, "a": 0.25}\n'
    # A damaged line before the end is still an error (it is not a cut-off write).
    path.write_text('{"env_steps": 32\n{"env_steps": 64}\n')
    with pytest.raises(RunFileError, match="line 1"):
        MetricsWriter(str(tmp_path), tensorboard=False, resume_step=64)


def test_sigterm_and_sigint_become_stop_requests():
    stream = io.StringIO()
    previous = signal.getsignal(signal.SIGTERM)
    with StopRequests(stream=stream) as stop:
        assert not stop.requested
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.requested and stop.name == "SIGTERM" and stop.exit_status == 143
        assert "SIGTERM: stopping after the current chunk with a checkpoint" in stream.getvalue()
        with pytest.raises(KeyboardInterrupt):  # a second signal stops at once
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGTERM) is previous
    with StopRequests(stream=stream) as stop:
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.name == "SIGINT" and stop.exit_status == 130


def test_warp_lines_are_dropped_only_by_jaxsafe():
    def stdout(code: str) -> str:
        return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                              text=True, timeout=300, env={**os.environ, "PYTHONPATH": REPO}).stdout

    plain = stdout("import mujoco.mjx")
    if "Failed to import warp" not in plain:
        pytest.skip("warp is installed here: mujoco.mjx prints nothing to drop")
    assert stdout("import jaxsafe.envs; print('ok')") == "ok\n"


def test_orbax_read_only_warning_is_dropped_and_others_pass(tmp_path, caplog):
    import orbax.checkpoint as ocp

    import jaxsafe.checkpoint  # noqa: F401  (installs the filter)

    with caplog.at_level(logging.WARNING):
        ocp.CheckpointManager(str(tmp_path), options=ocp.CheckpointManagerOptions(
            read_only=True, create=False)).close()
        logging.getLogger("absl").warning("Given directory is missing=%s", tmp_path)
    messages = [r.getMessage() for r in caplog.records]
    assert not any("read only" in m for m in messages), messages
    assert f"Given directory is missing={tmp_path}" in messages


def test_progress_rate_counts_training_chunks_only():
    stream = io.StringIO()
    bar = Progress(1000, stream=stream)
    bar.phase("compiling the training program")
    seconds = bar.done("compiled")
    bar.update(100, chunk_seconds=1.0)
    bar.update(300, chunk_seconds=1.0, pending_seconds=5.0)  # 200 steps/s over 2 s of chunks
    time.sleep(0.05)  # e.g. a periodic evaluation: not training time
    bar.status("periodic evaluation ...")
    bar.update(400, chunk_seconds=1.0)
    bar.phase("final evaluation (8 episodes per run)")
    bar.close()
    lines = stream.getvalue().splitlines()
    assert lines[0] == "compiling the training program ..."
    assert lines[1] == f"  compiled in {seconds:.1f} s"
    assert "300/1,000 env steps | 150 steps/s" in lines[3]
    assert lines[3].split("ETA ")[1] == "0:00:09"  # 700 / 150 + 5
    assert "300/1,000 env steps | 150 steps/s" in lines[4]
    assert lines[4].endswith("ETA 0:00:09 | periodic evaluation ...")
    assert "400/1,000 env steps | 133 steps/s" in lines[5]  # 400 / 3 s of chunks
    recent = Progress(10_000, stream=io.StringIO(), window=2)
    for steps, seconds in [(100, 10.0), (200, 1.0), (300, 1.0)]:  # a slow first chunk
        recent.update(steps, chunk_seconds=seconds)
    assert recent.rate == 100.0  # the last two chunks only
    assert lines[6] == "final evaluation (8 episodes per run) ..."


def test_save_schedule_by_evaluation_steps_and_minutes():
    from jaxsafe.checkpoint import SaveSchedule

    now = [0.0]
    schedule = SaveSchedule(0, interval=100, at_eval=True, minutes=1.0, clock=lambda: now[0])
    assert not schedule.due(64, evaluated=False)
    assert schedule.due(64, evaluated=True)  # after a periodic evaluation
    assert schedule.due(128, evaluated=False)  # passed a multiple of the interval
    schedule.saved(128)
    assert not schedule.due(192, evaluated=False)
    now[0] = 59.0
    assert not schedule.due(192, evaluated=False)
    now[0] = 60.0
    assert schedule.due(192, evaluated=False)  # a minute since the last checkpoint
    schedule.saved(192)
    assert not schedule.due(199, evaluated=False) and schedule.due(200, evaluated=False)
    off = SaveSchedule(300, interval=0, at_eval=False, minutes=0.0, clock=lambda: now[0])
    now[0] = 1e9
    assert not off.due(10**9, evaluated=True)  # every kind turned off
