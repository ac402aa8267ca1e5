"""The compiled training program: ``make_train(config, env) -> (init, train_chunk)``.

One **iteration** steps all ``E = num_envs`` envs once (a ``jax.vmap`` of the
single-env ``step``) and writes the ``E`` transitions to the replay buffer. One
**update round** is ``update_every`` iterations followed by ``updates_per_iteration``
gradient updates, so the update ratio is ``updates_per_iteration / update_every``
updates per iteration (fractional ratios without ``lax.cond`` on every iteration).
``train_chunk`` is a ``jax.lax.scan`` over ``iterations_per_chunk / update_every``
rounds; it takes only the train state (hyper-parameters are traced inside it) and
returns metrics reduced in-graph, so the host sees one small dict per chunk.

Schedule (SPEC C.2, per agent, counted in env steps):

- actions are uniform in [-1, 1] while ``env_steps < init_steps``, then the stochastic
  actor acts;
- no gradient update runs before ``max(init_steps, batch_size)`` env steps, and none
  while the buffer holds fewer than ``batch_size`` transitions (after a resume without
  the buffer);
- with ``init_burst`` the first update round that reaches ``init_steps`` runs
  ``init_steps`` updates instead (the original's catch-up burst).

The schedule depends only on ``TrainState.iteration``, which :mod:`jaxsafe.sweep`
keeps *unbatched* across seeds, so these branches stay real ``lax.cond``/``switch``
under the seed ``vmap`` (a batched predicate would run both branches, burst included,
on every iteration).

Replay content: ``obs = observation_fn(obs_t)``, ``next_obs =
observation_fn(final_obs)`` (the true s_{t+1}, before any auto-reset), the raw env
reward and cost (shaping is the agent's job), ``terminated`` and ``truncated``, and
``teacher_reward`` = 0, or with ``config.teacher`` the ensemble teacher's ``r_teacher``
for s_{t+1} together with ``teacher_alpha``, the alpha of the transition's episode (the
agent trains on the Preference Reward ``(1 - alpha) r_env - alpha r_teacher``; SPEC D),
and with hindsight replay or n-step returns (``config.episode_replay``) ``episode_step``,
the env's step count at s_t, which :mod:`jaxsafe.her` samples by.
With ``--obs-norm`` (an agent with ``observe``) each iteration first merges its ``E``
observations s_t into the agent's running statistics (random warm-up steps included),
then acts; the buffer keeps the raw observations and the agent normalises what it reads.
Pixel agents (``config.pixels``, :data:`PIXEL_ALGOS`) get the same transitions; their
buffer (:mod:`jaxsafe.pixel_replay`) stores each frame once and rebuilds the stacks when
sampling.

All functions returned here are pure and unjitted; :mod:`jaxsafe.sweep` adds the seed
axis and the ``jit`` (with the train state donated).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jaxsafe import teacher as pr
from jaxsafe.algos import safety
from jaxsafe.config import TrainConfig
from jaxsafe.envs.base import EnvState, flatten_obs
from jaxsafe.types import Metrics, PRNGKey, Transition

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
        import numpy as np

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
    """

    success: jax.Array
    return_: jax.Array
    cost: jax.Array
    position: jax.Array
    count: jax.Array

    @classmethod
    def empty(cls, size: int = EPISODE_WINDOW) -> EpisodeWindow:
        zeros = jnp.zeros((size,), jnp.float32)
        return cls(
            success=zeros,
            return_=zeros,
            cost=zeros,
            position=jnp.zeros((), jnp.int32),
            count=jnp.zeros((), jnp.int32),
        )

    def record(self, done, success, return_, cost) -> EpisodeWindow:
        """Writes the episodes that ended (``done`` bool[E]); keeps the newest W if E > W."""
        size = self.success.shape[0]
        done = done.astype(jnp.int32)
        rank = jnp.cumsum(done) - 1
        total = jnp.sum(done)
        keep = (done > 0) & (rank >= total - size)
        index = jnp.where(keep, (self.position + rank) % size, size)  # size -> dropped

        def write(buffer, values):
            return buffer.at[index].set(values.astype(jnp.float32), mode="drop")

        return EpisodeWindow(
            success=write(self.success, success),
            return_=write(self.return_, return_),
            cost=write(self.cost, cost),
            position=(self.position + total) % size,
            count=jnp.minimum(self.count + total, size),
        )

    def means(self) -> Metrics:
        """Means over the valid slots (0 while no episode has finished)."""
        valid = (jnp.arange(self.success.shape[0]) < self.count).astype(jnp.float32)
        denominator = jnp.maximum(self.count, 1).astype(jnp.float32)

        def mean(values):
            return jnp.sum(values * valid) / denominator

        return {
            "train/success_rate": mean(self.success),
            "train/episode_return": mean(self.return_),
            "train/episode_cost": mean(self.cost),
            "train/episodes_in_window": self.count.astype(jnp.float32),
        }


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
        teacher: :class:`TeacherState` with ``config.teacher``, else None.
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
    """The teacher's part of the train state (``config.teacher``; SPEC D).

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


class RoundMetrics(NamedTuple):
    """Sums of the agent's update metrics over one round, and how many updates ran."""

    sums: Metrics
    updates: jax.Array


