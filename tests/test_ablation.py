"""experiments/ablation.py: the variants' flags and the table read from run directories."""

from __future__ import annotations

import json
import os

import pytest

from experiments import ablation
from tests.table_runs import H100, write_run


def test_each_variant_removes_exactly_one_ingredient():
    table = ablation.variants()
    assert list(table) == ["full"] + [f"no_{name}" for name in ablation.INGREDIENTS]
    full = table["full"]
    assert full[:2] == ["--her", "future"] and "--obs-norm" in full
    for name, (on, off) in ablation.INGREDIENTS.items():
        flags = table[f"no_{name}"]
        assert len(flags) == len(full) - len(on) + len(off)
        joined, joined_off = " ".join(flags), " ".join(off)
        assert joined_off in joined and " ".join(on) not in joined
        for other, (other_on, _) in ablation.INGREDIENTS.items():
            if other != name:
                assert " ".join(other_on) in joined
    with pytest.raises(ValueError, match=r"unknown variant\(s\) \['no_magic'\]"):
        ablation.variants(["full", "no_magic"])


def test_command_resumes_an_existing_run(tmp_path):
    out = str(tmp_path / "full")
    argv = ablation.command("--preset push_fast", ["--her", "future"], out, 120.0, 0.9)
    assert argv[1:5] == ["-m", "jaxsafe.train", "--preset", "push_fast"]
    assert argv[-6:] == ["--target-success", "0.9", "--max-train-seconds", "120.0", "--out", out]
    write_run(out, {"env": "FetchPush", "cost": "none"}, [(0.9, -5.0, 0.0)])
    assert ablation.command("", [], out, 1.0, 0.9)[-1] == "--resume"


def test_table_reads_time_to_target_and_final_success(tmp_path, capsys):
    out = tmp_path / "abl"
    path = write_run(str(out / "full"), {"env": "FetchPush", "cost": "none"}, [(0.95, -4.0, 0.0)],
                     stop_reason="target_success", env_steps=500_000)  # fmt: skip
    final_path = os.path.join(path, "final.json")
    with open(final_path) as f:
        final = json.load(f)
    final["target_reached"] = {"target_success": 0.9, "env_steps": 450_000, "seconds": 41.5}
    with open(final_path, "w") as f:
        json.dump(final, f)
    assert ablation.main(["--out", str(out), "--only", "full", "no_her", "--print-only"]) == 0
    printed = capsys.readouterr().out
    assert "| full | 42 | 450,000 | 0.950 | 500,000 |" in printed
    assert "| no_her | missing |" in printed
    rows = json.loads((out / "ablation.json").read_text())["rows"]
    assert rows[0]["seconds_to_target"] == 41.5 and rows[1]["status"] == "missing"


def test_a_subset_of_ingredients_leaves_the_others_to_the_base(capsys):
    table = ablation.variants(ingredients=["obs_norm", "her"])
    assert list(table) == ["full", "no_her", "no_obs_norm"]  # INGREDIENTS' order
    assert table["full"] == ["--her", "future", "--obs-norm"]
    assert table["no_her"] == ["--her", "none", "--obs-norm"]
    assert not any("--batch-size" in flags for flags in table.values())
    with pytest.raises(ValueError, match=r"unknown ingredient\(s\) \['magic'\]; choose from"):
        ablation.variants(ingredients=["her", "magic"])
    with pytest.raises(SystemExit):
        ablation.main(["--out", "x", "--ingredients", "magic", "--dry-run"])
    assert "unknown ingredient(s) ['magic']" in capsys.readouterr().err


def test_jobs_run_variants_at_once_with_a_share_of_the_memory(tmp_path, capsys):
    # Each child marks itself, then waits for the other's mark: one after the other, the
    # first would time out (exit 3); at once, both see the other and exit 0.
    def child(me, other):
        code = (
            "import os, sys, time\n"
            f"open({str(tmp_path / me)!r}, 'w').write(os.environ['XLA_PYTHON_CLIENT_MEM_FRACTION'])\n"
            "deadline = time.time() + 20\n"
            f"while not os.path.exists({str(tmp_path / other)!r}):\n"
            "    if time.time() > deadline: sys.exit(3)\n"
            "    time.sleep(0.05)\n"
            "print('saw', " + repr(other) + ")\n"
        )
        return ["python", "-c", code]

    commands = {"a": child("a", "b"), "b": child("b", "a")}
    ablation.run_all(commands, str(tmp_path / "out"), jobs=2)
    assert "exited" not in capsys.readouterr().err
    assert (tmp_path / "a").read_text() == (tmp_path / "b").read_text() == "0.450"
    assert (tmp_path / "out" / "a.log").read_text().strip() == "saw b"
    with pytest.raises(SystemExit):
        ablation.main(["--out", str(tmp_path / "x"), "--jobs", "0", "--dry-run"])
    assert "--jobs 0: must be at least 1" in capsys.readouterr().err


