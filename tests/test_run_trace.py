"""experiments/run_trace.py: peaks, finals, values at steps and segment rates of a run."""

import json

from experiments import run_trace


def test_trace_of_a_hand_written_run(tmp_path):
    records = [
        {"env_steps": 10, "env_steps_per_s": 4.0, "per_run": {"m": [0.0, 1.0]}},
        {"env_steps": 20, "env_steps_per_s": 6.0, "per_run": {"m": [2.0, 0.5]}},
        {"env_steps": 30, "env_steps_per_s": 9.0, "per_run": {}},
        {"env_steps": 40, "env_steps_per_s": 1.0, "per_run": {"m": [1.0, 3.0]}},
    ]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    (tmp_path / "final.json").write_text(json.dumps({"runs": [{"name": "a"}, {"name": "b"}]}))
    out = tmp_path / "trace.json"
    argv = [str(tmp_path), "--metrics", "m", "--at", "15", "35", "5", "--above", "0.75",
            "--segments", "0", "20", "40", "--out", str(out)]  # fmt: skip
    assert run_trace.main(argv) == 0
    got = json.loads(out.read_text())
    assert got["runs"] == ["a", "b"]
    a, b = got["metrics"]["m"]["a"], got["metrics"]["m"]["b"]
    assert a == {"peak": [20, 2.0], "final": [40, 1.0],
                 "at": {"15": 0.0, "35": 2.0, "5": None}, "first_above": 20}  # fmt: skip
    assert b["peak"] == [40, 3.0] and b["at"]["35"] == 0.5 and b["first_above"] == 10
    assert [s["median_env_steps_per_s"] for s in got["segments"]] == [5.0, 5.0]


def test_a_one_run_program_traces_its_logged_means(tmp_path):
    records = [{"env_steps": 10, "m": 1.0}, {"env_steps": 20, "m": 3.0}, {"env_steps": 30}]
    assert run_trace.trace(records, "m", at=(25,)) == [
        {"peak": [20, 3.0], "final": [20, 3.0], "at": {"25": 3.0}}
    ]


def test_a_metric_no_record_holds_is_an_error(tmp_path, capsys):
    path = tmp_path / "metrics.jsonl"
    path.write_text(json.dumps({"env_steps": 1, "per_run": {}}) + "\n")
    assert run_trace.main([str(tmp_path), "--metrics", "nope"]) == 1
    assert f"{path}: no record holds per_run values of 'nope'" in capsys.readouterr().err
    path.write_text(json.dumps({"env_steps": 1, "m": 0.5}) + "\n")  # a one-run program
    assert run_trace.main([str(tmp_path), "--metrics", "nope"]) == 1
    assert f"{path}: no record holds 'nope'" in capsys.readouterr().err


def test_a_paused_run_takes_its_names_from_config_json(tmp_path):
    record = {"env_steps": 8, "per_run": {"m": [0.0, 1.0]}}
    (tmp_path / "metrics.jsonl").write_text(json.dumps(record) + "\n")
    (tmp_path / "final.json").write_text(json.dumps({"status": "paused"}))
    runs = [{"name": "seed1,cost=reward"}, {"name": "seed1,cost=lagrangian"}]
    (tmp_path / "config.json").write_text(json.dumps({"runs": runs}))
    assert run_trace.run_names(str(tmp_path), 2) == ["seed1,cost=reward", "seed1,cost=lagrangian"]
    assert run_trace.run_names(str(tmp_path), 3) == ["run0", "run1", "run2"]


def test_reach_gives_the_first_record_at_the_level_with_its_seconds():
    records = [
        {"env_steps": 10, "time/elapsed_s": 5.0, "m": 0.5},
        {"env_steps": 20, "time/elapsed_s": 9.0, "m": 0.89999998},  # float32 0.9: reaches
        {"env_steps": 30, "time/elapsed_s": 12.0, "m": 0.95},
    ]
    (row,) = run_trace.trace(records, "m", reach=0.9)
    assert row["first_reaching"] == [20, 9.0]
    assert run_trace.trace(records, "m", reach=0.99)[0]["first_reaching"] is None