class AlgoSpec(NamedTuple):
    """How the loop builds an algorithm (registry entry of :data:`ALGOS`).

    Attributes:
        make_agent: ``(config, obs_dim, action_dim) -> Agent``.
        make_hyperparams: ``(**overrides) -> hparams pytree`` (traced, scalar leaves).
        observation_fn: env obs dict ``[..., *]`` -> agent input stored in the buffer.
        cost_modes: the cost modes the algorithm supports.
        pixels: the agent reads pixel observations; ``make_agent`` then takes the
            agent-input spec (a tree of ShapeDtypeStructs) instead of ``obs_dim``, and the
            replay is a :func:`jaxsafe.pixel_replay.make_pixel_replay` buffer.
        cost_mode_hyperparams: ``cost_mode -> {name: value}``, the traced
            hyper-parameters that make a run of the agent's ``per_run`` cost mode act as
            ``cost_mode`` (``jaxsafe.algos.sac.cost_mode_hyperparams``); None: the agent
            cannot train several cost modes in one program (``--sweep.cost``).
    """

    make_agent: Callable[..., Any]
    make_hyperparams: Callable[..., Any]
    observation_fn: Callable[[Any], Any]
    cost_modes: tuple[str, ...]
    pixels: bool = False
    cost_mode_hyperparams: Callable[[str], dict[str, float]] | None = None


def _make_sac_agent(config: TrainConfig, obs_dim: int, action_dim: int):
    from jaxsafe.algos import sac

    return sac.make_sac(
        sac.SACConfig(
            obs_dim=obs_dim,
            action_dim=action_dim,
            network=config.network,
            feature_dim=config.feature_dim,
            hidden_dims=tuple(config.hidden_dims),
            cost_mode=config.agent_cost_mode,
            entropy_in_cost_target=config.entropy_in_cost_target,
            safety_eval_samples=config.safety_eval_samples,
            actor_update_freq=config.actor_update_freq,
            target_update_freq=config.target_update_freq,
            use_teacher_reward=config.teacher is not None,
            layer_norm=config.layer_norm,
            obs_norm=config.obs_norm,
            obs_norm_clip=config.obs_norm_clip,
            obs_norm_eps=config.obs_norm_eps,
            num_atoms=config.num_atoms,
            v_min=config.v_min,
            v_max=config.v_max,
        )
    )


def _sac_hyperparams(**overrides):
    from jaxsafe.algos import sac

    return sac.default_hyperparams(**overrides)


def _sac_cost_mode_hyperparams(cost_mode: str) -> dict[str, float]:
    from jaxsafe.algos import sac

    return sac.cost_mode_hyperparams(cost_mode)


