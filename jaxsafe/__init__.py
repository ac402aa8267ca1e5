"""jaxsafe: safe, teacher-guided RL for Fetch manipulation in JAX and MuJoCo MJX.

Public entry points (imported lazily, so ``import jaxsafe`` stays cheap):

- ``jaxsafe.make_env(name, **options)``: the Fetch tasks (:mod:`jaxsafe.envs`);
- ``jaxsafe.make_train(config, env)``: the training program of one agent
  (:mod:`jaxsafe.program`, :mod:`jaxsafe.loop`);
- ``jaxsafe.TrainConfig``: the static run configuration (:mod:`jaxsafe.config`);
- ``jaxsafe.make_sac``: the SAC agent with safety critics (:mod:`jaxsafe.algos.sac`);
- ``jaxsafe.make_pixel_sac`` / ``make_drq`` / ``make_sac_ae``: the pixel agents
  (:mod:`jaxsafe.algos.pixel_sac`);
- ``jaxsafe.load_policy(run_dir)``: a trained run as a pure ``act(obs) -> action``
  (:mod:`jaxsafe.policy`).
"""

from __future__ import annotations

import importlib
import os

__version__ = "0.1.0"

# jax 0.10's CPU runtime can deadlock (all threads asleep) on small machines when several
# batched LAPACK calls are in flight at once; a batch of >= 1,024 FetchPush envs (MJX's
# solver) did so on 2 cores. Turning off XLA's concurrency-optimised CPU scheduler avoids
# it at no measured cost (FetchPush, 256 envs, 2 cores: 952 vs 907 env steps/s). XLA reads
# the flag when the CPU backend starts, so it only applies if jaxsafe is imported before
# the first JAX computation; set JAXSAFE_KEEP_XLA_FLAGS=1 to leave XLA_FLAGS alone.
CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if not os.environ.get("JAXSAFE_KEEP_XLA_FLAGS"):
    from jaxsafe.xla_options import add_flag  # no JAX import

    os.environ["XLA_FLAGS"] = add_flag(os.environ.get("XLA_FLAGS", ""), CPU_SCHEDULER_FLAG)

_EXPORTS = {
    "make_env": ("jaxsafe.envs", "make"),
    "make_train": ("jaxsafe.program", "make_train"),
    "TrainState": ("jaxsafe.loop", "TrainState"),
    "TrainConfig": ("jaxsafe.config", "TrainConfig"),
    "make_sac": ("jaxsafe.algos.sac", "make_sac"),
    "make_pixel_sac": ("jaxsafe.algos.pixel_sac", "make_pixel_sac"),
    "make_drq": ("jaxsafe.algos.pixel_sac", "make_drq"),
    "make_sac_ae": ("jaxsafe.algos.pixel_sac", "make_sac_ae"),
    "load_policy": ("jaxsafe.policy", "load_policy"),
}


def __getattr__(name: str):
    if name in _EXPORTS:
        module, attr = _EXPORTS[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'jaxsafe' has no attribute {name!r}")


__all__ = sorted(_EXPORTS) + ["__version__"]
