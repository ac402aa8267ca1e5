"""experiments/table51.py: Table 5.1 rows from teacher evaluations, with named errors."""

from __future__ import annotations

import json
import os

import pytest

from experiments import table51


def _run(root, env, members, best=True, cost_mode="none"):
    os.makedirs(root)
    with open(os.path.join(root, "config.json"), "w") as f:
        json.dump({"config": {"env": env}}, f)
    runs = [
        {"index": i, "name": f"seed{i}", "cost_mode": cost_mode, "eval/success_rate": s,
         "eval/episode_return": r, "eval/episode_cost": c,
         "eval/episode_return_minus_cost": r - c}
        for i, (s, r, c) in enumerate(members)
    ]
    evaluation = {"best_actors": {"score": [0.0] * len(runs)} if best else None,
                  "settings": [{"episodes": 1000, "eval_seed": 582784, "runs": runs}]}
    with open(os.path.join(root, "evaluation.json"), "w") as f:
        json.dump(evaluation, f)
    return root


def test_rows_means_and_barrier_reward_minus_cost(tmp_path, capsys):
    push = _run(str(tmp_path / "push"), "FetchPush", [(0.9, -4.0, 0.0), (0.8, -5.0, 0.0)])
    barrier = _run(str(tmp_path / "barrier"), "FetchPushBarrier",
                   [(0.7, -14.0, 1.0), (0.8, -12.0, 2.0), (0.6, -15.0, 3.0)], cost_mode="reward")
    out = str(tmp_path / "t.json")
    assert table51.main(["--push", push, "--barrier", barrier, "--out", out]) == 0
    printed = capsys.readouterr().out
    assert "| FetchPush | seed0 | 0.900 (0.930) | -4.000 (-3.374) |" in printed
    assert "| FetchPushBarrier | seed1 | 0.800 (0.790) | -14.000 (-12.439) | 2.000 (1.075) |" in printed
    with open(out) as f:
        tables = json.load(f)["table_5_1"]
    assert tables[0]["mean"] == pytest.approx({"success": 0.85, "reward": -4.5, "cost": 0.0})
    # Barrier: reward includes -cost; thesis means 0.761 / -14.083 / 1.58.
    assert tables[1]["mean"] == pytest.approx({"success": 0.7, "reward": -15.667, "cost": 2.0},
                                              abs=1e-3)
    assert "| FetchPushBarrier | mean | 0.700 (0.761) | -15.667 (-14.083) | 2.000 (1.580) |" in printed


def test_named_errors(tmp_path, capsys):
    latest = _run(str(tmp_path / "latest"), "FetchReach", [(1.0, -0.5, 0.0)], best=False)
    assert table51.main(["--reach", latest]) == 1
    assert "--best-actors" in capsys.readouterr().err
    assert table51.main(["--push", latest]) == 1
    assert "trained on FetchReach, not on FetchPush" in capsys.readouterr().err
    assert table51.main(["--reach", str(tmp_path / "missing")]) == 1
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        table51.main([])


def test_members_pick_a_teacher_out_of_a_larger_program(tmp_path, capsys):
    # e.g. the Reward Based runs 0 and 2 of a program that also trained other cost modes
    barrier = _run(str(tmp_path / "b"), "FetchPushBarrier",
                   [(0.7, -14.0, 1.0), (0.1, -50.0, 0.0), (0.9, -12.0, 3.0)], cost_mode="reward")
    out = str(tmp_path / "t.json")
    assert table51.main(["--barrier", barrier, "--members", "2", "0", "--out", out]) == 0
    with open(out) as f:
        table = json.load(f)["table_5_1"][0]
    assert [m["name"] for m in table["members"]] == ["seed2", "seed0"]
    assert table["mean"] == pytest.approx({"success": 0.8, "reward": -15.0, "cost": 2.0})
    capsys.readouterr()
    assert table51.main(["--barrier", barrier, "--members", "0", "3"]) == 1
    assert "--members [0, 3]" in capsys.readouterr().err