def _pixel_sac_config(config: TrainConfig, obs_spec, action_dim: int, **algo_fields):
    from jaxsafe.algos import pixel_sac

    robot_dim = 0
    if config.pixel_robot:
        if "robot" not in obs_spec:
            raise ValueError("--pixel-robot needs obs['robot'] from the env; pass --no-pixel-robot")
        robot_dim = int(obs_spec["robot"].shape[-1])
    return pixel_sac.PixelSACConfig(
        image_shape=tuple(obs_spec["pixels"].shape),
        action_dim=action_dim,
        robot_dim=robot_dim,
        network=config.network,
        feature_dim=config.feature_dim,
        hidden_dims=tuple(config.hidden_dims),
        robot_hidden_dims=tuple(config.robot_hidden_dims),
        cnn_dtype=config.cnn_dtype,
        cnn_conv=config.cnn_conv,
        cost_mode=config.agent_cost_mode,
        entropy_in_cost_target=config.entropy_in_cost_target,
        safety_eval_samples=config.safety_eval_samples,
        actor_update_freq=config.actor_update_freq,
        target_update_freq=config.target_update_freq,
        use_teacher_reward=config.teacher is not None,
        image_pad=config.image_pad,
        latent_penalty=config.ae_latent_penalty,
        reproduce_drq_robot_bug=config.reproduce_drq_robot_bug,
        **algo_fields,
    )


def _make_pixel_sac_agent(config: TrainConfig, obs_spec, action_dim: int):
    from jaxsafe.algos import pixel_sac

    return pixel_sac.make_pixel_sac(_pixel_sac_config(config, obs_spec, action_dim))


def _make_drq_agent(config: TrainConfig, obs_spec, action_dim: int):
    from jaxsafe.algos import drq

    return drq.make_drq(
        _pixel_sac_config(
            config,
            obs_spec,
            action_dim,
            augmentation="crop",
            target_augmentations=config.drq_target_augmentations,
            q_augmentations=config.drq_q_augmentations,
        )
    )


def _make_sac_ae_agent(config: TrainConfig, obs_spec, action_dim: int):
    from jaxsafe.algos import sac_ae

    return sac_ae.make_sac_ae(_pixel_sac_config(config, obs_spec, action_dim, autoencoder=True))


def _pixel_hyperparams(**overrides):
    from jaxsafe.algos import pixel_sac

    return pixel_sac.default_hyperparams(**overrides)


def _pixel_observation(obs):
    from jaxsafe.algos.pixel_sac import pixel_observation

    return pixel_observation(obs)


_ALL_COST_MODES = ("none", "reward", "safety_training", "safety_evaluation", "lagrangian")


def _pixel_spec(make_agent) -> AlgoSpec:
    return AlgoSpec(
        make_agent=make_agent,
        make_hyperparams=_pixel_hyperparams,
        observation_fn=_pixel_observation,
        cost_modes=_ALL_COST_MODES,
        pixels=True,
    )


