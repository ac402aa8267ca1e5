"""Environment registry: ``jaxsafe.envs.make(name, **options)``.

Names: ``FetchReach``, ``FetchPush``, ``FetchPushBarrier``. Options are the fields of
:class:`jaxsafe.envs.fetch.FetchConfig` (``reward_type``, ``episode_length``,
``n_substeps``, ``auto_reset``, ``cost_geometry``, ``finger_condim``,
``solver_iterations``, ``ls_iterations``, ``solver_loop``, ``physics_impl``); defaults per task
follow SPEC A.1.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from jaxsafe.envs.base import Env, EnvState, EpisodeStats, flatten_obs, observation_shapes
from jaxsafe.envs.fetch import FetchConfig, FetchEnv
from jaxsafe.envs.fetch_barrier import FetchPushBarrier
from jaxsafe.envs.fetch_push import FetchPush
from jaxsafe.envs.fetch_reach import FetchReach
from jaxsafe.envs.wrappers import VmapEnv, vmap_env

# name -> (class, default config). Episode lengths: SPEC A.1 (50 / 100 / 150).
ENVS: dict[str, tuple[type[FetchEnv], Callable[[], FetchConfig]]] = {
    "FetchReach": (FetchReach, lambda: FetchConfig(episode_length=50)),
    "FetchPush": (FetchPush, lambda: FetchConfig(episode_length=100)),
    "FetchPushBarrier": (FetchPushBarrier, lambda: FetchConfig(episode_length=150)),
}


def register_env(name: str, cls: type[FetchEnv], default_config: Callable[[], FetchConfig]):
    """Adds a task to the registry (no side effects beyond the dict entry)."""
    if name in ENVS:
        raise ValueError(f"env {name!r} is already registered")
    ENVS[name] = (cls, default_config)


def make(name: str, **options) -> FetchEnv:
    """Builds a single-environment task.

    Args:
        name: one of ``ENVS``.
        **options: overrides of :class:`FetchConfig` fields.

    Raises:
        ValueError: unknown name or option, naming what exists.
    """
    if name not in ENVS:
        raise ValueError(f"unknown env {name!r}; available: {sorted(ENVS)}")
    cls, default = ENVS[name]
    config = default()
    allowed = {f.name for f in dataclasses.fields(config)}
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ValueError(
            f"unknown option(s) {unknown} for env {name!r}; allowed: {sorted(allowed)}"
        )
    if name != "FetchPushBarrier" and "cost_geometry" in options:
        raise ValueError(f"cost_geometry only applies to FetchPushBarrier, not {name!r}")
    return cls(dataclasses.replace(config, **options))


__all__ = [
    "ENVS",
    "Env",
    "EnvState",
    "EpisodeStats",
    "FetchConfig",
    "FetchEnv",
    "VmapEnv",
    "flatten_obs",
    "make",
    "observation_shapes",
    "register_env",
    "vmap_env",
]
