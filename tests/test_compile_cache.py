"""A resumed run lowers to the program of its fresh start, so the compilation cache holds
one entry for both (a fresh state of uncommitted arrays lowered to another program than a
checkpoint's committed ones, and every first resume compiled again)."""

from __future__ import annotations

import jax

from jaxsafe import program as program_lib
from jaxsafe import sweep
from jaxsafe.algos import registry
from jaxsafe.checkpoint import Checkpointer
from tests.probes import PointReach, tiny_train_config

CONFIG = tiny_train_config(seeds=2)


def test_a_restored_state_lowers_to_the_fresh_program(tmp_path):
    parts = program_lib.make_train_parts(CONFIG, PointReach())
    runs = sweep.make_runs(CONFIG)
    # One device, as program.build passes it (several: tests/multi_device_check.py).
    program_sweep = sweep.make_sweep(parts.init, parts.train_chunk, devices=jax.devices()[:1])
    keys = sweep.run_keys(runs)
    hparams = sweep.make_run_hyperparams(CONFIG, runs, registry.get_algo("sac"))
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
