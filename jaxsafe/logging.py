"""Host-side metric sinks: metrics.jsonl, TensorBoard, a progress line. NOT jittable.

Records are flat dicts of floats keyed with slash namespaces (``train/success_rate``).
With several runs (seeds / grid points) a record holds the mean over runs under the
plain key and the per-run values in ``per_run`` (``{key: [S values]}``); TensorBoard
gets the mean under the key and run ``i`` under ``runs/<i>/<key>``.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from typing import Any

import numpy as np


def summarize(per_run: list[dict[str, float]]) -> dict[str, Any]:
    """``[{k: v} per run]`` -> ``{k: mean, ..., "per_run": {k: [v...]}}`` (per_run if S > 1)."""
    if not per_run:
        return {}
    keys = list(per_run[0])
    record: dict[str, Any] = {k: float(np.mean([run[k] for run in per_run])) for k in keys}
    if len(per_run) > 1:
        record["per_run"] = {k: [run[k] for run in per_run] for k in keys}
    return record


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _finite_or_none(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None  # strict JSON has no NaN/inf
    return value


class MetricsWriter:
    """Appends records to ``<out>/metrics.jsonl`` and TensorBoard events in ``<out>/tb``.

    Args:
        out_dir: run directory.
        tensorboard: also write TensorBoard scalars (tensorboardX).
        resume_step: on resume, drop records with ``env_steps`` beyond this (they were
            logged after the last checkpoint) before appending.
    """

    def __init__(self, out_dir: str, *, tensorboard: bool = True, resume_step: int | None = None):
        os.makedirs(out_dir, exist_ok=True)
        self.path = os.path.join(out_dir, "metrics.jsonl")
        if resume_step is not None and os.path.exists(self.path):
            with open(self.path) as f:
                kept = [
                    line
                    for line in f
                    if line.strip() and json.loads(line).get("env_steps", 0) <= resume_step
                ]
            with open(self.path, "w") as f:
                f.writelines(kept)
        elif resume_step is None and os.path.exists(self.path):
            os.remove(self.path)
        self._file = open(self.path, "a")  # noqa: SIM115 - closed in close()
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(os.path.join(out_dir, "tb"), purge_step=resume_step)

    def write(self, record: dict[str, Any]) -> None:
        """Writes one record; ``record["env_steps"]`` is the x axis."""
        step = int(record["env_steps"])
        clean = {k: _finite_or_none(v) for k, v in record.items()}
        self._file.write(json.dumps(clean, default=_json_default) + "\n")
        self._file.flush()
        if self._tb is not None:
            for key, value in record.items():
                if isinstance(value, int | float) and key != "env_steps":
                    self._tb.add_scalar(key, value, step)
            for key, values in record.get("per_run", {}).items():
                for i, value in enumerate(values):
                    self._tb.add_scalar(f"runs/{i}/{key}", value, step)
            self._tb.flush()

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(seconds)
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


class Progress:
    """A one-line progress bar on stderr: env steps, env steps/s and ETA.

    On a terminal the line is redrawn in place; otherwise one line is printed per update.
    """

    def __init__(self, total: int, start: int = 0, stream=None, width: int = 30):
        self.total = max(int(total), 1)
        self.start_steps = int(start)
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.start_time = time.perf_counter()
        self.interactive = hasattr(self.stream, "isatty") and self.stream.isatty()

    def update(self, steps: int, extra: str = "") -> None:
        elapsed = time.perf_counter() - self.start_time
        rate = (steps - self.start_steps) / elapsed if elapsed > 0 else 0.0
        eta = (self.total - steps) / rate if rate > 0 else float("inf")
        filled = int(self.width * min(steps / self.total, 1.0))
        bar = "#" * filled + "-" * (self.width - filled)
        line = (
            f"[{bar}] {steps:,}/{self.total:,} env steps | {rate:,.0f} steps/s | "
            f"elapsed {_duration(elapsed)} | ETA {_duration(eta)}"
        )
        if extra:
            line += f" | {extra}"
        if self.interactive:
            self.stream.write("\r\033[K" + line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.interactive:
            self.stream.write("\n")
            self.stream.flush()


def write_json(path: str, data: dict[str, Any]) -> None:
    """Writes ``data`` as indented JSON (atomically: temp file then rename)."""
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2, default=_json_default)
        f.write("\n")
    os.replace(tmp, path)
