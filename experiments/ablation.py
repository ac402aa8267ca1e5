"""Ablation of the off-policy recipe: the full recipe, then each ingredient removed in turn.

Every variant is one ``python -m jaxsafe.train`` run with the same base flags, budget and
machine; the full recipe's flags are the base plus one flag group per ingredient, and a
variant replaces one group by its "off" value. The table gives each variant's time and
env steps to ``--target`` (periodic evaluation, ``--target-success``), its final success,
wall-clock and median training rate (env steps/s per agent), read from the run
directories; the curves go to one figure with ``jaxsafe.plot``.

Example (one GPU, FetchPush)::

    python experiments/ablation.py --out runs/ablation_push --budget-seconds 300 \\
        --base "--preset push_fast" --target 0.9

``--ingredients her obs_norm`` ablates a subset (the others keep the base's flags: on a
2-core CPU, leave ``big_batch`` out); ``--only full no_her`` runs some variants;
``--dry-run`` prints the commands; ``--print-only`` prints the table of what exists. A
stopped variant is continued with ``--resume``. ``--variant NAME FLAGS`` adds a variant
made of the full recipe and FLAGS (for example ``--variant u4_b16k "--batch-size 16384
--updates-per-iteration 4"``), so that settings around the recipe run in the same table.

``--warm-cache-jobs N`` first compiles every new variant's programs into the compilation
cache (``jaxsafe.train --compile-only``, N at a time, logs ``OUT/VARIANT.compile.log``), so
that the variants then start with a warm cache and their seconds to the target leave
XLA's compile out, as a repeated run's would (with ``--jobs 1``: each alone).
``--compile-only`` stops after that phase, so that an ablation longer than one job of a
GPU machine compiles everything at once and then runs its variants in parts (``--only``).

``--jobs N`` runs N variants at once on the same device (each logs to
``OUT/VARIANT.log`` and gets ``1/N`` of the GPU memory). They then share the device, so
their seconds are not comparable with one run alone: give them an env-step budget in
``--base`` (``--total-env-steps``) and read the env steps to the target.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import statistics
import sys
import time
from typing import Any

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

from experiments import rundirs  # noqa: E402

INGREDIENTS: dict[str, tuple[list[str], list[str]]] = {
    "her": (["--her", "future"], ["--her", "none"]),
    "n_step": (["--n-step", "3"], ["--n-step", "1"]),
    "layer_norm": (["--layer-norm"], ["--no-layer-norm"]),
    "obs_norm": (["--obs-norm"], ["--no-obs-norm"]),
    "c51": (["--num-atoms", "101", "--v-min", "-50", "--v-max", "0"], ["--num-atoms", "0"]),
    "big_batch": (["--batch-size", "2048"], ["--batch-size", "256"]),
}
"""Ingredient -> (flags of the full recipe, flags with the ingredient removed)."""


def variants(
    only: list[str] | None = None,
    ingredients: list[str] | None = None,
    batch: tuple[int, int] | None = None,
    extra: list[tuple[str, str]] | None = None,
) -> dict[str, list[str]]:
    """``{variant: recipe flags}``: ``full`` and ``no_<ingredient>`` for each ingredient.

    Args:
        only: the variants to keep (default: all).
        ingredients: the ingredients to ablate (default: all of ``INGREDIENTS``); the
            others get no flags, so they stay as the base flags set them.
        batch: ``big_batch``'s (full, removed) batch sizes instead of (2048, 256).
        extra: ``(name, flags)`` pairs: more variants, each the full recipe followed by its
            own flags (which override the recipe's), such as a grid of widths around it.

    Raises:
        ValueError: an ``only`` name that is no variant, an ingredient that is not in
            ``INGREDIENTS`` (the message lists the allowed names), or an extra variant
            whose name is taken or not usable as a directory name.
    """
    names = list(INGREDIENTS) if ingredients is None else list(ingredients)
    unknown = [n for n in names if n not in INGREDIENTS]
    if unknown:
        raise ValueError(f"unknown ingredient(s) {unknown}; choose from {list(INGREDIENTS)}")
    chosen = {n: INGREDIENTS[n] for n in INGREDIENTS if n in names}
    if batch is not None and "big_batch" in chosen:
        big, small = batch
        if not 0 < small < big:
            raise ValueError(f"--batch {big} {small}: needs 0 < SMALL < BIG")
        chosen["big_batch"] = (["--batch-size", str(big)], ["--batch-size", str(small)])
    table = {"full": [f for on, _ in chosen.values() for f in on]}
    for name in chosen:
        table[f"no_{name}"] = [
            f for other, (on, off) in chosen.items() for f in (off if other == name else on)
        ]
    for name, flags in extra or []:
        if name in table or not re.fullmatch(r"[A-Za-z0-9][\w.\-]*", name):
            taken = "is taken" if name in table else "is not a plain directory name"
            raise ValueError(f"--variant {name!r}: the name {taken}; variants: {list(table)}")
        table[name] = table["full"] + shlex.split(flags)
    if only:
        unknown = [v for v in only if v not in table]
        if unknown:
            raise ValueError(f"unknown variant(s) {unknown}; choose from {list(table)}")
        table = {k: v for k, v in table.items() if k in only}
    return table


def command(base: str, flags: list[str], out: str, seconds: float, target: float) -> list[str]:
    """The train command of one variant (``--resume`` added when its run exists)."""
    argv = [sys.executable, "-m", "jaxsafe.train", *shlex.split(base), *flags]
    argv += ["--target-success", str(target), "--max-train-seconds", str(seconds), "--out", out]
    if os.path.exists(os.path.join(out, "config.json")):
        argv.append("--resume")
    return argv


def row(name: str, path: str) -> dict[str, Any]:
    """One table row from a variant's run directory (``status`` missing if none)."""
    if not os.path.exists(os.path.join(path, "config.json")):
        return {"variant": name, "status": "missing"}
    run = rundirs.read_run(path)
    timing = rundirs.timing(run)
    final = run.final or {}
    reached = final.get("target_reached") or {}
    rates = [r["env_steps_per_s"] for r in run.metrics if "env_steps_per_s" in r]
    return {
        "variant": name,
        "status": rundirs.status(run),
        "seconds_to_target": reached.get("seconds"),
        "env_steps_to_target": reached.get("env_steps"),
        "final_success": (final.get("mean") or {}).get("eval/success_rate"),
        "env_steps": timing["env_steps"],
        "wall_clock_s": timing["wall_clock_s"],
        "env_steps_per_s": statistics.median(rates) if rates else None,
        "device": timing["device"],
    }


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def table(rows: list[dict[str, Any]], target: float) -> str:
    lines = [
        f"| variant | s to {target} | env steps to {target} | final success | env steps | "
        "wall-clock s | env steps/s | device |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["status"] == "missing":
            lines.append(f"| {r['variant']} | missing | | | | | | |")
            continue
        lines.append(
            f"| {r['variant']} | {_fmt(r['seconds_to_target'], '.0f')} | "
            f"{_fmt(r['env_steps_to_target'], ',')} | {_fmt(r['final_success'], '.3f')} | "
            f"{_fmt(r['env_steps'], ',')} | {_fmt(r['wall_clock_s'], '.0f')} | "
            f"{_fmt(r['env_steps_per_s'], ',.0f')} | {r['device']} |"
        )
    return "\n".join(lines)


def run_all(commands: dict[str, list[str]], out: str, jobs: int) -> None:
    """Runs the variants' commands, ``jobs`` at a time (one after the other for 1)."""
    if jobs == 1:
        for name, cmd in commands.items():
            report(name, rundirs.execute(cmd, "ablation"))
        return
    os.makedirs(out, exist_ok=True)
    memory = {"XLA_PYTHON_CLIENT_MEM_FRACTION": f"{0.9 / jobs:.3f}"}
    pending, running = list(commands.items()), {}
    while pending or running:
        while pending and len(running) < jobs:
            name, cmd = pending.pop(0)
            log = os.path.join(out, f"{name}.log")
            running[name] = rundirs.start(cmd, log, **memory)
        finished = [name for name, process in running.items() if process.poll() is not None]
        for name in finished:
            report(name, running.pop(name).returncode)
        if finished:
            continue
        try:
            time.sleep(0.2)
        except KeyboardInterrupt:  # the variants got it too: they save; none starts now
            print("ablation: interrupted; waiting for the running variants", file=sys.stderr)
            pending.clear()
            for name, process in running.items():
                report(name, rundirs.wait(process, "ablation"))
            running.clear()


def report(name: str, status: int) -> None:
    if status != 0:
        print(f"ablation: {name} exited with {status}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="directory of the variants' run directories")
    ap.add_argument("--base", default="--preset push_fast", help="flags every variant shares")
    ap.add_argument("--budget-seconds", type=float, default=300.0, help="per variant")
    ap.add_argument("--target", type=float, default=0.9, help="--target-success")
    ap.add_argument("--only", nargs="+", default=None, help="variants to run")
    ap.add_argument(
        "--ingredients",
        nargs="+",
        default=None,
        help=f"ingredients to ablate (default: all of {', '.join(INGREDIENTS)})",
    )
    ap.add_argument(
        "--batch",
        type=int,
        nargs=2,
        metavar=("BIG", "SMALL"),
        default=None,
        help="big_batch's batch sizes with and without it (default: 2048 256)",
    )
    ap.add_argument(
        "--variant",
        nargs=2,
        action="append",
        metavar=("NAME", "FLAGS"),
        default=None,
        help="one more variant: the full recipe plus FLAGS (repeatable)",
    )
    ap.add_argument(
        "--jobs", type=int, default=1, help="variants run at once (sharing the device)"
    )
    ap.add_argument(
        "--warm-cache-jobs",
        type=int,
        default=0,
        help="first compile the new variants' programs into the compilation cache "
        "(--compile-only), this many at once, so that their runs start warm (0: no)",
    )
    ap.add_argument(
        "--compile-only",
        action="store_true",
        help="only the compile phase: compile the new variants' programs into the cache "
        "(--warm-cache-jobs at once, 1 if 0) and exit, so that later calls with --only "
        "run parts of the ablation warm",
    )
    ap.add_argument("--dry-run", action="store_true", help="print the commands only")
    ap.add_argument("--print-only", action="store_true", help="print the table only")
    args = ap.parse_args(argv)
    try:
        plan = variants(args.only, args.ingredients, args.batch, args.variant)
    except ValueError as err:
        ap.error(str(err))
    if args.jobs < 1:
        ap.error(f"--jobs {args.jobs}: must be at least 1")
    if args.warm_cache_jobs < 0:
        ap.error(f"--warm-cache-jobs {args.warm_cache_jobs}: must be 0 (off) or more")
    if args.compile_only and args.print_only:
        ap.error("--compile-only and --print-only: choose one")
    if not args.print_only:
        commands = {
            name: command(
                args.base, flags, os.path.join(args.out, name), args.budget_seconds, args.target
            )
            for name, flags in plan.items()
        }
        warm = {
            f"{name}.compile": [*cmd, "--compile-only"]
            for name, cmd in commands.items()
            if (args.warm_cache_jobs or args.compile_only) and "--resume" not in cmd
        }
        shown = [*warm.values()] if args.compile_only else [*warm.values(), *commands.values()]
        for cmd in shown:
            print("$", shlex.join(cmd[1:]), flush=True)
        if args.dry_run:
            return 0
        if warm:
            run_all(warm, args.out, max(args.warm_cache_jobs, 1))
        if args.compile_only:
            return 0
        run_all(commands, args.out, args.jobs)
    rows = [row(name, os.path.join(args.out, name)) for name in plan]
    print(table(rows, args.target))
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "ablation.json"), "w") as f:
        json.dump(
            {
                "base": args.base,
                "target": args.target,
                "jobs": args.jobs,
                "batch": args.batch,
                "variants": {name: shlex.join(flags) for name, flags in plan.items()},
                "ingredients": list(args.ingredients or INGREDIENTS),
                "rows": rows,
            },
            f,
            indent=2,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
