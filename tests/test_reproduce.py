"""experiments/reproduce.py: each table's commands, the budget split, skip/resume, the run."""

from __future__ import annotations

import json
import os
import shlex

import pytest

from experiments import pixel_tables, reproduce, rundirs
from jaxsafe import train
from jaxsafe.config import to_dict
from tests.table_runs import write_run, write_teacher_evaluation

# table -> (training programs, evaluate steps) of both protocols
COUNTS = {"5.1": (3, 3), "5.2": (13, 1), "5.3": (5, 1), "5.4": (1, 1), "5.5": (1, 1), "5.6": (5, 1)}
# the fast protocol trains several constant-alpha rows as one program (--sweep.pr-alpha):
# 5.2 pairs each teacher row with its no-teacher row, 5.3 has the adaptive and the constant
# program, 5.6 one program of both cost modes x both alphas (--sweep.cost) and the same
# with the actor's imitation term; 5.4 is a curriculum of two programs, the second with
# twice the budget share
FAST_COUNTS = COUNTS | {"5.2": (7, 1), "5.3": (3, 1), "5.4": (2, 1), "5.5": (2, 1), "5.6": (3, 1)}
SHARES = {("fast", "5.4"): (1, 2), ("fast", "5.5"): (1, 2)}


def _dry_run(capsys, *args: str) -> tuple[int, list[list[str]], str]:
    rc = reproduce.main([*args, "--dry-run"])
    captured = capsys.readouterr()
    commands = [shlex.split(line) for line in captured.out.splitlines() if line[:1] not in "#"]
    return rc, commands, captured.err


def _option(argv: list[str], name: str) -> str:
    return argv[argv.index(name) + 1]


@pytest.mark.parametrize("protocol", reproduce.PROTOCOLS)
@pytest.mark.parametrize("table", reproduce.TABLES)
def test_dry_run_lists_the_tables_commands_and_splits_the_budget(tmp_path, capsys, protocol, table):
    out = str(tmp_path / "runs")
    rc, commands, _ = _dry_run(capsys, table, "--budget-seconds", "1300", "--out", out,
                               "--protocol", protocol)  # fmt: skip
    assert rc == 0
    trains = [c for c in commands if c[:3] == ["python", "-m", "jaxsafe.train"]]
    evaluates = [c for c in commands if c[:3] == ["python", "-m", "jaxsafe.evaluate"]]
    assert (len(trains), len(evaluates)) == (FAST_COUNTS if protocol == "fast" else COUNTS)[table]
    assert len(commands) == len(trains) + len(evaluates) + 1  # and the printer
    shares = SHARES.get((protocol, table), (1,) * len(trains))
    for argv, share in zip(trains, shares, strict=True):
        assert float(_option(argv, "--max-train-seconds")) == round(1300 * share / sum(shares))
        assert os.path.dirname(_option(argv, "--out")) == out and "--resume" not in argv
    printer = commands[-1]
    assert printer[1].startswith("experiments") and printer[-2:] == [
        "--out",
        os.path.join(out, f"table{reproduce.ALIASES.get(table, table).replace('.', '')}.json"),
    ]
    assert not os.path.exists(out)  # a dry run writes nothing


def test_dry_run_commands_of_table_5_4_and_5_6(tmp_path, capsys):
    out = str(tmp_path)
    _, commands, _ = _dry_run(capsys, "5.4", "--budget-seconds", "600", "--out", out)
    assert [shlex.join(c) for c in commands] == [
        f"python -m jaxsafe.train --preset barrier_curriculum_r --out {out}/curriculum_r "
        "--max-train-seconds 200",
        f"python -m jaxsafe.train --preset barrier_curriculum_cost --init-agent {out}/curriculum_r "
        "--init-agent-runs 0 0 0 1 1 1 2 2 2 --sweep.zip --sweep.cost reward safety_training "
        "lagrangian --sweep.init-lagrange 0 1 1 --sweep.lagrange-lr 0 0 0.001 "
        "--sweep.lagrange-start 0 0 40000 --sweep.cost-limit 1 1 0.5 "
        f"--out {out}/table54 --max-train-seconds 400",
        f"python -m jaxsafe.evaluate {out}/curriculum_r --cost-modes safety_evaluation "
        "--safety-eval-samples 1 2 5 10 "
        "--safety-threshold 0.0 0.05 0.1 0.2 0.5 --reward-type dense",
        f"python experiments/table54.py {out}/curriculum_r {out}/table54 --out {out}/table54.json",
    ]
    _, commands, _ = _dry_run(capsys, "5.6", "--budget-seconds", "500", "--out", out,
                              "--protocol", "thesis")  # fmt: skip
    assert shlex.join(commands[0]) == (
        f"python -m jaxsafe.train --preset teacher_barrier --out {out}/teacher_barrier "
        "--max-train-seconds 100"
    )
    assert (
        shlex.join(commands[1]) == f"python -m jaxsafe.evaluate {out}/teacher_barrier --best-actors"
    )
    assert shlex.join(commands[-2]) == (
        f"python -m jaxsafe.train --preset barrier_pixels_student --teacher {out}/teacher_barrier "
        "--cost safety_training --pr-alpha-schedule constant --hparams.pr-alpha 1.0 "
        f"--out {out}/barrier_safety_training_alpha1.0 --max-train-seconds 100"
    )
    _, commands, _ = _dry_run(capsys, "5.6", "--budget-seconds", "300", "--out", out)
    assert shlex.join(commands[-3]).endswith(
        "--teacher-checkpoint best --sweep.cost reward safety_training --pr-alpha-schedule "
        f"constant --sweep.pr-alpha 0.5 1 --out {out}/barrier --max-train-seconds 100"
    )
    assert shlex.join(commands[-2]).endswith(
        "--sweep.pr-alpha 0.5 1 --hparams.imitation-weight 4 "
        f"--out {out}/barrier_imitation --max-train-seconds 100"
    )


