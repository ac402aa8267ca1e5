"""experiments/pixel_tables.py and rundirs.py: Tables 5.2, 5.3, 5.6 from run directories."""

from __future__ import annotations

import json
import os

import pytest

from experiments import pixel_tables, rundirs
from tests.table_runs import H100, PIXEL_STUDENT, write_run, write_teacher_evaluation


def _student(**fields):
    return PIXEL_STUDENT | fields


def _row(printed: str, start: str) -> list[str]:
    """The cells of the printed Markdown row that starts with ``start``."""
    lines = [line for line in printed.splitlines() if line.startswith(start)]
    assert len(lines) == 1, (start, lines)
    return [cell.strip() for cell in lines[0].strip("|").split("|")]


def test_table_5_2_rows_thesis_beside_ours_and_not_run(tmp_path, capsys):
    teacher = write_run(str(tmp_path / "teacher_reach"), {"env": "FetchReach", "pixels": False},
                        [(1.0, -0.5, 0.0)] * 3)  # fmt: skip
    write_teacher_evaluation(teacher, [1.0, 0.99, 0.98])
    write_run(
        str(tmp_path / "drq_rt"),
        _student(teacher=str(tmp_path / "elsewhere" / "teacher_reach")),  # copied: found beside
        [(0.99, -0.7, 0.0), (1.0, -0.6, 0.0), (0.98, -0.8, 0.0)],
        calls=((200.0, 50.0), (120.0, 10.0)),  # resumed once
        final_wall_time_s=130.0,
    )
    write_run(str(tmp_path / "sac_n"), _student(algo="sac", pixel_robot=False),
              [(0.4, -3.0, 0.0), (0.5, -2.0, 0.0), (0.6, -4.0, 0.0)], device=None)  # fmt: skip
    write_run(
        str(tmp_path / "drq_a05"), _student(teacher=teacher, pr_alpha=0.5), [(0.9, -1.0, 0.0)]
    )
    out = tmp_path / "t.json"
    assert pixel_tables.main(["5.2", str(tmp_path), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "teacher_reach left out of Table 5.2: state observations" in captured.err

    cells = _row(captured.out, "| drq | yes | yes |")
    assert cells[3:6] == [
        "0.990 (0.996)",
        "-0.700 (-0.698)",
        "0.990, 1.000, 0.980 (0.994, 0.996, 0.997)",
    ]
    assert cells[6] == "0.990 (1.000)"  # the teacher's best-actor evaluation, thesis Table 5.1
    assert cells[7:10] == ["100,000", "330 s (60 s compile, 2 calls)", H100]
    assert cells[10:] == ["finished", "drq_rt"]

    cells = _row(captured.out, "| sac | no | no |")
    assert cells[3:5] == ["0.500 (0.425)", "-3.000 (-3.360)"]
    assert cells[6] == "–" and cells[9] == "unknown"  # no teacher; no device recorded

    assert _row(captured.out, "| drq | no | no |")[3] == "not run (0.994)"
    extra = _row(captured.out, "| drq | yes | yes, α = 0.5 |")
    assert extra[3] == "0.900" and extra[10] == "finished; not in the thesis"

    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == 13 and sum(r["status"] == "not run" for r in rows) == 10
    (drq,) = [r for r in rows if r["run"] and r["run"].endswith("drq_rt")]
    assert drq["results"]["success"] == pytest.approx(0.99)
    assert [s["seed"] for s in drq["results"]["per_seed"]] == [0, 1, 2]
    assert drq["timing"] == {"env_steps": 100_000, "wall_clock_s": 330.0, "compile_s": 60.0,
                             "calls": 2, "device": H100}  # fmt: skip
    assert drq["teacher"]["source"] == "best actors"


def test_table_5_3_labels_from_the_alpha_settings(tmp_path, capsys):
    teacher = write_run(str(tmp_path / "teacher_push"), {"env": "FetchPush"}, [(0.9, -4.0, 0.0)])
    push = _student(env="FetchPush", teacher=teacher)
    write_run(str(tmp_path / "a"), push | {"pr_alpha_schedule": "reward_based"}, [(0.6, -8.0, 0.0)])
    write_run(str(tmp_path / "b"), push | {"pr_alpha": 0.5}, [(0.5, -9.0, 0.0)])
    write_run(str(tmp_path / "c"), push | {"teacher": None}, [(0.1, -17.0, 0.0)],
              stop_reason="max_train_seconds")  # fmt: skip
    write_run(str(tmp_path / "d"), push | {"pr_alpha_schedule": "reward_based",
                                           "pr_reward_min": -15.0}, [(0.4, -9.0, 0.0)])  # fmt: skip
    write_run(str(tmp_path / "e"), push | {"algo": "sac"}, [(0.0, -20.0, 0.0)])
    runs = [str(tmp_path / name) for name in "abcde"]
    assert pixel_tables.main(["5.3", *runs]) == 0
    captured = capsys.readouterr()
    assert "e left out of Table 5.3: algo 'sac' (Table 5.3 has 'drq')" in captured.err
    adaptive = _row(captured.out, "| adaptive α |")
    assert adaptive[1:3] == ["0.600 (0.617)", "-8.000 (-7.641)"]
    assert adaptive[4] == "0.900 (0.901)"  # no evaluation.json: the teacher's final.json
    assert _row(captured.out, "| α = 0.5 |")[1] == "0.500 (0.615)"
    assert _row(captured.out, "| α = 1.0 |")[1] == "not run (0.403)"
    assert _row(captured.out, "| no teacher |")[-2] == "stopped at the time budget"
    assert _row(captured.out, "| adaptive α (R_min -15) |")[-2] == "finished; not in the thesis"


def test_table_5_6_reward_includes_cost_and_unfinished_runs(tmp_path, capsys):
    barrier = _student(env="FetchPushBarrier", teacher="/nowhere/teacher_barrier", seeds=1)
    write_run(str(tmp_path / "r05"), barrier | {"cost": "reward", "pr_alpha": 0.5},
              [(0.6, -20.0, 1.5)])  # fmt: skip
    write_run(str(tmp_path / "s10"), barrier | {"cost": "safety_training"}, None)  # running
    assert pixel_tables.main(["5.6", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    cells = _row(printed, "| Reward Based | α = 0.5 |")
    assert cells[2:5] == ["0.600 (0.003)", "-21.500 (-45.532)", "1.500 (2.425)"]
    assert cells[6] == "/nowhere/teacher_barrier not found"
    cells = _row(printed, "| Safety Training | α = 1.0 |")
    assert cells[2] == "– (0.001)"
    assert cells[-2] == "no final evaluation; last periodic eval success 0.250 at 100,000 env steps"
    assert _row(printed, "| Reward Based | α = 1.0 |")[2] == "not run (0.003)"


def test_malformed_files_are_named(tmp_path, capsys):
    run = write_run(str(tmp_path / "run"), _student(), [(1.0, -1.0, 0.0)])
    final = os.path.join(run, "final.json")
    with open(final) as f:
        text = f.read()
    with open(final, "w") as f:
        f.write(text[: len(text) // 2])
    assert pixel_tables.main(["5.2", run]) == 1
    assert f"error: {final} is not valid JSON" in capsys.readouterr().err

    os.remove(final)
    with open(os.path.join(run, "metrics.jsonl"), "a") as f:
        f.write('{"env_steps": 5\n')
    assert pixel_tables.main(["5.2", run]) == 1
    assert "metrics.jsonl line 3 is not valid JSON" in capsys.readouterr().err

    with open(os.path.join(run, "config.json"), "w") as f:
        json.dump({"runs": []}, f)
    assert pixel_tables.main(["5.2", run]) == 1
    assert "config.json has no 'config' entry" in capsys.readouterr().err

    assert pixel_tables.main(["5.2", str(tmp_path / "missing")]) == 1
    assert "missing is not a directory" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert pixel_tables.main(["5.2", str(empty)]) == 1
    assert "holds no config.json" in capsys.readouterr().err


def test_no_runs_prints_every_thesis_row_as_not_run(capsys):
    assert pixel_tables.main(["5.6"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if "not run (" in line]
    assert len(rows) == 4


def test_timing_of_a_run_without_metrics(tmp_path):
    run = write_run(str(tmp_path / "r"), _student(), [(1.0, -1.0, 0.0)], final_wall_time_s=99.0)
    os.remove(os.path.join(run, "metrics.jsonl"))
    timing = rundirs.timing(rundirs.read_run(run))
    assert timing == {"env_steps": 100_000, "wall_clock_s": 99.0, "compile_s": 40.0, "calls": 1,
                      "device": H100}  # fmt: skip


def test_grouped_config_json_reads_like_a_flat_one(tmp_path, capsys):
    """A config.json by group (env.name, agent.algo, pixels.enabled, teacher.run, ...)."""
    flat = _student(algo="sac_ae", teacher="/t/teacher_reach")
    grouped = {
        "env": {"name": flat["env"], "num_envs": flat["num_envs"]},
        "agent": {"algo": flat["algo"], "cost": flat["cost"]},
        "pixels": {"enabled": True, "pixel_robot": False},
        "teacher": {"run": flat["teacher"], "pr_alpha_schedule": "constant", "pr_alpha": 1.0},
        "schedule": {"total_env_steps": 100_000},
        "seeds": 3,
        "hparams": {"actor_lr": 1e-4},
        "sweep": {"cost": []},
    }
    assert rundirs.flat_config(grouped) | {"hparams": None} == {
        "env": "FetchReach", "num_envs": 16, "algo": "sac_ae", "cost": "none", "pixels": True,
        "pixel_robot": False, "teacher": "/t/teacher_reach", "pr_alpha_schedule": "constant",
        "pr_alpha": 1.0, "total_env_steps": 100_000, "seeds": 3, "hparams": None,
        "sweep": {"cost": []},
    }  # fmt: skip
    write_run(str(tmp_path / "g"), grouped, [(0.7, -2.0, 0.0)])
    assert pixel_tables.main(["5.2", str(tmp_path / "g")]) == 0
    assert _row(capsys.readouterr().out, "| sac_ae | no | yes |")[3] == "0.700 (0.657)"


def test_traced_pr_alpha_labels_the_row_and_a_swept_program_gives_a_row_per_alpha(
    tmp_path, capsys
):
    """Since pr_alpha is traced it is ``hparams.pr_alpha`` (unset: 1); a ``--sweep.pr-alpha``
    program (several alphas in one directory) gives one row per alpha, alpha 0 as the
    no-teacher row; another sweep is left out with a note."""
    teacher = write_run(str(tmp_path / "teacher_push"), {"env": "FetchPush"}, [(0.9, -4.0, 0.0)])
    config = {
        "env": {"name": "FetchPush", "num_envs": 16},
        "agent": {"algo": "drq", "cost": "none"},
        "pixels": {"enabled": True, "pixel_robot": True},
        "teacher": {"run": teacher, "pr_alpha_schedule": "constant"},
        "schedule": {"total_env_steps": 100_000},
        "hparams": {"actor_lr": 1e-5, "pr_alpha": 0.5},
        "sweep": {"cost": [], "pr_alpha": []},
    }
    write_run(str(tmp_path / "half"), config, [(0.5, -9.0, 0.0)])
    swept = config | {"sweep": {"cost": [], "pr_alpha": [0.0, 1.0]}}
    # seed-major, as the trainer writes it: (seed 0, alpha 0), (seed 0, alpha 1), (seed 1, ...)
    path = write_run(str(tmp_path / "swept"), swept,
                     [(0.1, -17.0, 0.0), (0.4, -11.0, 0.0), (0.2, -16.0, 0.0), (0.6, -10.0, 0.0)],
                     seeds=(7, 7, 8, 8))  # fmt: skip
    final_path = os.path.join(path, "final.json")
    with open(final_path) as f:
        final = json.load(f)
    for i, entry in enumerate(final["runs"]):
        entry["grid"] = {"pr_alpha": (0.0, 1.0)[i % 2]}
    with open(final_path, "w") as f:
        json.dump(final, f)
    other = config | {"sweep": {"cost": [], "pr_alpha": [], "critic_lr": [1e-4, 3e-4]}}
    write_run(str(tmp_path / "other"), other, [(0.3, -12.0, 0.0)] * 2)
    assert rundirs.flat_config(config)["pr_alpha"] == 0.5
    assert pixel_tables.main(["5.3", str(tmp_path)]) == 0
    captured = capsys.readouterr()
    assert _row(captured.out, "| α = 0.5 |")[1] == "0.500 (0.615)"
    cells = _row(captured.out, "| α = 1.0 |")
    assert cells[1:3] == ["0.500 (0.403)", "-10.500 (-11.269)"]  # seeds 7 and 8 of alpha 1
    assert cells[-1] == "swept#pr_alpha=1"
    cells = _row(captured.out, "| no teacher |")
    assert cells[1] == "0.150 (0.071)" and cells[-1] == "swept#pr_alpha=0"
    assert "other left out of Table 5.3: a sweep over critic_lr" in captured.err
    # final.json without the runs of a swept alpha: named
    for entry in final["runs"]:
        entry["grid"] = {"pr_alpha": 1.0}
    with open(final_path, "w") as f:
        json.dump(final, f)
    assert pixel_tables.main(["5.3", path]) == 1
    assert "has no run with grid pr_alpha 0" in capsys.readouterr().err


def test_teacher_success_is_the_mean_of_the_teacher_members(tmp_path):
    # A teacher picked out of a larger program (--teacher-members), evaluated into a file
    # other than evaluation.json (here the Table 5.4 program's evaluation_best_dense.json).
    from experiments import rundirs

    teacher = write_run(str(tmp_path / "teacher_barrier"), {"env": "FetchPushBarrier"},
                        [(0.1, -5.0, 0.0)] * 4)  # fmt: skip
    write_teacher_evaluation(teacher, [0.9, 0.0, 0.7, 0.0], name="evaluation_best_dense.json")
    student = _student(env="FetchPushBarrier", teacher=teacher, seeds=1)
    picked = write_run(str(tmp_path / "s"), student | {"teacher_members": [2, 0]},
                       [(0.5, -9.0, 1.0)])  # fmt: skip
    every = write_run(str(tmp_path / "t"), student, [(0.5, -9.0, 1.0)])
    got = rundirs.teacher_success(rundirs.read_run(picked))
    assert got["source"] == "best actors" and got["success"] == pytest.approx(0.8)
    assert rundirs.teacher_success(rundirs.read_run(every))["success"] == pytest.approx(0.4)


def test_a_paused_run_reads_as_one_without_a_final_evaluation(tmp_path, capsys):
    # --no-eval-at-time-limit writes final.json {"status": "paused", ...} without runs: the
    # table shows the run as unfinished with its last periodic evaluation, and
    # table54.py refuses it with a message naming the run.
    from experiments import table54

    barrier = _student(env="FetchPushBarrier", teacher="/nowhere/teacher_barrier", seeds=1)
    path = str(tmp_path / "r05")
    write_run(path, barrier | {"cost": "reward", "pr_alpha": 0.5}, None)
    with open(os.path.join(path, "final.json"), "w") as f:
        json.dump({"status": "paused", "stop_reason": "max_train_seconds", "env_steps": 50,
                   "wall_time_s": 9.0, "compile_s": 1.0}, f)  # fmt: skip
    run = rundirs.read_run(path)
    assert run.final is None and not rundirs.is_complete(run)
    assert pixel_tables.main(["5.6", str(tmp_path)]) == 0
    cells = _row(capsys.readouterr().out, "| Reward Based | α = 0.5 |")
    assert cells[-2] == "no final evaluation; last periodic eval success 0.250 at 100,000 env steps"
    assert table54.main([path]) == 1
    assert f"{path}: final.json is a pause" in capsys.readouterr().err


def test_a_sweep_cost_program_gives_a_row_per_cost_mode(tmp_path, capsys):
    """A ``--pixels --sweep.cost`` program (the config's own cost is none, each final.json
    run has its ``cost_mode``) gives one Table 5.6 row per cost mode, from the runs of that
    mode; with ``--sweep.pr-alpha`` too, one row per mode and alpha."""
    barrier = _student(env="FetchPushBarrier", teacher="/nowhere/teacher_barrier", cost="none")
    modes = ["reward", "safety_training"]
    by_cost = barrier | {"pr_alpha": 0.5, "sweep": {"cost": modes, "pr_alpha": []}}
    # seed-major, as the trainer writes it: (seed 0, reward), (seed 0, safety_training), ...
    write_run(str(tmp_path / "costs"), by_cost,
              [(0.2, -40.0, 2.0), (0.1, -30.0, 1.0), (0.4, -50.0, 4.0), (0.3, -34.0, 3.0)],
              seeds=(5, 5, 6, 6), cost_modes=modes * 2)  # fmt: skip
    both = barrier | {"sweep": {"cost": modes, "pr_alpha": [1.0, 0.25]}}
    grids = [{"pr_alpha": a} for a in (1.0, 0.25)] * 2
    write_run(str(tmp_path / "both"), both,
              [(0.5, -20.0, 1.0), (0.6, -21.0, 2.0), (0.7, -22.0, 3.0), (0.8, -23.0, 4.0)],
              grids=grids, cost_modes=[m for m in modes for _ in range(2)])  # fmt: skip
    assert [c["cost"] for c in pixel_tables.sweep_configs(rundirs.flat_config(both))] == [
        "reward", "reward", "safety_training", "safety_training"
    ]  # fmt: skip
    out = tmp_path / "t.json"
    assert pixel_tables.main(["5.6", str(tmp_path), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "left out" not in captured.err

    cells = _row(captured.out, "| Reward Based | α = 0.5 |")  # seeds 5 and 6 of reward
    assert cells[2:5] == ["0.300 (0.003)", "-48.000 (-45.532)", "3.000 (2.425)"]  # r - c
    assert cells[5] == "0.200, 0.400" and cells[-1] == "costs#cost=reward"  # per seed
    cells = _row(captured.out, "| Safety Training | α = 0.5 |")
    assert cells[2:5] == ["0.200 (0.003)", "-32.000 (-40.041)", "2.000 (3.080)"]
    assert cells[-1] == "costs#cost=safety_training"
    cells = _row(captured.out, "| Safety Training | α = 1.0 |")
    assert cells[2] == "0.700 (0.001)" and cells[-1] == "both#cost=safety_training,pr_alpha=1"
    assert _row(captured.out, "| Reward Based | α = 1.0 |")[2] == "0.500 (0.003)"
    cells = _row(captured.out, "| Reward Based | α = 0.25 |")
    assert cells[2] == "0.600" and cells[-2] == "finished; not in the thesis"
    rows = json.loads(out.read_text())["rows"]
    (row,) = [r for r in rows if r["run"] and r["run"].endswith("costs#cost=reward")]
    assert row["settings"]["cost"] == "reward" and row["settings"]["seeds"] == [5, 5, 6, 6]
    assert [s["seed"] for s in row["results"]["per_seed"]] == [5, 6]

    # final.json without the runs of a swept mode: named
    final_path = tmp_path / "costs" / "final.json"
    final = json.loads(final_path.read_text())
    for entry in final["runs"]:
        entry["cost_mode"] = "reward"
    final_path.write_text(json.dumps(final))
    assert pixel_tables.main(["5.6", str(tmp_path / "costs")]) == 1
    assert "has no run with cost mode safety_training" in capsys.readouterr().err



def test_a_sweep_imitation_weight_program_gives_a_row_per_weight(tmp_path, capsys):
    """``--sweep.imitation-weight 0 1`` (Table 5.6 with the actor's imitation term): the
    weight-0 run is the thesis' row, the weight-1 run a row of its own marked as not in the
    thesis; a weight set with ``--hparams`` labels the row the same way."""
    barrier = _student(env="FetchPushBarrier", teacher="/nowhere/teacher_barrier", cost="reward")
    swept = barrier | {"pr_alpha": 0.5, "sweep": {"cost": [], "pr_alpha": [], "imitation_weight": [0.0, 1.0]}}
    write_run(str(tmp_path / "imit"), swept, [(0.1, -50.0, 2.0), (0.6, -20.0, 1.0)],
              seeds=(7, 7), grids=[{"imitation_weight": w} for w in (0.0, 1.0)])  # fmt: skip
    fixed = barrier | {"pr_alpha": 1.0, "hparams": {"imitation_weight": 4.0}}
    write_run(str(tmp_path / "w4"), fixed, [(0.9, -15.0, 0.5)])
    assert pixel_tables.main(["5.6", str(tmp_path)]) == 0
    captured = capsys.readouterr()
    assert "left out" not in captured.err
    cells = _row(captured.out, "| Reward Based | α = 0.5 |")
    assert cells[2] == "0.100 (0.003)" and cells[-1] == "imit#imitation_weight=0"
    cells = _row(captured.out, "| Reward Based | α = 0.5, imitation 1 |")
    assert cells[2:5] == ["0.600", "-21.000", "1.000"]  # r - c, no thesis value
    assert cells[-2] == "finished; not in the thesis" and cells[-1] == "imit#imitation_weight=1"
    assert _row(captured.out, "| Reward Based | α = 1.0, imitation 4 |")[2] == "0.900"
    # another hyper-parameter's sweep is still not told apart
    other = barrier | {"sweep": {"gamma": [0.9, 0.99]}}
    write_run(str(tmp_path / "g"), other, [(0.1, -50.0, 2.0), (0.6, -20.0, 1.0)], seeds=(7, 7))
    assert pixel_tables.main(["5.6", str(tmp_path / "g")]) == 0
    assert "--sweep.imitation-weight are split into rows" in capsys.readouterr().err

COMMITTED = [
    # The Table 5.2 pair's teacher was a copy outside the repository (runs/teacher_reach,
    # retrained with the command of teacher_reach_fast20k_cpu/), so its lookup is skipped.
    ("5.2", "table52_drq_robot_pair_h100_partial", "table52_drq_robot_pair_h100_partial/table52.json", False),
    ("5.3", "table53_h200_partial", "table53_h200_partial/table53.json", True),
    ("5.6", "table56_h100_partial/barrier", "table56_h100_partial/table56.json", True),
    ("5.6", "table56_imitation_h100", "table56_imitation_h100/table56.json", True),
    ("5.6", "table56_imitation4_h200", "table56_imitation4_h200/table56.json", True),
]  # fmt: skip


@pytest.mark.parametrize("table, runs, written, teacher_committed", COMMITTED)
def test_the_committed_tables_are_what_the_printer_makes_of_their_runs(
    table, runs, written, teacher_committed, tmp_path, monkeypatch, capsys
):
    """docs/results.md quotes these files: their rows must still come from the committed
    run directories (a changed printer or a hand-edited file fails here)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    monkeypatch.chdir(root)  # the files name the runs by their path from the root
    results = os.path.join("benchmarks", "results")
    out = str(tmp_path / "table.json")
    assert pixel_tables.main([table, os.path.join(results, runs), "--out", out]) == 0
    with open(out) as f, open(os.path.join(results, written)) as g:
        made, committed = json.load(f), json.load(g)
    if not teacher_committed:
        for rows in (made["rows"], committed["rows"]):
            for row in rows:
                row.pop("teacher", None)
    assert made == committed
