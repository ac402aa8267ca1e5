"""Cost mode as a sweep axis (``--sweep.cost``): run table, program equivalence, CLI output.

The key check: run r of the one compiled ``per_run`` program (all five cost modes, vmapped)
equals the dedicated single-mode program of its mode, for the whole training loop (agent,
env, replay, metrics) and its evaluation.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe import program as program_lib
from jaxsafe import sweep, train
from jaxsafe.algos import registry
from jaxsafe.config import HyperparamsConfig, SweepConfig
from jaxsafe.evaluation import default_policy, make_evaluate
from tests.probes import PointReach, tiny_train_config

jax.config.update("jax_compilation_cache_dir", os.path.join("/tmp", "jaxsafe_test_jax_cache"))

MODES = ("none", "reward", "safety_training", "safety_evaluation", "lagrangian")
TINY = tiny_train_config(
    seeds=1,
    seed=3,
    # lagrangian runs use their own start and step; reward_weight != 1 must reach only
    # the reward run; a loose threshold makes the selector pick among candidates.
    hparams=HyperparamsConfig(
        actor_lr=1e-3,
        critic_lr=1e-3,
        alpha_lr=1e-3,
        gamma=0.95,
        init_temperature=0.1,
        reward_weight=0.7,
        cost_weight=2.0,
        init_lagrange=0.5,
        lagrange_lr=0.05,
        cost_limit=0.0,
        safety_threshold=1.0,
    ),
)
MIXED = TINY.replace(sweep=SweepConfig(cost=MODES))


def assert_trees_close(a, b, rtol=1e-4, atol=1e-5):
    leaves_a, tree_a = jax.tree_util.tree_flatten_with_path(a)
    leaves_b, tree_b = jax.tree.flatten(b)
    assert tree_a == tree_b
    for (path, x), y in zip(leaves_a, leaves_b, strict=True):
        x, y, name = np.asarray(x), np.asarray(y), jax.tree_util.keystr(path)
        assert x.shape == y.shape and x.dtype == y.dtype, name
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=rtol, atol=atol, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)


def _hparams(config):
    runs = sweep.make_runs(config)
    return runs, sweep.make_run_hyperparams(config, runs, registry.get_algo("sac"))


def _evaluator(env, agent, policy):
    evaluate = make_evaluate(env, agent, num_episodes=4, num_envs=4, policy=policy)
    return jax.jit(jax.vmap(evaluate))


def _two_chunks(config, env):
    """Two training chunks of ``config``'s vmapped program: its parts, run table, state and
    the second chunk's metrics."""
    parts = program_lib.make_train_parts(config, env)
    program = sweep.make_sweep(parts.init, parts.train_chunk)
    runs, hparams = _hparams(config)
    state = program.init(sweep.run_keys(runs), hparams)
    state, _ = program.train_chunk(state)
    state, metrics = program.train_chunk(state)
    return parts, runs, state, metrics


@pytest.fixture(scope="module")
def mixed():
    """Two chunks of the one vmapped program over the five modes, and its evaluation."""
    env = PointReach()
    parts, runs, state, metrics = _two_chunks(MIXED, env)
    keys = jnp.stack([jax.random.PRNGKey(11)] * len(runs))
    policy = default_policy(MIXED.agent_cost_mode)
    evaluation = _evaluator(env, parts.agent, policy)(state.agent, state.hparams, keys)
    return dict(runs=runs, state=state, metrics=metrics, evaluation=evaluation, policy=policy)


def test_run_table_is_seed_major_over_cost_modes_and_grid():
    config = TINY.replace(
        seeds=2,
        sweep=SweepConfig(cost=("reward", "lagrangian"), critic_lr=(1e-4, 3e-4)),
    )
    runs = sweep.make_runs(config)
    assert [(r.seed, r.cost, r.grid["critic_lr"]) for r in runs] == [
        (seed, cost, lr)
        for seed in (3, 4)
        for cost in ("reward", "lagrangian")
        for lr in (1e-4, 3e-4)
    ]
    assert runs[5].name == "seed4,cost=reward,critic_lr=0.0003"
    assert runs[5].setting == "cost=reward,critic_lr=0.0003"
    assert config.agent_cost_mode == "per_run"
    # Without --sweep.cost nothing changes: the program's cost mode, names without it.
    plain = sweep.make_runs(TINY.replace(cost="safety_training"))
    assert [(r.name, r.cost, r.cost_swept) for r in plain] == [("seed3", "safety_training", False)]


