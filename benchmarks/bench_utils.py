"""Shared helpers of the benchmark scripts: what ran where, and the JSON output.

The scripts run as ``python benchmarks/<name>.py``, so this module is imported from the
script's own directory (``from bench_utils import ...``).
"""

from __future__ import annotations

import json
import os
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

import jax

from jaxsafe.distributed import device_info  # noqa: F401  (re-exported for the scripts)
from jaxsafe.xla_options import with_setting


def peak_memory_bytes() -> int | None:
    """Peak bytes in use on the default device; on CPU the process' peak resident set."""
    dev = jax.devices()[0]
    stats = dev.memory_stats() if hasattr(dev, "memory_stats") else None
    if stats and "peak_bytes_in_use" in stats:
        return int(stats["peak_bytes_in_use"])
    # CPU: ru_maxrss is in KiB on Linux.
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def write_json(path: str, payload: dict[str, Any]) -> None:
    """Writes ``payload`` plus the command line to ``path`` (creating its directory)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump({**payload, "command": " ".join(sys.argv)}, f, indent=2)
    print(f"wrote {path}")


def train_subprocess(flags: list[str], out: str) -> tuple[dict[str, Any], float]:
    """Runs ``python -m jaxsafe.train FLAGS --out OUT`` (no TensorBoard, no progress bar)
    in a new process; returns its ``final.json`` and the call's wall-clock seconds.

    Raises:
        SystemExit: the run failed (its command and stderr).
    """
    command = [sys.executable, "-m", "jaxsafe.train", *flags, "--out", out,
               "--no-tensorboard", "--no-progress"]  # fmt: skip
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    wall_s = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{shlex.join(command)} failed ({done.returncode}):\n{done.stderr}")
    with open(os.path.join(out, "final.json")) as f:
        return json.load(f), wall_s


def rows_with_autotune(
    setting: str, command: Callable[[str], list[str]], *, key: str, tag: str, timeout: float
) -> list[dict[str, Any]]:
    """A script's rows measured by a child process under one ``--gpu-autotune`` setting
    (XLA reads ``XLA_FLAGS`` once, when the backend starts).

    Runs ``command(out)``, which writes JSON with the rows under ``key`` to ``out``, with
    the setting's flags added to ``XLA_FLAGS``; tags each row with ``tag: setting`` and the
    ``xla_flags`` used. A child past ``timeout`` seconds gives one ``timed_out`` row.
    """
    env = dict(os.environ)
    env["XLA_FLAGS"] = with_setting(env.get("XLA_FLAGS", ""), setting)
    with tempfile.TemporaryDirectory() as scratch:
        out = os.path.join(scratch, "rows.json")
        try:
            subprocess.run(command(out), env=env, check=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            print(f"{tag} {setting}: nothing within {timeout:g} s", flush=True)
            return [{tag: setting, "timed_out": True, "timeout_s": timeout}]
        with open(out) as f:
            rows = json.load(f)[key]
    return [row | {tag: setting, "xla_flags": env["XLA_FLAGS"]} for row in rows]
