"""Runs the multi-process checks (``tests/test_multi_process.py``): 2 processes on localhost.

``python -m tests.multi_process_check OUT_DIR`` trains a teacher (one process), then the
tiny CLI run (2 seeds) with that ensemble teacher in several ways, and writes
``OUT_DIR/result.json``; the test makes the assertions:

- ``one``: one process, 96 env steps (the reference);
- ``two``: 2 processes (CPU backend, gloo collectives, one CPU device each: one run per
  process), where process 1 dies right after the checkpoint at 64 env steps
  (:mod:`tests.multi_process_worker`); process 0 must stop on its own; then ``--resume``
  with 2 processes to 96;
- ``hang``: 2 processes, where process 1 stops (``SIGSTOP``, a hung host) after 32 env
  steps: process 0 must be stopped by the heartbeat timeout;
- ``term``: 2 processes, where process 1 gets SIGTERM after 64 env steps: both must save
  a checkpoint of the same chunk and exit with status 143;
- ``to_one``: a copy of the crashed directory resumed by a single process to 96 (orbax
  re-shards the 2-process checkpoint);
- ``jaxsafe.evaluate`` with 2 processes on ``two``;
- 2 processes started with different flags.

Single-process runs go through ``jaxsafe.train.main`` in this process (which never starts
``jax.distributed``); multi-process ones are subprocesses.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time

import jax
import numpy as np

jax.config.update("jax_compilation_cache_dir", "/tmp/jaxsafe_test_jax_cache")

from jaxsafe import program as program_lib  # noqa: E402
from jaxsafe import train  # noqa: E402
from tests.probes import TINY_CLI_ARGS  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BASE = [*TINY_CLI_ARGS, "--no-tensorboard", "--checkpoint-interval", "32"]
HEARTBEAT_S = 10


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def launch(
    module: str, args: list[str], root: str, name: str, *, env=None, extra=None, hung=None
):
    """Runs ``python -m module args`` as processes 0 and 1 of one job (through
    :mod:`tests.every_process_caches`, so that process 1 also finds its programs in the
    compilation cache); returns per process its exit status, the seconds until it exited
    and the tail of its stderr.

    ``hung``: the id of a process that is expected to stop itself; once the other has
    exited, it is killed (and its ``seconds`` are None). Every process's ``failed_at``:
    the seconds when its log first said that it fails (:mod:`tests.multi_process_worker`),
    else None."""
    port = free_port()
    procs, logs = [], []
    start = time.monotonic()
    for pid in range(2):
        log = open(os.path.join(root, f"{name}.{pid}.log"), "w")  # noqa: SIM115
        command = [
            sys.executable, "-m", "tests.every_process_caches", module, *args,
            *(extra or {}).get(pid, []),
            "--coordinator-address", f"127.0.0.1:{port}", "--num-processes", "2",
            "--process-id", str(pid),
        ]  # fmt: skip
        procs.append(
            subprocess.Popen(
                command,
                cwd=REPO,
                stdout=log,
                stderr=subprocess.STDOUT,
                env={**os.environ, "PYTHONPATH": REPO, **(env or {})},
            )
        )
        logs.append(log)
    ended, failed_at = [None, None], [None, None]
    deadline = start + 900
    while any(e is None for e in ended) and time.monotonic() < deadline:
        for pid, proc in enumerate(procs):
            if ended[pid] is None and proc.poll() is not None:
                ended[pid] = time.monotonic() - start
            if failed_at[pid] is None:
                with open(os.path.join(root, f"{name}.{pid}.log")) as f:
                    if f"process {pid}: " in f.read():
                        failed_at[pid] = time.monotonic() - start
        if hung is not None and ended[1 - hung] is not None:
            break
        time.sleep(0.2)
    result = []
    for pid, proc in enumerate(procs):
        if proc.poll() is None:  # hung: the test fails on the status
            proc.kill()
            proc.wait()
        logs[pid].close()
        with open(os.path.join(root, f"{name}.{pid}.log")) as f:
            text = f.read()
        result.append(
            {
                "code": proc.returncode,
                "seconds": ended[pid],
                "failed_at": failed_at[pid],
                "log": text[-3000:],
            }
        )
    return result


def read(path: str):
    with open(path) as f:
        return json.load(f)


def read_metrics(out: str) -> list[dict]:
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]


KEYS = ["eval/success_rate", "eval/episode_return", "eval/episode_cost"]


def summary(out: str) -> dict:
    final = read(os.path.join(out, "final.json"))
    records = read_metrics(out)
    restored = program_lib.restore_run(out)  # one process: every run
    return {
        "final": [[run[k] for k in KEYS] for run in final["runs"]],
        "env_steps": final["env_steps"],
        "num_processes": final.get("num_processes"),
        "steps": [r["env_steps"] for r in records],
        "critic_loss": [r["per_run"]["loss/critic"] for r in records],
        "teacher_reward": [r["per_run"]["train/teacher_reward"] for r in records],
        "params": jax.tree.map(np.asarray, jax.device_get(restored.state.agent)),
        "checkpoint_step": restored.step,
    }


def max_difference(a, b) -> float:
    worst = 0.0
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        if x.shape != y.shape:
            return float("inf")
        if np.issubdtype(x.dtype, np.floating):
            worst = max(worst, float(np.max(np.abs(x - y), initial=0.0)))
        elif not np.array_equal(x, y):
            return float("inf")
    return worst


def main(root: str) -> None:
    one, two, to_one = (os.path.join(root, n) for n in ("one", "two", "to_one"))
    result: dict = {}
    teacher = os.path.join(root, "teacher")
    result["teacher_code"] = train.main([*BASE, "--out", teacher])
    # Every process loads the whole teacher (program.load_teacher: a local restore).
    args = [*BASE, "--teacher", teacher, "--pr-alpha-schedule", "reward_based"]
    result["one_code"] = train.main([*args, "--out", one])

    # The crash comes right after the chunk of step 64 and its checkpoint: blocking saves,
    # so that checkpoint is complete when the process dies (a background write cut short
    # leaves orbax's temporary directory, which no step lists: tests/test_checkpoint.py).
    worker = [*args, "--out", two, "--heartbeat-timeout-seconds", str(HEARTBEAT_S),
              "--no-checkpoint-background"]  # fmt: skip
    crash = launch(
        "tests.multi_process_worker", worker, root, "crash", env={"JAXSAFE_TEST_DIE_AT": "64"}
    )
    result["crash"] = crash
    result["crash_steps"] = sorted(int(s) for s in os.listdir(os.path.join(two, "checkpoints"))
                                   if s.isdigit())  # fmt: skip
    result["crash_files"] = sorted(os.listdir(os.path.join(two, "checkpoints", "64", "state")))
    shutil.copytree(two, to_one)

    hang = [*args, "--out", os.path.join(root, "hang"), "--total-env-steps", "64",
            "--heartbeat-timeout-seconds", str(HEARTBEAT_S)]  # fmt: skip
    result["hang"] = launch(
        "tests.multi_process_worker", hang, root, "hang", hung=1,
        env={"JAXSAFE_TEST_DIE_AT": "32", "JAXSAFE_TEST_DIE_HOW": "stop"},
    )  # fmt: skip

    term = os.path.join(root, "term")
    result["term"] = launch(
        "tests.multi_process_worker", [*args, "--out", term, "--total-env-steps", "640", "--checkpoint-interval", "0"],
        root, "term", env={"JAXSAFE_TEST_DIE_AT": "64", "JAXSAFE_TEST_DIE_HOW": "term"},
    )  # fmt: skip
    result["term_steps"] = sorted(int(s) for s in os.listdir(os.path.join(term, "checkpoints"))
                                  if s.isdigit())  # fmt: skip
    result["term_logged"] = [r["env_steps"] for r in read_metrics(term)]
    result["term_final"] = os.path.exists(os.path.join(term, "final.json"))
    result["term_files"] = sorted(
        os.listdir(os.path.join(term, "checkpoints", str(result["term_steps"][-1]), "state"))
    )

    result["resume"] = launch("jaxsafe.train", [*args, "--out", two, "--resume"], root, "resume")
    result["to_one_code"] = train.main([*args, "--out", to_one, "--resume"])
    result["evaluate"] = launch("jaxsafe.evaluate", [two], root, "evaluate")
    evaluation = read(os.path.join(two, "evaluation.json"))
    result["evaluation"] = [[run[k] for k in KEYS] for run in evaluation["settings"][0]["runs"]]
    result["evaluation_processes"] = evaluation["num_processes"]
    result["config_processes"] = read(os.path.join(two, "config.json"))["process_devices"]

    mismatch = os.path.join(root, "mismatch")
    result["mismatch"] = launch(
        "jaxsafe.train", [*args, "--out", mismatch], root, "mismatch",
        extra={1: ["--seed", "7"]},
    )  # fmt: skip

    summaries = {"one": summary(one), "two": summary(two), "to_one": summary(to_one)}
    params = {name: s.pop("params") for name, s in summaries.items()}
    for name in ("two", "to_one"):
        result[f"param_difference_{name}"] = max_difference(params["one"], params[name])
    result["runs"] = summaries
    with open(os.path.join(root, "result.json"), "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
