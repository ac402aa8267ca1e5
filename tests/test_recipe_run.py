"""A training run with the recipe options (--obs-norm, a C51 critic, --no-layer-norm):
the loop's observation statistics are those of every collected observation, and they
survive checkpoints, resume, re-evaluation, the best-actor store and the teacher."""

from __future__ import annotations

import json
import os
import shutil

import jax
import numpy as np
import pytest

from jaxsafe import evaluate, normalization, sweep, teacher, train
from jaxsafe import program as program_lib
from jaxsafe.algos.common import policy_params, with_policy_params
from jaxsafe.best_actors import BestActors
from jaxsafe.checkpoint import Checkpointer
from tests.probes import CACHE_ARGS, TINY_CLI_ARGS

jax.config.update("jax_compilation_cache_dir", os.path.join("/tmp", "jaxsafe_test_jax_cache"))

RECIPE_ARGS = TINY_CLI_ARGS + [
    "--obs-norm", "--num-atoms", "5", "--v-min", "-4", "--v-max", "1", "--no-layer-norm",
    "--eval-interval", "32", "--checkpoint-interval", "32", "--keep-checkpoints", "5",
    "--save-best-actors",
]  # fmt: skip


@pytest.fixture(scope="module")
def recipe_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("recipe"))
    assert train.main(RECIPE_ARGS + ["--out", out]) == 0
    with open(os.path.join(out, "final.json")) as f:
        return out, json.load(f)


def _full_state(run):
    """The last checkpoint with its replay buffer."""
    restored = program_lib.restore_run(run)
    checkpointer = Checkpointer(os.path.join(run, "checkpoints"))
    try:
        abstract = restored.program.sweep.abstract_state(
            sweep.run_keys(restored.runs), restored.state.hparams
        )
        state, _ = checkpointer.restore(abstract)
    finally:
        checkpointer.close()
    return restored, state


def test_statistics_are_those_of_every_collected_observation(recipe_run):
    run, final = recipe_run
    restored, state = _full_state(run)
    assert restored.config.agent.obs_norm and restored.config.agent.num_atoms == 5
    stats = state.agent.obs_norm
    obs = np.asarray(state.replay.data.obs, np.float64)  # [S, C, O]: raw observations
    for s in range(len(restored.runs)):
        size = int(state.replay.size[s])
        assert size == final["env_steps"] == int(stats.count[s]) == 96  # buffer holds all
        np.testing.assert_allclose(stats.mean[s], obs[s, :size].mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(
            normalization.RunningStats(stats.count[s], stats.mean[s], stats.m2[s]).variance,
            obs[s, :size].var(0),
            rtol=1e-4,
            atol=1e-8,
        )
    # The restored evaluation state (no buffer) has the same statistics.
    jax.tree.map(np.testing.assert_array_equal, restored.state.agent.obs_norm, stats)


def test_reevaluation_uses_the_saved_statistics(recipe_run):
    run, final = recipe_run
    assert evaluate.main([run]) == 0
    with open(os.path.join(run, "evaluation.json")) as f:
        (setting,) = json.load(f)["settings"]
    for again, first in zip(setting["runs"], final["runs"], strict=True):
        assert {k: v for k, v in again.items() if k.startswith("eval")} == {
            k: v for k, v in first.items() if k.startswith("eval")
        }
    # Those statistics matter: with fresh ones the same actor acts differently.
    restored = program_lib.restore_run(run)
    agent = restored.parts.agent
    agent_0 = jax.tree.map(lambda leaf: leaf[0], restored.state.agent)
    fresh = agent_0.replace(obs_norm=normalization.init_stats(agent.config.obs_dim))
    obs = restored.parts.observation_fn(jax.tree.map(lambda x: x[0], restored.state.env.obs))
    key = jax.random.PRNGKey(0)
    assert not np.allclose(agent.act(agent_0, obs, key, True), agent.act(fresh, obs, key, True))


def test_resume_with_statistics_equals_the_uninterrupted_run(recipe_run, tmp_path):
    run, final = recipe_run
    out = str(tmp_path / "resumed")
    shutil.copytree(run, out)
    shutil.rmtree(os.path.join(out, "checkpoints", "96"))
    assert train.main(["--out", out, "--resume", "--no-progress", *CACHE_ARGS]) == 0
    with open(os.path.join(out, "final.json")) as f:
        resumed = json.load(f)
    assert resumed["env_steps"] == 96
    for again, first in zip(resumed["runs"], final["runs"], strict=True):
        assert {k: v for k, v in again.items() if k.startswith("eval")} == {
            k: v for k, v in first.items() if k.startswith("eval")
        }


def test_best_actors_and_the_teacher_keep_the_statistics(recipe_run):
    run, _ = recipe_run
    restored = program_lib.restore_run(run)
    agent = restored.parts.agent
    store = BestActors(run)
    best = store.restore(policy_params(restored.state.agent))
    # Each run's best policy carries the statistics of its best evaluation's env step.
    assert set(best) == {"actor", "obs_norm"}
    np.testing.assert_array_equal(best["obs_norm"].count, store.read_meta()["env_steps"])
    obs = jax.random.normal(jax.random.PRNGKey(3), (agent.config.obs_dim,))
    key = jax.random.PRNGKey(0)
    for checkpoint, source in (("latest", restored.state.agent), ("best", None)):
        model, ensemble = program_lib.load_teacher(
            run, env="tests.probes:PointReach", checkpoint=checkpoint
        )
        if source is None:
            source = with_policy_params(restored.state.agent, best)
        actions = teacher.member_actions(model, ensemble, obs)
        for i in range(len(restored.runs)):
            agent_i = jax.tree.map(lambda leaf, i=i: leaf[i], source)
            np.testing.assert_allclose(
                actions[i], agent.act(agent_i, obs, key, True), rtol=1e-6, atol=1e-7
            )


def test_load_policy_applies_the_observation_statistics(recipe_run):
    # The loaded policy normalises with the run's statistics (else its actions, and so
    # the replayed final evaluation, would differ); its best actor carries its own.
    import jaxsafe
    from tests.test_evaluate_cli import assert_policies_replay_final_evaluation

    run, final = recipe_run
    assert_policies_replay_final_evaluation(run, final)
    policy = jaxsafe.load_policy(run)
    assert policy.agent_state.obs_norm is not None and int(policy.agent_state.obs_norm.count) == 96
    best = jaxsafe.load_policy(run, best_actor=True)
    step = BestActors(run).read_meta()["env_steps"][0]
    assert int(best.agent_state.obs_norm.count) == step