def _parsed(argv: list[str]):
    assert argv[:3] == ["python", "-m", "jaxsafe.train"]
    return train.parse_args(argv[3:])


def _config(argv: list[str]) -> dict:
    """The config a training command gives, by flag name, as its config.json holds it."""
    return rundirs.flat_config(to_dict(_parsed(argv).config))


def _seeds(config: dict) -> list[int]:
    return config["seed_list"] or [config["seed"] + i for i in range(config["seeds"])]


@pytest.mark.parametrize("protocol", reproduce.PROTOCOLS)
def test_every_program_parses_into_its_table_row(tmp_path, protocol):
    """The trainer's CLI accepts every planned command, and each student lands in its own
    thesis row of the printer (every row once), with the teacher the plan trained."""
    out = str(tmp_path)
    for table in ("5.2", "5.3", "5.6"):
        rows = []
        for step in reproduce.PLANS[protocol][table]:
            if not isinstance(step, reproduce.Train):
                continue
            argv = reproduce.train_command(step, out, 60.0, resume=False)
            config = _config(argv)
            assert config["max_train_seconds"] == 60.0 and _parsed(argv).out == f"{out}/{step.out}"
            if step.out.startswith("teacher_"):
                assert config["save_best_actors"] and config["eval_seed"] == 582784
                assert not config["pixels"]
                continue
            spec = pixel_tables.TABLES[table]
            for part in pixel_tables.sweep_configs(config):  # a --sweep.pr-alpha pair: 2 rows
                assert spec.membership(part) is None, step.out
                rows.append(spec.key(part))
            if config["teacher"] is not None:
                assert config["teacher"] == os.path.join(out, step.needs[0])
                assert config["teacher_checkpoint"] == "best"
        thesis = pixel_tables.TABLES[table].thesis
        if protocol == "fast" and table == "5.6":  # and the same 4 rows with imitation
            thesis = {**thesis, **{(a, f"{b}, imitation 4"): None for a, b in thesis}}
        assert sorted(rows) == sorted(thesis), table
    modes = set()
    for step in reproduce.PLANS[protocol]["5.4"]:
        if not isinstance(step, reproduce.Train):
            continue
        config = _config(reproduce.train_command(step, out, 60.0, resume=False))
        assert config["env"] == "FetchPushBarrier" and _seeds(config) == [211755, 368011, 771143]
        modes |= set(config["sweep"]["cost"] or [config["cost"]])
        if config["init_agent"] is not None:  # the curriculum: each seed from its own agent
            assert config["init_agent"] == os.path.join(out, step.needs[0])
            assert config["init_agent_runs"] == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    assert {"reward", "safety_training", "safety_evaluation"} <= modes
    assert ("lagrangian" in modes) == (protocol == "fast")  # not in the thesis' table
    teachers = [s for s in reproduce.PLANS[protocol]["5.1"] if isinstance(s, reproduce.Train)]
    envs = [_config(reproduce.train_command(s, out, 1.0, False))["env"] for s in teachers]
    assert envs == ["FetchReach", "FetchPush", "FetchPushBarrier"]


def _finished_teacher(out: str, stop_reason: str = "total_env_steps") -> str:
    return write_run(os.path.join(out, "teacher_barrier"), {"env": "FetchPushBarrier"},
                     [(0.8, -14.0, 1.0)] * 3, stop_reason=stop_reason)  # fmt: skip


