"""Agents. ``AGENTS`` maps an algorithm name to its ``make_*`` factory.

``sac`` is state SAC (:mod:`jaxsafe.algos.sac`); ``pixel_sac``, ``drq`` and ``sac_ae``
are the pixel agents (:mod:`jaxsafe.algos.pixel_sac`, built from a
:class:`~jaxsafe.algos.pixel_sac.PixelSACConfig`). The training loop's registry,
``jaxsafe.loop.ALGOS`` / ``PIXEL_ALGOS``, builds them from a ``TrainConfig``.
"""

from jaxsafe.algos.drq import make_drq
from jaxsafe.algos.pixel_sac import (
    PixelAgentState,
    PixelSACConfig,
    PixelSACHyperparams,
    make_pixel_sac,
)
from jaxsafe.algos.sac import (
    COST_MODES,
    Agent,
    AgentState,
    SACConfig,
    SACHyperparams,
    default_hyperparams,
    make_sac,
)
from jaxsafe.algos.sac_ae import make_sac_ae

AGENTS = {"sac": make_sac, "pixel_sac": make_pixel_sac, "drq": make_drq, "sac_ae": make_sac_ae}

__all__ = [
    "AGENTS",
    "COST_MODES",
    "Agent",
    "AgentState",
    "PixelAgentState",
    "PixelSACConfig",
    "PixelSACHyperparams",
    "SACConfig",
    "SACHyperparams",
    "default_hyperparams",
    "make_drq",
    "make_pixel_sac",
    "make_sac",
    "make_sac_ae",
]
