"""``--init-agent``: a program's agents from another run's (``jaxsafe.warm_start``)."""

from __future__ import annotations

import functools
import json
import os

import jax
import numpy as np
import pytest

from jaxsafe import export, train, warm_start
from jaxsafe import program as program_lib
from jaxsafe.config import HyperparamsConfig, SweepConfig
from jaxsafe.rundir import RunDirError
from tests.probes import tiny_train_config

jax.config.update("jax_compilation_cache_dir", os.path.join("/tmp", "jaxsafe_test_jax_cache"))

# Two runs with a cost critic (per_run: every run has a multiplier too).
SOURCE = tiny_train_config(
    seeds=2, obs_norm=True, sweep=SweepConfig(cost=("safety_training",)), eval_interval=0,
    hparams=HyperparamsConfig(init_lagrange=0.5),
)  # fmt: skip


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def _rows(tree, runs):
    """``tree``'s leaves at these positions of the run axis (the source run of each run)."""
    return jax.tree.map(lambda x: np.asarray(x)[np.array(runs)], tree)


def _assert_equal(a, b):
    for x, y in zip(_leaves(a), _leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def source_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("warm") / "source")
    train.run(SOURCE, out, tensorboard=False, progress=False)
    return out


def _fresh(config):
    program = program_lib.build(config)
    return program, program.sweep.init(program.keys, program.hparams)


def test_warm_start_copies_the_networks_and_keeps_the_rest(source_dir):
    restored = program_lib.restore_for_actors(source_dir, best_actors=False)
    src = restored.state.agent
    # Swapped runs and another multiplier: the mapping and the new run's own values.
    config = SOURCE.replace(
        hparams=HyperparamsConfig(init_lagrange=0.5), init_agent=source_dir,
        init_agent_runs=(1, 0),
    )  # fmt: skip
    program, fresh = _fresh(config)
    state, described = warm_start.warm_start(fresh, program.runs, source_dir, (1, 0))
    agent = jax.device_get(state.agent)
    pick = functools.partial(_rows, runs=(1, 0))
    _assert_equal(agent.actor.params, pick(src.actor.params))
    _assert_equal(agent.critic.params, pick(src.critic.params))
    _assert_equal(agent.cost_critic.params, pick(src.cost_critic.params))
    _assert_equal(agent.log_alpha.params, pick(src.log_alpha.params))
    _assert_equal(agent.obs_norm, pick(src.obs_norm))
    # Targets: the copied critics; optimisers, multiplier and counter: the fresh ones.
    _assert_equal(agent.critic_target, pick(src.critic.params))
    _assert_equal(agent.cost_critic_target, pick(src.cost_critic.params))
    _assert_equal(agent.actor.opt_state, fresh.agent.actor.opt_state)
    _assert_equal(agent.lagrange, fresh.agent.lagrange)
    _assert_equal(agent.update_step, fresh.agent.update_step)
    assert not np.array_equal(
        np.asarray(jax.tree.leaves(src.actor.params)[0]), np.asarray(jax.tree.leaves(fresh.agent.actor.params)[0])
    )  # the copy is not the fresh init by chance
    assert described["source_runs"] == [restored.runs[1].name, restored.runs[0].name]
    assert described["source_env_steps"] == restored.step


def test_an_evaluation_only_export_gives_the_same_start(source_dir, tmp_path):
    out = str(tmp_path / "export")
    assert export.main([source_dir, out, "--evaluation-only"]) == 0
    program, fresh = _fresh(SOURCE.replace(init_agent=source_dir))
    from_checkpoint, _ = warm_start.warm_start(fresh, program.runs, source_dir, ())
    from_export, _ = warm_start.warm_start(fresh, program.runs, out, ())
    _assert_equal(from_checkpoint.agent, from_export.agent)


def test_train_from_a_source_and_the_errors(source_dir, tmp_path):
    out = str(tmp_path / "tuned")
    config = SOURCE.replace(init_agent=source_dir, total_env_steps=32)
    final = train.run(config, out, tensorboard=False, progress=False)
    assert final["status"] == "finished"
    with open(os.path.join(out, "init_agent.json")) as f:
        assert json.load(f)["source_runs"] == [r["name"] for r in final["runs"]]
    with pytest.raises(RunDirError, match="is --out itself"):
        train.run(config, source_dir, overwrite=True, tensorboard=False, progress=False)
    assert os.path.exists(os.path.join(source_dir, "final.json"))
    with pytest.raises(ValueError, match="has 2 runs and the source 2|--init-agent-runs lists 3"):
        warm_start.source_runs((0, 1, 1), 2, 2)
    with pytest.raises(ValueError, match="this program has 3 runs and the source 2"):
        warm_start.source_runs((), 3, 2)
    with pytest.raises(ValueError, match=r"--init-agent-runs \[5\]: the source has runs 0..1"):
        warm_start.source_runs((0, 5), 2, 2)
    with pytest.raises(ValueError, match="needs --init-agent"):
        SOURCE.replace(init_agent_runs=(0, 1))
    with pytest.raises(FileNotFoundError, match="no checkpoints/ and no evaluation_state/"):
        program, fresh = _fresh(SOURCE)
        warm_start.warm_start(fresh, program.runs, str(tmp_path), ())
    # Other networks: the leaf and both shapes are named.
    wide = SOURCE.replace(hidden_dims=(32,), init_agent=source_dir)
    program, fresh = _fresh(wide)
    with pytest.raises(ValueError, match=r"agent\.actor\.params.* has shape"):
        warm_start.warm_start(fresh, program.runs, source_dir, ())


