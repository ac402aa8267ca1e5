"""The teacher-imitation term of the actor loss (``--hparams.imitation-weight``, a jaxsafe
extension): its known value and gradient, the teacher's action and confidence at s_t in
the replay, weight 0 as the program without the term, and the term pulling the actor
towards the teacher where the critic alone does not."""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe import program as program_lib
from jaxsafe import teacher, train
from jaxsafe.algos import registry
from jaxsafe.algos.common import imitation_loss
from jaxsafe.config import FAST_REACH_HPARAMS, HyperparamsConfig, SweepConfig
from jaxsafe.envs.base import flatten_obs
from tests.probes import TINY_CLI_ARGS, PointReach, tiny_train_config

jax.config.update("jax_compilation_cache_dir", os.path.join("/tmp", "jaxsafe_test_jax_cache"))


def test_the_term_and_its_gradient_by_hand():
    rng = np.random.default_rng(0)
    mu = rng.normal(size=(5, 4)).astype(np.float32)
    target_action = rng.uniform(-1, 1, size=(5, 4)).astype(np.float32)
    confidence = rng.uniform(0.2, 1.0, size=(5,)).astype(np.float32)
    q_pi = rng.normal(scale=10.0, size=(5,)).astype(np.float32)
    loss, error = imitation_loss(jnp.asarray(mu), jnp.asarray(q_pi), (target_action, confidence, 2.0))
    # c * mean over x, y, z (not the gripper) of the squared error, over the largest MSE 4.
    expected_error = confidence * np.mean((np.tanh(mu)[:, :3] - target_action[:, :3]) ** 2, 1) / 4
    np.testing.assert_allclose(error, expected_error, rtol=1e-5)
    np.testing.assert_allclose(loss, 2.0 * np.mean(np.abs(q_pi)) * expected_error.mean(), rtol=1e-5)
    # The Q scale carries no gradient, the gripper's dimension none either.
    grad_mu, grad_q = jax.grad(lambda m, q: imitation_loss(m, q, (target_action, confidence, 2.0))[0],
                               argnums=(0, 1))(jnp.asarray(mu), jnp.asarray(q_pi))  # fmt: skip
    np.testing.assert_array_equal(grad_q, 0.0)
    np.testing.assert_array_equal(grad_mu[:, 3], 0.0)
    assert np.all(np.abs(grad_mu[:, :3]) > 0)


@pytest.fixture(scope="module")
def teacher_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("teacher"))
    assert train.main(TINY_CLI_ARGS + ["--seeds", "3", "--out", out]) == 0  # 3 members
    return out


def _student(teacher_run, **overrides):
    base = dict(teacher=teacher_run, chunk_length=6, total_env_steps=48)
    return tiny_train_config(**(base | overrides))


def _first_run(config, chunks=2):
    """Every run of ``config`` on PointReach after ``chunks`` chunks: (state, metrics)."""
    program = program_lib.build(config)
    state = program.sweep.init(program.keys, program.hparams)
    for _ in range(chunks):
        state, metrics = program.sweep.train_chunk(state)
    return jax.device_get(state), jax.device_get(metrics)


