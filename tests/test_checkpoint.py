"""Checkpoints: round trip (identical actions), exact resume, mismatch errors, no-buffer mode."""

from __future__ import annotations

import os
import shutil
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from jaxsafe import program as program_lib
from jaxsafe import rundir, sweep
from jaxsafe.checkpoint import Checkpointer, CheckpointMismatchError, CheckpointReadError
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


def _straight_and_resumed(program_sweep, keys, hparams, checkpointer, config=None, chunks=3):
    """``chunks`` chunks straight through, and 1 chunk, a checkpoint, a restore and the rest:
    ``(straight, its last metrics, resumed, its last metrics)``."""
    straight = program_sweep.init(keys, hparams)
    for _ in range(chunks):
        straight, straight_metrics = program_sweep.train_chunk(straight)
    state = program_sweep.init(keys, hparams)
    state, _ = program_sweep.train_chunk(state)
    meta = {} if config is None else {"config": to_dict(config)}
    checkpointer.save(int(state.env_steps.value()), state, meta)
    del state
    target = program_sweep.abstract_state(keys, hparams)
    state, _ = checkpointer.restore(target, config=meta.get("config"))
    for _ in range(chunks - 1):
        state, metrics = program_sweep.train_chunk(state)
    return straight, straight_metrics, state, metrics


def test_resume_equals_uninterrupted(program, tmp_path):
    checkpointer = Checkpointer(str(tmp_path / "ckpt"))
    straight, straight_metrics, state, metrics = _straight_and_resumed(
        program["sweep"], program["keys"], program["hparams"], checkpointer
    )
    assert_trees_close(state, straight, rtol=0, atol=0)
    for key in straight_metrics:
        np.testing.assert_array_equal(np.asarray(metrics[key]), np.asarray(straight_metrics[key]))


def test_background_save_keeps_the_state_and_meta_it_was_given(program, tmp_path):
    """A background save copies the arrays before returning: deleting them (as the next
    donated chunk does) and changing the caller's meta afterwards change nothing saved."""
    state = program["sweep"].init(program["keys"], program["hparams"])
    state, _ = program["sweep"].train_chunk(state)
    expected = jax.device_get(state)
    checkpointer = Checkpointer(str(tmp_path / "ckpt"), background=True)
    meta = {"host": {"evals": 1}}
    checkpointer.save(int(state.env_steps.value()), state, meta)
    meta["host"]["evals"] = 2
    for leaf in jax.tree.leaves(state):
        if isinstance(leaf, jax.Array):
            leaf.delete()
    assert checkpointer.all_steps() == [int(expected.env_steps.value())]  # waits
    target = program["sweep"].abstract_state(program["keys"], program["hparams"])
    restored, saved_meta = checkpointer.restore(target)
    assert saved_meta["host"] == {"evals": 1}
    assert_trees_close(restored, expected, rtol=0, atol=0)
    checkpointer.close()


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


# --- crash safety: half-written and damaged steps (a small stand-in state) ---


@flax.struct.dataclass
class _Small:
    weights: jax.Array
    replay: jax.Array | None = None


def _small(value: float) -> _Small:
    return _Small(weights=jnp.full((64,), value), replay=jnp.arange(8.0) + value)


_SMALL_TARGET = jax.eval_shape(lambda: _small(0.0))


def _saved(tmp_path, steps=(32, 64)) -> Checkpointer:
    checkpointer = Checkpointer(str(tmp_path / "ckpt"), max_to_keep=5)
    for step in steps:
        checkpointer.save(step, _small(float(step)), {"host": {"evals": step}})
    return checkpointer


