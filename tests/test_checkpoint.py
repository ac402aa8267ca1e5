"""Checkpoints: round trip (identical actions), exact resume, mismatch errors, no-buffer mode."""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest

from jaxsafe import program as program_lib
from jaxsafe import sweep
from jaxsafe.checkpoint import Checkpointer, CheckpointMismatchError
from jaxsafe.config import to_dict
from tests.probes import PointReach
from tests.test_loop import TINY, _hparams, assert_trees_close

jax.config.update("jax_compilation_cache_dir", os.path.join("/tmp", "jaxsafe_test_jax_cache"))


@pytest.fixture(scope="module")
def program():
    parts = program_lib.make_train_parts(TINY, PointReach())
    runs = sweep.make_runs(TINY)
    return dict(
        parts=parts,
        sweep=sweep.make_sweep(parts.init, parts.train_chunk),
        keys=sweep.run_keys(runs),
        hparams=_hparams(TINY, runs),
    )


def _actions(parts, state):
    obs = parts.observation_fn(state.env.obs)  # [S, E, O]
    act = jax.vmap(lambda agent, o: parts.agent.act(agent, o, jax.random.PRNGKey(0), True))
    return np.asarray(act(state.agent, obs))


def test_round_trip_gives_identical_state_and_actions(program, tmp_path):
    state = program["sweep"].init(program["keys"], program["hparams"])
    state, _ = program["sweep"].train_chunk(state)
    checkpointer = Checkpointer(str(tmp_path / "ckpt"))
    checkpointer.save(int(state.env_steps.value()), state, {"config": to_dict(TINY)})
    target = program["sweep"].abstract_state(program["keys"], program["hparams"])
    restored, meta = checkpointer.restore(target, config=to_dict(TINY))
    assert meta["config"] == to_dict(TINY)
    assert_trees_close(restored, state, rtol=0, atol=0)
    np.testing.assert_array_equal(_actions(program["parts"], restored), _actions(program["parts"], state))


def test_resume_equals_uninterrupted(program, tmp_path):
    program_sweep = program["sweep"]
    straight = program_sweep.init(program["keys"], program["hparams"])
    for _ in range(3):
        straight, straight_metrics = program_sweep.train_chunk(straight)

    state = program_sweep.init(program["keys"], program["hparams"])
    state, _ = program_sweep.train_chunk(state)
    checkpointer = Checkpointer(str(tmp_path / "ckpt"))
    checkpointer.save(int(state.env_steps.value()), state, {})
    del state
    target = program_sweep.abstract_state(program["keys"], program["hparams"])
    state, _ = checkpointer.restore(target)
    for _ in range(2):
        state, metrics = program_sweep.train_chunk(state)
    assert_trees_close(state, straight, rtol=0, atol=0)
    for key in straight_metrics:
        np.testing.assert_array_equal(np.asarray(metrics[key]), np.asarray(straight_metrics[key]))


def test_other_config_gives_clear_error(program, tmp_path):
    state = program["sweep"].init(program["keys"], program["hparams"])
    checkpointer = Checkpointer(str(tmp_path / "ckpt"))
    checkpointer.save(0, state, {"config": to_dict(TINY)})
    other = TINY.replace(hidden_dims=(32,))
    parts = program_lib.make_train_parts(other, PointReach())
    target = sweep.make_sweep(parts.init, parts.train_chunk).abstract_state(
        program["keys"], program["hparams"]
    )
    with pytest.raises(CheckpointMismatchError) as error:
        checkpointer.restore(target, config=to_dict(other))
    message = str(error.value)
    assert "does not match" in message and "hidden_dims" in message
    assert "checkpoint shape/dtype" in message and ".actor" in message


def test_checkpoint_without_replay(program, tmp_path):
    state = program["sweep"].init(program["keys"], program["hparams"])
    state, _ = program["sweep"].train_chunk(state)
    checkpointer = Checkpointer(str(tmp_path / "ckpt"), include_replay=False)
    checkpointer.save(1, state, {})
    assert "replay" not in " ".join(checkpointer.read_meta()["layout"])
    target = program["sweep"].abstract_state(program["keys"], program["hparams"])
    restored, _ = checkpointer.restore(target)
    assert restored.replay is None
    assert_trees_close(restored.agent, state.agent, rtol=0, atol=0)
