"""jaxsafe.plot: curves are per-setting means and min-max bands over seeds, from the run files."""

import json

import numpy as np
import pytest

from jaxsafe import plot


def _write_run(path, runs, records):
    path.mkdir()
    (path / "config.json").write_text(json.dumps({"runs": runs}))
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))


RUNS = [
    {"index": 0, "name": "seed0,cost=reward"},
    {"index": 1, "name": "seed0,cost=safety_training"},
    {"index": 2, "name": "seed1,cost=reward"},
    {"index": 3, "name": "seed1,cost=safety_training"},
]
RECORDS = [
    {"env_steps": 10, "per_run": {"train/episode_return": [0.0, 0.0, -3.0, 0.0],
                                  "train/episodes_in_window": [0, 0, 2, 0]}},
    {"env_steps": 20, "per_run": {"train/episode_return": [-1.0, -2.0, -3.0, -6.0],
                                  "train/episodes_in_window": [1, 1, 3, 2],
                                  "eval/success_rate": [0.1, 0.2, 0.3, 0.6]}},
]


def test_settings_group_seeds_and_unfinished_windows_are_left_out(tmp_path):
    _write_run(tmp_path / "a", RUNS, RECORDS)
    lines = plot.curves([str(tmp_path / "a")], "train/episode_return")
    assert sorted(lines) == ["cost=reward", "cost=safety_training"]
    reward = lines["cost=reward"]
    # step 10: only seed 1 had finished episodes; step 20: both seeds.
    np.testing.assert_array_equal(reward["env_steps"], [10, 20])
    np.testing.assert_array_equal(reward["mean"], [-3.0, -2.0])
    np.testing.assert_array_equal(reward["low"], [-3.0, -3.0])
    np.testing.assert_array_equal(reward["high"], [-3.0, -1.0])
    # safety_training had no finished episode at step 10: that point is dropped.
    st = lines["cost=safety_training"]
    np.testing.assert_array_equal(st["env_steps"], [20])
    np.testing.assert_array_equal(st["mean"], [-4.0])
    # eval metrics exist only where they were logged.
    success = plot.curves([str(tmp_path / "a")], "eval/success_rate")
    np.testing.assert_allclose(success["cost=safety_training"]["mean"], [0.4])


def test_several_directories_and_single_runs_are_labelled(tmp_path):
    _write_run(tmp_path / "sweep", RUNS, RECORDS)
    _write_run(
        tmp_path / "single",
        [{"index": 0, "name": "seed7"}],
        [{"env_steps": 5, "eval/success_rate": 0.5}],
    )
    lines = plot.curves([str(tmp_path / "sweep"), str(tmp_path / "single")], "eval/success_rate")
    assert sorted(lines) == ["single", "sweep: cost=reward", "sweep: cost=safety_training"]
    assert int(lines["single"]["seeds"]) == 1 and lines["single"]["mean"].tolist() == [0.5]


def test_unknown_metric_and_missing_files_are_named_errors(tmp_path, capsys):
    _write_run(tmp_path / "a", RUNS, RECORDS)
    with pytest.raises(KeyError, match="metrics in these runs: .*train/episode_return"):
        plot.curves([str(tmp_path / "a")], "loss/critic")
    assert plot.main([str(tmp_path / "missing"), "--out", str(tmp_path / "x.png")]) == 1
    assert "config.json does not exist" in capsys.readouterr().err
    assert plot.main(["--out", str(tmp_path / "x.png")]) == 1
    assert "no run directory given" in capsys.readouterr().err


def test_main_writes_an_image(tmp_path):
    pytest.importorskip("matplotlib")
    _write_run(tmp_path / "a", RUNS, RECORDS)
    out = tmp_path / "figs" / "curves.png"
    metrics = ["--metrics", "eval/success_rate", "train/episode_return"]
    assert plot.main([str(tmp_path / "a"), *metrics, "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
