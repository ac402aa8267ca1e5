"""``python -m jaxsafe.train`` end to end on the probe env: files, keys, resume, Ctrl-C, NaN, errors."""

from __future__ import annotations

import dataclasses
import glob
import json
import os
import subprocess
import sys
import typing

import jax
import numpy as np
import pytest

from jaxsafe import train
from jaxsafe.config import SweepConfig, TrainConfig, from_dict
from jaxsafe.presets import BARRIER_HER_SCALED
from tests.probes import CACHE_ARGS, TINY_CLI_ARGS

jax.config.update("jax_compilation_cache_dir", os.path.join("/tmp", "jaxsafe_test_jax_cache"))

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

TINY_ARGS = TINY_CLI_ARGS

TRAIN_KEYS = ["env_steps", "train/episode_return", "train/episode_cost", "train/success_rate",
              "loss/critic", "loss/actor", "loss/alpha", "env_steps_per_s"]
EVAL_KEYS = ["eval/success_rate", "eval/episode_return", "eval/episode_cost"]


def _records(out):
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("run"))
    assert train.main(TINY_ARGS + ["--out", out]) == 0
    return out


def test_cli_writes_all_files_with_documented_keys(finished_run):
    out = finished_run
    with open(os.path.join(out, "config.json")) as f:
        config_json = json.load(f)
    config = from_dict(config_json["config"])
    assert config.env.name == "tests.probes:PointReach" and config.seeds == 2
    assert [r["seed"] for r in config_json["runs"]] == [0, 1]
    assert len(config_json["hyperparams"]) == 2

    records = _records(out)
    assert [r["env_steps"] for r in records] == [32, 64, 96]
    for record in records:
        for key in TRAIN_KEYS:
            assert key in record, key
        assert len(record["per_run"]["train/success_rate"]) == 2
    assert all(key in records[1] for key in EVAL_KEYS)
    assert len(records[1]["per_run"]["eval/success_rate"]) == 2

    with open(os.path.join(out, "final.json")) as f:
        final = json.load(f)
    assert final["status"] == "finished" and final["env_steps"] == 96
    assert final["episodes"] == 8 and len(final["runs"]) == 2
    for key in EVAL_KEYS:
        assert key in final["mean"] and all(key in run for run in final["runs"])
    assert glob.glob(os.path.join(out, "tb", "events.out.tfevents.*"))
    assert os.path.isdir(os.path.join(out, "checkpoints", "96"))


def test_resume_continues_a_finished_run(finished_run, tmp_path):
    out = str(tmp_path / "resumed")
    import shutil

    shutil.copytree(finished_run, out)
    assert train.main(["--out", out, "--resume", "--total-env-steps", "128", "--no-progress", *CACHE_ARGS]) == 0
    records = _records(out)
    assert [r["env_steps"] for r in records] == [32, 64, 96, 128]
    with open(os.path.join(out, "final.json")) as f:
        assert json.load(f)["env_steps"] == 128


def test_target_success_and_time_limit_stop_early(tmp_path):
    # target 0 is met by the first evaluation (env step 64 of 96); a tiny time limit stops
    # after the first chunk (32). Both still checkpoint and run the final evaluation.
    for extra, steps, reason in [
        (["--target-success", "0"], 64, "target_success"),
        (["--max-train-seconds", "1e-6"], 32, "max_train_seconds"),
    ]:
        out = str(tmp_path / reason)
        assert train.main(TINY_ARGS + extra + ["--out", out]) == 0
        with open(os.path.join(out, "final.json")) as f:
            final = json.load(f)
        assert final["stop_reason"] == reason and final["env_steps"] == steps
        assert final["episodes"] == 8 and len(final["runs"]) == 2
        assert os.path.isdir(os.path.join(out, "checkpoints", str(steps)))
        if reason == "target_success":
            assert final["target_reached"]["env_steps"] == 64
            assert final["target_reached"]["seconds"] > 0
        else:
            assert final["target_reached"] is None


