"""Each run's best actor, kept beside the checkpoints (host code, NOT jittable)."""

from __future__ import annotations

import os
import shutil
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from jaxsafe import distributed
from jaxsafe.checkpoint import restore_tree
from jaxsafe.logging import MetaDir, RunFileError, read_json, write_json

BEST_ACTORS_DIR = "best_actors"


class BestActors(MetaDir):
    """Each run's actor parameters at its best periodic evaluation (host only).

    The original kept a ``best_model`` per run, the weights of the best periodic
    evaluation reward (SPEC F), and the thesis' teachers are those (SPEC E). Here the
    actors of all runs live in ``<out>/best_actors/``: ``params`` (orbax, every leaf with
    the run axis ``[S, ...]``; run i's row is its best actor so far) and ``meta.json``
    (per run: the best ``score`` and its ``env_steps``, None before the first evaluation).

    Args:
        out: the training run's output directory.
    """

    def __init__(self, out: str):
        super().__init__(out, BEST_ACTORS_DIR)
        self._params = None  # host copy of the saved rows
        self._meta: dict[str, Any] | None = None

    def clear(self) -> None:
        """Removes an earlier run's best actors (a fresh run starts without).

        Every process calls it (process 0 removes the files, the others wait for it)."""
        if distributed.is_primary():
            shutil.rmtree(self.directory, ignore_errors=True)
        distributed.barrier("jaxsafe_best_actors_cleared")
        self._params, self._meta = None, None

    def read_meta(self) -> dict[str, Any]:
        """``{"score": [S], "env_steps": [S], "params": name}`` as saved.

        Raises:
            FileNotFoundError: no best actors.
            RunFileError: ``meta.json`` is not valid JSON or lacks a field (naming it).
        """
        if not self.exists():
            raise FileNotFoundError(
                f"no best actors in {self.directory}; train with --save-best-actors"
            )
        meta = read_json(self.meta_path)
        missing = [k for k in ("score", "env_steps") if not isinstance(meta.get(k), list)]
        if missing:
            raise RunFileError(f"{self.meta_path} has no list {missing[0]!r}; it is damaged")
        return {"params": "params", **meta}

    def into_agent(self, agent, required=None):
        """``agent`` (an agent state with the run axis) acting with the saved actors (and,
        with ``--obs-norm``, their statistics); ``required`` as in :meth:`restore`."""
        from jaxsafe.algos.common import policy_params, with_policy_params

        return with_policy_params(agent, self.restore(policy_params(agent), required))

    def restore(self, target, required=None):
        """The saved actors into ``target`` (a tree of arrays or ShapeDtypeStructs [S, ...]).

        Args:
            target: the layout of the actors of all runs.
            required: run indices whose rows are used (default: all): each must have
                had an evaluation, else ValueError naming them.
        """
        meta = self.read_meta()
        runs = range(len(meta["score"])) if required is None else required
        never = [i for i in runs if meta["score"][i] is None]
        if never:
            raise ValueError(f"runs {never} in {self.directory} have no evaluated best actor yet")
        params = restore_tree(
            os.path.join(self.directory, meta["params"]), target,
            f"best actors {self.directory}/{meta['params']}",
        )  # fmt: skip
        self._params = distributed.to_host(params)
        self._meta = meta
        return params

    def update(self, actor_params, scores: list[float], env_steps: int) -> list[int]:
        """Keeps the rows of the runs whose ``scores`` beat their best; returns those runs.

        Args:
            actor_params: the current actors of all runs (leaves ``[S, ...]``).
            scores: per run, the evaluation's score (higher is better).
            env_steps: the env step of the evaluation.
        """
        if self._meta is None:
            if self.exists():
                self.restore(actor_params, required=())  # a resumed run continues its best
            else:
                self._meta = {"score": [None] * len(scores), "env_steps": [None] * len(scores)}
        best = self._meta["score"]
        if len(best) != len(scores):
            raise ValueError(
                f"{self.directory} holds {len(best)} runs, this program has {len(scores)}"
            )
        improved = [
            i for i, s in enumerate(scores) if np.isfinite(s) and (best[i] is None or s > best[i])
        ]
        if not improved:
            return []
        current = distributed.to_host(actor_params)
        if self._params is None:
            self._params = current
        else:
            rows = np.zeros(len(scores), bool)
            rows[improved] = True
            self._params = jax.tree.map(
                lambda new, old: np.where(rows.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
                current,
                self._params,
            )
        for i in improved:
            self._meta["score"][i] = float(scores[i])
            self._meta["env_steps"][i] = int(env_steps)
        # Crash safe: the params go to a new directory, then meta.json (written
        # atomically) names it, then the older directories go.
        name = f"params-{int(env_steps)}"
        os.makedirs(self.directory, exist_ok=True)
        checkpointer = ocp.StandardCheckpointer()  # every process calls it; process 0 writes
        try:
            checkpointer.save(os.path.join(self.directory, name), self._params, force=True)
            checkpointer.wait_until_finished()
        finally:
            checkpointer.close()
        self._meta["params"] = name
        if distributed.is_primary():
            write_json(self.meta_path, self._meta)
            for entry in os.listdir(self.directory):
                if entry.startswith("params") and entry != name:
                    shutil.rmtree(os.path.join(self.directory, entry), ignore_errors=True)
        return improved