def test_run_hyperparams_follow_each_runs_cost_mode():
    runs, hparams = _hparams(MIXED)
    values = jax.tree.map(np.asarray, hparams)
    assert [r.cost for r in runs] == list(MODES)
    np.testing.assert_array_equal(values.cost_shaping, [0, 1, 0, 0, 0])
    np.testing.assert_array_equal(values.safety_selector, [0, 0, 0, 1, 0])
    np.testing.assert_array_equal(values.init_lagrange, [0, 0, 1, 0, 0.5])
    np.testing.assert_allclose(values.lagrange_lr, [0, 0, 0, 0, 0.05])
    np.testing.assert_allclose(values.lagrange_kp, [0, 0, 0, 0, 0])  # fixed modes' multiplier stays
    np.testing.assert_allclose(values.lagrange_start, [0, 0, 0, 0, 0])
    np.testing.assert_allclose(values.reward_weight, [0.7] * 5)  # only the reward run reads it
    np.testing.assert_array_equal(values.cost_entropy, [1, 1, 1, 1, 0])  # a lagrangian default


def test_the_lagrangian_default_of_cost_entropy_yields_to_the_users_value():
    single = jax.tree.map(np.asarray, _hparams(TINY.replace(cost="lagrangian"))[1])
    np.testing.assert_array_equal(single.cost_entropy, [0])  # single-mode programs too
    set_ = MIXED.replace(hparams=dataclasses.replace(TINY.hparams, cost_entropy=1.0))
    np.testing.assert_array_equal(np.asarray(_hparams(set_)[1].cost_entropy), [1] * 5)
    swept = TINY.replace(sweep=SweepConfig(cost=("safety_training", "lagrangian"), cost_entropy=(0.0, 1.0)))
    runs, values = _hparams(swept)
    assert [(r.cost, r.grid["cost_entropy"]) for r in runs] == [
        ("safety_training", 0.0), ("safety_training", 1.0), ("lagrangian", 0.0), ("lagrangian", 1.0)
    ]
    np.testing.assert_array_equal(np.asarray(values.cost_entropy), [0, 1, 0, 1])


def test_bad_combinations_give_clear_errors(tmp_path, capsys):
    with pytest.raises(ValueError, match="both set the cost mode"):
        MIXED.replace(cost="reward")
    with pytest.raises(ValueError, match=r"unknown cost mode\(s\) \['penalty'\]"):
        SweepConfig(cost=("reward", "penalty"))  # constructs; the TrainConfig checks
        TINY.replace(sweep=SweepConfig(cost=("reward", "penalty")))
    with pytest.raises(ValueError, match="twice"):
        TINY.replace(sweep=SweepConfig(cost=("reward", "reward")))
    # A mode that fixes a swept hyper-parameter: the run would not have its named value.
    clash = TINY.replace(
        sweep=SweepConfig(cost=("safety_training", "lagrangian"), lagrange_lr=(1e-3, 1e-2))
    )
    with pytest.raises(ValueError, match="--sweep.lagrange-lr cannot be combined"):
        _hparams(clash)
    _hparams(
        clash.replace(sweep=SweepConfig(cost=("lagrangian",), lagrange_lr=(1e-3,)))
    )
    pid = TINY.replace(sweep=SweepConfig(cost=("reward", "lagrangian"), lagrange_kp=(0.0, 1.0)))
    with pytest.raises(ValueError, match="--sweep.lagrange-kp cannot be combined"):
        _hparams(pid)
    delay = TINY.replace(sweep=SweepConfig(cost=("none", "lagrangian"), lagrange_start=(0.0, 9.0)))
    with pytest.raises(ValueError, match="--sweep.lagrange-start cannot be combined"):
        _hparams(delay)
    # The pixel agents train several cost modes in one program too; an agent registered
    # without per-mode hyper-parameters is refused, naming the modes it can train one by one.
    pixel = MIXED.replace(pixels=True)
    spec = registry.get_algo("sac", pixels=True)
    registry.check_cost_modes(pixel, spec)
    with pytest.raises(ValueError, match="cannot train several cost modes") as info:
        registry.check_cost_modes(pixel, spec._replace(cost_mode_hyperparams=None))
    assert "safety_evaluation" in str(info.value)
    # Through the CLI: status 1 (2 for names tyro rejects) with the reason on stderr.
    for args, status, text in [
        (["--cost", "reward", "--sweep.cost", "reward", "lagrangian"], 1, "both set the cost mode"),
        (["--sweep.cost", "reward", "penalty"], 2, "penalty"),
    ]:
        try:
            result = train.main(args + ["--out", str(tmp_path), "--no-progress"])
        except SystemExit as error:
            result = error.code
        assert result == status, args
        assert text in capsys.readouterr().err, args