def test_a_pause_without_evaluation_resumes_to_the_uninterrupted_result(
    finished_run, tmp_path, capsys
):
    # --no-eval-at-time-limit: the time limit stops after the first chunk (32 of 96) with a
    # checkpoint and a final.json that says "paused" and holds no evaluation; --resume then
    # trains to the end and evaluates, as the uninterrupted run did.
    out = str(tmp_path / "paused")
    extra = ["--max-train-seconds", "1e-6", "--no-eval-at-time-limit"]
    assert train.main(TINY_ARGS + extra + ["--out", out]) == 0
    assert "paused by max_train_seconds at env step 32" in capsys.readouterr().err
    with open(os.path.join(out, "final.json")) as f:
        paused = json.load(f)
    assert paused["status"] == "paused" and paused["env_steps"] == 32
    assert paused["stop_reason"] == "max_train_seconds"
    assert "runs" not in paused and "mean" not in paused
    assert os.path.isdir(os.path.join(out, "checkpoints", "32"))
    resume = ["--out", out, "--resume", "--max-train-seconds", "None", "--no-progress"]
    assert train.main(resume + CACHE_ARGS) == 0
    with open(os.path.join(out, "final.json")) as f:
        final = json.load(f)
    with open(os.path.join(finished_run, "final.json")) as f:
        expected = json.load(f)
    assert final["status"] == "finished" and final["env_steps"] == 96
    np.testing.assert_allclose(final["mean"]["eval/success_rate"], expected["mean"]["eval/success_rate"])
    np.testing.assert_allclose(
        final["mean"]["eval/episode_return"], expected["mean"]["eval/episode_return"], rtol=1e-5
    )


def test_total_not_a_whole_number_of_chunks_is_announced(tmp_path, capsys):
    # chunks of 32 env steps: 80 rounds up to 96, and the run says so before it starts
    out = str(tmp_path / "run")
    assert train.main(TINY_ARGS + ["--total-env-steps", "80", "--out", out]) == 0
    err = capsys.readouterr().err
    assert "total_env_steps 80 is not a whole number of chunks of 32" in err
    assert "stops after 96" in err
    with open(os.path.join(out, "final.json")) as f:
        assert json.load(f)["env_steps"] == 96


def test_target_success_counts_float32_rounded_rates():
    # 99 of 100 successes as an H100 evaluation reported them (a float32 mean one ulp
    # below 0.99: 0.98999995); this stopped a run one evaluation late.
    rate = float(np.nextafter(np.float32(0.99), np.float32(0.0)))
    assert rate < 0.99
    assert train.reaches_target(rate, 0.99)
    assert not train.reaches_target(float(np.float32(98 / 100)), 0.99)
    assert train.reaches_target(1.0, 1.0) and not train.reaches_target(0.0, 0.01)


def test_target_success_needs_evaluations():
    with pytest.raises(ValueError, match="eval_interval"):
        TrainConfig.from_flat(target_success=0.9, eval_interval=0)


def test_keyboard_interrupt_saves_a_checkpoint(tmp_path):
    args = train.parse_args(TINY_ARGS + ["--out", str(tmp_path)])

    def interrupt(env_steps, state, record):
        raise KeyboardInterrupt

    result = train.run(args.config, args.out, tensorboard=False, progress=False, on_chunk=interrupt)
    assert result == {"status": "interrupted", "env_steps": 32, "exit_status": 130}
    assert os.path.isdir(os.path.join(str(tmp_path), "checkpoints", "32"))
    assert not os.path.exists(os.path.join(str(tmp_path), "final.json"))


def test_nan_stops_with_named_metric(tmp_path, capsys):
    status = train.main(TINY_ARGS + ["--out", str(tmp_path), "--hparams.critic-lr", "nan"])
    assert status == 1
    err = capsys.readouterr().err
    assert "non-finite" in err and "'loss/" in err, err


def test_nan_in_parameters_is_named():
    state = {"actor": {"kernel": jax.numpy.array([[1.0, 2.0], [float("nan"), 0.0]])},
             "step": jax.numpy.zeros((2,), jax.numpy.int32)}
    runs = [type("R", (), {"index": i, "name": f"seed{i}"}) for i in range(2)]
    with pytest.raises(train.NonFiniteError, match=r"\['actor'\]\['kernel'\] \(run 1\)"):
        train.check_finite([{}, {}], state, train.make_nonfinite_check(), runs, 10)


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--env", "FetchNope"], ["unknown env 'FetchNope'", "FetchReach"]),
        (["--algo", "ppo"], ["unknown algo 'ppo'", "sac"]),
        (["--preset", "nope"], ["unknown preset 'nope'", "barrier_state"]),
        (["--env", "tests.probes:Nope"], ["cannot load env factory"]),
    ],
)
def test_unknown_names_give_clear_errors(args, expected, tmp_path, capsys):
    assert train.main(args + ["--out", str(tmp_path), "--no-progress", *CACHE_ARGS]) == 1
    err = capsys.readouterr().err
    for text in expected:
        assert text in err, err