def test_merge_rules_on_small_trees():
    new = {"actor": {"params": np.zeros(2), "opt_state": np.ones(2)}, "actor_target": np.zeros(2),
           "lagrange": np.full(1, 3.0), "update_step": np.zeros(()), "obs_norm": None}  # fmt: skip
    src = {"actor": {"params": np.full(2, 7.0), "opt_state": np.full(2, 9.0)},
           "actor_target": np.full(2, 5.0), "lagrange": np.zeros(1), "update_step": np.full((), 4.0),
           "obs_norm": None}  # fmt: skip
    merged = warm_start.merge_agent(new, src)
    np.testing.assert_array_equal(merged["actor"]["params"], [7, 7])
    np.testing.assert_array_equal(merged["actor"]["opt_state"], [1, 1])
    np.testing.assert_array_equal(merged["actor_target"], [7, 7])  # the copied online params
    np.testing.assert_array_equal(merged["lagrange"], [3])
    assert merged["update_step"] == 0
    with pytest.raises(ValueError, match="exists in only one"):
        warm_start.merge_agent(new, {**src, "obs_norm": np.zeros(2)})


def test_a_warm_start_without_updates_evaluates_as_its_source(tmp_path):
    """No gradient update runs (every env step is a warm-up step), so the final evaluation
    acts with the copied actors and equals the source's, run by run. (Without --obs-norm:
    the statistics would move with the new run's observations.)"""
    plain = SOURCE.replace(obs_norm=False)
    source_dir = str(tmp_path / "plain")
    source = train.run(plain, source_dir, tensorboard=False, progress=False)
    config = plain.replace(init_agent=source_dir, total_env_steps=16, init_steps=64)
    with pytest.raises(ValueError, match="obs_norm"):  # one side normalises its inputs
        train.run(config.replace(obs_norm=True), str(tmp_path / "other"), tensorboard=False,
                  progress=False)  # fmt: skip
    final = train.run(config, str(tmp_path / "same"), tensorboard=False, progress=False)
    for ours, theirs in zip(final["runs"], source["runs"], strict=True):
        for key in ("eval/success_rate", "eval/episode_return", "eval/episode_cost"):
            assert ours[key] == pytest.approx(theirs[key], rel=1e-6, abs=1e-6), key


def test_the_curriculum_starts_every_mode_of_a_seed_from_its_safety_evaluation_agent(tmp_path):
    """Table 5.4's curriculum (presets barrier_curriculum_r, barrier_curriculum_cost): a
    one-mode safety_evaluation program (r alone, the cost critic trained) is the source of a
    --sweep.zip --sweep.cost reward safety_training lagrangian program, each seed's agent
    starting its three modes; the Lagrangian keeps its own multiplier and controller
    settings (training from a merged state: test_train_from_a_source_and_the_errors)."""
    quick = dict(obs_norm=True, final_eval_episodes=8, num_eval_envs=8)
    phase1 = tiny_train_config(seeds=2, cost="safety_evaluation", **quick)
    source_dir = str(tmp_path / "r")
    train.run(phase1, source_dir, tensorboard=False, progress=False)
    runs = (0, 0, 0, 1, 1, 1)
    sweep = SweepConfig(
        zip=True, cost=("reward", "safety_training", "lagrangian"), init_lagrange=(0.0, 1.0, 1.0),
        lagrange_lr=(0.0, 0.0, 0.001), cost_limit=(1.0, 1.0, 0.5),
    )  # fmt: skip
    phase2 = tiny_train_config(seeds=2, sweep=sweep, **quick, init_agent=source_dir, init_agent_runs=runs)
    program, fresh = _fresh(phase2)
    assert [(r.seed_index, r.cost) for r in program.runs] == [
        (s, c) for s in (0, 1) for c in ("reward", "safety_training", "lagrangian")]  # fmt: skip
    state, described = warm_start.warm_start(fresh, program.runs, source_dir, runs)
    src = program_lib.restore_for_actors(source_dir, best_actors=False)
    pick = functools.partial(_rows, runs=runs)
    agent = jax.device_get(state.agent)
    _assert_equal(agent.actor.params, pick(src.state.agent.actor.params))
    _assert_equal(agent.cost_critic.params, pick(src.state.agent.cost_critic.params))
    _assert_equal(agent.lagrange, fresh.agent.lagrange)
    assert [s.split(",")[0] for s in described["source_runs"]] == [src.runs[i].name for i in runs]
    # The merged state trains: a few updates of all six runs from the warm start.
    final = train.run(phase2.replace(total_env_steps=48), str(tmp_path / "rc"), tensorboard=False, progress=False)
    assert final["status"] == "finished" and len(final["runs"]) == 6