def test_preset_cost_gives_way_to_sweep_cost():
    args = train.parse_args(["--preset", "barrier_state", "--sweep.cost", "reward", "lagrangian"])
    assert args.config.agent.cost == "none" and args.config.sweep.cost == ("reward", "lagrangian")
    assert train.parse_args(["--preset", "barrier_state"]).config.agent.cost == "reward"


@pytest.mark.slow
@pytest.mark.parametrize("mode", MODES)
def test_mixed_program_run_equals_the_dedicated_program(mixed, mode):
    config = TINY.replace(cost=mode)
    env = PointReach()
    parts = program_lib.make_train_parts(config, env)
    runs, hparams = _hparams(config)
    state = jax.jit(parts.init)(
        jax.random.PRNGKey(runs[0].seed), jax.tree.map(lambda x: x[0], hparams)
    )
    chunk = jax.jit(parts.train_chunk)
    state, _ = chunk(state)
    state, metrics = chunk(state)

    run = MODES.index(mode)
    assert mixed["runs"][run].cost == mode
    mixed_state = sweep.select_run(mixed["state"], run)
    # Env, replay, counters and episode statistics: the whole trajectory is the same.
    for field in ("env", "replay", "key", "iteration", "episodes"):
        assert_trees_close(getattr(mixed_state, field), getattr(state, field))
    agent, dedicated = mixed_state.agent, state.agent
    for field in ("actor", "critic", "critic_target", "log_alpha", "update_step"):
        assert_trees_close(getattr(agent, field), getattr(dedicated, field))
    if dedicated.cost_critic is not None:
        assert_trees_close(agent.cost_critic, dedicated.cost_critic)
    if dedicated.lagrange is not None:
        assert_trees_close(agent.lagrange, dedicated.lagrange)
    for key, value in metrics.items():
        np.testing.assert_allclose(
            mixed["metrics"][key][run], value, rtol=1e-4, atol=1e-5, err_msg=key
        )

    # Evaluation with the run's own policy (selector only for safety_evaluation).
    if mode in ("none", "safety_evaluation"):
        evaluate = _evaluator(env, parts.agent, default_policy(mode))
        batched = jax.tree.map(lambda x: x[None], (state.agent, state.hparams))
        expected = evaluate(*batched, jax.random.PRNGKey(11)[None])
        for key, value in expected.items():
            np.testing.assert_allclose(
                mixed["evaluation"][key][run], value[0], rtol=1e-4, atol=1e-5, err_msg=key
            )


