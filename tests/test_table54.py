"""experiments/table54.py: Table 5.4/5.5 rows are the right means of the right fields."""

import json
from pathlib import Path

import pytest

from experiments import table54


def _run(index, seed, mode, success, ret, cost, det=None):
    run = {
        "index": index,
        "seed": seed,
        "cost_mode": mode,
        "eval/success_rate": success,
        "eval/episode_return": ret,
        "eval/episode_cost": cost,
    }
    if mode == "reward":
        run["eval/episode_return_minus_cost"] = ret - cost
    if det is not None:
        run.update({f"eval_deterministic/{k}": v for k, v in det.items()})
    return run


def _final(runs, env_steps=3_000_000):
    return {"runs": runs, "env_steps": env_steps}


def test_rows_are_seed_means_with_the_thesis_reward_convention(tmp_path):
    det = {"success_rate": 0.2, "episode_return": -20.0, "episode_cost": 9.0}
    a = _final(
        [
            _run(0, 1, "reward", 0.5, -10.0, 2.0),
            _run(1, 1, "safety_training", 0.6, -12.0, 1.0),
            _run(2, 2, "reward", 0.7, -14.0, 4.0),
            _run(3, 2, "safety_training", 0.8, -16.0, 3.0),
        ]
    )
    b = _final(
        [
            _run(0, 1, "safety_evaluation", 0.3, -18.0, 5.0, det),
            _run(1, 2, "safety_evaluation", 0.5, -22.0, 7.0, {**det, "success_rate": 0.4}),
        ]
    )
    for name, final in (("a", a), ("b", b)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "final.json").write_text(json.dumps(final))
    rows = {r["row"]: r for r in table54.table_5_4([a, b])}
    assert list(rows) == [
        "Reward Based",
        "Safety Evaluation deactivated",
        "Safety Evaluation activated",
        "Safety Training",
    ]
    reward = rows["Reward Based"]
    assert reward["success"] == 0.6 and reward["cost"] == 3.0
    assert reward["reward"] == -15.0  # mean of (r - c): -12 and -18
    assert rows["Safety Training"]["reward"] == -14.0  # plain sum of rewards
    off, on = rows["Safety Evaluation deactivated"], rows["Safety Evaluation activated"]
    assert abs(off["success"] - 0.3) < 1e-12 and off["cost"] == 9.0
    assert on["success"] == 0.4 and on["cost"] == 6.0 and on["per_seed_success"] == [0.3, 0.5]
    assert reward["thesis"] == (0.675, -16.466, 3.115)

    out = tmp_path / "t.json"
    assert table54.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 0
    assert json.loads(out.read_text())["table_5_4"][0]["row"] == "Reward Based"


def test_runs_without_cost_get_the_last_row_without_thesis_numbers():
    final = _final([_run(0, 1, "none", 0.5, -90.0, 20.0), _run(1, 1, "safety_training", 0.3,
                    -110.0, 5.0), _run(2, 2, "none", 0.7, -70.0, 24.0)])  # fmt: skip
    rows = table54.table_5_4([final])
    assert [r["row"] for r in rows] == ["Safety Training", "No cost, r alone (not in the thesis)"]
    plain = rows[1]
    assert plain["cost_mode"] == "none" and plain["thesis"] is None
    assert plain["success"] == pytest.approx(0.6) and plain["cost"] == 22.0
    assert plain["reward"] == -80.0 and plain["per_seed_success"] == [0.5, 0.7]


def test_grid_keeps_one_n1_row_and_reads_the_selector_group():
    def setting(n, delta, success):
        mean = {"eval/success_rate": success, "eval/episode_return": -1.0, "eval/episode_cost": n}
        other = {"eval/success_rate": 9.0, "eval/episode_return": 9.0, "eval/episode_cost": 9.0}
        return {
            "safety_eval_samples": n,
            "safety_threshold": delta,
            "by_cost_mode": {"safety_evaluation": {"mean": mean}, "lagrangian": {"mean": other}},
        }

    evaluation = {
        "settings": [setting(10, 0.05, 0.5), setting(1, 0.0, 0.1), setting(1, 0.5, 0.1)]
    }
    rows = table54.table_5_5(evaluation)
    assert [(r["n"], r["delta"]) for r in rows] == [(1, None), (10, 0.05)]
    assert rows[1]["success"] == 0.5 and rows[1]["thesis"] == (0.576, -15.498, 16.069)


