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
- ``no-fusion``: XLA's autotuning of GEMMs and convolutions, without its fusion
  autotuner (``--xla_gpu_experimental_enable_fusion_autotuner=false``), the pass that
  compiles and times candidate emitters (XLA's own, Triton's) for some fusions;
- ``auto`` (default): ``no-fusion`` for programs with behaviour goals at the frontier
  (``--explore-goals frontier``), ``on`` otherwise.

Measured on one H100 in one call (2026-12-25, ``benchmarks/train_throughput.py
--gpu-autotune``; docs/performance.md): the 6-agent ``barrier_her_explore`` program
compiled in 40.8 s with ``no-fusion`` and 39.9 s with ``off``, and trained at 46,572 env
steps/s (6 agents) against 16,355, 2.85x; ``push_her_wide`` trained at 26,008 (``on``),
25,761 (``no-fusion``) and 16,344 (``off``). With ``on``, the frontier program had not
compiled within 600 s on the same kind of card, so the fusion autotuner is what held its
compile, and the GEMM autotuning is what the training rate needs.

A flag already in ``XLA_FLAGS`` that a setting would add wins over the setting.
"""

from __future__ import annotations

import os
from typing import Literal, get_args

GpuAutotune = Literal["auto", "on", "off", "no-fusion"]
GPU_AUTOTUNE_CHOICES: tuple[str, ...] = get_args(GpuAutotune)
AUTOTUNE_OFF_FLAG = "--xla_gpu_autotune_level=0"
FUSION_AUTOTUNER_OFF_FLAG = "--xla_gpu_experimental_enable_fusion_autotuner=false"
SETTING_FLAGS: dict[str, tuple[str, ...]] = {
    "on": (),
    "off": (AUTOTUNE_OFF_FLAG,),
    "no-fusion": (FUSION_AUTOTUNER_OFF_FLAG,),
}
"""The ``XLA_FLAGS`` each resolved setting adds."""


def add_flag(flags: str, flag: str) -> str:
    """``flags`` (an ``XLA_FLAGS`` value) with ``--name=value`` added, unless it already
    sets ``--name`` (the user's own setting wins)."""
    if flag.split("=", 1)[0] in flags:
        return flags
    return f"{flags} {flag}".strip()


def resolve(choice: str, config) -> str:
    """``choice`` with ``auto`` resolved for ``config``'s run: on, off or no-fusion."""
    if choice not in GPU_AUTOTUNE_CHOICES:
        raise ValueError(
            f"--gpu-autotune {choice!r} is not allowed; choose one of {list(GPU_AUTOTUNE_CHOICES)}"
        )
    if choice == "auto":
        return "no-fusion" if config.replay.explore_goals == "frontier" else "on"
    return choice


def with_setting(flags: str, setting: str) -> str:
    """``flags`` (an ``XLA_FLAGS`` value) with the flags of a resolved ``setting`` added."""
    for flag in SETTING_FLAGS[setting]:
        flags = add_flag(flags, flag)
    return flags


def apply_gpu_autotune(choice: str, config) -> str | None:
    """Adds the flags of ``choice`` (resolved for ``config``) to ``XLA_FLAGS``.

    Returns a note for the log when flags were wanted but cannot apply (the backend has
    started), else None. Leaves a flag alone that ``XLA_FLAGS`` already sets.
    """
    setting = resolve(choice, config)
    flags = os.environ.get("XLA_FLAGS", "")
    wanted = with_setting(flags, setting)
    if wanted == flags:
        return None  # nothing to add, or the user's own flags
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        added = wanted[len(flags):].strip()
        return (
            f"--gpu-autotune {choice}: JAX's backend has already started in this process, "
            f"so XLA keeps the flags it started with (set XLA_FLAGS={added} before it starts)"
        )
    os.environ["XLA_FLAGS"] = wanted
    return None