def test_the_replay_holds_the_teachers_mean_action_and_confidence_at_s_t(teacher_run):
    config = _student(teacher_run, hparams=dataclasses.replace(FAST_REACH_HPARAMS, imitation_weight=1.0))
    assert config.imitates_teacher
    parts = program_lib.make_train_parts(config, PointReach())
    hparams = registry.get_algo("sac").make_hyperparams(imitation_weight=1.0)
    state = jax.jit(parts.init)(jax.random.PRNGKey(3), hparams)
    before = state.env.obs
    state, metrics = jax.jit(parts.train_chunk)(state)
    model, ensemble = program_lib.load_teacher(teacher_run)
    data, size = state.replay.data, int(state.replay.size)
    assert size == 24 and model.num_members == 3
    # Row 0 (the first iteration's 4 envs) was stored from the reset observations.
    first = flatten_obs(before)
    actions = jax.vmap(lambda o: teacher.member_actions(model, ensemble, o))(first)
    np.testing.assert_allclose(data.teacher_action[:4], actions.mean(axis=1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(data.teacher_confidence[:4], jax.vmap(teacher.confidence)(actions),
                               rtol=1e-5)  # fmt: skip
    # Every stored step: the teacher's at that step's obs.
    every = jax.vmap(lambda o: teacher.imitation_target(model, ensemble, o))(data.obs[:size])
    np.testing.assert_allclose(data.teacher_action[:size], every[0], rtol=1e-5, atol=1e-6)
    assert np.all(np.asarray(data.teacher_confidence[:size]) < 1.0)  # 3 members disagree
    assert float(metrics["train/updates"]) > 0
    assert 0.0 < float(metrics["train/imitation_error"]) < 1.0


def test_without_the_weight_nothing_is_stored_and_a_zero_run_trains_as_without_it(teacher_run):
    plain = _student(teacher_run)
    assert not plain.imitates_teacher
    assert not _student(teacher_run, sweep=SweepConfig(imitation_weight=(0.0,))).imitates_teacher
    without, _ = _first_run(plain)
    assert without.replay.data.teacher_action is None
    swept, _ = _first_run(_student(teacher_run, sweep=SweepConfig(imitation_weight=(0.0, 4.0))))
    assert swept.replay.data.teacher_action is not None
    # Run 0 (weight 0) of the sweep against the plain program's run (the same seed): the
    # same updates up to XLA's rounding of another graph.
    zero, four = np.array([0]), np.array([1])
    for a, b in zip(jax.tree.leaves(swept.agent), jax.tree.leaves(without.agent), strict=True):
        np.testing.assert_allclose(np.asarray(a)[zero], b, rtol=1e-5, atol=1e-6)
    first = lambda s: np.asarray(jax.tree.leaves(s.agent.actor.params)[0])  # noqa: E731
    assert not np.allclose(first(swept)[four], first(without))


def test_the_term_brings_the_actor_to_the_teacher(teacher_run):
    """alpha 0 (no Preference Reward): only the imitation term knows the teacher. Over the
    same 288 env steps a weight-8 run ends far closer to the teacher's actions."""
    config = _student(teacher_run, total_env_steps=288, chunk_length=24,
                      sweep=SweepConfig(imitation_weight=(0.0, 8.0)), seeds=1)  # fmt: skip
    _, metrics = _first_run(config, chunks=3)
    error = np.asarray(metrics["train/imitation_error"])  # per run, the last chunk's
    assert error.shape == (2,)
    assert error[1] < 0.5 * error[0], error


def test_a_pixel_student_imitates_from_its_state_part(teacher_run):
    """DrQ on the pixel probe: the replay keeps the one-member teacher's action for the
    state entries of each stored step (confidence 1), and the actor's update reads it."""
    from tests.pixel_probes import PixelPointReach, pixel_student_config

    config = pixel_student_config(teacher_run, imitation_weight=1.0)
    model, one = program_lib.load_teacher(teacher_run, members=[2])
    env = PixelPointReach(cost_center=None)
    parts = program_lib.make_train_parts(config, env, teacher=(model, one))
    hparams = registry.get_algo("drq", True).make_hyperparams(imitation_weight=1.0)
    state = jax.jit(parts.init)(jax.random.PRNGKey(0), hparams)
    first = flatten_obs(state.env.obs)
    state, metrics = jax.jit(parts.train_chunk)(state)
    stored = parts.replay.gather(state.replay, jnp.arange(4))  # the first env step
    taught = jax.vmap(lambda o: teacher.member_actions(model, one, o)[0])(first)
    np.testing.assert_allclose(stored.teacher_action, taught, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(stored.teacher_confidence, 1.0)
    assert float(metrics["train/updates"]) > 0
    assert 0.0 < float(metrics["train/imitation_error"]) < 1.0


def test_a_resumed_imitation_run_equals_the_uninterrupted_one(teacher_run, tmp_path):
    """The teacher's stored actions and confidences go through a checkpoint and back."""
    from jaxsafe.checkpoint import Checkpointer
    from tests.test_loop import assert_trees_close

    program = program_lib.build(_student(teacher_run, sweep=SweepConfig(imitation_weight=(0.0, 4.0))))
    straight = program.sweep.init(program.keys, program.hparams)
    for _ in range(3):
        straight, straight_metrics = program.sweep.train_chunk(straight)
    state = program.sweep.init(program.keys, program.hparams)
    state, _ = program.sweep.train_chunk(state)
    checkpointer = Checkpointer(str(tmp_path / "ckpt"))
    checkpointer.save(int(state.env_steps.value()), state, {})
    del state
    state, _ = checkpointer.restore(program.sweep.abstract_state(program.keys, program.hparams))
    assert state.replay.data.teacher_action is not None
    for _ in range(2):
        state, metrics = program.sweep.train_chunk(state)
    assert_trees_close(state, straight, rtol=0, atol=0)
    np.testing.assert_array_equal(metrics["train/imitation_error"], straight_metrics["train/imitation_error"])


def test_bad_weights_are_refused(teacher_run):
    with pytest.raises(ValueError, match="imitation_weight 2 needs --teacher RUN"):
        tiny_train_config(hparams=HyperparamsConfig(imitation_weight=2.0))
    with pytest.raises(ValueError, match=r"--sweep.imitation-weight -1: imitation_weight must be >= 0"):
        _student(teacher_run, sweep=SweepConfig(imitation_weight=(0.0, -1.0)))
    # the sweep's values are the runs' weights: a swept 0 0 over --hparams 2 stores nothing
    # and needs no teacher (one rule for both, config_checks.imitation_weights)
    zeros = tiny_train_config(
        hparams=HyperparamsConfig(imitation_weight=2.0), sweep=SweepConfig(imitation_weight=(0.0, 0.0))
    )
    assert not zeros.imitates_teacher
    assert _student(teacher_run, sweep=SweepConfig(imitation_weight=(0.0, 3.0))).imitates_teacher