def _truncate_state_files(step_dir: str) -> None:
    for root, _, files in os.walk(os.path.join(step_dir, "state")):
        if os.path.basename(root) == "d":  # the array data files of orbax's OCDBT store
            for name in files:
                path = os.path.join(root, name)
                with open(path, "r+b") as f:
                    f.truncate(os.path.getsize(path) // 2)


def test_a_save_cut_short_is_never_picked(tmp_path):
    # orbax writes into <step>.orbax-checkpoint-tmp-<time> and renames when complete: a
    # kill -9 during the save of step 96 leaves such a directory, which is not a step.
    checkpointer = _saved(tmp_path)
    checkpointer.close()
    partial = tmp_path / "ckpt" / "96.orbax-checkpoint-tmp-1765800000"
    shutil.copytree(tmp_path / "ckpt" / "64", partial)
    shutil.rmtree(partial / "state" / "d")
    checkpointer = Checkpointer(str(tmp_path / "ckpt"), max_to_keep=5)
    assert checkpointer.all_steps() == [32, 64] and checkpointer.latest_step() == 64
    state, meta = checkpointer.restore(_SMALL_TARGET)
    assert checkpointer.restored_step == 64 and meta["host"] == {"evals": 64}
    np.testing.assert_array_equal(state.weights, np.full((64,), 64.0))


def test_has_checkpoint_reads_the_steps_that_orbax_lists(tmp_path):
    """``rundir.has_checkpoint`` reads directory names (no orbax, no JAX backend): it
    agrees with orbax's steps, and a save cut short alone is no checkpoint."""
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    assert not rundir.has_checkpoint(str(run)) and not rundir.has_checkpoint(str(tmp_path / "none"))
    partial = run / "checkpoints" / "96.orbax-checkpoint-tmp-1765800000"
    partial.mkdir()
    assert not rundir.has_checkpoint(str(run))
    checkpointer = _saved(tmp_path)
    checkpointer.close()
    shutil.move(str(tmp_path / "ckpt" / "32"), str(run / "checkpoints" / "32"))
    assert Checkpointer(str(run / "checkpoints"), read_only=True).all_steps() == [32]
    assert rundir.has_checkpoint(str(run))


def test_truncated_newest_step_falls_back_to_the_previous_one(tmp_path, capsys):
    checkpointer = _saved(tmp_path)
    _truncate_state_files(checkpointer.step_path(64))
    state, meta = checkpointer.restore(_SMALL_TARGET)
    assert checkpointer.restored_step == 32 and checkpointer.unreadable_steps == [64]
    assert meta["host"] == {"evals": 32}
    np.testing.assert_array_equal(state.weights, np.full((64,), 32.0))
    err = capsys.readouterr().err
    assert f"checkpoint step 64 ({checkpointer.step_path(64)})" in err, err
    assert os.path.join(checkpointer.step_path(64), "state", "d") in err, err  # the file
    assert "using checkpoint step 32, the newest readable one (skipped: 64)" in err, err
    # Asked for by name, the damaged step is an error naming it (no silent fallback).
    with pytest.raises(CheckpointReadError, match=r"checkpoint step 64 \(.*/ckpt/64\): file "):
        checkpointer.restore(_SMALL_TARGET, 64)
    # A resumed run moves it aside and writes step 64 again.
    moved = checkpointer.set_aside([64])
    assert moved == [os.path.join(checkpointer.directory, "unreadable", "64")]
    assert checkpointer.all_steps() == [32]
    checkpointer.save(64, _small(64.0), {})
    assert checkpointer.all_steps() == [32, 64]
    np.testing.assert_array_equal(checkpointer.restore(_SMALL_TARGET)[0].weights, 64.0)


def test_damaged_metadata_and_foreign_checkpoints_are_named(tmp_path):
    checkpointer = _saved(tmp_path, steps=(32,))
    meta_file = os.path.join(checkpointer.step_path(32), "meta", "metadata")
    with open(meta_file, "r+b") as f:
        f.truncate(10)
    with pytest.raises(CheckpointReadError) as error:
        checkpointer.restore(_SMALL_TARGET)
    assert str(error.value).startswith(f"checkpoint step 32 ({checkpointer.step_path(32)}): metadata")
    # A step directory of another orbax program: its meta item is no jaxsafe metadata.
    foreign = ocp.CheckpointManager(str(tmp_path / "foreign"), item_names=("state", "meta"))
    foreign.save(7, args=ocp.args.Composite(state=ocp.args.StandardSave({"w": jnp.ones(3)}),
                                            meta=ocp.args.JsonSave({"note": "not jaxsafe"})))
    foreign.wait_until_finished()
    foreign.close()
    with pytest.raises(CheckpointReadError, match=r"step 7 .* was not written by jaxsafe"):
        Checkpointer(str(tmp_path / "foreign")).restore(_SMALL_TARGET)


def test_no_readable_checkpoint_lists_every_step(tmp_path):
    checkpointer = _saved(tmp_path)
    for step in (32, 64):
        _truncate_state_files(checkpointer.step_path(step))
    with pytest.raises(CheckpointReadError) as error:
        checkpointer.restore(_SMALL_TARGET)
    message = str(error.value)
    assert message.startswith(f"no checkpoint in {checkpointer.directory} can be read:")
    assert "checkpoint step 64" in message and "checkpoint step 32" in message
    with pytest.raises(FileNotFoundError, match=r"no checkpoint at step 48 .* \[32, 64\]"):
        checkpointer.restore(_SMALL_TARGET, 48)


# --- a hyper-parameter added after the checkpoint was written (pr_alpha) ---


@flax.struct.dataclass
class _OldHparams:
    lr: jax.Array


@flax.struct.dataclass
class _NewHparams:
    lr: jax.Array
    pr_alpha: jax.Array


@flax.struct.dataclass
class _WithHparams:
    weights: jax.Array
    hparams: _OldHparams | _NewHparams
    replay: jax.Array | None = None


@pytest.mark.parametrize("skip_replay", [False, True])
def test_a_hyperparameter_the_checkpoint_predates_takes_the_configured_value(
    tmp_path, capsys, skip_replay
):
    old = _WithHparams(jnp.arange(4.0), _OldHparams(lr=jnp.full((2,), 3e-4)), jnp.arange(6.0))
    checkpointer = Checkpointer(str(tmp_path / "ckpt"))
    checkpointer.save(16, old, {"host": {}})
    configured = _NewHparams(lr=jnp.full((2,), 1e-3), pr_alpha=jnp.array([0.5, 0.25]))
    target = jax.eval_shape(lambda: old.replace(hparams=configured))
    with pytest.raises(CheckpointMismatchError, match=r"\.hparams\.pr_alpha: in the current"):
        checkpointer.restore(target)  # without the run's hyper-parameters: a mismatch
    state, _ = checkpointer.restore(target, hparams=configured, skip_replay=skip_replay)
    np.testing.assert_array_equal(state.hparams.pr_alpha, configured.pr_alpha)  # configured
    np.testing.assert_array_equal(state.hparams.lr, old.hparams.lr)  # the checkpoint's
    np.testing.assert_array_equal(state.weights, old.weights)
    if skip_replay:
        assert state.replay is None
    else:
        np.testing.assert_array_equal(state.replay, old.replay)
    assert "written before pr_alpha became a hyper-parameter" in capsys.readouterr().err
    checkpointer.close()


@flax.struct.dataclass
class _WithCostEntropy:
    lr: jax.Array
    cost_entropy: jax.Array


def test_cost_entropy_the_checkpoint_predates_keeps_the_whole_entropy_term(tmp_path, capsys):
    """Checkpoints before cost_entropy held the whole term: a lagrangian run (configured
    0 now) resumes with 1, what it computed."""
    old = _WithHparams(jnp.arange(4.0), _OldHparams(lr=jnp.full((2,), 3e-4)))
    checkpointer = Checkpointer(str(tmp_path / "ckpt"))
    checkpointer.save(16, old, {"host": {}})
    configured = _WithCostEntropy(lr=jnp.full((2,), 1e-3), cost_entropy=jnp.array([1.0, 0.0]))
    target = jax.eval_shape(lambda: old.replace(hparams=configured))
    state, _ = checkpointer.restore(target, hparams=configured)
    np.testing.assert_array_equal(state.hparams.cost_entropy, [1.0, 1.0])
    np.testing.assert_array_equal(state.hparams.lr, old.hparams.lr)
    assert "except cost_entropy=1, what the run computed" in capsys.readouterr().err
    checkpointer.close()


# --- the PID multiplier's memory added after the checkpoint was written ---


@flax.struct.dataclass
class _OldLagrange:
    multiplier: jax.Array


@flax.struct.dataclass
class _Agent:
    weights: jax.Array
    lagrange: Any


@flax.struct.dataclass
class _WithAgent:
    agent: _Agent
    replay: jax.Array | None = None


def test_a_multiplier_checkpoint_resumes_with_its_integral_and_a_zero_cost_average(
    tmp_path, capsys
):
    from jaxsafe.algos.safety import LagrangeState

    old = _WithAgent(_Agent(jnp.arange(3.0), _OldLagrange(jnp.array([2.5, 0.0]))), jnp.ones(4))
    checkpointer = Checkpointer(str(tmp_path / "ckpt"))
    checkpointer.save(8, old, {"host": {}})
    new = _Agent(jnp.zeros(3), LagrangeState(*(jnp.zeros(2),) * 3))
    target = jax.eval_shape(lambda: _WithAgent(new, jnp.zeros(4)))
    state, _ = checkpointer.restore(target)
    np.testing.assert_array_equal(state.agent.lagrange.multiplier, [2.5, 0.0])
    np.testing.assert_array_equal(state.agent.lagrange.integral, [2.5, 0.0])
    np.testing.assert_array_equal(state.agent.lagrange.cost_ema, [0.0, 0.0])
    np.testing.assert_array_equal(state.agent.weights, old.agent.weights)
    np.testing.assert_array_equal(state.replay, old.replay)
    assert "written before the PID multiplier" in capsys.readouterr().err
    checkpointer.close()


def test_a_restored_state_lowers_to_the_fresh_program(program, tmp_path):
    """A resumed run finds the program of its fresh start in the compilation cache: a
    fresh state of uncommitted arrays lowered to another program than a checkpoint's
    committed ones, and every first resume compiled again."""
    program_sweep, keys, hparams = program["sweep"], program["keys"], program["hparams"]
    fresh = program_sweep.init(keys, hparams)
    checkpointer = Checkpointer(str(tmp_path / "ckpt"))
    checkpointer.save(0, fresh, {})
    restored, _ = checkpointer.restore(program_sweep.abstract_state(keys, hparams))
    # What the trainer resumes with: the restored state, hparams from the current flags.
    resumed = program_sweep.place(restored.replace(hparams=hparams))
    lowered = [program_sweep.train_chunk.lower(s).as_text() for s in (fresh, resumed)]
    assert lowered[0] == lowered[1]
    # Placing a fresh state (as the trainer does with a host-made field) changes nothing.
    assert program_sweep.train_chunk.lower(program_sweep.place(fresh)).as_text() == lowered[0]


def test_a_flat_optimizer_run_resumes_exactly_and_refuses_the_other_layout(program, tmp_path):
    """``--flat-optimizer``'s one-vector Adam moments survive a checkpoint (resume equals
    no interruption), and its checkpoint does not restore into a leaf-by-leaf program."""
    flat = TINY.replace(flat_optimizer=True)
    parts = program_lib.make_train_parts(flat, PointReach())
    flat_sweep = sweep.make_sweep(parts.init, parts.train_chunk)
    checkpointer = Checkpointer(str(tmp_path / "ckpt"))
    straight, _, restored, _ = _straight_and_resumed(
        flat_sweep, program["keys"], program["hparams"], checkpointer, config=flat, chunks=2
    )
    assert_trees_close(restored, straight, rtol=0, atol=0)
    assert restored.agent.critic.opt_state.inner_state[0].mu.ndim == 2  # [runs, parameters]
    with pytest.raises(CheckpointMismatchError, match="flat_optimizer"):
        checkpointer.restore(
            program["sweep"].abstract_state(program["keys"], program["hparams"]),
            config=to_dict(TINY),
        )
