"""The package's shape: no import cycle among ``jaxsafe`` modules, modules of a readable
size, and a run config whose flags and files stay those of the flat config it replaced."""

from __future__ import annotations

import ast
import contextlib
import glob
import io
import json
import os
import pathlib
import re

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = REPO / "jaxsafe"
MAX_MODULE_LINES = 600


def _modules() -> dict[str, pathlib.Path]:
    modules = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(REPO).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        modules[name] = path
    return modules


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """Nodes under ``if TYPE_CHECKING:`` (imported for annotations only, never run)."""
    skipped = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", "") == "TYPE_CHECKING":
            skipped |= {id(n) for n in ast.walk(node)}
    return skipped


def import_graph() -> dict[str, set[str]]:
    """Module -> the ``jaxsafe`` modules it imports, at module level or inside functions
    (a function-local import runs too, so it cannot hide a cycle)."""
    modules = _modules()

    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph = {name: set() for name in modules}
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        skipped = _type_checking_nodes(tree)
        for node in ast.walk(tree):
            if id(node) in skipped:
                continue
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [
                    f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                    for a in node.names
                ]
            else:
                continue
            for target in targets:
                resolved = resolve(target) if target.startswith("jaxsafe") else None
                if resolved is not None and resolved != name:
                    graph[name].add(resolved)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as ``[a, b, ..., a]``, or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a"}}) is None


def test_jaxsafe_modules_import_each_other_without_a_cycle():
    graph = import_graph()
    assert "jaxsafe.program" in graph["jaxsafe.train"]  # the graph sees real imports
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph))


def test_no_module_imports_a_cli_and_the_loop_imports_no_agent():
    graph = import_graph()
    clis = {"jaxsafe.train", "jaxsafe.evaluate", "jaxsafe.plot", "jaxsafe.export"}
    importers = {name for name, deps in graph.items() if deps & clis}
    assert not importers, importers
    agents = {"jaxsafe.algos.sac", "jaxsafe.algos.pixel_sac", "jaxsafe.algos.registry"}
    assert not graph["jaxsafe.loop"] & agents, graph["jaxsafe.loop"]


def test_modules_stay_readable():
    long = {
        str(path.relative_to(REPO)): n
        for path in PACKAGE.rglob("*.py")
        if (n := len(path.read_text().splitlines())) > MAX_MODULE_LINES
    }
    assert not long, f"modules over {MAX_MODULE_LINES} lines: {long}"


def test_flat_config_json_of_earlier_versions_loads():
    """The recorded runs' config.json files: the flat ones (before the groups) load with
    every value in the field of the same flat name; the grouped ones load with every value
    in its group's field."""
    from jaxsafe.config import from_dict, to_dict

    paths = sorted(glob.glob(str(REPO / "benchmarks" / "results" / "**" / "config.json"), recursive=True))
    flat_paths = []
    for path in paths:
        with open(path) as f:
            data = json.load(f)["config"]
        if isinstance(data["env"], str):
            flat_paths.append(path)
            continue
        saved = to_dict(from_dict(data))  # grouped: this version or a later-extended one
        _check_moved_pr_alpha(data.get("teacher", {}), saved)
        for group, fields in data.items():
            if group == "teacher":
                fields = {k: v for k, v in fields.items() if k != "pr_alpha"}
            if isinstance(fields, dict):
                assert {k: saved[group][k] for k in fields} == fields, (path, group)
            else:
                assert saved[group] == fields, (path, group)
    assert len(flat_paths) >= 10, flat_paths  # the runs recorded before the groups
    for path in flat_paths:
        with open(path) as f:
            flat = json.load(f)["config"]
        config = from_dict(flat)
        values = config.to_flat()
        _check_moved_pr_alpha(flat, to_dict(config))
        for key, value in flat.items():
            if key == "pr_alpha":
                continue
            if key in ("hparams", "sweep"):
                saved = to_dict(config)[key]  # older files lack later fields
                assert {k: saved[k] for k in value} == value, (path, key)
            else:
                got = list(values[key]) if isinstance(values[key], tuple) else values[key]
                assert got == value, (path, key)
        assert from_dict(to_dict(config)) == config  # and the grouped dict round-trips


def _check_moved_pr_alpha(old: dict, saved: dict) -> None:
    """The static pr_alpha of before is hparams.pr_alpha now (its default 1 left unset)."""
    if "pr_alpha" in old:
        assert saved["hparams"]["pr_alpha"] == (None if old["pr_alpha"] == 1.0 else old["pr_alpha"])


def test_config_dicts_with_unknown_names_are_refused():
    from jaxsafe.config import TrainConfig, from_dict, to_dict

    with pytest.raises(ValueError, match="bogus"):
        from_dict({"env": "FetchReach", "bogus": 1})  # flat
    grouped = to_dict(TrainConfig())
    grouped["schedule"]["bogus"] = 1
    with pytest.raises(ValueError, match=r"schedule.*bogus"):
        from_dict(grouped)
    with pytest.raises(ValueError, match="bogus"):
        TrainConfig().replace(bogus=1)


def test_every_flat_name_is_a_cli_flag_and_the_groups_stay_prefix_free():
    """The groups add no prefix: tyro's flags are exactly the flat names (plus the
    ``--no-`` forms of booleans), ``--hparams.*`` and ``--sweep.*``."""
    import dataclasses

    import tyro

    from jaxsafe.config import FLAT_FIELDS, HyperparamsConfig, SweepConfig, TrainConfig

    help_text = io.StringIO()
    with contextlib.redirect_stdout(help_text), pytest.raises(SystemExit):
        tyro.cli(TrainConfig, args=["--help"])
    option_line = re.compile(r"^[\s\u2502|]*(--[a-z][a-z0-9.-]*)(?:, (--[a-z][a-z0-9.-]*))?")
    flags = {
        flag
        for line in help_text.getvalue().splitlines()
        if (match := option_line.match(line))
        for flag in match.groups()
        if flag
    }
    expected = {f"--{name.replace('_', '-')}" for name in FLAT_FIELDS if name not in ("hparams", "sweep")}
    expected |= {f"--hparams.{f.name.replace('_', '-')}" for f in dataclasses.fields(HyperparamsConfig)}
    expected |= {f"--sweep.{f.name.replace('_', '-')}" for f in dataclasses.fields(SweepConfig)}
    flags -= {"-h", "--help"}
    negated = {flag for flag in flags if flag.startswith(("--no-", "--sweep.no-"))}
    assert flags - negated == expected
    assert {"--env", "--pixels", "--teacher", "--num-envs", "--her", "--num-atoms"} <= flags
    config = TrainConfig.from_flat(env="FetchPush", pixels=True, teacher="runs/t", num_envs=3)
    assert (config.env.name, config.pixels.enabled, config.teacher.run) == ("FetchPush", True, "runs/t")
    assert config.env.num_envs == 3 and config.to_flat()["num_envs"] == 3


def test_groups_are_not_booleans():
    from jaxsafe.config import TrainConfig

    config = TrainConfig()
    with pytest.raises(TypeError, match="pixels.enabled"):
        bool(config.pixels)
    with pytest.raises(TypeError, match="teacher.enabled"):
        bool(config.teacher)
    assert not config.teacher.enabled and not config.pixels.enabled


def test_presets_live_in_the_package():
    from jaxsafe import presets

    assert os.path.dirname(presets.__file__) == str(PACKAGE)
    assert "reach_fast" in presets.PRESETS
