"""Host-side metric sinks: metrics.jsonl, TensorBoard, a progress line. NOT jittable.

Records are flat dicts of floats keyed with slash namespaces (``train/success_rate``).
With several runs (seeds / grid points) a record holds the mean over runs under the
plain key and the per-run values in ``per_run`` (``{key: [S values]}``); TensorBoard
gets the mean under the key and run ``i`` under ``runs/<i>/<key>``.
"""

from __future__ import annotations

import collections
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


class RunFileError(ValueError):
    """A file of a run directory is not valid JSON (damaged or cut short) or lacks a field."""


def _json_problem(path: str, error: ValueError, line: int | None = None) -> RunFileError:
    where = f"{path} line {line}" if line is not None else path
    if isinstance(error, json.JSONDecodeError):
        what = f"{error.msg} at line {error.lineno} column {error.colno}"
        if line is not None:
            what = f"{error.msg} at column {error.colno}"
    else:
        what = str(error).splitlines()[0]
    return RunFileError(f"{where} is not valid JSON ({what}); the file is damaged or cut short")


def read_json(path: str) -> Any:
    """The JSON value in ``path``.

    Raises:
        FileNotFoundError: no such file.
        RunFileError: not valid JSON, as one line naming the file and the position.
    """
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise _json_problem(path, error) from None


def read_jsonl(path: str, *, drop_cut_last: bool = False) -> list[dict[str, Any]]:
    """The records of a JSON-lines file (empty lines skipped).

    Args:
        path: the file.
        drop_cut_last: a last line without its newline that is not valid JSON (the
            writer was killed while writing it) is left out instead of an error.

    Raises:
        RunFileError: a line is not a JSON object (naming the file and the line).
    """
    with open(path, encoding="utf-8", errors="replace") as f:
        lines = f.readlines()
    records = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as error:
            if drop_cut_last and number == len(lines) and not line.endswith("\n"):
                break
            raise _json_problem(path, error, number) from None
        if not isinstance(record, dict):
            raise RunFileError(f"{path} line {number} is not a JSON object; the file is damaged")
        records.append(record)
    return records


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
            kept = [
                r
                for r in read_jsonl(self.path, drop_cut_last=True)
                if r.get("env_steps", 0) <= resume_step
            ]
            tmp = self.path + ".tmp"
            with open(tmp, "w") as f:
                f.writelines(json.dumps(r) + "\n" for r in kept)
            os.replace(tmp, self.path)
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
    """Progress of a whole run on stderr: a line per phase and a training bar.

    :meth:`phase` prints what runs now on a line of its own (compiling, a periodic
    evaluation, the final evaluation) and :meth:`done` how long it took, so no stretch
    of the run passes in silence. :meth:`update` draws the bar: env steps, the training
    rate and the ETA. The rate counts training chunks only (the caller passes each chunk's
    measured seconds) over the last ``window`` updates, so compiling and evaluating do
    not distort it; the ETA is the remaining steps at that rate plus ``pending_seconds``,
    the caller's estimate of the periodic evaluations still to come. On a terminal the
    bar is redrawn in place; otherwise one line is printed per update.

    Args:
        total: env steps of the whole run.
        start: env steps already done (a resumed run).
        stream: where to write (default: stderr).
        width: characters of the bar.
        window: training updates the rate is measured over.
    """

    def __init__(
        self, total: int, start: int = 0, stream=None, width: int = 30, window: int = 20
    ):
        self.total = max(int(total), 1)
        self.start_steps = int(start)
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.start_time = time.perf_counter()
        self.interactive = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._steps = int(start)
        self._chunks: collections.deque[tuple[int, float]] = collections.deque(maxlen=window)
        self._open_line = False
        self._phase_start: float | None = None
        self._last_update = self.start_time
        self._pending = 0.0

    @property
    def rate(self) -> float:
        """Env steps per second of the last ``window`` training updates (0 before the
        first): recent chunks only, so a slow first chunk or a change of pace (e.g. the
        end of the random warm-up steps) does not linger in the ETA."""
        steps = sum(n for n, _ in self._chunks)
        seconds = sum(t for _, t in self._chunks)
        return steps / seconds if seconds > 0 else 0.0

    def _end_line(self) -> None:
        if self._open_line:
            self.stream.write("\n")
            self._open_line = False

    def phase(self, text: str) -> None:
        """Prints ``text ...`` on its own line (e.g. ``compiling the training program``)."""
        self._end_line()
        self.stream.write(f"{text} ...\n")
        self.stream.flush()
        self._phase_start = time.perf_counter()

    def done(self, text: str = "done") -> float:
        """Prints ``text in X s`` for the last :meth:`phase`; returns its seconds."""
        seconds = time.perf_counter() - (self._phase_start or time.perf_counter())
        self._end_line()
        self.stream.write(f"  {text} in {seconds:.1f} s\n")
        self.stream.flush()
        self._phase_start = None
        return seconds

    def status(self, text: str) -> None:
        """Redraws the bar at the current step with ``text`` (e.g. ``periodic evaluation
        ...``) in place of the extra text; the rate is unchanged."""
        self._draw(text, self._pending)

    def update(
        self,
        steps: int,
        extra: str = "",
        *,
        chunk_seconds: float | None = None,
        pending_seconds: float = 0.0,
    ) -> None:
        """Redraws the bar at ``steps``.

        Args:
            steps: env steps done.
            extra: text after the numbers (e.g. the training success rate).
            chunk_seconds: measured seconds of the training since the last update
                (None: the wall-clock time since then).
            pending_seconds: estimated seconds of work still to come besides training.
        """
        now = time.perf_counter()
        if chunk_seconds is None:
            chunk_seconds = now - self._last_update
        self._last_update = now
        self._chunks.append((int(steps) - self._steps, max(float(chunk_seconds), 0.0)))
        self._steps = int(steps)
        self._pending = pending_seconds
        self._draw(extra, pending_seconds)

    def _draw(self, extra: str, pending_seconds: float) -> None:
        now = time.perf_counter()
        steps, rate = self._steps, self.rate
        remaining = max(self.total - steps, 0)
        eta = remaining / rate + pending_seconds if rate > 0 else float("inf")
        if remaining == 0:
            eta = pending_seconds
        filled = int(self.width * min(steps / self.total, 1.0))
        bar = "#" * filled + "-" * (self.width - filled)
        line = (
            f"[{bar}] {steps:,}/{self.total:,} env steps | {rate:,.0f} steps/s | "
            f"elapsed {_duration(now - self.start_time)} | ETA {_duration(eta)}"
        )
        if extra:
            line += f" | {extra}"
        if self.interactive:
            self.stream.write("\r\033[K" + line)
            self._open_line = True
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        self._end_line()
        self.stream.flush()


def write_json(path: str, data: dict[str, Any]) -> None:
    """Writes ``data`` as indented JSON (atomically: temp file then rename)."""
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2, default=_json_default)
        f.write("\n")
    os.replace(tmp, path)


class MetaDir:
    """A folder of a run directory that ``meta.json`` marks as complete (written last).

    Args:
        run_dir: the run directory.
        name: the folder's name in it.
    """

    def __init__(self, run_dir: str, name: str):
        self.directory = os.path.join(os.path.abspath(run_dir), name)

    @property
    def meta_path(self) -> str:
        return os.path.join(self.directory, "meta.json")

    def exists(self) -> bool:
        return os.path.exists(self.meta_path)
