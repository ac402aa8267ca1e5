"""``python -m jaxsafe.evaluate``: re-evaluating a finished run reproduces its final
evaluation exactly, the (n, delta) grid changes only the selector runs, and bad input
gets a clear error."""

from __future__ import annotations

import json
import os

import jax
import pytest

from jaxsafe import evaluate, train
from tests.test_train_cli import TINY_ARGS

jax.config.update("jax_compilation_cache_dir", os.path.join("/tmp", "jaxsafe_test_jax_cache"))

# Two cost modes x 2 seeds in one program: the selector runs and tanh(mu) runs side by side.
SWEEP_ARGS = TINY_ARGS + ["--sweep.cost", "safety_evaluation", "reward"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("trained"))
    assert train.main(SWEEP_ARGS + ["--out", out]) == 0
    with open(os.path.join(out, "final.json")) as f:
        return out, json.load(f)


def _metrics(run: dict) -> dict:
    return {k: v for k, v in run.items() if k.startswith("eval")}


def test_reevaluation_equals_the_final_evaluation(trained):
    out, final = trained
    assert evaluate.main([out]) == 0
    with open(os.path.join(out, "evaluation.json")) as f:
        result = json.load(f)
    assert result["env_steps"] == final["env_steps"] == 96
    (setting,) = result["settings"]
    assert setting["episodes"] == final["episodes"]
    assert [r["name"] for r in setting["runs"]] == [r["name"] for r in final["runs"]]
    for again, first in zip(setting["runs"], final["runs"], strict=True):
        assert _metrics(again) == _metrics(first)  # same agents, seed and policy: exact
    assert setting["by_cost_mode"].keys() == final["by_cost_mode"].keys()


def test_threshold_grid_changes_only_the_selector_runs(trained, tmp_path):
    out, final = trained
    path = str(tmp_path / "grid.json")
    args = [out, "--safety-eval-samples", "1", "4", "--safety-threshold", "0.0", "100.0",
            "--out", path]
    assert evaluate.main(args) == 0
    with open(path) as f:
        settings = json.load(f)["settings"]
    assert [(s["safety_eval_samples"], s["safety_threshold"]) for s in settings] == [
        (1, 0.0), (1, 100.0), (4, 0.0), (4, 100.0)
    ]
    selector = [r["index"] for r in final["runs"] if r["cost_mode"] == "safety_evaluation"]
    others = [r["index"] for r in final["runs"] if r["cost_mode"] != "safety_evaluation"]
    assert selector and others
    for setting in settings:
        for i in others:  # tanh(mu) runs ignore n and delta
            assert _metrics(setting["runs"][i]) == _metrics(final["runs"][i])
    # The selector really runs with the new settings: n = 1 takes the one stochastic
    # sample, n = 4 chooses among four, so the returns differ.
    returns = {
        (s["safety_eval_samples"], s["safety_threshold"]): [
            s["runs"][i]["eval/episode_return"] for i in selector
        ]
        for s in settings
    }
    assert returns[(1, 0.0)] != returns[(4, 0.0)]


def test_deterministic_policy_for_every_run(trained, tmp_path):
    out, final = trained
    path = str(tmp_path / "det.json")
    assert evaluate.main([out, "--policy", "deterministic", "--out", path]) == 0
    with open(path) as f:
        (setting,) = json.load(f)["settings"]
    assert setting["policy"] == "deterministic"
    for run, first in zip(setting["runs"], final["runs"], strict=True):
        if first["cost_mode"] == "safety_evaluation":  # = final's "deactivated" numbers
            assert run["eval/success_rate"] == first["eval_deterministic/success_rate"]
            assert run["eval/episode_return"] == first["eval_deterministic/episode_return"]


def test_bad_input_is_named(tmp_path, capsys, trained):
    assert evaluate.main([str(tmp_path / "missing")]) == 1
    assert "config.json" in capsys.readouterr().err
    out, _ = trained
    assert evaluate.main([out, "--episodes", "0"]) == 1
    assert "--episodes must be > 0" in capsys.readouterr().err
    assert evaluate.main([out, "--step", "12345"]) == 1
    err = capsys.readouterr().err
    assert "no checkpoint at step 12345" in err and "available steps: [96]" in err
