"""Every benchmark script imports (a moved name breaks a script that no other test runs)."""

from __future__ import annotations

import glob
import importlib.util
import os
import sys

import pytest

BENCHMARKS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks")
SCRIPTS = sorted(
    os.path.basename(path)[:-3]
    for path in glob.glob(os.path.join(BENCHMARKS, "*.py"))
    if os.path.basename(path) != "bench_utils.py"
)


@pytest.mark.parametrize("name", SCRIPTS)
def test_benchmark_script_imports(name, monkeypatch):
    if name == "gymnasium_reference_throughput":
        pytest.importorskip("gymnasium_robotics")
    monkeypatch.syspath_prepend(BENCHMARKS)  # the scripts import bench_utils beside them
    spec = importlib.util.spec_from_file_location(
        f"benchmark_{name}", os.path.join(BENCHMARKS, f"{name}.py")
    )
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)
    spec.loader.exec_module(module)  # runs the imports, not main()
    assert callable(getattr(module, "main", None))
