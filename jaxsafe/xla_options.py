"""XLA options that ``python -m jaxsafe.train`` sets for its process (``--gpu-autotune``).

XLA reads ``XLA_FLAGS`` once, when JAX starts its backend, so these are set before the
first JAX computation of the process; a process whose backend has already started (a
second ``train.main`` call in one Python process, as the tests make) keeps its flags and
gets a note instead.

``--gpu-autotune``: XLA:GPU autotunes its kernels while compiling (GEMM algorithms, and
in recent versions the emitter of some fusions). On one H100
(2026-12-25) that autotuning is what made the ``barrier_her_explore`` program, whose
behaviour-goal density is a reduction over ``[agents, envs, 16, 1024]``, compile for more
than 10 minutes: the density alone at 6 agents x 1,024 envs printed nothing within 100 s,
and with ``--xla_gpu_autotune_level=0`` it compiled in 0.32 s and the whole 6-agent
program in 47.1 s (docs/performance.md, "Slow compiles on the H100").

- ``on``: XLA's default autotuning;
- ``off``: ``--xla_gpu_autotune_level=0`` (kernels from XLA's heuristics; no effect on
  the CPU backend);
- ``auto`` (default): ``off`` for programs with behaviour goals at the frontier
  (``--explore-goals frontier``), ``on`` otherwise.

A ``--xla_gpu_autotune_level`` already in ``XLA_FLAGS`` wins over all three.
"""

from __future__ import annotations

import os
from typing import Literal, get_args

GpuAutotune = Literal["auto", "on", "off"]
GPU_AUTOTUNE_CHOICES: tuple[str, ...] = get_args(GpuAutotune)
AUTOTUNE_OFF_FLAG = "--xla_gpu_autotune_level=0"


def add_flag(flags: str, flag: str) -> str:
    """``flags`` (an ``XLA_FLAGS`` value) with ``--name=value`` added, unless it already
    sets ``--name`` (the user's own setting wins)."""
    if flag.split("=", 1)[0] in flags:
        return flags
    return f"{flags} {flag}".strip()


def autotune_off(choice: str, config) -> bool:
    """Whether ``choice`` turns XLA:GPU's autotuning off for ``config``'s run."""
    if choice not in GPU_AUTOTUNE_CHOICES:
        raise ValueError(
            f"--gpu-autotune {choice!r} is not allowed; choose one of {list(GPU_AUTOTUNE_CHOICES)}"
        )
    if choice == "auto":
        return config.replay.explore_goals == "frontier"
    return choice == "off"


def apply_gpu_autotune(choice: str, config) -> str | None:
    """Adds :data:`AUTOTUNE_OFF_FLAG` to ``XLA_FLAGS`` where ``choice`` asks for it.

    Returns a note for the log when the flag was wanted but cannot apply (the backend has
    started), else None. Leaves ``XLA_FLAGS`` alone when it already sets the level.
    """
    if not autotune_off(choice, config):
        return None
    from jax._src import xla_bridge

    flags = os.environ.get("XLA_FLAGS", "")
    if add_flag(flags, AUTOTUNE_OFF_FLAG) == flags:
        return None  # the user's own level
    if xla_bridge.backends_are_initialized():
        return (
            f"--gpu-autotune {choice}: JAX's backend has already started in this process, "
            f"so XLA keeps its autotuning (set XLA_FLAGS={AUTOTUNE_OFF_FLAG} before it starts)"
        )
    os.environ["XLA_FLAGS"] = add_flag(flags, AUTOTUNE_OFF_FLAG)
    return None
