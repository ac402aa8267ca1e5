"""Learning curves of training runs: ``python -m jaxsafe.plot RUN [RUN ...] --out FILE.png``.

Reads each run directory's ``config.json`` (the run table) and ``metrics.jsonl`` and draws
one panel per metric, env steps on the x axis. Runs that differ only in their seed form
one setting (``Run.setting``: the cost mode and grid point), drawn as the mean over the
seeds with a band from the lowest to the highest seed. Several run directories can go in
one figure (e.g. the two halves of a Table 5.4 sweep, or runs from different machines).

Examples::

    python -m jaxsafe.plot runs/table54 --out table54.png
    python -m jaxsafe.plot runs/push runs/reach --metrics eval/success_rate train/episode_return

Needs matplotlib (``pip install -e ".[plot]"``). :func:`curves` gives the numbers without
drawing.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
import tyro

from jaxsafe.logging import RunFileError, read_json, read_jsonl
from jaxsafe.sweep import setting_of

DEFAULT_METRICS = ("eval/success_rate", "eval/episode_cost", "train/episode_return")


@dataclass(frozen=True)
class PlotArgs:
    """Plot learning curves (mean and min-max band over seeds) of jaxsafe runs."""

    runs: Annotated[tuple[str, ...], tyro.conf.Positional, tyro.conf.arg(metavar="RUN")]
    """Training run directories (their --out: config.json, metrics.jsonl)."""
    metrics: tuple[str, ...] = DEFAULT_METRICS
    """metrics.jsonl keys to plot, one panel each (e.g. eval/success_rate, loss/critic)."""
    out: str = "curves.png"
    """Output image (the format follows the suffix: .png, .pdf, .svg)."""
    title: str | None = None
    """Figure title; default: the run directories."""


def _read_run(path: str) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    config_path = os.path.join(path, "config.json")
    metrics_path = os.path.join(path, "metrics.jsonl")
    for required in (config_path, metrics_path):
        if not os.path.exists(required):
            raise FileNotFoundError(f"{required} does not exist (is {path!r} a training run?)")
    config = read_json(config_path)
    if not isinstance(config, dict) or "runs" not in config:
        raise RunFileError(f"{config_path} has no 'runs' table; it is not a jaxsafe run's")
    return config["runs"], read_jsonl(metrics_path)


# Means over the last 100 training episodes: undefined (logged as 0) before the first one.
EPISODE_WINDOW_METRICS = ("train/episode_return", "train/episode_cost", "train/success_rate")


def curves(paths: list[str], metric: str) -> dict[str, dict[str, np.ndarray]]:
    """:func:`curves_of` the run directories ``paths`` (reads their files).

    Raises:
        FileNotFoundError: a directory lacks config.json or metrics.jsonl.
        KeyError: as :func:`curves_of`.
    """
    return curves_of({path: _read_run(path) for path in paths}, metric)


def curves_of(
    loaded: dict[str, tuple[list, list]], metric: str
) -> dict[str, dict[str, np.ndarray]]:
    """``{label: {"env_steps", "mean", "low", "high", "seeds"}}`` for one metric.

    ``loaded`` maps a run directory to its (config.json runs, metrics.jsonl records).

    A label is the setting (``dir: setting`` with several directories; the directory's
    name for a run without one). Only records holding ``metric`` count (evaluation
    metrics exist at eval intervals only); the training-episode means are left out
    where a run had no finished episode yet (``train/episodes_in_window`` 0).

    Raises:
        KeyError: no record of any run holds ``metric`` (the message lists those that exist).
    """
    result: dict[str, dict[str, np.ndarray]] = {}
    available: set[str] = set()
    for path, (runs, records) in loaded.items():
        name = os.path.basename(os.path.normpath(path))
        rows = []
        for record in records:
            per_run = record.get("per_run", {})
            available |= set(per_run) | {k for k in record if "/" in k}
            if metric in per_run:
                values, window = per_run[metric], per_run.get("train/episodes_in_window")
            elif metric in record and len(runs) == 1:
                values, window = [record[metric]], [record.get("train/episodes_in_window")]
            else:
                continue
            if metric in EPISODE_WINDOW_METRICS and window is not None:
                values = [v if w else np.nan for v, w in zip(values, window, strict=True)]
            rows.append((record["env_steps"], values))
        if not rows:
            continue
        steps = np.asarray([s for s, _ in rows], dtype=np.float64)
        values = np.asarray([v for _, v in rows], dtype=np.float64)  # [T, S]
        groups: dict[str, list[int]] = {}
        for run in runs:
            groups.setdefault(setting_of(run["name"]), []).append(int(run["index"]))
        for setting, members in groups.items():
            group = values[:, members]
            keep = ~np.isnan(group).all(axis=1)
            label = f"{name}: {setting}" if len(loaded) > 1 and setting else (setting or name)
            result[label] = {
                "env_steps": steps[keep],
                "mean": np.nanmean(group[keep], axis=1),
                "low": np.nanmin(group[keep], axis=1),
                "high": np.nanmax(group[keep], axis=1),
                "seeds": np.asarray(len(members)),
            }
    if not result:
        raise KeyError(
            f"no record holds {metric!r}; metrics in these runs: {sorted(available)}"
        )
    return result


def plot(args: PlotArgs) -> str:
    """Draws the figure and writes ``args.out``; returns its path."""
    if not args.runs:
        raise FileNotFoundError("no run directory given: jaxsafe.plot RUN [RUN ...]")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as error:  # pragma: no cover - depends on the install
        raise ImportError(
            'jaxsafe.plot needs matplotlib: pip install -e ".[plot]"'
        ) from error
    loaded = {path: _read_run(path) for path in args.runs}  # each file read once
    data = {metric: curves_of(loaded, metric) for metric in args.metrics}
    fig, axes = plt.subplots(
        1, len(args.metrics), figsize=(5 * len(args.metrics), 3.6), squeeze=False
    )
    for ax, (metric, lines) in zip(axes[0], data.items(), strict=True):
        for label, line in lines.items():
            seeds = int(line["seeds"])
            (drawn,) = ax.plot(
                line["env_steps"], line["mean"], label=f"{label} ({seeds} seed{'s' * (seeds > 1)})"
            )
            if seeds > 1:
                ax.fill_between(
                    line["env_steps"], line["low"], line["high"], color=drawn.get_color(),
                    alpha=0.2, linewidth=0,
                )
        ax.set_xlabel("env steps per agent")
        ax.set_title(metric)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(args.title or ", ".join(args.runs), fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, dpi=120)
    plt.close(fig)
    return args.out


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit status."""
    args = tyro.cli(PlotArgs, args=argv)
    try:
        out = plot(args)
    except (FileNotFoundError, KeyError, ImportError, RunFileError) as error:
        message = error.args[0] if isinstance(error, KeyError) else error
        print(f"error: {message}", file=sys.stderr)
        return 1
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