def test_finished_runs_are_skipped_and_unfinished_ones_need_resume(tmp_path, capsys):
    out = str(tmp_path)
    _finished_teacher(out)
    student = os.path.join(out, "barrier_reward_alpha0.5")
    write_run(student, {"env": "FetchPushBarrier", "pixels": True}, [(0.0, -50.0, 3.0)],
              stop_reason="max_train_seconds")  # fmt: skip
    thesis = ("--protocol", "thesis")
    rc, _, err = _dry_run(capsys, "5.6", "--budget-seconds", "1200", "--out", out, *thesis)
    assert rc == 1 and f"{student} holds an unfinished run; pass --resume" in err

    rc = reproduce.main(
        ["5.6", "--budget-seconds", "1200", "--out", out, "--resume", "--dry-run", *thesis]
    )
    printed = capsys.readouterr().out
    assert rc == 0 and printed.startswith("# finished: skipped\n# after teacher_barrier\n")
    commands = [shlex.split(line) for line in printed.splitlines() if line[:1] != "#"]
    trains = [c for c in commands if "jaxsafe.train" in c]
    assert len(trains) == 4  # the teacher is done: 1200 s over the 4 student programs
    assert all(_option(c, "--max-train-seconds") == "300" for c in trains)
    assert [c[-1] == "--resume" for c in trains] == [True, False, False, False]


def _fake_trainer(calls: list[list[str]], fail: tuple[str, ...] = ()):
    """Stands in for the subprocesses: writes the run directory a command would."""

    def execute(argv: list[str]) -> int:
        calls.append(argv)
        if argv[2] == "jaxsafe.evaluate":
            write_teacher_evaluation(argv[3], [0.7, 0.8, 0.9])
            return 0
        out, config = _parsed(argv).out, _config(argv)
        if os.path.basename(out) in fail:
            return 1
        seeds = _seeds(config)
        alphas = config["sweep"]["pr_alpha"] or [None]  # final.json: an agent per seed x grid
        costs = config["sweep"]["cost"] or [config["cost"]]
        grid = [(cost, alpha) for cost in costs for alpha in alphas]
        runs = [(seed, cost, alpha) for seed in seeds for cost, alpha in grid]
        write_run(out, config, [(0.5, -20.0, 2.0)] * len(runs),
                  seeds=tuple(seed for seed, _, _ in runs),
                  grids=[{} if a is None else {"pr_alpha": float(a)} for _, _, a in runs],
                  cost_modes=[cost for _, cost, _ in runs])  # fmt: skip
        if config["save_best_actors"]:
            os.makedirs(os.path.join(out, "best_actors"))
        return 0

    return execute


def test_run_executes_the_programs_then_prints_the_table(tmp_path, capsys, monkeypatch):
    out = str(tmp_path / "runs")
    calls: list[list[str]] = []
    monkeypatch.setattr(reproduce, "_execute", _fake_trainer(calls))
    assert reproduce.main(["5.6", "--budget-seconds", "500", "--out", out]) == 0
    printed = capsys.readouterr().out
    assert [os.path.basename(c[3] if "jaxsafe.evaluate" in c else _option(c, "--out"))
            for c in calls] == ["teacher_barrier", "teacher_barrier", "barrier",
                                "barrier_imitation"]  # fmt: skip
    row = [line for line in printed.splitlines() if line.startswith("| Reward Based | α = 1.0 |")]
    assert "| 0.500 (0.003) | -22.000 (-52.985) | 2.000 (6.809) |" in row[0]
    assert "| 0.800 (0.761) |" in row[0]  # the teacher's own success beside the thesis'
    assert "| teacher_barrier | finished | 100,000 | 305 s (40 s compile) |" in printed
    log = json.loads((tmp_path / "runs" / "reproduce.json").read_text())
    assert log["protocol"] == "fast" and [s["rc"] for s in log["calls"][0]["steps"]] == [0] * 4
    assert os.path.exists(os.path.join(out, "table56.json"))

    calls.clear()  # everything is done: a second call runs nothing
    assert reproduce.main(["5.6", "--budget-seconds", "500", "--out", out]) == 0
    assert calls == [] and "evaluation.json up to date: skipped" in capsys.readouterr().err
    final = os.path.join(out, "teacher_barrier", "final.json")
    later = os.path.getmtime(final) + 10
    os.utime(final, (later, later))  # the teacher changed: its evaluation runs again
    assert reproduce.main(["5.6", "--budget-seconds", "500", "--out", out]) == 0
    assert calls == [
        ["python", "-m", "jaxsafe.evaluate", f"{out}/teacher_barrier", "--best-actors"]
    ]
    capsys.readouterr()

    assert reproduce.main(["5.6", "--out", out, "--print-only"]) == 0  # no budget needed
    assert "| Reward Based | α = 0.5 | 0.500 (0.003) |" in capsys.readouterr().out
    assert len(calls) == 1

    rc = reproduce.main(["5.6", "--budget-seconds", "500", "--out", out, "--protocol", "thesis"])
    assert rc == 1
    assert f"holds runs of the 'fast' protocol ({out}/reproduce.json)" in capsys.readouterr().err


