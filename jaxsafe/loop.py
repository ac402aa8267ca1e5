"""The compiled training program: ``make_train_parts(config, env, spec, ...)``.

``init`` and ``train_chunk`` of one agent, pure and unjitted. The program builder
(:mod:`jaxsafe.program`) picks the algorithm (``spec``, from
:mod:`jaxsafe.algos.registry`), loads the teacher and adds the run axis and ``jit``
(:mod:`jaxsafe.sweep`); this module imports no concrete agent and reads no files.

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
keeps *unbatched* across seeds, so the warm-up ``lax.cond`` stays a real branch and
the update count (0, ``updates_per_iteration`` or the burst) an unbatched trip count
of one ``while`` loop under the seed ``vmap`` (a batched predicate would run both
branches, and a batched count the longest loop for every agent).

Replay content: ``obs = observation_fn(obs_t)``, ``next_obs =
observation_fn(final_obs)`` (the true s_{t+1}, before any auto-reset), the raw env
reward and cost (shaping is the agent's job), ``terminated`` and ``truncated``, and
``teacher_reward`` = 0, or with ``config.teacher.run`` the ensemble teacher's ``r_teacher``
for s_{t+1} together with ``teacher_alpha``, the alpha of the transition's episode (the
agent trains on the Preference Reward ``(1 - alpha) r_env - alpha r_teacher``; SPEC D),
and with hindsight replay or n-step returns (``config.replay.episode_replay``) ``episode_step``,
the env's step count at s_t, which :mod:`jaxsafe.her` samples by. With
``--explore-goals`` the episodes that start in an iteration may get a behaviour goal
(:mod:`jaxsafe.goal_explore`) before the next iteration acts.
With ``--obs-norm`` (an agent with ``observe``) each iteration first merges its ``E``
observations s_t into the agent's running statistics (random warm-up steps included),
then acts; the buffer keeps the raw observations and the agent normalises what it reads.
Pixel agents (``config.pixels.enabled``, ``registry.PIXEL_ALGOS``) get the same transitions; their
buffer (:mod:`jaxsafe.pixel_replay`) stores each frame once and rebuilds the stacks when
sampling.

All functions returned here are pure and unjitted; :mod:`jaxsafe.sweep` adds the seed
axis and the ``jit`` (with the train state donated).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxsafe import her
from jaxsafe import teacher as pr
from jaxsafe.algos import safety
from jaxsafe.algos.common import AlgoSpec
from jaxsafe.config import TrainConfig
from jaxsafe.envs.base import EnvState, flatten_obs
from jaxsafe.goal_explore import make_goal_explorer
from jaxsafe.pixel_replay import make_pixel_replay
from jaxsafe.replay import make_replay
from jaxsafe.train_state import EpisodeWindow, StepCounter, TeacherState, TrainState
from jaxsafe.types import Metrics, PRNGKey, Transition


class RoundMetrics(NamedTuple):
    """Sums of the agent's update metrics over one round, and how many updates ran."""

    sums: Metrics
    updates: jax.Array


def observation_spec(env, observation_fn=flatten_obs):
    """The agent input of one env as a tree of ShapeDtypeStructs (``jax.eval_shape``)."""
    state = jax.eval_shape(env.reset, jax.ShapeDtypeStruct((2,), jnp.uint32))
    return jax.eval_shape(observation_fn, state.obs)


def build_replay(
    config: TrainConfig, env, spec: AlgoSpec, *, num_buffers: int = 1, check_memory: bool = True
):
    """The replay buffer of ``config``'s algorithm ``spec`` (host function, NOT jittable).

    State agents: :func:`jaxsafe.replay.make_replay`, or with hindsight replay or n-step
    returns (``config.replay.episode_replay``) :func:`jaxsafe.her.make_goal_replay`. Pixel agents:
    :func:`jaxsafe.pixel_replay.make_pixel_replay` for ``config.env.num_envs`` envs, frame rings
    sized for ``config.env.min_episode_length`` (default ``env.episode_length``).

    Raises:
        ValueError: if the buffer cannot fit in free device memory (see the buffers).
    """
    example = example_transition(
        env,
        spec.observation_fn,
        teacher=config.teacher.run is not None,
        episode_step=config.replay.episode_replay,
        imitation=config.imitates_teacher,
    )
    if config.replay.episode_replay:
        return her.make_goal_replay(
            config.replay.replay_capacity,
            example,
            num_envs=config.env.num_envs,
            episode_length=int(env.episode_length),
            strategy=config.replay.her,
            ratio=config.replay.her_ratio,
            n_step=config.replay.n_step,
            compute_reward=her.env_reward_fn(env) if config.replay.her != "none" else None,
            check_memory=check_memory,
            num_buffers=num_buffers,
        )
    if spec.pixels:
        return make_pixel_replay(
            config.replay.replay_capacity,
            example,
            num_envs=config.env.num_envs,
            min_episode_length=int(config.env.min_episode_length or env.episode_length),
            check_memory=check_memory,
            num_buffers=num_buffers,
        )
    return make_replay(
        config.replay.replay_capacity, example, check_memory=check_memory, num_buffers=num_buffers
    )


