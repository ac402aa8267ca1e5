"""``python -m jaxsafe.evaluate``: re-evaluating a finished run reproduces its final
evaluation exactly, the (n, delta) grid changes only the selector runs, and bad input
gets a clear error."""

from __future__ import annotations

import json
import os
from types import SimpleNamespace

import jax
import numpy as np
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


def _disk_bytes(directory: str) -> int:
    return sum(
        os.path.getsize(os.path.join(root, name))
        for root, _, files in os.walk(directory)
        for name in files
    )


def _metrics(run: dict) -> dict:
    return {k: v for k, v in run.items() if k.startswith("eval")}


def test_reevaluation_equals_the_final_evaluation(trained, monkeypatch):
    out, final = trained
    monkeypatch.chdir(os.path.dirname(out))  # a relative run path is recorded as given
    assert evaluate.main([os.path.basename(out)]) == 0
    with open(os.path.join(out, "evaluation.json")) as f:
        result = json.load(f)
    assert result["run"] == os.path.basename(out)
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
    # n = 1 once: its one candidate is taken whatever delta is (checked below).
    assert [(s["safety_eval_samples"], s["safety_threshold"]) for s in settings] == [
        (1, 0.0), (4, 0.0), (4, 100.0)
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
    assert returns[(4, 0.0)] != returns[(4, 100.0)]  # delta matters with several candidates
    one = str(tmp_path / "one.json")
    assert evaluate.main([out, "--safety-eval-samples", "1", "--safety-threshold", "100.0",
                          "--out", one]) == 0  # fmt: skip
    with open(one) as f:
        (at_100,) = json.load(f)["settings"]
    for i in selector:  # the n = 1 row that the grid skipped equals the one it played
        assert _metrics(at_100["runs"][i]) == _metrics(settings[0]["runs"][i])
    # tanh(mu) of the selector runs is the same at every setting, as in final.json.
    for setting in settings:
        for i in selector:
            det = {k: v for k, v in setting["runs"][i].items() if k.startswith("eval_deterministic/")}
            assert det and det == {k: final["runs"][i][k] for k in det}


def test_a_grid_evaluates_tanh_mu_once(trained, tmp_path, monkeypatch):
    # The selector's (n, delta) does not change tanh(mu): one evaluation per setting for
    # the selector policy, and one tanh(mu) evaluation for the whole grid.
    from jaxsafe import sweep

    calls = []
    real = sweep.per_run_metrics
    monkeypatch.setattr(sweep, "per_run_metrics", lambda m: calls.append(1) or real(m))
    out, _ = trained
    args = [out, "--safety-eval-samples", "1", "4", "--safety-threshold", "0.0", "0.5",
            "--out", str(tmp_path / "g.json")]
    assert evaluate.main(args) == 0
    assert len(calls) == 3 + 1  # (1, 0.0), (4, 0.0), (4, 0.5); then tanh(mu)


def test_a_threshold_grid_compiles_each_evaluation_once(trained, tmp_path, monkeypatch):
    # Thresholds are traced: three of them must reuse one jitted evaluation per policy
    # (the selector and tanh(mu)), not build and compile a new one per threshold.
    from jaxsafe import program as program_lib

    built = []
    real = program_lib.make_evaluate
    monkeypatch.setattr(
        program_lib, "make_evaluate", lambda *a, **k: built.append(k["policy"]) or real(*a, **k)
    )
    out, _ = trained
    args = [out, "--safety-threshold", "0.0", "0.5", "100.0", "--out", str(tmp_path / "g.json")]
    assert evaluate.main(args) == 0
    assert sorted(built) == ["deterministic", "safety"]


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


def test_selector_policy_for_every_run(trained, tmp_path):
    """``--policy selector``: the safety_evaluation runs as in the final evaluation, the
    reward runs through the selector too (as ``load_policy(policy="selector")`` plays
    them), not as their tanh(mu); a single-mode program is refused by name."""
    import jaxsafe
    from jaxsafe import program as program_lib
    from jaxsafe.config import TrainConfig

    out, final = trained
    path = str(tmp_path / "selector.json")
    assert evaluate.main([out, "--policy", "selector", "--out", path]) == 0
    with open(path) as f:
        result = json.load(f)
    (setting,) = result["settings"]
    assert result["arguments"]["policy"] == "selector"
    assert [r["policy"] for r in setting["runs"]] == ["safety"] * len(final["runs"])
    changed = False
    for run, first in zip(setting["runs"], final["runs"], strict=True):
        if first["cost_mode"] == "safety_evaluation":
            assert _metrics(run) == _metrics(first)
            continue
        changed |= run["eval/episode_return"] != first["eval/episode_return"]
        assert "eval_deterministic/success_rate" in run  # tanh(mu) beside the selector
        assert run["eval_deterministic/episode_return"] == first["eval/episode_return"]
        selecting = {"name": run["name"], "policy": "safety", "eval_seed": final["eval_seed"]}
        replay = {"runs": [{**first, **_metrics(run), **selecting}], "episodes": final["episodes"],
                  "eval_seed": final["eval_seed"], "env_steps": final["env_steps"]}  # fmt: skip
        assert_policies_replay_final_evaluation(out, replay, choice="selector")
    assert changed  # the selector's candidates are not tanh(mu)
    assert jaxsafe.load_policy(out, run=1, policy="selector").policy == "safety"
    restored = program_lib.restore_for_actors(out, best_actors=False)
    single = SimpleNamespace(config=TrainConfig.from_flat(cost="reward"), step=restored.step)
    with pytest.raises(ValueError, match=r"--policy selector: R is a single-mode 'reward' program"):
        program_lib.selector_everywhere("R", single, restored.runs, restored.state.hparams)


def test_bad_input_is_named(tmp_path, capsys, trained):
    assert evaluate.main([str(tmp_path / "missing")]) == 1
    assert "config.json" in capsys.readouterr().err
    out, _ = trained
    assert evaluate.main([out, "--episodes", "0"]) == 1
    assert "--episodes must be > 0" in capsys.readouterr().err
    assert evaluate.main([out, "--step", "12345"]) == 1
    err = capsys.readouterr().err
    # Checkpoints of the evaluation at 64 and of the end.
    assert "no checkpoint at step 12345" in err and "available steps: [64, 96]" in err


def assert_policies_replay_final_evaluation(out: str, final: dict, choice="default") -> None:
    """Every run loaded with ``jaxsafe.load_policy`` plays the final evaluation again.

    make_evaluate plays batch b from fold_in(PRNGKey(eval_seed), b) with the same key
    splits as play_episodes, so the loaded policies give final.json's numbers: the
    selector for safety_evaluation runs, tanh(mu) otherwise, with the run's observation
    statistics under --obs-norm.
    """
    import jax.numpy as jnp

    import jaxsafe
    from jaxsafe.policy import play_episodes

    for expected in final["runs"]:
        policy = jaxsafe.load_policy(out, run=expected["name"], policy=choice)
        assert policy.run.index == expected["index"] and policy.step == final["env_steps"]
        assert policy.policy == expected["policy"]
        key = jax.random.PRNGKey(final["eval_seed"])
        batch_size = policy.config.evaluation.num_eval_envs
        assert final["episodes"] % batch_size == 0  # (no partial batch to mask here)
        success = returns = costs = 0.0
        act = jax.jit(policy.act)
        for batch in range(final["episodes"] // batch_size):
            states = play_episodes(policy.env, act, jax.random.fold_in(key, batch), batch_size)
            success += float(jnp.sum(states.is_success[-1].astype(jnp.float32)))
            returns += float(jnp.sum(jnp.sum(states.reward[1:], axis=0)))
            costs += float(jnp.sum(jnp.sum(states.cost[1:], axis=0)))
        episodes = final["episodes"]
        assert success / episodes == pytest.approx(expected["eval/success_rate"], abs=1e-6)
        assert returns / episodes == pytest.approx(expected["eval/episode_return"], rel=1e-5)
        assert costs / episodes == pytest.approx(expected["eval/episode_cost"], rel=1e-5, abs=1e-6)


def test_load_policy_replays_the_final_evaluation(trained):
    import jax.numpy as jnp

    import jaxsafe

    out, final = trained
    assert_policies_replay_final_evaluation(out, final)
    policy = jaxsafe.load_policy(out, run=3)
    obs = policy.env.reset(jax.random.PRNGKey(1)).obs
    action = policy.act(obs)
    assert action.shape == (4,) and bool(jnp.all(jnp.abs(action) <= 1.0))
    # jit fuses what the eager call runs op by op: equal up to float rounding (bit-equal on
    # some CPUs, an ulp apart on others, e.g. AVX-512 EPYC).
    np.testing.assert_allclose(jax.jit(policy.act)(obs), action, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match=r"run 9 does not exist; the program has runs 0..3"):
        jaxsafe.load_policy(out, run=9)


def test_video_needs_a_mujoco_scene(trained, tmp_path, capsys):
    out, _ = trained
    assert evaluate.main([out, "--video", str(tmp_path / "v.mp4")]) == 1
    assert "has no MuJoCo model (mj_model) to render; --video needs a Fetch task" in (
        capsys.readouterr().err)
    assert evaluate.main([out, "--video", str(tmp_path / "v.mp4"), "--video-episodes", "0"]) == 1
    assert "--video-episodes must be > 0" in capsys.readouterr().err


@pytest.mark.slow
def test_video_of_a_fetch_run(tmp_path, capsys):
    # The untrained state as the checkpoint (training is not what is tested here).
    import imageio_ffmpeg
    import numpy as np

    out = str(tmp_path)
    _untrained_fetch_run(out, ("episode_length=10",))
    video = str(tmp_path / "eval.mp4")
    assert evaluate.main([out, "--video", video, "--video-episodes", "2"]) == 0
    assert f"wrote {video} (2 episode(s) of run 0)" in capsys.readouterr().err
    frames, seconds = imageio_ffmpeg.count_frames_and_secs(video)
    assert (frames, seconds) == (2 * 11, pytest.approx(22 / 25))  # reset + 10 steps each, 25 fps
    reader = imageio_ffmpeg.read_frames(video)
    size = next(reader)["size"]
    frame = np.frombuffer(next(reader), np.uint8).reshape(size[1], size[0], 3)
    reader.close()
    assert size == (480, 480) and frame.std() > 10  # a rendered scene, not a blank image


def _untrained_fetch_run(out: str, env_options: tuple[str, ...]) -> None:
    """A FetchReach run directory whose checkpoint is the untrained state."""
    from jaxsafe import program as program_lib
    from jaxsafe.checkpoint import Checkpointer
    from jaxsafe.config import TrainConfig, to_dict
    from jaxsafe.logging import write_json

    config = TrainConfig.from_flat(
        env="FetchReach", feature_dim=8, hidden_dims=(16,), num_envs=1, replay_capacity=64,
        batch_size=4, init_steps=2, log_interval=4, total_env_steps=4, eval_interval=0,
        final_eval_episodes=8, num_eval_envs=8, env_options=env_options,
    )  # fmt: skip
    program = program_lib.build(config)
    state = program.sweep.init(program.keys, program.hparams)
    write_json(os.path.join(out, "config.json"), {"config": to_dict(config)})
    Checkpointer(os.path.join(out, "checkpoints")).save(0, state, {"config": to_dict(config)})


def test_reward_type_changes_only_the_return(tmp_path):
    out = str(tmp_path)
    _untrained_fetch_run(out, ("reward_type=sparse", "episode_length=10"))
    results = {}
    for reward in ("sparse", "dense"):
        path = str(tmp_path / f"{reward}.json")
        assert evaluate.main([out, "--reward-type", reward, "--out", path]) == 0
        with open(path) as f:
            results[reward] = json.load(f)
        assert results[reward]["reward_type"] == reward
    sparse, dense = (results[r]["settings"][0]["mean"] for r in ("sparse", "dense"))
    assert sparse["eval/success_rate"] == dense["eval/success_rate"]  # same episodes
    episodes = 8 * sparse["eval/episode_return"]  # a mean of 8 integer returns
    assert episodes == pytest.approx(round(episodes))
    assert -10.0 <= sparse["eval/episode_return"] <= 0.0  # -1 per step away from the goal
    assert -10.0 < dense["eval/episode_return"] < 0.0  # -distance (< 1 m) per step
    assert dense["eval/episode_return"] != pytest.approx(sparse["eval/episode_return"])
    with open(os.path.join(out, "config.json")) as f:  # the run itself is unchanged
        assert "reward_type=sparse" in json.load(f)["config"]["env"]["env_options"]


def test_a_default_output_with_other_options_is_not_overwritten(tmp_path, capsys):
    out = str(tmp_path)
    _untrained_fetch_run(out, ("episode_length=10",))
    path = os.path.join(out, "evaluation.json")
    assert evaluate.main([out]) == 0
    with open(path) as f:  # as if written before --runs existed: its default, so the same
        older = json.load(f)
    del older["arguments"]["runs"]
    with open(path, "w") as f:
        json.dump(older, f)
    assert evaluate.main([out]) == 0  # the same options again: rewritten
    with open(path) as f:
        first = f.read()
    assert json.loads(first)["arguments"]["reward_type"] is None
    capsys.readouterr()
    assert evaluate.main([out, "--reward-type", "sparse"]) == 1
    message = capsys.readouterr().err
    assert path in message and "reward_type" in message and "--out" in message
    with open(path) as f:
        assert f.read() == first  # untouched
    other = str(tmp_path / "sparse.json")
    assert evaluate.main([out, "--reward-type", "sparse", "--out", other]) == 0
    with open(other) as f:
        assert json.load(f)["arguments"]["reward_type"] == "sparse"


def test_an_export_without_the_replay_evaluates_as_the_run(trained, tmp_path, capsys):
    from jaxsafe import export
    from jaxsafe.checkpoint import Checkpointer

    out, final = trained
    copy = str(tmp_path / "export")
    assert export.main([out, copy]) == 0
    reader = Checkpointer(os.path.join(copy, "checkpoints"), read_only=True)
    meta = reader.read_meta()
    reader.close()
    assert reader.all_steps() == [96] and meta["include_replay"] is False
    original = Checkpointer(os.path.join(out, "checkpoints"), read_only=True).read_meta()
    replay = {path for path in original["layout"] if path.startswith(".replay")}
    assert replay and set(meta["layout"]) == set(original["layout"]) - replay
    assert meta["host"] == original["host"] and meta["config"] == original["config"]
    assert evaluate.main([copy]) == 0
    with open(os.path.join(copy, "evaluation.json")) as f:
        (setting,) = json.load(f)["settings"]
    for again, first in zip(setting["runs"], final["runs"], strict=True):
        assert _metrics(again) == _metrics(first)
    # Never over another run; training goes on from it (an empty buffer, refilled).
    capsys.readouterr()
    assert export.main([out, copy]) == 1
    assert "already holds a run" in capsys.readouterr().err
    assert train.main(["--resume", "--out", copy, "--total-env-steps", "160"]) == 0
    with open(os.path.join(copy, "final.json")) as f:
        assert json.load(f)["env_steps"] == 160


def test_an_evaluation_only_export_evaluates_as_the_run_and_cannot_resume(
    trained, tmp_path, capsys
):
    from jaxsafe import export
    from jaxsafe.eval_state import EVALUATION_STATE_DIR, EvaluationState

    out, _ = trained
    copy = str(tmp_path / "slim")
    assert export.main([out, copy, "--evaluation-only"]) == 0
    assert not os.path.exists(os.path.join(copy, "checkpoints"))
    assert EvaluationState(copy).step() == 96
    # Only parameters, multipliers and statistics: no optimiser moments, no targets, no envs.
    with open(os.path.join(copy, EVALUATION_STATE_DIR, "meta.json")) as f:
        fields = json.load(f)["agent_fields"]
    assert "actor" in fields and "cost_critic" in fields
    assert not any(name.endswith("_target") for name in fields)
    full = str(tmp_path / "full")
    assert export.main([out, full]) == 0
    assert _disk_bytes(copy) < _disk_bytes(os.path.join(full, "checkpoints")) / 2
    # The selector runs score candidates with the critics: the whole grid must agree.
    grid = ["--safety-eval-samples", "1", "4", "--safety-threshold", "0.0", "100.0"]
    assert evaluate.main([out, *grid, "--out", str(tmp_path / "run.json")]) == 0
    assert evaluate.main([copy, *grid, "--out", str(tmp_path / "slim.json")]) == 0
    results = []
    for name in ("run.json", "slim.json"):
        with open(tmp_path / name) as f:
            results.append(json.load(f))
    assert results[1]["env_steps"] == results[0]["env_steps"] == 96
    for a, b in zip(results[0]["settings"], results[1]["settings"], strict=True):
        assert (a["safety_eval_samples"], a["safety_threshold"]) == (
            b["safety_eval_samples"], b["safety_threshold"]
        )
        for again, first in zip(b["runs"], a["runs"], strict=True):
            assert _metrics(again) == _metrics(first)
    capsys.readouterr()
    assert evaluate.main([copy, "--step", "64"]) == 1
    assert "only the evaluation state of env step 96" in capsys.readouterr().err
    # Training cannot continue from it, and does not silently start it again.
    before = sorted(os.listdir(copy))
    assert train.main(["--resume", "--out", copy, "--total-env-steps", "160"]) == 1
    err = capsys.readouterr().err
    assert "has no checkpoint to continue from" in err and EVALUATION_STATE_DIR in err
    assert sorted(os.listdir(copy)) == before


def test_resume_of_a_finished_run_without_checkpoints_is_refused(trained, tmp_path, capsys):
    import shutil

    out, _ = trained
    kept = str(tmp_path / "kept")  # as a teacher kept in benchmarks/results/: no checkpoints
    os.makedirs(kept)
    for name in ("config.json", "metrics.jsonl", "final.json"):
        shutil.copy2(os.path.join(out, name), os.path.join(kept, name))
    with open(os.path.join(kept, "metrics.jsonl")) as f:
        metrics = f.read()
    capsys.readouterr()
    assert train.main(["--resume", "--out", kept, "--total-env-steps", "160"]) == 1
    assert "final.json" in capsys.readouterr().err
    with open(os.path.join(kept, "metrics.jsonl")) as f:
        assert f.read() == metrics


def test_a_grid_cut_short_keeps_the_settings_it_finished(trained, tmp_path, monkeypatch):
    from jaxsafe import program as program_lib

    out, _ = trained
    path = str(tmp_path / "grid.json")
    real = program_lib.final_evaluation
    calls = []

    def stop_at_the_third(*args, **kwargs):  # as if a time limit struck there
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(program_lib, "final_evaluation", stop_at_the_third)
    grid = [out, "--safety-eval-samples", "1", "4", "--safety-threshold", "0.0", "100.0"]
    with pytest.raises(KeyboardInterrupt):
        evaluate.main([*grid, "--out", path])
    with open(path) as f:
        partial = json.load(f)
    assert partial["complete"] is False
    assert [(s["safety_eval_samples"], s["safety_threshold"]) for s in partial["settings"]] == [
        (1, 0.0), (4, 0.0)
    ]
    monkeypatch.setattr(program_lib, "final_evaluation", real)
    assert evaluate.main([*grid, "--out", path]) == 0  # the same options: written over
    with open(path) as f:
        whole = json.load(f)
    assert whole["complete"] is True and len(whole["settings"]) == 3
    assert whole["settings"][:2] == partial["settings"]


def test_a_subset_of_runs_evaluates_as_in_the_whole_program(trained, tmp_path, capsys):
    out, final = trained
    selector = [r["index"] for r in final["runs"] if r["cost_mode"] == "safety_evaluation"]
    assert 0 < len(selector) < len(final["runs"])
    grid = ["--safety-eval-samples", "1", "4", "--safety-threshold", "100.0"]
    assert evaluate.main([out, *grid, "--out", str(tmp_path / "all.json")]) == 0
    chosen = [str(i) for i in reversed(selector)]  # any order; the rows follow it
    assert evaluate.main([out, *grid, "--runs", *chosen, "--out", str(tmp_path / "sub.json")]) == 0
    results = [json.loads((tmp_path / name).read_text()) for name in ("all.json", "sub.json")]
    assert results[1]["arguments"]["runs"] == [int(i) for i in chosen]
    for whole, part in zip(results[0]["settings"], results[1]["settings"], strict=True):
        rows = {r["index"]: r for r in whole["runs"]}
        assert [r["index"] for r in part["runs"]] == [int(i) for i in chosen]
        for row in part["runs"]:
            assert _metrics(row) == pytest.approx(_metrics(rows[row["index"]]), abs=1e-5)
        group = part["by_cost_mode"]["safety_evaluation"]
        assert group["runs"] == [int(i) for i in chosen]
        assert group["mean"] == pytest.approx(
            whole["by_cost_mode"]["safety_evaluation"]["mean"], abs=1e-5
        )
    # By cost mode: the same runs, in run order.
    by_mode = str(tmp_path / "mode.json")
    assert evaluate.main([out, *grid, "--cost-modes", "safety_evaluation", "--out", by_mode]) == 0
    with open(by_mode) as f:
        for setting, part in zip(json.load(f)["settings"], results[1]["settings"], strict=True):
            assert [r["index"] for r in setting["runs"]] == selector
            rows = {r["index"]: r for r in part["runs"]}
            assert all(_metrics(r) == _metrics(rows[r["index"]]) for r in setting["runs"])
    capsys.readouterr()
    bad = ["--out", str(tmp_path / "bad.json")]
    assert evaluate.main([out, "--runs", "0", "0", *bad]) == 1
    assert evaluate.main([out, "--runs", "9", *bad]) == 1
    assert evaluate.main([out, "--cost-modes", "lagrangian", *bad]) == 1
    assert evaluate.main([out, "--runs", "0", "--cost-modes", "reward", *bad]) == 1
    err = capsys.readouterr().err
    assert "--runs [9] must be distinct run indices" in err and "runs 0..3" in err
    assert "--cost-modes ['lagrangian'] not in" in err and "'safety_evaluation'" in err
    assert "not both" in err