def test_unknown_cost_mode_lists_choices(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        train.main(["--cost", "penalty", "--out", str(tmp_path), *CACHE_ARGS])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "safety_training" in err and "penalty" in err


def test_pr_alpha_is_traced_and_old_config_json_moves_it_into_hparams():
    from jaxsafe.config import to_dict

    teacher = ["--teacher", "runs/teacher"]  # parsing does not read it
    args = train.parse_args(teacher + ["--hparams.pr-alpha", "0.5", "--sweep.pr-alpha", "0", "1"])
    assert (args.config.hparams.pr_alpha, args.config.sweep.pr_alpha) == (0.5, (0.0, 1.0))
    with pytest.raises(ValueError, match="--sweep.pr-alpha 0 1 needs --teacher"):
        train.parse_args(["--sweep.pr-alpha", "0", "1"])  # every alpha the same agent
    with pytest.raises(ValueError, match="needs --pr-alpha-schedule constant, not 'reward_based'"):
        train.parse_args(teacher + ["--pr-alpha-schedule", "reward_based", "--sweep.pr-alpha", "0"])
    for bad, shown in ((["--hparams.pr-alpha", "1.5"], "--hparams.pr-alpha 1.5"),
                       (teacher + ["--sweep.pr-alpha", "0", "-0.1"], "--sweep.pr-alpha -0.1")):  # fmt: skip
        with pytest.raises(ValueError, match=f"{shown}: .* must be in \\[0, 1\\]"):
            train.parse_args(bad)
    # A config.json of before: pr_alpha under teacher (grouped) or at the top (flat).
    grouped = to_dict(TrainConfig())
    grouped["teacher"]["pr_alpha"] = 0.5
    assert from_dict(grouped).hparams.pr_alpha == 0.5
    assert from_dict({"env": "FetchReach", "pr_alpha": 0.25}).hparams.pr_alpha == 0.25
    assert from_dict(to_dict(TrainConfig().replace(hparams=dataclasses.replace(
        TrainConfig().hparams, pr_alpha=0.75)))).hparams.pr_alpha == 0.75  # fmt: skip


def test_lagrange_pid_gains_parse_sweep_and_reject_bad_values():
    args = train.parse_args(["--cost", "lagrangian", "--hparams.lagrange-kp", "2",
                             "--sweep.lagrange-kd", "0", "10", "--hparams.lagrange-ema", "0.9",
                             "--hparams.lagrange-start", "5000"])  # fmt: skip
    assert (args.config.hparams.lagrange_kp, args.config.sweep.lagrange_kd) == (2.0, (0.0, 10.0))
    assert args.config.hparams.lagrange_start == 5000.0
    for bad, shown in ((["--hparams.lagrange-kp", "-1"], "--hparams.lagrange-kp -1: lagrange_kp must be >= 0"),
                       (["--sweep.lagrange-ema", "0.5", "1"], "--sweep.lagrange-ema 1: lagrange_ema must be in \\[0, 1\\)"),
                       (["--hparams.lagrange-lr", "nan"], "--hparams.lagrange-lr nan: lagrange_lr must be >= 0"),
                       (["--sweep.lagrange-start", "0", "-5"], "--sweep.lagrange-start -5: lagrange_start must be >= 0"),
                       (["--hparams.cost-entropy", "2"], "--hparams.cost-entropy 2: cost_entropy must be in \\[0, 1\\]")):  # fmt: skip
        with pytest.raises(ValueError, match=shown):
            train.parse_args(bad)
    assert train.parse_args(["--sweep.cost-entropy", "0", "1"]).config.sweep.cost_entropy == (0.0, 1.0)


def test_presets_construct_and_parse():
    from jaxsafe.presets import PRESETS

    assert PRESETS["reach_fast"] == TrainConfig()
    barrier = PRESETS["barrier_state"]
    assert (barrier.agent.feature_dim, barrier.agent.hidden_dims, barrier.schedule.batch_size) == (1024, (1024, 512, 256), 256)
    assert (barrier.schedule.init_steps, barrier.schedule.total_env_steps, barrier.schedule.init_burst) == (10_000, 3_000_000, True)
    assert barrier.hparams.actor_lr == barrier.hparams.critic_lr == 1e-4
    assert (barrier.hparams.gamma, barrier.hparams.init_temperature) == (0.99, 0.5)
    assert (barrier.hparams.critic_tau, barrier.hparams.encoder_tau) == (0.01, 0.05)
    args = train.parse_args(["--preset", "barrier_state", "--cost", "safety_training", "--seeds", "1"])
    assert args.config.agent.cost == "safety_training" and args.config.env.name == "FetchPushBarrier"
    assert args.config == barrier.replace(cost="safety_training", seeds=1)
    for name in ["teacher_reach", "teacher_push", "teacher_barrier"]:
        assert PRESETS[name].schedule.total_env_steps in (100_000, 2_000_000, 4_000_000)
    assert PRESETS["teacher_barrier"].agent.cost == "reward"
    # The pixel students (SPEC C.5) read the teachers from where the README trains them.
    students = {name: PRESETS[f"{name}_pixels_student"] for name in ("reach", "push", "barrier")}
    for name, student in students.items():
        assert student.teacher.run == f"runs/teacher_{name}" and student.agent.algo == "drq"
        assert (student.env.num_envs, student.schedule.batch_size, student.hparams.gamma) == (1, 256, 0.85)
    assert students["reach"].hparams.actor_lr == 1e-4 and students["push"].hparams.actor_lr == 1e-5
    assert students["push"].teacher.pr_alpha_schedule == "reward_based"
    assert (students["barrier"].agent.cost, students["barrier"].hparams.pr_alpha) == ("reward", 0.5)
    assert students["reach"].hparams.pr_alpha == 1.0 and students["push"].hparams.pr_alpha is None
    none = train.parse_args(["--preset", "reach_pixels_student", "--teacher", "None"]).config
    assert none.teacher.run is None and none.env.name == "FetchReach"


def test_env_options_are_laid_over_the_presets(tmp_path):
    """``--env-options`` adds to a preset's options (push_her_wide's reward_type=sparse
    stays) and replaces a key it names; without a preset it is the whole list. The same
    over a run's stored options on ``--resume``."""
    from jaxsafe.config_checks import merge_env_options

    def options(*argv):
        return train.parse_args(list(argv)).config.env.env_options

    assert options("--preset", "push_her_wide") == ("reward_type=sparse",)
    assert options("--preset", "push_her_wide", "--env-options", "solver_loop=fixed") == (
        "reward_type=sparse", "solver_loop=fixed")  # fmt: skip
    assert options("--preset", "push_her_wide", "--env-options", "reward_type=dense") == (
        "reward_type=dense",)  # fmt: skip
    assert options("--env", "FetchPush", "--env-options", "finger_condim=4") == ("finger_condim=4",)
    assert merge_env_options(("a=1", "b=2"), ("b=3", "c=4", "c=5")) == ("a=1", "b=3", "c=5")
    with pytest.raises(ValueError, match="env option 'c' is not of the form key=value"):
        merge_env_options(("a=1",), ("c",))
    run = tmp_path / "run"
    run.mkdir()
    config = TrainConfig.from_flat(env_options=("reward_type=sparse",))
    (run / "config.json").write_text(json.dumps({"config": train.to_dict(config)}))
    (run / "final.json").write_text(json.dumps({"status": "paused"}))
    os.makedirs(run / "checkpoints" / "512")
    assert options("--out", str(run), "--resume", "--env-options", "n_substeps=10") == (
        "reward_type=sparse", "n_substeps=10")  # fmt: skip


def test_cost_modes_match_the_agent():
    from jaxsafe.algos import hyperparams as hp
    from jaxsafe.config import AgentConfig, HyperparamsConfig, SweepConfig

    # --cost offers exactly the agent's run cost modes (one list, jaxsafe.algos.hyperparams).
    cost_type = typing.get_type_hints(AgentConfig)["cost"]
    assert typing.get_args(cost_type) == hp.RUN_COST_MODES
    assert hp.COST_MODES == hp.RUN_COST_MODES + (hp.PER_RUN,)
    # The config mirrors the pixel agents' hyper-parameters: SAC's plus autoencoder_lr,
    # except those that per_run programs derive from each run's cost mode.
    sac_fields = [f.name for f in dataclasses.fields(hp.SACHyperparams)]
    fields = [f.name for f in dataclasses.fields(hp.PixelSACHyperparams)]
    assert fields == sac_fields + ["autoencoder_lr"]
    configured = [name for name in fields if name not in hp.PER_RUN_HYPERPARAMS]
    assert [f.name for f in dataclasses.fields(HyperparamsConfig)] == configured
    assert [f.name for f in dataclasses.fields(SweepConfig)] == ["cost", "zip"] + configured


def test_module_entry_point_help():
    result = subprocess.run([sys.executable, "-m", "jaxsafe.train", "--help"], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0
    for flag in ["--env", "--algo", "--cost", "--num-envs", "--total-env-steps", "--seeds",
                 "--out", "--preset", "--resume", "--sweep.critic-lr", "--hparams.gamma"]:
        assert flag in result.stdout, flag


def test_tensorboard_reads_the_event_files(finished_run):
    # What `tensorboard --logdir` shows (the `tensorboard` extra installs it).
    accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    events = accumulator.EventAccumulator(os.path.join(finished_run, "tb"))
    events.Reload()
    tags = events.Tags()["scalars"]
    assert "train/success_rate" in tags and "runs/1/train/success_rate" in tags
    assert [e.step for e in events.Scalars("train/success_rate")] == [32, 64, 96]
    assert [e.step for e in events.Scalars("eval/success_rate")] == [64]
    means = [r["train/success_rate"] for r in _records(finished_run)]
    assert [e.value for e in events.Scalars("train/success_rate")] == pytest.approx(means)


def test_preset_differences_name_every_changed_field(capsys):
    from jaxsafe import presets

    diff = presets.differences("barrier_table54")
    assert diff["batch_size"] == (256, 1024)
    assert diff["num_envs"] == (1, 256)
    assert diff["hparams.init_temperature"] == (0.5, 0.1)
    assert "hparams.gamma" not in diff  # both 0.99
    assert "env" not in diff and "seed_list" not in diff
    assert presets.differences("barrier_state") == {}
    presets.main(["push_fast", "--base", "barrier_fast"])
    out = capsys.readouterr().out
    assert "push_fast vs barrier_fast" in out and "| `env` | FetchPushBarrier | FetchPush |" in out
    with pytest.raises(ValueError, match="unknown preset 'nope'"):
        presets.differences("nope")


def test_target_entropy_reaches_the_agent_and_is_checked():
    from jaxsafe.algos import registry

    config = TrainConfig.from_flat(target_entropy=-2.0)
    sac_config = registry.agent_fields(config.agent, registry.SACConfig)
    assert sac_config["target_entropy"] == -2.0
    assert registry.SACConfig(obs_dim=3, action_dim=4).target_entropy == -4.0
    with pytest.raises(ValueError, match="target_entropy must be a finite number, got nan"):
        TrainConfig.from_flat(target_entropy=float("nan"))
    with pytest.raises(ValueError, match="--target-entropy -2.0: supported by the state agent"):
        TrainConfig.from_flat(target_entropy=-2.0, pixels=True, algo="drq")


def _resolved_run_map(config):
    from jaxsafe import sweep
    from jaxsafe.config_checks import resolve_run_map

    runs = len(sweep.make_runs(config))
    return config.replace(run_map=resolve_run_map(config.run_map, config.pixels.enabled, runs))


@pytest.mark.parametrize(
    "preset, run_dir, flags",
    [
        (
            "push_her_wide",
            "benchmarks/results/push_her_wide_h100/run_3m",
            dict(seeds=3, target_success=0.95, max_train_seconds=400.0),
        ),
        (
            "barrier_her_wide",
            "benchmarks/results/barrier_her_scripted_all_h200",
            dict(
                cost="none",  # --sweep.cost replaces the preset's single mode
                sweep=SweepConfig(
                    cost=("reward", "safety_training", "safety_evaluation", "lagrangian")
                ),
                max_train_seconds=200.0,  # the last of its three calls
            ),
        ),
        (
            "barrier_her_scaled",
            "benchmarks/results/barrier_costscale_h200",
            dict(
                cost="none",
                sweep=SweepConfig(
                    cost=("reward", "safety_training", "safety_evaluation", "lagrangian"),
                    zip=True,
                    cost_scale=(4.0, 4.0, 1.0, 1.0),
                    init_lagrange=(0.0, 1.0, 0.0, 1.0),
                    lagrange_lr=(0.0, 0.0, 0.0, 0.001),
                    lagrange_start=(0.0, 0.0, 0.0, 47000.0),
                    cost_limit=(1.0, 1.0, 1.0, 0.5),
                ),
                checkpoint_at_eval=False,  # chained calls: one checkpoint per call
                checkpoint_minutes=0.0,
                # The recorded command gave the scale per mode (--sweep.cost-scale) only.
                hparams=dataclasses.replace(BARRIER_HER_SCALED.hparams, cost_scale=None),
                max_train_seconds=330.0,  # the last of its three calls
            ),
        ),
        (
            "barrier_her_explore",
            "benchmarks/results/barrier_frontier_h200",
            dict(
                cost="none",
                sweep=SweepConfig(cost=("none", "safety_training")),
                max_train_seconds=250.0,  # the last of its four calls
                eval_at_time_limit=False,  # given in the first call; --resume keeps it
            ),
        ),
        (
            "barrier_curriculum_r",
            "benchmarks/results/barrier_curriculum_presets_h200/curriculum_r",
            dict(max_train_seconds=470.0),
        ),
        (
            "barrier_curriculum_cost",
            "benchmarks/results/barrier_curriculum_presets_h200/table54",
            dict(
                cost="none",
                sweep=SweepConfig(
                    cost=("reward", "safety_training", "lagrangian"),
                    zip=True,
                    init_lagrange=(0.0, 1.0, 1.0),
                    lagrange_lr=(0.0, 0.0, 0.001),
                    lagrange_start=(0.0, 0.0, 40000.0),
                    cost_limit=(1.0, 1.0, 0.5),
                ),
                init_agent="/tmp/runs/cr",  # phase 1's run directory on the GPU machine
                init_agent_runs=(0, 0, 0, 1, 1, 1, 2, 2, 2),
                max_train_seconds=180.0,  # the second of its two calls
            ),
        ),
    ],
)
def test_a_measured_preset_is_the_configuration_of_its_recorded_run(preset, run_dir, flags):
    # A preset whose comment quotes a measurement must still be that run's configuration
    # (up to the flags given on its command line), or the comment describes another one.
    from jaxsafe.presets import get_preset
    from jaxsafe.program import load_run_config

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    recorded = load_run_config(os.path.join(root, run_dir))
    expected = get_preset(preset).replace(**flags)
    # Runs recorded before the run map existed read as run_map "vmap", which is what the
    # presets' "auto" resolves to for a one-device program of state agents.
    got, want = _resolved_run_map(recorded).to_flat(), _resolved_run_map(expected).to_flat()
    assert {k: got[k] for k in want if got[k] != want[k]} == {}


def test_compile_only_fills_the_cache_that_the_run_then_reads(tmp_path, capsys):
    # Subprocesses, each with its own cache directory (this process's cache is set once).
    cache, out = str(tmp_path / "cache"), str(tmp_path / "run")
    flags = [a for a in TINY_ARGS if a not in CACHE_ARGS]
    flags += ["--seeds", "1", "--final-eval-episodes", "12", "--no-tensorboard",
              "--compilation-cache", cache]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=REPO, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")

    def train_cli(*extra):
        result = subprocess.run([sys.executable, "-m", "jaxsafe.train", *flags, "--out", out,
                                 *extra], cwd=REPO, env=env, capture_output=True, text=True,
                                timeout=600)  # fmt: skip
        assert result.returncode == 0, result.stderr[-2000:]
        return result.stderr

    log = train_cli("--compile-only")
    assert "nothing trained" in log and not os.path.exists(out)
    entries = set(os.listdir(cache))
    # The training chunk (one run: the single map's chunk_one) and both evaluations.
    assert sum(e.startswith("jit_chunk_one-") for e in entries) == 1
    assert sum(e.startswith("jit_mapped-") for e in entries) == 2
    train_cli()
    assert os.path.exists(os.path.join(out, "final.json"))
    new = {e for e in set(os.listdir(cache)) - entries if e.startswith(("jit_chunk", "jit_mapped"))}
    assert not new, f"the run compiled {new} again"
    for bad, message in ((["--resume"], "drop --resume"),
                         (["--compilation-cache", "None"], "needs --compilation-cache")):  # fmt: skip
        assert train.main([*flags, "--out", out, "--compile-only", *bad]) == 1
        assert message in capsys.readouterr().err