def observation_dim(env, observation_fn=flatten_obs) -> int:
    """Size of the agent input, found with ``jax.eval_shape`` (no reset runs)."""
    state = jax.eval_shape(env.reset, jax.ShapeDtypeStruct((2,), jnp.uint32))
    return int(jax.eval_shape(observation_fn, state.obs).shape[-1])


def example_transition(
    env,
    observation_fn=flatten_obs,
    *,
    teacher: bool = False,
    episode_step: bool = False,
    imitation: bool = False,
) -> Transition:
    """A zero :class:`Transition` with the per-transition shapes/dtypes of the buffer
    (``teacher_alpha`` stored only with a ``teacher``, ``episode_step`` only with
    ``episode_step``, ``teacher_action`` and ``teacher_confidence`` only with
    ``imitation``)."""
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
        teacher_action=jnp.zeros((env.action_size,), jnp.float32) if imitation else None,
        teacher_confidence=scalar if imitation else None,
    )


class TrainParts(NamedTuple):
    """The pure functions of one agent's training program (:func:`make_train_parts`).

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


def _warmup_policy(config: TrainConfig, env) -> Callable[[PRNGKey, Any], jax.Array]:
    """``(key, raw obs[E]) -> actions[E, A]`` of the first ``init_steps`` env steps.

    ``random``: uniform in [-1, 1]. ``scripted`` (``--init-policy``, a diagnostic): the
    env's scripted policy plus N(0, init_noise^2) noise, clipped to [-1, 1].
    """
    num_envs, action_size = config.env.num_envs, env.action_size
    if config.schedule.init_policy == "random":
        return lambda key, obs: jax.random.uniform(
            key, (num_envs, action_size), jnp.float32, -1, 1
        )
    from jaxsafe.envs.scripted import scripted_policy

    policy = jax.vmap(scripted_policy(env))
    noise = config.schedule.init_noise

    def scripted(key, obs):
        action = policy(obs) + noise * jax.random.normal(key, (num_envs, action_size))
        return jnp.clip(action, -1.0, 1.0).astype(jnp.float32)

    return scripted


def make_train_parts(
    config: TrainConfig, env, spec: AlgoSpec, *, agent=None, replay=None, teacher=None
) -> TrainParts:
    """Builds the pure functions of one agent's training program.

    The program builder (:func:`jaxsafe.program.make_train_parts`) looks the algorithm up
    in the registry and loads the teacher; this function reads no files.

    Args:
        config: static configuration (closed over).
        env: single-env task with ``reset(key)`` / ``step(state, action)``.
        spec: the algorithm (:func:`jaxsafe.algos.registry.get_algo`): builds the agent
            and gives the observation function.
        agent: optional ``Agent`` to use instead of ``spec.make_agent``'s (tests).
        replay: optional ``Replay`` (default :func:`build_replay`).
        teacher: ``(TeacherModel, EnsembleTeacher)`` when ``config.teacher.run`` is set
            (:func:`jaxsafe.program.load_teacher`), else None.

    Returns:
        :class:`TrainParts`.

    Raises:
        ValueError: a teacher without ``config.teacher.run`` or the other way round.
    """
    observation_fn = spec.observation_fn
    if agent is None:
        if spec.pixels:
            agent_input = observation_spec(env, observation_fn)
        else:
            agent_input = observation_dim(env, observation_fn)
        agent = spec.make_agent(config, agent_input, env.action_size)
    if replay is None:
        replay = build_replay(config, env, spec)
    if teacher is not None and config.teacher.run is None:
        raise ValueError("a teacher was given but config.teacher.run is None (set --teacher)")
    if config.teacher.run is not None and teacher is None:
        raise ValueError(
            f"config.teacher.run is {config.teacher.run!r} but no teacher was given (load it with "
            "jaxsafe.program.load_teacher, or build with jaxsafe.program.make_train_parts)"
        )
    teacher_model, teacher_ensemble = teacher if config.teacher.run is not None else (None, None)
    imitation = config.imitates_teacher

    num_envs = config.env.num_envs
    update_every = config.schedule.update_every
    updates_per_round = config.schedule.updates_per_iteration
    burst_updates = config.schedule.init_steps if config.schedule.init_burst else 0
    batch_size = config.schedule.batch_size
    episode_replay, n_step = config.replay.episode_replay, config.replay.n_step
    if config.iterations_per_chunk % update_every:
        raise ValueError(
            f"iterations_per_chunk ({config.iterations_per_chunk}) must be a multiple of "
            f"update_every ({update_every})"
        )
    rounds_per_chunk = config.iterations_per_chunk // update_every
    # Iteration thresholds (static ints; comparing iterations avoids int32 overflow of
    # iteration * E): iteration i acts randomly while i * E < init_steps, and a round
    # updates once (iterations done) * E >= max(init_steps, batch_size).
    random_iterations = math.ceil(config.schedule.init_steps / num_envs)
    learn_iterations = math.ceil(max(config.schedule.init_steps, batch_size) / num_envs)

    reset_envs = jax.vmap(env.reset)
    step_envs = jax.vmap(env.step)
    warmup_actions = _warmup_policy(config, env)
    observe = getattr(agent, "observe", None)  # running obs statistics (--obs-norm)
    explore_goals = make_goal_explorer(config, env)  # --explore-goals (None: off)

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
            episodes=EpisodeWindow.empty(
                num_envs=None if explore_goals is None else num_envs
            ),
            teacher=None if teacher_model is None else init_teacher_state(hparams),
        )

    def init_teacher_state(hparams) -> TeacherState:
        zero = jnp.zeros((), jnp.float32)
        return TeacherState(
            ensemble=teacher_ensemble,
            alpha=pr.init_alpha(
                num_envs,
                config.teacher.pr_alpha_schedule,
                pr_alpha=hparams.pr_alpha,
                reward_min=config.teacher.pr_reward_min,
                total_env_steps=config.schedule.total_env_steps,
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
            config.teacher.pr_alpha_schedule,
            pr_alpha=hparams.pr_alpha,
            reward_min=config.teacher.pr_reward_min,
            env_steps=(state.iteration + 1).astype(jnp.float32) * num_envs,
            total_env_steps=config.schedule.total_env_steps,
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
            lambda: warmup_actions(key_action, state.env.obs),
            lambda: policy_actions(agent_state, obs, key_action).astype(jnp.float32),
        )
        action = jnp.clip(action, -1.0, 1.0)
        env_state = step_envs(state.env, action)
        teacher_reward = jnp.zeros((num_envs,), jnp.float32)
        teacher_alpha, teacher_state = None, state.teacher
        teacher_action = teacher_confidence = None
        if teacher_model is not None:
            teacher_reward, teacher_alpha, teacher_state = teach(state, env_state, action)
        if imitation:  # the teacher's action at s_t, for the actor's imitation term
            teacher_action, teacher_confidence = jax.vmap(
                lambda o: pr.imitation_target(teacher_model, state.teacher.ensemble, o)
            )(flatten_obs(state.env.obs))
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
            teacher_action=teacher_action,
            teacher_confidence=teacher_confidence,
        )
        replay_state = replay.add(state.replay, transition)
        episodes = state.episodes.record(
            env_state.done,
            env_state.is_success,
            env_state.episode.return_,
            env_state.episode.cost_return,
        )
        if explore_goals is not None:  # new episodes may aim at a behaviour goal
            env_state, explored = explore_goals(env_state, replay_state, state.key)
            episodes = episodes.begin(env_state.done.astype(bool), explored)
        return state.replace(
            agent=agent_state,
            env=env_state,
            replay=replay_state,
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

    def metric_shapes(agent_state, replay_state, hparams, key):
        batch = jax.eval_shape(sample, replay_state, key, hparams)
        _, metrics = jax.eval_shape(agent.update, agent_state, batch, hparams, key)
        return metrics

    def run_updates(num_updates, agent_state, replay_state, hparams, key):
        """``num_updates`` gradient updates (a traced count, the same for every agent).

        One ``while`` loop whose carry XLA updates in place; a conditional with an
        update branch and an empty one returned a fresh copy of the whole agent state
        (parameters and optimiser moments) every round, updating or not. Each agent
        holds its state while its buffer is short (resume without buffer); the select
        fuses with the optimiser's element-wise update.
        """
        can_update = replay_state.size >= batch_size
        shapes = metric_shapes(agent_state, replay_state, hparams, key)
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, jnp.float32), shapes)

        def update_step(_, carry):
            agent_state, sums, key = carry
            key, key_sample, key_update = jax.random.split(key, 3)
            batch = sample(replay_state, key_sample, hparams)
            new_agent_state, metrics = agent.update(agent_state, batch, hparams, key_update)
            agent_state = jax.tree.map(
                lambda new, old: jnp.where(can_update, new, old), new_agent_state, agent_state
            )
            sums = jax.tree.map(
                lambda total, m: total + jnp.where(can_update, m.astype(jnp.float32), 0.0),
                sums,
                metrics,
            )
            return agent_state, sums, key

        agent_state, sums, _ = jax.lax.fori_loop(
            0, num_updates, update_step, (agent_state, zeros, key)
        )
        updates = jnp.where(can_update, num_updates, 0).astype(jnp.int32)
        return agent_state, RoundMetrics(sums, updates)

    def train_round(state: TrainState) -> tuple[TrainState, RoundMetrics]:
        """``update_every`` iterations, then this round's gradient updates."""
        if update_every == 1:
            state = iterate(state)
        else:
            state = jax.lax.fori_loop(0, update_every, lambda _, s: iterate(s), state)
        done = state.iteration  # iterations completed, after this round's env steps
        learning = done >= learn_iterations
        num_updates = jnp.where(learning, updates_per_round, 0)
        if burst_updates > 0:
            first = learning & (done - update_every < learn_iterations)
            num_updates = jnp.where(first, burst_updates, num_updates)
        key, key_updates = jax.random.split(state.key)
        agent_state, metrics = run_updates(
            num_updates.astype(jnp.int32), state.agent, state.replay, state.hparams, key_updates
        )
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
