"""experiments/cost_value.py: the cost and entropy parts of E[Q_C] from a run's metrics."""

import json

import pytest

from experiments import cost_value


def test_cost_and_entropy_values_of_a_hand_written_run(tmp_path):
    metrics = {"train/cost_mean": [0.02, 0.01], "train/alpha": [0.5, 0.1],
               "train/entropy": [2.0, -1.0], "train/cost_q_pi_mean": [30.0, 1.0],
               "train/lagrange_multiplier": [4.0, 0.0], "train/episode_cost": [3.0, 1.0]}  # fmt: skip
    records = [{"env_steps": 8, "per_run": metrics}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    hparams = [{"gamma": 0.98}, {"gamma": 0.9, "cost_entropy": 0.0}]  # run 0 predates W
    runs = [{"name": "a"}, {"name": "b"}]
    (tmp_path / "config.json").write_text(json.dumps({"hyperparams": hparams, "runs": runs}))
    out = tmp_path / "cost_value.json"
    assert cost_value.main([str(tmp_path), "--at", "8", "--out", str(out)]) == 0
    got = json.loads(out.read_text())["steps"]["8"]
    a, b = got["runs"]["a"], got["runs"]["b"]
    assert a["cost_value"] == pytest.approx(1.0) and a["entropy_value"] == pytest.approx(50.0)
    assert a["sum"] == pytest.approx(51.0) and a["cost_q_pi_mean"] == 30.0
    assert b["cost_value"] == pytest.approx(0.1) and b["entropy_value"] == 0.0  # W = 0
    assert got["range"]["lagrange_multiplier"] == [0.0, 4.0]
    assert cost_value.main([str(tmp_path / "missing"), "--at", "8"]) == 1