def test_grid_of_a_run_with_only_the_selector_mode():
    # `--cost safety_evaluation` without --sweep.cost: final.json and evaluation.json have
    # no by_cost_mode, and the setting's own mean is the Safety Evaluation row.
    def setting(n, delta, modes):
        mean = {"eval/success_rate": 0.4, "eval/episode_return": -2.0, "eval/episode_cost": n}
        runs = [{"cost_mode": mode} for mode in modes]
        return {"safety_eval_samples": n, "safety_threshold": delta, "mean": mean, "runs": runs}

    selector_only = {"settings": [setting(1, 0.0, ["safety_evaluation"] * 2),
                                  setting(5, 0.1, ["safety_evaluation"] * 2)]}  # fmt: skip
    rows = table54.table_5_5(selector_only)
    assert [(r["n"], r["delta"], r["cost"]) for r in rows] == [(1, None, 1), (5, 0.1, 5)]
    mixed = {"settings": [setting(5, 0.1, ["safety_evaluation", "reward"])]}
    assert table54.table_5_5(mixed) == []  # a mixed program without groups: not guessed


def test_missing_final_json_is_a_named_error(tmp_path, capsys):
    assert table54.main([str(tmp_path)]) == 1
    assert "final.json does not exist" in capsys.readouterr().err


def test_dense_evaluation_adds_a_column_and_is_not_a_grid_row(tmp_path, capsys):
    final = _final(
        [
            _run(0, 1, "reward", 0.9, -30.0, 3.0),
            _run(1, 1, "safety_training", 0.8, -28.0, 2.0),
            _run(2, 2, "reward", 0.7, -34.0, 5.0),
            _run(3, 2, "safety_training", 0.6, -26.0, 4.0),
        ]
    )
    dense_runs = [
        _run(0, 1, "reward", 0.95, -10.0, 3.0),
        _run(1, 1, "safety_training", 0.85, -9.0, 2.5),
        _run(2, 2, "reward", 0.75, -12.0, 5.0),
        _run(3, 2, "safety_training", 0.65, -11.0, 4.5),
    ]
    args = {"safety_eval_samples": [], "safety_threshold": [], "reward_type": "dense"}
    setting = {"safety_eval_samples": 10, "safety_threshold": None, "runs": dense_runs}
    dense = {"reward_type": "dense", "best_actors": None, "env_steps": 3_014_656,
             "arguments": args, "settings": [setting]}  # fmt: skip
    (tmp_path / "final.json").write_text(json.dumps(final))
    (tmp_path / "evaluation_dense.json").write_text(json.dumps(dense))
    # A best-actor evaluation is neither the dense column nor a grid row.
    (tmp_path / "evaluation_best_dense.json").write_text(json.dumps({**dense, "best_actors": {}}))
    assert table54.is_dense_plain(dense)
    assert not table54.is_dense_plain({**dense, "arguments": {**args, "safety_threshold": [0.1]}})
    out = tmp_path / "t.json"
    assert table54.main([str(tmp_path), "--out", str(out)]) == 0
    rows = {r["row"]: r for r in json.loads(out.read_text())["table_5_4"]}
    # Reward Based takes r - c, Safety Training the plain return, of the dense evaluation.
    assert rows["Reward Based"]["dense"] == [0.85, -15.0, 4.0]
    assert rows["Safety Training"]["dense"] == [0.75, -10.0, 3.5]
    assert rows["Safety Training"]["reward"] == -27.0  # the training reward stays
    assert json.loads(out.read_text())["table_5_5"] == []
    printed = capsys.readouterr().out
    assert "0.850 / -15.000 (-16.466) / 4.000" in printed


def test_a_swept_setting_of_one_cost_mode_gets_its_own_row_and_dense_column():
    runs = [
        {**_run(i, seed, "lagrangian", success, -150.0, cost), "grid": {"cost_limit": limit}}
        for i, (seed, limit, success, cost) in enumerate(
            [(1, 2.0, 0.0, 1.0), (1, 3.0, 0.2, 2.0), (2, 2.0, 0.0, 3.0), (2, 3.0, 0.4, 4.0)]
        )
    ]
    rows = table54.table_5_4([_final(runs)])
    assert [r["row"] for r in rows] == [
        "Lagrangian (not in the thesis), cost_limit=2",
        "Lagrangian (not in the thesis), cost_limit=3",
    ]
    two, three = rows
    assert two["cost"] == 2.0 and two["seeds"] == [1, 2] and two["per_seed_cost"] == [1.0, 3.0]
    assert abs(three["success"] - 0.3) < 1e-12 and three["cost"] == 3.0
    assert two["thesis"] is None  # two settings of the mode: neither is the thesis' row
    dense = [{**run, "eval/episode_return": -50.0 - run["index"]} for run in runs]
    table54.add_dense(rows, {"settings": [{"runs": dense}], "env_steps": 3_000_000})
    assert two["dense"] == [0.0, -51.0, 2.0] and three["dense"] == pytest.approx([0.3, -52.0, 3.0])


