"""Warm start: a new program's agents from another run's (``--init-agent RUN``; host code).

Fine-tuning with another objective (a cost weight, a multiplier, a cost limit) continues
from agents that already solve the task instead of from scratch, and a run carried off a
GPU machine as an evaluation-only export (``jaxsafe.export --evaluation-only``, tens of
MB) can be trained on in a later session. What is copied, leaf by leaf of each run's agent
state (:func:`merge_agent`):

- copied from the source run: every parameter set (actor, critics, cost critic, the
  temperature) and the observation statistics;
- the target networks: the copied critics (as SAC initialises them), also where the
  source is a checkpoint with its own targets, so that both kinds of source give the same
  start;
- kept from the new program's own initialisation: the optimiser states (``opt_state``),
  the Lagrange multiplier (this run's ``--hparams.init-lagrange``) and the update counter
  (so ``lagrange_start``, ``cost_scale_start`` and the target-update schedule count this
  run's updates).

The envs and the replay start empty, and the first ``--init-steps`` env steps act with
``--init-policy`` as in any run. A resumed run continues from its own checkpoints and
reads the source no more.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from flax import serialization

KEPT = ("opt_state", "lagrange", "update_step")
"""Agent-state fields that keep the new program's initial values."""

TARGET_SUFFIX = "_target"


def source_runs(init_agent_runs: tuple[int, ...], num_runs: int, num_source_runs: int) -> list[int]:
    """The source run of each of ``num_runs`` runs.

    Raises:
        ValueError: a length or index that does not fit, naming the values allowed.
    """
    if not init_agent_runs:
        if num_runs != num_source_runs:
            raise ValueError(
                f"--init-agent: this program has {num_runs} runs and the source "
                f"{num_source_runs}; give --init-agent-runs with one source run (0.."
                f"{num_source_runs - 1}) per run"
            )
        return list(range(num_runs))
    if len(init_agent_runs) != num_runs:
        raise ValueError(
            f"--init-agent-runs lists {len(init_agent_runs)} source runs; this program has "
            f"{num_runs} runs (one entry each, in run order)"
        )
    bad = [i for i in init_agent_runs if not 0 <= i < num_source_runs]
    if bad:
        raise ValueError(
            f"--init-agent-runs {bad}: the source has runs 0..{num_source_runs - 1}"
        )
    return list(init_agent_runs)


def merge_agent(new: dict[str, Any], source: dict[str, Any], path: str = "agent") -> dict[str, Any]:
    """The state dict ``new`` with the leaves of ``source`` copied by the module's rules.

    Both are state dicts of the same agent class (``flax.serialization.to_state_dict``) with
    the same run count on the leading axis.

    Raises:
        ValueError: the trees or a leaf's shape differ (naming the leaf), e.g. other
            networks, observations or agent.
    """
    if not isinstance(new, dict):
        if np.shape(new) != np.shape(source):
            raise ValueError(
                f"--init-agent: {path} has shape {np.shape(source)} in the source and "
                f"{np.shape(new)} here; the networks and observations must match"
            )
        return np.asarray(source, dtype=np.asarray(new).dtype)
    if not isinstance(source, dict) or set(new) != set(source):
        have = sorted(source) if isinstance(source, dict) else type(source).__name__
        raise ValueError(
            f"--init-agent: {path} differs between the source ({have}) and this program "
            f"({sorted(new)}); the agents must be of one kind"
        )
    merged = {}
    for key, value in new.items():
        where = f"{path}.{key}"
        if key in KEPT:
            merged[key] = value
        elif key.endswith(TARGET_SUFFIX) and value is not None:
            online = source.get(key[: -len(TARGET_SUFFIX)])
            online = online.get("params", online) if isinstance(online, dict) else online
            merged[key] = merge_agent(value, online, f"{where} (from the copied network)")
        elif value is None or source[key] is None:
            if (value is None) != (source[key] is None):
                raise ValueError(
                    f"--init-agent: {where} exists in only one of the source and this "
                    "program (e.g. a cost critic, or --obs-norm); the agents must match"
                )
            merged[key] = value
        else:
            merged[key] = merge_agent(value, source[key], where)
    return merged


def warm_start(state, runs, init_agent: str, init_agent_runs: tuple[int, ...]):
    """``state`` (a fresh program's, run axis on the agent) with the agents of
    ``init_agent``'s runs (:func:`source_runs`); returns ``(state, description)``.

    Raises:
        FileNotFoundError: ``init_agent`` holds neither a checkpoint nor an evaluation state.
        ValueError: run counts, indices or networks that do not fit.
    """
    from jaxsafe import rundir
    from jaxsafe.eval_state import EvaluationState
    from jaxsafe.program import restore_for_actors

    if jax.process_count() > 1:
        raise ValueError("--init-agent is for one process; start the program without it")
    if not (rundir.has_checkpoint(init_agent) or EvaluationState(init_agent).exists()):
        raise FileNotFoundError(
            f"--init-agent {init_agent}: no checkpoints/ and no evaluation_state/ there; "
            "give a training directory (its --out) or an export of jaxsafe.export "
            "--evaluation-only (best_actors/ alone has no critics)"
        )
    restored = restore_for_actors(init_agent, best_actors=False, local=True)
    chosen = source_runs(init_agent_runs, len(runs), len(restored.runs))
    index = np.asarray(chosen)
    source = jax.tree.map(lambda x: np.asarray(x)[index], jax.device_get(restored.state.agent))
    new = jax.device_get(state.agent)
    merged = merge_agent(
        serialization.to_state_dict(new), serialization.to_state_dict(source)
    )
    agent = serialization.from_state_dict(new, merged)
    description = {
        "init_agent": os.path.normpath(init_agent),
        "source_env_steps": int(restored.step),
        "source_runs": [restored.runs[i].name for i in chosen],
    }
    return state.replace(agent=agent), description