def test_batch_sets_the_big_batch_ingredient(capsys):
    table = ablation.variants(ingredients=["big_batch"], batch=(8192, 512))
    assert table == {"full": ["--batch-size", "8192"], "no_big_batch": ["--batch-size", "512"]}
    with pytest.raises(ValueError, match=r"--batch 256 512: needs 0 < SMALL < BIG"):
        ablation.variants(batch=(256, 512))


def test_a_freed_job_slot_starts_the_next_variant_at_once(tmp_path):
    # Two slots: "slow" holds one for 3 s; "quick" frees the other, so "next" starts then.
    def write_time(name, sleep=0.0):
        code = f"import time; time.sleep({sleep}); open({str(tmp_path / name)!r}, 'w').write(repr(time.time()))"
        return ["python", "-c", code]

    commands = {"slow": write_time("slow", 3.0), "quick": write_time("quick"),
                "next": write_time("next")}  # fmt: skip
    ablation.run_all(commands, str(tmp_path / "out"), jobs=2)
    assert float((tmp_path / "next").read_text()) < float((tmp_path / "slow").read_text())


def test_extra_variants_are_the_full_recipe_plus_their_flags(tmp_path, capsys):
    extra = [("u4_b16k", "--batch-size 16384 --updates-per-iteration 4")]
    table = ablation.variants(ingredients=["her", "big_batch"], batch=(4096, 256), extra=extra)
    assert table["u4_b16k"] == table["full"] + [
        "--batch-size", "16384", "--updates-per-iteration", "4"
    ]  # fmt: skip
    assert table["full"] == ["--her", "future", "--batch-size", "4096"]
    only = ablation.variants(only=["u4_b16k"], ingredients=["her"], extra=extra)
    assert only == {"u4_b16k": ["--her", "future", "--batch-size", "16384",
                                "--updates-per-iteration", "4"]}  # fmt: skip
    with pytest.raises(ValueError, match=r"--variant 'full': the name is taken"):
        ablation.variants(extra=[("full", "--n-step 5")])
    with pytest.raises(ValueError, match=r"--variant '../x': the name is not a plain directory"):
        ablation.variants(extra=[("../x", "--n-step 5")])
    out = tmp_path / "abl"
    argv = ["--out", str(out), "--ingredients", "her", "--variant", "n5", "--n-step 5",
            "--dry-run"]  # fmt: skip
    assert ablation.main(argv) == 0
    printed = capsys.readouterr().out
    assert "--her future --n-step 5 --target-success" in printed


def test_table_gives_the_median_training_rate(tmp_path, capsys):
    out = tmp_path / "abl"
    path = write_run(str(out / "full"), {"env": "FetchPush", "cost": "none"}, [(0.5, -9.0, 0.0)])
    metrics = os.path.join(path, "metrics.jsonl")
    with open(metrics, "a") as f:
        for steps, rate in ((1000, 10.0), (2000, 30.0), (3000, 20.0)):
            f.write(json.dumps({"env_steps": steps, "env_steps_per_s": rate}) + "\n")
    assert ablation.main(["--out", str(out), "--only", "full", "--print-only"]) == 0
    assert f"| 20 | {H100} |" in capsys.readouterr().out


def _dry_run(tmp_path, capsys, *flags: str):
    """The ``$`` command lines of a dry run where the full recipe's run exists."""
    out = tmp_path / "abl"
    write_run(str(out / "full"), {"env": "FetchPush", "cost": "none"}, [(0.5, -9.0, 0.0)])
    assert ablation.main(["--out", str(out), *flags, "--dry-run"]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("$")]
    return out, lines


def test_warm_cache_jobs_compile_the_new_variants_first(tmp_path, capsys):
    out, lines = _dry_run(tmp_path, capsys, "--ingredients", "her", "--warm-cache-jobs", "2")
    # full exists (it resumes, nothing to warm); no_her compiles first, then both run.
    assert len(lines) == 3 and lines[0].endswith("no_her --compile-only")
    assert lines[1].endswith("--resume") and lines[2].endswith(str(out / "no_her"))
    with pytest.raises(SystemExit):
        ablation.main(["--out", str(out), "--warm-cache-jobs", "-1", "--dry-run"])
    assert "--warm-cache-jobs -1: must be 0 (off) or more" in capsys.readouterr().err


def test_compile_only_compiles_the_new_variants_and_runs_none(tmp_path, capsys):
    out, lines = _dry_run(tmp_path, capsys, "--ingredients", "her", "n_step", "--compile-only")
    # full exists: nothing to compile; the two new variants compile, and no run follows.
    assert [line.split("--out ")[1] for line in lines] == [
        f"{out / 'no_her'} --compile-only",
        f"{out / 'no_n_step'} --compile-only",
    ]
    with pytest.raises(SystemExit):
        ablation.main(["--out", str(out), "--compile-only", "--print-only"])
    assert "--compile-only and --print-only: choose one" in capsys.readouterr().err
