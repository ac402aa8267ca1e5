"""The algorithm registry: ``--algo`` name -> how to build the agent from a run config.

:func:`get_algo` looks an entry up (:data:`ALGOS` for state observations,
:data:`PIXEL_ALGOS` with ``--pixels``); :func:`check_cost_modes` checks that the agent
supports the run's cost mode(s). Each entry is a :class:`~jaxsafe.algos.common.AlgoSpec`:
the agent factory, its hyper-parameter defaults, the observation function (what the
replay buffer stores) and its cost modes. This is the one module that imports every
agent; the training loop (:mod:`jaxsafe.loop`) gets the spec from the program builder
(:mod:`jaxsafe.program`) and imports none.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from jaxsafe.algos import pixel_sac, sac
from jaxsafe.algos.common import AlgoSpec, pixel_observation
from jaxsafe.algos.hyperparams import (
    RUN_COST_MODES,
    cost_mode_hyperparams,
    default_hyperparams,
    pixel_default_hyperparams,
)
from jaxsafe.algos.pixel_types import PixelSACConfig
from jaxsafe.algos.sac_types import SACConfig
from jaxsafe.config import TrainConfig
from jaxsafe.envs.base import flatten_obs


def agent_fields(group, agent_config_cls) -> dict[str, Any]:
    """The fields of a ``TrainConfig`` group that the agent config class also has.

    The agent's options are declared twice by name: in the run config's group
    (``config.agent``, ``config.pixels``: CLI flags and their help) and in the agent's own
    static config (``SACConfig``, ``PixelSACConfig``); this hands the group down without
    listing its fields, so a new option needs no change here.
    """
    names = {f.name for f in dataclasses.fields(agent_config_cls)}
    return {k: v for k, v in dataclasses.asdict(group).items() if k in names}


def _make_sac_agent(config: TrainConfig, obs_dim: int, action_dim: int):
    return sac.make_sac(
        SACConfig(
            obs_dim=obs_dim,
            action_dim=action_dim,
            cost_mode=config.agent_cost_mode,
            use_teacher_reward=config.teacher.enabled,
            **agent_fields(config.agent, SACConfig),
        )
    )


def _pixel_sac_config(config: TrainConfig, obs_spec, action_dim: int, **algo_fields):
    robot_dim = 0
    if config.pixels.pixel_robot:
        if "robot" not in obs_spec:
            raise ValueError("--pixel-robot needs obs['robot'] from the env; pass --no-pixel-robot")
        robot_dim = int(obs_spec["robot"].shape[-1])
    return PixelSACConfig(
        image_shape=tuple(obs_spec["pixels"].shape),
        action_dim=action_dim,
        robot_dim=robot_dim,
        cost_mode=config.agent_cost_mode,
        use_teacher_reward=config.teacher.enabled,
        latent_penalty=config.pixels.ae_latent_penalty,
        **agent_fields(config.agent, PixelSACConfig),
        **agent_fields(config.pixels, PixelSACConfig),
        **algo_fields,
    )


def _make_pixel_sac_agent(config: TrainConfig, obs_spec, action_dim: int):
    return pixel_sac.make_pixel_sac(_pixel_sac_config(config, obs_spec, action_dim))


def _make_drq_agent(config: TrainConfig, obs_spec, action_dim: int):
    return pixel_sac.make_drq(
        _pixel_sac_config(
            config,
            obs_spec,
            action_dim,
            augmentation="crop",
            target_augmentations=config.pixels.drq_target_augmentations,
            q_augmentations=config.pixels.drq_q_augmentations,
        )
    )


def _make_sac_ae_agent(config: TrainConfig, obs_spec, action_dim: int):
    return pixel_sac.make_sac_ae(_pixel_sac_config(config, obs_spec, action_dim, autoencoder=True))


def _pixel_spec(make_agent) -> AlgoSpec:
    return AlgoSpec(
        make_agent=make_agent,
        make_hyperparams=pixel_default_hyperparams,
        observation_fn=pixel_observation,
        cost_modes=RUN_COST_MODES,
        pixels=True,
        cost_mode_hyperparams=cost_mode_hyperparams,
    )


ALGOS: dict[str, AlgoSpec] = {
    "sac": AlgoSpec(
        make_agent=_make_sac_agent,
        make_hyperparams=default_hyperparams,
        observation_fn=flatten_obs,
        cost_modes=RUN_COST_MODES,
        cost_mode_hyperparams=cost_mode_hyperparams,
    ),
    "drq": _pixel_spec(_make_drq_agent),
    "sac_ae": _pixel_spec(_make_sac_ae_agent),
}
"""``--algo`` name -> spec. ``sac`` is the state agent; drq and sac_ae read pixels. Every
agent, state and pixel, trains several cost modes in one program (``--sweep.cost``,
cost mode ``per_run``)."""

PIXEL_ALGOS: dict[str, AlgoSpec] = {
    "sac": _pixel_spec(_make_pixel_sac_agent),
    "drq": ALGOS["drq"],
    "sac_ae": ALGOS["sac_ae"],
}
"""``--algo`` name -> spec with ``--pixels``: plain pixel SAC, DrQ, SAC-AE (SPEC C.2)."""


def get_algo(name: str, pixels: bool = False) -> AlgoSpec:
    """Registry lookup (:data:`PIXEL_ALGOS` if ``pixels``, else :data:`ALGOS`).

    Raises:
        ValueError: unknown name (listing the registered ones), or a pixel agent asked
            for without ``pixels``.
    """
    table = PIXEL_ALGOS if pixels else ALGOS
    if name not in table:
        kind = "pixel " if pixels else ""
        raise ValueError(f"unknown {kind}algo {name!r}; available: {sorted(table)}")
    spec = table[name]
    if spec.pixels and not pixels:
        raise ValueError(f"algo {name!r} reads pixel observations: pass --pixels")
    return spec


def check_cost_modes(config: TrainConfig, spec: AlgoSpec) -> None:
    """Raises ValueError unless ``spec``'s agent supports the cost mode(s) of ``config``.

    ``config.agent.cost`` must be one of ``spec.cost_modes``; with ``config.sweep.cost`` every
    listed mode must be, and the agent must train several modes in one program
    (``spec.cost_mode_hyperparams``; every registered agent does, an agent registered
    without it is refused here).
    """
    kind = "pixel " if spec.pixels else ""
    if config.sweep.cost:
        if spec.cost_mode_hyperparams is None:
            raise ValueError(
                f"--sweep.cost {' '.join(config.sweep.cost)}: the {kind}agent {config.agent.algo!r} "
                "cannot train several cost modes in one program; give one --cost per "
                f"program (one of {list(spec.cost_modes)})"
            )
        unsupported = [mode for mode in config.sweep.cost if mode not in spec.cost_modes]
        if unsupported:
            raise ValueError(
                f"{kind}algo {config.agent.algo!r} does not support cost mode(s) {unsupported}; "
                f"supported: {list(spec.cost_modes)}"
            )
    if config.agent.cost not in spec.cost_modes:
        raise ValueError(
            f"{kind}algo {config.agent.algo!r} does not support cost mode {config.agent.cost!r}; "
            f"supported: {list(spec.cost_modes)}"
        )