ALGOS: dict[str, AlgoSpec] = {
    "sac": AlgoSpec(
        make_agent=_make_sac_agent,
        make_hyperparams=_sac_hyperparams,
        observation_fn=flatten_obs,
        cost_modes=_ALL_COST_MODES,
        cost_mode_hyperparams=_sac_cost_mode_hyperparams,
    ),
    "drq": _pixel_spec(_make_drq_agent),
    "sac_ae": _pixel_spec(_make_sac_ae_agent),
}
"""``--algo`` name -> spec. ``sac`` is the state agent; drq and sac_ae read pixels. Only
the state agent trains several cost modes in one program (``--sweep.cost``)."""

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

    ``config.cost`` must be one of ``spec.cost_modes``; with ``config.sweep.cost`` every
    listed mode must be, and the agent must train several modes in one program
    (``spec.cost_mode_hyperparams``).
    """
    kind = "pixel " if spec.pixels else ""
    if config.sweep.cost:
        if spec.cost_mode_hyperparams is None:
            raise ValueError(
                f"--sweep.cost {' '.join(config.sweep.cost)}: the {kind}agent {config.algo!r} "
                "cannot train several cost modes in one program; give one --cost per "
                f"program (one of {list(spec.cost_modes)}), or use the state agent "
                "(--algo sac without --pixels)"
            )
        unsupported = [mode for mode in config.sweep.cost if mode not in spec.cost_modes]
        if unsupported:
            raise ValueError(
                f"{kind}algo {config.algo!r} does not support cost mode(s) {unsupported}; "
                f"supported: {list(spec.cost_modes)}"
            )
    if config.cost not in spec.cost_modes:
        raise ValueError(
            f"{kind}algo {config.algo!r} does not support cost mode {config.cost!r}; "
            f"supported: {list(spec.cost_modes)}"
        )


def observation_spec(env, observation_fn=flatten_obs):
    """The agent input of one env as a tree of ShapeDtypeStructs (``jax.eval_shape``)."""
    state = jax.eval_shape(env.reset, jax.ShapeDtypeStruct((2,), jnp.uint32))
    return jax.eval_shape(observation_fn, state.obs)


def build_replay(config: TrainConfig, env, *, num_buffers: int = 1, check_memory: bool = True):
    """The replay buffer of ``config``'s algorithm (host function, NOT jittable).

    State agents: :func:`jaxsafe.replay.make_replay`, or with hindsight replay or n-step
    returns (``config.episode_replay``) :func:`jaxsafe.her.make_goal_replay`. Pixel agents:
    :func:`jaxsafe.pixel_replay.make_pixel_replay` for ``config.num_envs`` envs, frame rings
    sized for ``config.min_episode_length`` (default ``env.episode_length``).

    Raises:
        ValueError: if the buffer cannot fit in free device memory (see the buffers).
    """
    spec = get_algo(config.algo, config.pixels)
    example = example_transition(
        env,
        spec.observation_fn,
        teacher=config.teacher is not None,
        episode_step=config.episode_replay,
    )
    if config.episode_replay:
        from jaxsafe import her

        return her.make_goal_replay(
            config.replay_capacity,
            example,
            num_envs=config.num_envs,
            episode_length=int(env.episode_length),
            strategy=config.her,
            ratio=config.her_ratio,
            n_step=config.n_step,
            compute_reward=her.env_reward_fn(env) if config.her != "none" else None,
            check_memory=check_memory,
            num_buffers=num_buffers,
        )
    if spec.pixels:
        from jaxsafe.pixel_replay import make_pixel_replay

        return make_pixel_replay(
            config.replay_capacity,
            example,
            num_envs=config.num_envs,
            min_episode_length=int(config.min_episode_length or env.episode_length),
            check_memory=check_memory,
            num_buffers=num_buffers,
        )
    from jaxsafe.replay import make_replay

    return make_replay(
        config.replay_capacity, example, check_memory=check_memory, num_buffers=num_buffers
    )


def observation_dim(env, observation_fn=flatten_obs) -> int:
    """Size of the agent input, found with ``jax.eval_shape`` (no reset runs)."""
    state = jax.eval_shape(env.reset, jax.ShapeDtypeStruct((2,), jnp.uint32))
    return int(jax.eval_shape(observation_fn, state.obs).shape[-1])


def example_transition(
    env, observation_fn=flatten_obs, *, teacher: bool = False, episode_step: bool = False
) -> Transition:
    """A zero :class:`Transition` with the per-transition shapes/dtypes of the buffer
    (``teacher_alpha`` stored only with a ``teacher``, ``episode_step`` only with
    ``episode_step``)."""
    state = jax.eval_shape(env.reset, jax.ShapeDtypeStruct((2,), jnp.uint32))
    obs = jax.eval_shape(observation_fn, state.obs)
    zeros_obs = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), obs)
    scalar = jnp.zeros((), jnp.float32)
    flag = jnp.zeros((), bool)
    return Transition(
        obs=zeros_obs,
        action=jnp.zeros((env.action_size,), jnp.float32),
        reward=scalar,
        cost=scalar,
        teacher_reward=scalar,
        terminated=flag,
        truncated=flag,
        next_obs=zeros_obs,
        teacher_alpha=scalar if teacher else None,
        episode_step=jnp.zeros((), jnp.int32) if episode_step else None,
    )


class TrainParts(NamedTuple):
    """The pieces :func:`make_train` is built from (exposed for tests and benchmarks).

    Attributes:
        init: ``(key uint32[2], hparams) -> TrainState``.
        train_round: ``TrainState -> (TrainState, RoundMetrics)``: ``update_every``
            iterations then one update round. ``train_chunk`` scans it.
        train_chunk: ``TrainState -> (TrainState, Metrics)``.
        agent: the ``Agent`` (pure functions).
        replay: the ``Replay`` (pure functions).
        observation_fn: env obs -> agent input.
    """

    init: Callable[[PRNGKey, Any], TrainState]
    train_round: Callable[[TrainState], tuple[TrainState, RoundMetrics]]
    train_chunk: Callable[[TrainState], tuple[TrainState, Metrics]]
    agent: Any
    replay: Any
    observation_fn: Callable[[Any], Any]


def make_train_parts(
    config: TrainConfig, env, agent=None, replay=None, teacher=None
) -> TrainParts:
    """Builds the pure functions of one agent's training program.

    Args:
        config: static configuration (closed over).
        env: single-env task with ``reset(key)`` / ``step(state, action)``.
        agent: optional ``Agent`` to use instead of ``ALGOS[config.algo]`` (tests).
        replay: optional ``Replay`` (default :func:`build_replay`).
        teacher: optional ``(TeacherModel, EnsembleTeacher)`` to use instead of
            loading ``config.teacher`` (:func:`jaxsafe.teacher.load_teacher`).

    Returns:
        :class:`TrainParts`.
    """
    spec = get_algo(config.algo, config.pixels)
    check_cost_modes(config, spec)
    observation_fn = spec.observation_fn
    if agent is None:
        if spec.pixels:
            agent_input = observation_spec(env, observation_fn)
        else:
            agent_input = observation_dim(env, observation_fn)
        agent = spec.make_agent(config, agent_input, env.action_size)
    if replay is None:
        replay = build_replay(config, env)
    if teacher is not None and config.teacher is None:
        raise ValueError("a teacher was given but config.teacher is None (set --teacher)")
    if config.teacher is not None and teacher is None:
        teacher = pr.load_teacher(
            config.teacher,
            members=config.teacher_members or None,
            env=config.env,
            checkpoint=config.teacher_checkpoint,
        )
    teacher_model, teacher_ensemble = teacher if config.teacher is not None else (None, None)

    num_envs = config.num_envs
    action_size = env.action_size
    update_every = config.update_every
    updates_per_round = config.updates_per_iteration
    burst_updates = config.init_steps if config.init_burst else 0
    batch_size = config.batch_size
    episode_replay, n_step = config.episode_replay, config.n_step
    if config.iterations_per_chunk % update_every:
        raise ValueError(
            f"iterations_per_chunk ({config.iterations_per_chunk}) must be a multiple of "
            f"update_every ({update_every})"
        )
    rounds_per_chunk = config.iterations_per_chunk // update_every
    # Iteration thresholds (static ints; comparing iterations avoids int32 overflow of
    # iteration * E): iteration i acts randomly while i * E < init_steps, and a round
    # updates once (iterations done) * E >= max(init_steps, batch_size).
    random_iterations = math.ceil(config.init_steps / num_envs)
    learn_iterations = math.ceil(max(config.init_steps, batch_size) / num_envs)

    reset_envs = jax.vmap(env.reset)
    step_envs = jax.vmap(env.step)
    observe = getattr(agent, "observe", None)  # running obs statistics (--obs-norm)

    def init(key: PRNGKey, hparams) -> TrainState:
        key, key_agent, key_env = jax.random.split(key, 3)
        return TrainState(
            agent=agent.init(key_agent, hparams),
            env=reset_envs(jax.random.split(key_env, num_envs)),
            replay=replay.init(),
            hparams=hparams,
            key=key,
            iteration=jnp.zeros((), jnp.int32),
            env_steps=StepCounter.zero(),
            episodes=EpisodeWindow.empty(),
            teacher=None if teacher_model is None else init_teacher_state(),
        )

    def init_teacher_state() -> TeacherState:
        zero = jnp.zeros((), jnp.float32)
        return TeacherState(
            ensemble=teacher_ensemble,
            alpha=pr.init_alpha(
                num_envs,
                config.pr_alpha_schedule,
                pr_alpha=config.pr_alpha,
                reward_min=config.pr_reward_min,
                total_env_steps=config.total_env_steps,
            ),
            episode_r_env=jnp.zeros((num_envs,), jnp.float32),
            reward_sum=zero,
            confidence_sum=zero,
            alpha_sum=zero,
        )

    def teach(state: TrainState, env_state: EnvState, action: jax.Array):
        """The teacher's reward for s_{t+1} and the alpha of each env's episode (SPEC D).

        Its keys are folded from the loop key, so the loop's own random stream (actions,
        updates) is the same as without a teacher.
        """
        teacher_state = state.teacher
        keys = jax.random.split(jax.random.fold_in(state.key, 0x7EAC), num_envs)
        next_obs = flatten_obs(env_state.final_obs)  # the finished episode's last obs
        r_teacher, confidence, _ = jax.vmap(
            lambda o, a, k: pr.teacher_step(teacher_model, teacher_state.ensemble, o, a, k)
        )(next_obs, action, keys)
        alpha = teacher_state.alpha.alpha  # this transition's episode
        hparams = state.hparams
        r_env = safety.compose_reward(
            env_state.reward.astype(jnp.float32),
            env_state.cost.astype(jnp.float32),
            jnp.zeros_like(r_teacher),  # r_env: the reward without the teacher's term
            reward_weight=hparams.reward_weight,
            cost_weight=hparams.cost_weight,
            cost_mode=config.agent_cost_mode,
            cost_shaping=hparams.cost_shaping,
        )
        episode_r_env = teacher_state.episode_r_env + r_env
        done = env_state.done.astype(bool)
        new_alpha = pr.alpha_at_episode_end(
            teacher_state.alpha,
            done,
            episode_r_env,
            config.pr_alpha_schedule,
            pr_alpha=config.pr_alpha,
            reward_min=config.pr_reward_min,
            env_steps=(state.iteration + 1).astype(jnp.float32) * num_envs,
            total_env_steps=config.total_env_steps,
        )
        new_state = teacher_state.replace(
            alpha=new_alpha,
            episode_r_env=jnp.where(done, 0.0, episode_r_env),
            reward_sum=teacher_state.reward_sum + jnp.sum(r_teacher),
            confidence_sum=teacher_state.confidence_sum + jnp.sum(confidence),
            alpha_sum=teacher_state.alpha_sum + jnp.sum(alpha),
        )
        return r_teacher.astype(jnp.float32), alpha.astype(jnp.float32), new_state

    def policy_actions(agent_state, obs, key):
        keys = jax.random.split(key, num_envs)
        return jax.vmap(lambda o, k: agent.act(agent_state, o, k, False))(obs, keys)

    def iterate(state: TrainState) -> TrainState:
        """Steps all envs once and stores the transitions.

        With ``agent.observe`` (``--obs-norm``) the E observations s_t are merged into the
        agent's running statistics first, so the actor already acts with them.
        """
        key, key_action = jax.random.split(state.key)
        obs = observation_fn(state.env.obs)
        agent_state = state.agent if observe is None else observe(state.agent, obs)
        action = jax.lax.cond(
            state.iteration < random_iterations,
            lambda: jax.random.uniform(key_action, (num_envs, action_size), jnp.float32, -1, 1),
            lambda: policy_actions(agent_state, obs, key_action).astype(jnp.float32),
        )
        action = jnp.clip(action, -1.0, 1.0)
        env_state = step_envs(state.env, action)
        teacher_reward = jnp.zeros((num_envs,), jnp.float32)
        teacher_alpha, teacher_state = None, state.teacher
        if teacher_model is not None:
            teacher_reward, teacher_alpha, teacher_state = teach(state, env_state, action)
        transition = Transition(
            obs=obs,
            action=action,
            reward=env_state.reward.astype(jnp.float32),
            cost=env_state.cost.astype(jnp.float32),
            teacher_reward=teacher_reward,
            terminated=env_state.terminated.astype(bool),
            truncated=env_state.truncated.astype(bool),
            next_obs=observation_fn(env_state.final_obs),
            teacher_alpha=teacher_alpha,
            episode_step=state.env.step_count.astype(jnp.int32) if episode_replay else None,
        )
        episodes = state.episodes.record(
            env_state.done,
            env_state.is_success,
            env_state.episode.return_,
            env_state.episode.cost_return,
        )
        return state.replace(
            agent=agent_state,
            env=env_state,
            replay=replay.add(state.replay, transition),
            key=key,
            iteration=state.iteration + 1,
            env_steps=state.env_steps.add(num_envs),
            episodes=episodes,
            teacher=teacher_state,
        )

    def sample(replay_state, key, hparams):
        if n_step > 1:  # the n-step sampler discounts with the run's gamma
            return replay.sample(replay_state, key, batch_size, gamma=hparams.gamma)
        return replay.sample(replay_state, key, batch_size)

    def update_step(carry, _):
        agent_state, replay_state, hparams, key = carry
        key, key_sample, key_update = jax.random.split(key, 3)
        batch = sample(replay_state, key_sample, hparams)
        agent_state, metrics = agent.update(agent_state, batch, hparams, key_update)
        return (agent_state, replay_state, hparams, key), metrics

    def metric_shapes(agent_state, replay_state, hparams, key):
        batch = jax.eval_shape(sample, replay_state, key, hparams)
        _, metrics = jax.eval_shape(agent.update, agent_state, batch, hparams, key)
        return metrics

    # The update branches take and return only what they change or read (agent state,
    # key; replay and hparams read-only), so the big env/replay buffers are not
    # operands that a conditional would have to copy.
    def run_updates(num_updates, agent_state, replay_state, hparams, key):
        key_updates = key
        (new_agent_state, *_), metrics = jax.lax.scan(
            update_step,
            (agent_state, replay_state, hparams, key_updates),
            None,
            length=num_updates,
        )
        # Per agent: hold updates while the buffer is short (resume without buffer).
        can_update = replay_state.size >= batch_size
        new_agent_state = jax.tree.map(
            lambda new, old: jnp.where(can_update, new, old), new_agent_state, agent_state
        )
        sums = jax.tree.map(
            lambda m: jnp.where(can_update, jnp.sum(m.astype(jnp.float32), axis=0), 0.0),
            metrics,
        )
        updates = jnp.where(can_update, num_updates, 0).astype(jnp.int32)
        return new_agent_state, RoundMetrics(sums, updates)

    def no_updates(agent_state, replay_state, hparams, key):
        shapes = metric_shapes(agent_state, replay_state, hparams, key)
        sums = jax.tree.map(lambda s: jnp.zeros(s.shape, jnp.float32), shapes)
        return agent_state, RoundMetrics(sums, jnp.zeros((), jnp.int32))

    def train_round(state: TrainState) -> tuple[TrainState, RoundMetrics]:
        """``update_every`` iterations, then this round's gradient updates."""
        if update_every == 1:
            state = iterate(state)
        else:
            state = jax.lax.fori_loop(0, update_every, lambda _, s: iterate(s), state)
        done = state.iteration  # iterations completed, after this round's env steps
        learning = done >= learn_iterations
        branches = [no_updates]
        phase = jnp.zeros((), jnp.int32)
        if updates_per_round > 0:
            branches.append(functools.partial(run_updates, updates_per_round))
            phase = jnp.where(learning, len(branches) - 1, phase)
        if burst_updates > 0:
            branches.append(functools.partial(run_updates, burst_updates))
            first = learning & (done - update_every < learn_iterations)
            phase = jnp.where(first, len(branches) - 1, phase)
        key, key_updates = jax.random.split(state.key)
        operands = (state.agent, state.replay, state.hparams, key_updates)
        if len(branches) == 1:
            agent_state, metrics = no_updates(*operands)
        else:
            agent_state, metrics = jax.lax.switch(phase, branches, *operands)
        return state.replace(agent=agent_state, key=key), metrics

    def train_chunk(state: TrainState) -> tuple[TrainState, Metrics]:
        """``rounds_per_chunk`` rounds in one ``lax.scan``; metrics reduced in-graph.

        Returns the new state and a flat dict of scalars: the agent's update metrics
        averaged over the updates of the chunk (0 if none ran), ``train/updates``
        (updates in the chunk), the last-100-episode means (``train/success_rate``,
        ``train/episode_return``, ``train/episode_cost``) and ``train/replay_size``.
        """

        def body(state, _):
            return train_round(state)

        if state.teacher is not None:
            zero = jnp.zeros((), jnp.float32)
            state = state.replace(
                teacher=state.teacher.replace(
                    reward_sum=zero, confidence_sum=zero, alpha_sum=zero
                )
            )
        state, rounds = jax.lax.scan(body, state, None, length=rounds_per_chunk)
        updates = jnp.sum(rounds.updates)
        denominator = jnp.maximum(updates, 1).astype(jnp.float32)
        metrics = {
            _metric_name(k): jnp.sum(v, axis=0) / denominator for k, v in rounds.sums.items()
        }
        metrics.update(state.episodes.means())
        metrics["train/updates"] = updates.astype(jnp.float32)
        metrics["train/replay_size"] = jnp.asarray(state.replay.size, jnp.float32)
        overflow = getattr(state.replay, "frame_overflow", None)  # pixel replay only
        if overflow is not None:
            metrics["train/replay_frame_overflow"] = overflow.astype(jnp.float32)
        if state.teacher is not None:
            transitions = float(rounds_per_chunk * update_every * num_envs)
            metrics["train/teacher_reward"] = state.teacher.reward_sum / transitions
            metrics["train/teacher_confidence"] = state.teacher.confidence_sum / transitions
            metrics["train/pr_alpha"] = state.teacher.alpha_sum / transitions
        return state, metrics

    return TrainParts(init, train_round, train_chunk, agent, replay, observation_fn)


def _metric_name(name: str) -> str:
    """Agent metrics without a namespace go under ``agent/``."""
    return name if "/" in name else f"agent/{name}"


def make_train(config: TrainConfig, env, agent=None) -> tuple[Callable, Callable]:
    """``(init, train_chunk)`` of one agent; see the module docstring.

    Args:
        config: static configuration.
        env: single-env task (``reset(key)``, ``step(state, action)``).
        agent: optional ``Agent`` replacing the registry's.

    Returns:
        ``init(key uint32[2], hparams) -> TrainState`` and
        ``train_chunk(TrainState) -> (TrainState, Metrics)``, both pure and unjitted.
    """
    parts = make_train_parts(config, env, agent)
    return parts.init, parts.train_chunk