def test_at_cost_factor_0_the_cost_modes_that_train_a_cost_critic_make_the_same_updates():
    """The Table 5.4 curriculum's first phase: with the cost's factor 0 (r alone), reward and
    safety_training runs are safety_evaluation runs (barrier_curriculum_r trains that mode
    for them), to the last bit, the cost critics included."""
    plain = tiny_train_config(seeds=1)
    config = plain.replace(
        sweep=SweepConfig(cost=("safety_evaluation", "reward", "safety_training")),
        hparams=dataclasses.replace(plain.hparams, cost_scale=0.0),
    )
    _, _, state, metrics = _two_chunks(config, PointReach())
    assert int(np.asarray(state.agent.update_step)[0]) > 0 and float(metrics["train/cost_scale"][0]) == 0.0
    for field in ("actor", "critic", "cost_critic", "log_alpha"):
        for leaf in jax.tree.leaves(getattr(state.agent, field)):
            leaf = np.asarray(leaf)
            np.testing.assert_array_equal(leaf[1], leaf[0], err_msg=f"reward {field}")
            np.testing.assert_array_equal(leaf[2], leaf[0], err_msg=f"safety_training {field}")


TINY_ARGS = [
    "--env", "tests.probes:PointReach", "--network", "modern", "--feature-dim", "8",
    "--hidden-dims", "16", "--num-envs", "4", "--total-env-steps", "64", "--batch-size", "8",
    "--replay-capacity", "256", "--updates-per-iteration", "1", "--init-steps", "16",
    "--log-interval", "32", "--eval-interval", "32", "--eval-episodes", "4",
    "--final-eval-episodes", "8", "--num-eval-envs", "4", "--seeds", "2", "--no-progress",
    "--compilation-cache", "/tmp/jaxsafe_test_jax_cache",
]  # fmt: skip
CLI_MODES = ["reward", "safety_training", "safety_evaluation", "lagrangian"]


@pytest.mark.slow
def test_cli_trains_the_cost_modes_in_one_program_and_groups_final_json(tmp_path):
    out = str(tmp_path)
    assert train.main(TINY_ARGS + ["--sweep.cost", *CLI_MODES, "--out", out]) == 0
    with open(os.path.join(out, "config.json")) as f:
        config_json = json.load(f)
    runs = config_json["runs"]
    expected = [(seed, mode) for seed in (0, 1) for mode in CLI_MODES]
    assert [(r["seed"], r["cost"]) for r in runs] == expected
    assert runs[2]["name"] == "seed0,cost=safety_evaluation"
    assert [h["safety_selector"] for h in config_json["hyperparams"]] == [0, 0, 1, 0] * 2

    with open(os.path.join(out, "metrics.jsonl")) as f:
        records = [json.loads(line) for line in f]
    assert [r["env_steps"] for r in records] == [32, 64]
    for record in records:  # per_run lists stay aligned with the 8 runs
        assert all(len(v) == 8 for v in record["per_run"].values())
        assert len(record["per_run"]["eval/success_rate"]) == 8

    with open(os.path.join(out, "final.json")) as f:
        final = json.load(f)
    assert final["policy"] == "per_run" and len(final["runs"]) == 8
    for run, (seed, mode) in zip(final["runs"], expected, strict=True):
        assert (run["seed"], run["cost_mode"]) == (seed, mode)
        assert run["policy"] == ("safety" if mode == "safety_evaluation" else "deterministic")
        assert ("eval_deterministic/success_rate" in run) == (mode == "safety_evaluation")
        assert ("eval/episode_return_minus_cost" in run) == (mode == "reward")
    assert list(final["by_cost_mode"]) == CLI_MODES
    assert "by_setting" not in final  # no hyper-parameter grid
    for i, mode in enumerate(CLI_MODES):
        group = final["by_cost_mode"][mode]
        assert group["runs"] == [i, i + 4] and group["seeds"] == [0, 1]
        members = [final["runs"][j] for j in group["runs"]]
        for key, value in group["mean"].items():
            assert value == pytest.approx(np.mean([m[key] for m in members])), (mode, key)
    assert "eval_deterministic/episode_cost" in final["by_cost_mode"]["safety_evaluation"]["mean"]
    reward = final["by_cost_mode"]["reward"]["mean"]
    assert reward["eval/episode_return_minus_cost"] == pytest.approx(
        reward["eval/episode_return"] - reward["eval/episode_cost"]
    )
    # The mean over all runs keeps only the metrics that every run has.
    assert "eval/success_rate" in final["mean"]
    assert "eval_deterministic/success_rate" not in final["mean"]
