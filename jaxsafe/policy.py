"""A trained policy as a pure function: ``jaxsafe.load_policy(RUN)`` (host loader).

Use from a notebook or script::

    import jax, jaxsafe

    policy = jaxsafe.load_policy("runs/default")        # run 0, latest checkpoint
    act = jax.jit(policy.act)                           # obs dict -> float32[A]
    state = policy.env.reset(jax.random.PRNGKey(0))
    for _ in range(policy.env.episode_length):
        state = policy.env.step(state, act(state.obs))

``policy.act(obs, key=None)`` takes the observation dict of **one** env (``state.obs``;
``jax.vmap`` it for a batch) and returns the action the run's final evaluation would
take: ``tanh(mu)``, or for ``safety_evaluation`` runs the safety-evaluation selector,
which samples candidates from ``key`` (default ``PRNGKey(0)``). The observation goes
through the run's own ``observation_fn`` (the flat state vector, or the pixel stack) and,
for a run trained with ``--obs-norm``, the agent's normaliser: its running statistics
are part of ``policy.agent_state`` (``obs_norm``), frozen at the checkpoint's values.
``policy.apply(agent_state, obs, key)`` is the same with the parameters as an argument.
:func:`play_episodes` plays whole episodes with it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal, NamedTuple, get_args

import jax
import jax.numpy as jnp

from jaxsafe.evaluation import default_policy

PolicyChoice = Literal["default", "deterministic", "selector"]
"""How a loaded run acts: as its final evaluation, tanh(mu), or through the selector."""
POLICIES: tuple[str, ...] = get_args(PolicyChoice)


class LoadedPolicy(NamedTuple):
    """One run's trained policy.

    Attributes:
        act: ``act(obs, key=None) -> float32[A]`` for one env's observation dict (pure).
        apply: ``apply(agent_state, obs, key) -> float32[A]`` (pure).
        agent_state: the run's agent state (no run axis).
        hparams: the run's hyper-parameters (no run axis).
        env: the run's single-env task (``reset``/``step``).
        config: the run's ``TrainConfig``.
        run: the run's entry of the program's run table (index, seed, name, ...).
        step: the env step of the checkpoint.
        policy: ``"deterministic"`` (tanh(mu)) or ``"safety"`` (the agent's ``eval_act``).
    """

    act: Callable[..., jax.Array]
    apply: Callable[..., jax.Array]
    agent_state: Any
    hparams: Any
    env: Any
    config: Any
    run: Any
    step: int
    policy: str


def _pick_run(runs, run: int | str):
    if isinstance(run, str) and not run.isdigit():
        names = [r.name for r in runs]
        if run not in names:
            raise ValueError(f"no run named {run!r}; the runs are {names}")
        return runs[names.index(run)]
    index = int(run)
    if not 0 <= index < len(runs):
        raise ValueError(f"run {index} does not exist; the program has runs 0..{len(runs) - 1}")
    return runs[index]


def load_policy(
    run_dir: str,
    *,
    run: int | str = 0,
    step: int | None = None,
    best_actor: bool = False,
    policy: PolicyChoice = "default",
) -> LoadedPolicy:
    """Loads one run of a training directory as a pure policy (host function).

    Args:
        run_dir: the training's ``--out``.
        run: index or name (``config.json``'s run table) of the run to load.
        step: checkpoint env step (default: the newest readable one).
        best_actor: act with the run's actor of its best periodic evaluation
            (``--save-best-actors``) instead of the checkpoint's.
        policy: ``default``: as the final evaluation (the selector for
            ``safety_evaluation`` runs, tanh(mu) otherwise); ``deterministic``: tanh(mu);
            ``selector``: the selector whatever the run's cost mode (programs of several
            cost modes or of ``safety_evaluation``).

    Raises:
        FileNotFoundError / ValueError: no such run directory, checkpoint or run.
    """
    from jaxsafe.best_actors import BestActors
    from jaxsafe.program import check_selector_has_critics, restore_for_actors, selector_everywhere

    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; choose one of {list(POLICIES)}")
    restored = restore_for_actors(run_dir, best_actors=best_actor, step=step)
    chosen = _pick_run(restored.runs, run)
    if policy == "default":
        check_selector_has_critics(run_dir, restored, [chosen])
    agent = restored.state.agent
    if best_actor:  # the actor (and with --obs-norm its statistics) of the best evaluation
        agent = BestActors(run_dir).into_agent(agent, required=[chosen.index])
    agent_state, hparams = jax.tree.map(
        lambda x: jnp.asarray(x)[chosen.index], (agent, restored.state.hparams)
    )
    if policy == "selector":
        hparams = selector_everywhere(run_dir, restored, [chosen], hparams)
    selector = policy == "selector" or (
        policy == "default" and default_policy(restored.config.agent_cost_mode) == "safety"
    )
    selects = policy == "selector" or chosen.cost == "safety_evaluation"  # this run's own
    name = "safety" if selector and selects else "deterministic"
    act_with = policy_act(restored.parts, selector)

    def apply(agent_state, obs, key):
        return act_with(agent_state, hparams, obs, key)

    def act(obs, key=None):
        return apply(agent_state, obs, jax.random.PRNGKey(0) if key is None else key)

    return LoadedPolicy(
        act, apply, agent_state, hparams, restored.program.env, restored.config, chosen,
        restored.step, name,
    )  # fmt: skip


def policy_act(parts, selector: bool) -> Callable[..., jax.Array]:
    """``act(agent_state, hparams, obs, key)`` for one env's observation dict: the agent's
    ``eval_act`` with ``selector`` (the selector for safety_evaluation agents; a per_run
    agent picks per run), else ``tanh(mu)``. The run's parameters are arguments, so one
    jitted caller serves every run of a program."""

    def act(agent_state, hparams, obs, key):
        agent_input = parts.observation_fn(obs)
        if selector:
            return parts.agent.eval_act(agent_state, agent_input, key, hparams)
        return parts.agent.act(agent_state, agent_input, key, True)

    return act


def play_episodes(env, act: Callable, key: jax.Array, num_episodes: int = 1):
    """Plays ``num_episodes`` full episodes side by side (jitted inside).

    Args:
        env: a single-env task built with ``auto_reset=False`` (else the last frame shows
            the next episode's start).
        act: ``act(obs, key) -> action`` for one env (e.g. ``LoadedPolicy.act``).
        key: PRNG key of the resets and the policy.
        num_episodes: ``E``, episodes played at once.

    Returns:
        The ``EnvState`` of every step with leading axes ``[T + 1, E]`` (the reset state
        first; ``T = env.episode_length``).
    """
    if num_episodes <= 0:
        raise ValueError(f"num_episodes must be > 0, got {num_episodes}")

    @jax.jit
    def rollout(key):
        key_reset, key_act = jax.random.split(key)
        first = jax.vmap(env.reset)(jax.random.split(key_reset, num_episodes))

        def step(state, step_key):
            keys = jax.random.split(step_key, num_episodes)
            action = jax.vmap(act)(state.obs, keys)
            state = jax.vmap(env.step)(state, jnp.clip(action, -1.0, 1.0))
            return state, state

        _, states = jax.lax.scan(step, first, jax.random.split(key_act, env.episode_length))
        return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, states)

    return rollout(key)


def without_auto_reset(config):
    """``config`` with the env option ``auto_reset=false`` (for whole-episode videos)."""
    return config.replace(env_options=(*config.env.env_options, "auto_reset=false"))