def test_the_table_5_4_curriculum_trains_its_phases_in_order_and_prints_both(
    tmp_path, capsys, monkeypatch
):
    out = str(tmp_path / "runs")
    calls: list[list[str]] = []
    monkeypatch.setattr(reproduce, "_execute", _fake_trainer(calls))
    assert reproduce.main(["5.4", "--budget-seconds", "900", "--out", out]) == 0
    trains, grid = calls[:2], calls[2]  # phase 1, phase 2 from its agents, then Table 5.5's grid
    assert [os.path.basename(_option(c, "--out")) for c in trains] == ["curriculum_r", "table54"]
    assert [_option(c, "--max-train-seconds") for c in trains] == ["300", "600"]
    assert _option(trains[1], "--init-agent") == f"{out}/curriculum_r"
    assert grid[2:4] == ["jaxsafe.evaluate", f"{out}/curriculum_r"] and len(calls) == 3
    printed = capsys.readouterr().out
    for row in ("| Reward Based |", "| Safety Training |", "| Lagrangian", "| Safety Evaluation activated |"):
        assert row in printed, row  # the second phase's modes and the first phase's
    assert "| curriculum_r | finished |" in printed and "| table54 | finished |" in printed


def test_a_failed_teacher_skips_its_students(tmp_path, capsys, monkeypatch):
    out = str(tmp_path)
    calls: list[list[str]] = []
    monkeypatch.setattr(reproduce, "_execute", _fake_trainer(calls, fail=("teacher_push",)))
    thesis = ["--budget-seconds", "500", "--out", out, "--protocol", "thesis"]
    assert reproduce.main(["5.3", *thesis]) == 1
    captured = capsys.readouterr()
    ran = [os.path.basename(_option(c, "--out")) for c in calls]
    assert ran == ["teacher_push", "push_noteacher"]  # the 3 teacher rows and the evaluation wait
    assert captured.err.count(f"{out}/teacher_push has no final.json") == 4
    assert "| no teacher | 0.500 (0.071) |" in captured.out
    assert "| α = 0.5 | not run (0.615) |" in captured.out
    assert "| push_alpha0.5 | not run | – | – | – |" in captured.out

    fast = str(tmp_path / "fast")  # there the no-teacher row is alpha 0 of a teacher program
    calls.clear()
    assert reproduce.main(["5.3", "--budget-seconds", "500", "--out", fast]) == 1
    assert [os.path.basename(_option(c, "--out")) for c in calls] == ["teacher_push"]
    assert capsys.readouterr().err.count(f"{fast}/teacher_push has no final.json") == 3


def test_only_and_argument_errors(tmp_path, capsys):
    out = str(tmp_path)
    rc, commands, _ = _dry_run(capsys, "5.2", "--budget-seconds", "900", "--out", out,
                               "--only", "reach_drq_robot", "reach_sac_robot")  # fmt: skip
    assert rc == 0 and [_option(c, "--max-train-seconds") for c in commands[:-1]] == ["450"] * 2
    rc, _, err = _dry_run(capsys, "5.2", "--budget-seconds", "900", "--out", out, "--only", "x")
    assert rc == 1 and "--only ['x']: not a program of this table" in err
    assert "reach_sac_ae_norobot" in err
    with pytest.raises(SystemExit):
        reproduce.main(["5.2", "--out", out])  # no budget
    assert "--budget-seconds must be > 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        reproduce.main(["5.7", "--budget-seconds", "9", "--out", out])


def test_a_teacher_without_best_actors_is_not_evaluated(tmp_path, capsys, monkeypatch):
    out = str(tmp_path)
    teacher = _finished_teacher(out)  # finished, but no best_actors/ (no periodic evaluation)
    calls: list[list[str]] = []
    monkeypatch.setattr(reproduce, "_execute", _fake_trainer(calls))
    rc = reproduce.main(
        ["5.1", "--budget-seconds", "60", "--out", out, "--only", "teacher_barrier"]
    )
    assert rc == 1 and calls == []
    err = capsys.readouterr().err
    assert f"{teacher} has no best_actors/ yet (no periodic evaluation ran)" in err


def test_train_flags_reach_every_training_command(tmp_path, capsys):
    rc, commands, _ = _dry_run(capsys, "5.3", "--budget-seconds", "500", "--out", str(tmp_path),
                               "--train-flags", "--devices 0 --no-progress")  # fmt: skip
    trains = [c for c in commands if "jaxsafe.train" in c]
    assert rc == 0 and len(trains) == 3
    for argv in trains:
        assert argv[argv.index("--devices") : argv.index("--devices") + 3] == [
            "--devices", "0", "--no-progress"
        ]  # fmt: skip
        assert train.parse_args(argv[3:]).devices == 0
