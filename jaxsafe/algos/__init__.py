"""Agents. ``AGENTS`` maps an algorithm name to its ``make_*`` factory."""

from jaxsafe.algos.sac import (
    COST_MODES,
    Agent,
    AgentState,
    SACConfig,
    SACHyperparams,
    default_hyperparams,
    make_sac,
)

AGENTS = {"sac": make_sac}

__all__ = [
    "AGENTS",
    "COST_MODES",
    "Agent",
    "AgentState",
    "SACConfig",
    "SACHyperparams",
    "default_hyperparams",
    "make_sac",
]
