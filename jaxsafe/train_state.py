"""What the compiled training program carries: :class:`TrainState` and its parts.

:class:`TrainState` is one agent's whole state (agent, envs, replay, traced
hyper-parameters, PRNG key, counters, the last 100 episodes, the teacher's part);
:mod:`jaxsafe.sweep` adds the run axis ``S`` and keeps the counters unbatched.
:class:`StepCounter` counts env steps in 64 bits, :class:`EpisodeWindow` keeps the last
100 finished training episodes (SPEC F), :class:`TeacherState` the teacher's ensemble and
per-env alphas (SPEC D). :mod:`jaxsafe.loop` builds and steps them.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxsafe.envs.base import EnvState
from jaxsafe.types import Metrics

EPISODE_WINDOW = 100  # train metrics average over the last 100 episodes (SPEC F)


@struct.dataclass
class StepCounter:
    """A 64-bit counter as two uint32 words (JAX runs without x64); no overflow.

    ``int(counter)`` is not possible under jit; use :meth:`value` on host.
    """

    hi: jax.Array
    lo: jax.Array

    @classmethod
    def zero(cls) -> StepCounter:
        return cls(hi=jnp.zeros((), jnp.uint32), lo=jnp.zeros((), jnp.uint32))

    def add(self, n: int) -> StepCounter:
        """Adds a static ``0 <= n < 2**32``."""
        lo = self.lo + jnp.uint32(n)
        return StepCounter(hi=self.hi + (lo < self.lo).astype(jnp.uint32), lo=lo)

    def value(self) -> Any:
        """Host only: the count as Python int (or a numpy int array with a seed axis)."""
        return np.asarray(self.hi).astype(np.uint64) * (2**32) + np.asarray(self.lo).astype(
            np.uint64
        )


@struct.dataclass
class EpisodeWindow:
    """Ring buffer of the last ``W = 100`` finished training episodes.

    Attributes:
        success: float32[W], final-step ``is_success`` of each episode (SPEC F).
        return_: float32[W], episode sum of raw env rewards.
        cost: float32[W], episode sum of costs.
        position: int32[], next slot to write.
        count: int32[], valid slots (<= W); slots ``[0, count)`` are valid.
        task: float32[W], 1 where the episode aimed at the task's own goal, 0 where at a
            behaviour goal (``--explore-goals``); None without behaviour goals.
        behaviour: bool[E], whether each env's running episode aims at a behaviour goal
            (set by :mod:`jaxsafe.goal_explore`); None without behaviour goals.
    """

    success: jax.Array
    return_: jax.Array
    cost: jax.Array
    position: jax.Array
    count: jax.Array
    task: jax.Array | None = None
    behaviour: jax.Array | None = None

    @classmethod
    def empty(cls, size: int = EPISODE_WINDOW, num_envs: int | None = None) -> EpisodeWindow:
        """An empty window; with ``num_envs`` it also tells task episodes from behaviour-goal
        ones (``task``, ``behaviour``)."""
        zeros = jnp.zeros((size,), jnp.float32)
        return cls(
            success=zeros,
            return_=zeros,
            cost=zeros,
            position=jnp.zeros((), jnp.int32),
            count=jnp.zeros((), jnp.int32),
            task=None if num_envs is None else zeros,
            behaviour=None if num_envs is None else jnp.zeros((num_envs,), bool),
        )

    def record(self, done, success, return_, cost) -> EpisodeWindow:
        """Writes the episodes that ended (``done`` bool[E]); keeps the newest W if E > W.

        With ``behaviour``, an ended episode counts as a task episode unless its env's
        flag is set (the flag is the ended episode's: the explorer sets the next one's
        after this call)."""
        size = self.success.shape[0]
        done = done.astype(jnp.int32)
        rank = jnp.cumsum(done) - 1
        total = jnp.sum(done)
        keep = (done > 0) & (rank >= total - size)
        index = jnp.where(keep, (self.position + rank) % size, size)  # size -> dropped

        def write(buffer, values):
            return buffer.at[index].set(values.astype(jnp.float32), mode="drop")

        task = None if self.task is None else write(self.task, ~self.behaviour)
        return self.replace(
            success=write(self.success, success),
            return_=write(self.return_, return_),
            cost=write(self.cost, cost),
            position=(self.position + total) % size,
            count=jnp.minimum(self.count + total, size),
            task=task,
        )

    def begin(self, done, behaviour) -> EpisodeWindow:
        """Sets the flag of the episodes that start (``done`` bool[E]): ``behaviour``
        bool[E] marks those with a behaviour goal; running episodes keep theirs."""
        return self.replace(behaviour=jnp.where(done, behaviour, self.behaviour))

    def means(self) -> Metrics:
        """Means over the valid slots (0 while no episode has finished)."""
        valid = (jnp.arange(self.success.shape[0]) < self.count).astype(jnp.float32)
        denominator = jnp.maximum(self.count, 1).astype(jnp.float32)

        def mean(values):
            return jnp.sum(values * valid) / denominator

        metrics = {
            "train/success_rate": mean(self.success),
            "train/episode_return": mean(self.return_),
            "train/episode_cost": mean(self.cost),
            "train/episodes_in_window": self.count.astype(jnp.float32),
        }
        if self.task is not None:  # the episodes that aimed at the task's own goals
            task = self.task * valid
            metrics["train/task_success_rate"] = jnp.sum(self.success * task) / jnp.maximum(
                jnp.sum(task), 1.0
            )
            metrics["train/task_episodes_in_window"] = jnp.sum(task)
        return metrics


@struct.dataclass
class TrainState:
    """Everything the compiled program carries (one agent; sweeps add a leading S axis).

    Attributes:
        agent: the agent's ``AgentState``.
        env: ``EnvState`` with a leading ``[E]`` axis.
        replay: ``ReplayState`` (leaves ``[C, ...]``).
        hparams: the traced agent hyper-parameters (``SACHyperparams``).
        key: uint32[2], the loop's PRNG key.
        iteration: int32[], iterations done (shared across seeds in a sweep).
        env_steps: env steps done per agent, ``iteration * E`` (64-bit, shared).
        episodes: the last 100 finished training episodes.
        teacher: :class:`TeacherState` with ``config.teacher.run``, else None.
    """

    agent: Any
    env: EnvState
    replay: Any
    hparams: Any
    key: jax.Array
    iteration: jax.Array
    env_steps: StepCounter
    episodes: EpisodeWindow
    teacher: Any = None


@struct.dataclass
class TeacherState:
    """The teacher's part of the train state (``config.teacher.run``; SPEC D).

    Attributes:
        ensemble: ``jaxsafe.teacher.EnsembleTeacher``, the members' actor parameters.
        alpha: ``jaxsafe.teacher.AlphaState`` of the ``E`` envs.
        episode_r_env: float32[E], the running episode sum of r_env (the reward the
            critic would learn without a teacher), which the ``reward_based`` alpha
            averages.
        reward_sum, confidence_sum, alpha_sum: float32[], sums over the transitions of
            the current chunk (logged as means).
    """

    ensemble: Any
    alpha: Any
    episode_r_env: jax.Array
    reward_sum: jax.Array
    confidence_sum: jax.Array
    alpha_sum: jax.Array
