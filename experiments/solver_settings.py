"""Which physics settings keep the physics and parity tests green (issue: solver settings).

Runs ``tests/envs/test_physics.py`` and ``tests/envs/test_parity.py`` once per setting
of the grid (``--n-substeps`` x ``--solver-iterations`` x ``--ls-iterations``), each in
its own pytest process with ``--env-option`` (see ``tests/conftest.py``), and records
per setting the tests that passed and failed, with the first line of each failure. The
speed of each setting is measured separately on the target machine with
``benchmarks/env_throughput.py --n-substeps ... --solver-iterations ...``::

    python experiments/solver_settings.py --n-substeps 20 10 5 --solver-iterations 4 3 2 \\
        --out benchmarks/results/solver_settings_cpu.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from typing import Any

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TESTS = ("tests/envs/test_physics.py", "tests/envs/test_parity.py")


def _junit_results(path: str) -> dict[str, Any]:
    passed, failed = [], {}
    for case in ET.parse(path).getroot().iter("testcase"):
        name = f"{case.get('classname', '').rsplit('.', 1)[-1]}::{case.get('name')}"
        problem = case.find("failure")
        if problem is None:
            problem = case.find("error")
        if problem is not None:
            failed[name] = (problem.get("message") or "").splitlines()[0][:300]
        elif case.find("skipped") is None:
            passed.append(name)
    return {"passed": passed, "failed": failed}


def run_setting(options: dict[str, int], tests: tuple[str, ...], workers: int) -> dict[str, Any]:
    """One pytest process with ``--env-option`` for each item of ``options``."""
    with tempfile.TemporaryDirectory() as tmp:
        xml = os.path.join(tmp, "junit.xml")
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *tests]
        cmd += ["--junitxml", xml]
        if workers > 1:
            cmd += ["-n", str(workers), "--dist", "loadfile"]
        for key, value in options.items():
            cmd += ["--env-option", f"{key}={value}"]
        start = time.perf_counter()
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        seconds = time.perf_counter() - start
        if not os.path.exists(xml):
            tail = (proc.stdout + proc.stderr)[-2000:]
            raise RuntimeError(
                f"pytest wrote no report for {options} (rc {proc.returncode}):\n{tail}"
            )
        results = _junit_results(xml)
    return {
        "options": options,
        "green": not results["failed"] and proc.returncode == 0,
        "num_passed": len(results["passed"]),
        "num_failed": len(results["failed"]),
        "failed": results["failed"],
        "seconds": round(seconds, 1),
    }


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-substeps", nargs="+", type=int, default=[20, 10, 5])
    ap.add_argument("--solver-iterations", nargs="+", type=int, default=[4])
    ap.add_argument("--ls-iterations", nargs="+", type=int, default=[4])
    ap.add_argument("--tests", nargs="+", default=list(TESTS))
    ap.add_argument("--workers", type=int, default=1, help="pytest-xdist workers per setting")
    ap.add_argument("--out", default=None, help="JSON file for the results")
    args = ap.parse_args(argv)
    rows = []
    grid = itertools.product(args.n_substeps, args.solver_iterations, args.ls_iterations)
    for n_substeps, iterations, ls_iterations in grid:
        options = {
            "n_substeps": n_substeps,
            "solver_iterations": iterations,
            "ls_iterations": ls_iterations,
        }
        row = run_setting(options, tuple(args.tests), args.workers)
        rows.append(row)
        verdict = "green" if row["green"] else f"{row['num_failed']} failed"
        print(
            f"substeps {n_substeps:>2} iterations {iterations} ls {ls_iterations}: "
            f"{row['num_passed']} passed, {verdict} ({row['seconds']:.0f} s)",
            flush=True,
        )
        for name, message in row["failed"].items():
            print(f"    {name}: {message}", flush=True)
    if args.out:
        import jax

        from jaxsafe import distributed

        with open(args.out, "w") as f:
            json.dump(
                {
                    "machine": f"{os.cpu_count()}-core {jax.devices()[0].platform}",
                    "device_info": distributed.device_info(),
                    "date": time.strftime("%Y-%m-%d"),
                    "tests": list(args.tests),
                    "rows": rows,
                },
                f,
                indent=2,
            )
        print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