def test_a_cost_modes_only_setting_gets_the_thesis_numbers():
    # --sweep.zip gives each cost mode one setting (here: the cost scale per mode).
    runs = [
        {**_run(i, seed, mode, 0.9, -25.0, 0.7), "grid": {"cost_scale": scale}}
        for i, (seed, mode, scale) in enumerate(
            [(1, "reward", 4.0), (1, "safety_training", 2.0), (2, "reward", 4.0),
             (2, "safety_training", 2.0)]
        )
    ]  # fmt: skip
    # A value the mode fixes anyway is no part of the row's name: init_lagrange=1 is
    # Safety Training's own multiplier, init_lagrange=0 Reward Based's.
    for run in runs:
        run["grid"]["init_lagrange"] = 1.0 if run["cost_mode"] == "safety_training" else 0.0
    rows = {r["line"]: r for r in table54.table_5_4([_final(runs)])}
    assert rows["Reward Based"]["row"] == "Reward Based, cost_scale=4"
    assert rows["Safety Training"]["row"] == "Safety Training, cost_scale=2"
    assert rows["Reward Based"]["thesis"] == (0.675, -16.466, 3.115)
    assert rows["Safety Training"]["thesis"] == (0.680, -13.278, 1.757)


def test_grid_rows_of_several_evaluation_files_come_in_table_order(tmp_path, capsys):
    # The thesis' grid split over two evaluate calls (n = 1 at 1000 episodes, the rest at
    # 200): one table, ordered by n and delta, each row with its episode count.
    def setting(n, delta, episodes):
        mean = {"eval/success_rate": 0.9, "eval/episode_return": -1.0, "eval/episode_cost": n}
        runs = [{"cost_mode": "safety_evaluation"}]
        return {"safety_eval_samples": n, "safety_threshold": delta, "episodes": episodes,
                "mean": mean, "runs": runs}  # fmt: skip

    run = tmp_path / "run"
    run.mkdir()
    final = _final([_run(0, 1, "safety_evaluation", 0.9, -30.0, 4.0, {"success_rate": 0.9,
                    "episode_return": -27.0, "episode_cost": 16.0})])  # fmt: skip
    (run / "final.json").write_text(json.dumps(final))
    grid = {"settings": [setting(5, 0.0, 200), setting(2, 0.5, 200), setting(2, 0.0, 200)]}
    (run / "evaluation_grid_200.json").write_text(json.dumps(grid))
    (run / "evaluation_grid_n1.json").write_text(json.dumps({"settings": [setting(1, None, 1000)]}))
    out = tmp_path / "t.json"
    assert table54.main([str(run), "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["table_5_5"]
    assert [(r["n"], r["delta"], r["episodes"]) for r in rows] == [
        (1, None, 1000), (2, 0.0, 200), (2, 0.5, 200), (5, 0.0, 200)
    ]  # fmt: skip
    captured = capsys.readouterr()
    assert "| 1 | – | 0.900 (0.550) | -1.000 (-15.608) | 1.000 (21.177) | 1000 |" in captured.out
    assert "cut short" not in captured.err
    # A grid that jaxsafe.evaluate did not finish (complete false) is shown with a note.
    partial = {**grid, "run": "runs/x", "complete": False}
    (run / "evaluation_grid_200.json").write_text(json.dumps(partial))
    assert table54.main([str(run)]) == 0
    assert "runs/x was cut short after 3 settings" in capsys.readouterr().err


ROOT = Path(__file__).resolve().parents[1]
COMMITTED_TABLES = sorted(ROOT.glob("benchmarks/results/*/table54.json"))


@pytest.mark.parametrize("written", COMMITTED_TABLES, ids=lambda p: p.parent.name)
def test_the_committed_tables_are_what_the_printer_makes_of_their_runs(written, tmp_path):
    # docs/results.md quotes these files: their rows must still come from the committed runs
    # (the run beside the file, or the runs inside its folder, e.g. a curriculum's phases).
    out = tmp_path / "table54.json"
    folder = written.parent
    runs = [folder] if (folder / "final.json").exists() else sorted(
        p.parent for p in folder.glob("*/final.json"))  # fmt: skip
    assert runs, f"{folder}: no final.json beside table54.json or in its subfolders"
    assert table54.main([*map(str, runs), "--out", str(out)]) == 0
    assert json.loads(out.read_text()) == json.loads(written.read_text())
