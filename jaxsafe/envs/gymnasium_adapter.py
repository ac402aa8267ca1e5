"""Gymnasium views of the jaxsafe tasks: one env (``gymnasium.Env``) and N envs as one batch.

Install with the ``gymnasium`` extra (``pip install -e ".[gymnasium]"``). Importing this
module registers one id per task in ``jaxsafe.envs.ENVS`` (``jaxsafe/FetchReach-v0``,
``jaxsafe/FetchPush-v0``, ``jaxsafe/FetchPushBarrier-v0``), so after
``import jaxsafe.envs.gymnasium_adapter`` (or ``gymnasium.register_envs`` of it)::

    env = gymnasium.make("jaxsafe/FetchPush-v0", reward_type="sparse", episode_length=50)
    envs = gymnasium.make_vec("jaxsafe/FetchPush-v0", num_envs=256)  # one jitted batch

Keyword arguments are :class:`jaxsafe.envs.fetch.FetchConfig` fields except ``auto_reset``
(the adapter decides it). Both classes use the goal-env layout of gymnasium-robotics: a
``Dict`` observation with ``observation`` float32[O], ``achieved_goal`` float32[3] and
``desired_goal`` float32[3]; ``compute_reward(achieved_goal, desired_goal, info)``
(vectorised over leading axes, the task's own reward function); ``compute_cost`` and
``info["cost"]`` for the barrier's safety cost (0 for the other tasks); ``info["is_success"]``.

The time limit is the task's ``episode_length``, reported as ``truncated``; ``terminated`` is
always false. The ids are registered without ``max_episode_steps``, so ``gymnasium.make``
adds no ``TimeLimit`` of its own: set the length with ``episode_length``.

Seeding: ``reset(seed=s)`` starts from the PRNG key ``jax.random.PRNGKey(s)``; a later
``reset()`` without a seed continues from the key the episode carries, exactly as jaxsafe's
own auto-reset does, so ``reset(seed=s)`` followed by reset-after-each-episode replays the
episodes of the pure-JAX env reset with that key. The vector env seeds env ``i`` with
``s + i`` (Gymnasium's convention), so its env ``i`` equals a single env reset with
``seed=s + i``.

Autoreset (vector env, ``metadata["autoreset_mode"]``, Gymnasium's ``AutoresetMode``):
``NEXT_STEP`` (Gymnasium's default) returns the last observation of an ended episode; the
next ``step`` ignores that env's action and returns its fresh first observation with
reward 0 and no ``is_success``/``cost`` in ``info`` (their ``_key`` masks are false, as for
``SyncVectorEnv``). ``SAME_STEP`` (jaxsafe's native mode, no wasted step) returns the fresh
first observation at once, with the ended episode's last observation in
``info["final_obs"]`` and its info in ``info["final_info"]``. ``DISABLED`` never resets by
itself: call ``reset(options={"reset_mask": mask})``.

All arrays of one (batched) step cross from JAX to numpy in one ``jax.device_get``.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from jaxsafe.envs import ENVS, make, physics
from jaxsafe.envs.fetch import FetchEnv

GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")
ID_FORMAT = "jaxsafe/{task}-v0"
MAX_SEED = 2**32 - 1
STEP_INFO_KEYS = ("is_success", "cost")


def gymnasium_id(task: str) -> str:
    """The registered Gymnasium id of a jaxsafe task, e.g. ``jaxsafe/FetchPush-v0``."""
    if task not in ENVS:
        raise ValueError(f"unknown task {task!r}; available: {sorted(ENVS)}")
    return ID_FORMAT.format(task=task)


def _goal_obs(obs: dict[str, jax.Array]) -> dict[str, jax.Array]:
    return {k: obs[k] for k in GOAL_KEYS}


def _host(tree):
    """One device-to-host transfer of a pytree, as writable numpy arrays."""
    return jax.tree.map(np.array, jax.device_get(tree))


def seed_keys(seeds) -> np.ndarray:
    """uint32[N, 2]: ``jax.random.PRNGKey(s)`` for each seed (legacy threefry keys ``[0, s]``).

    Raises:
        ValueError: a seed that is not an int in ``[0, 2**32 - 1]``.
    """
    out = np.zeros((len(seeds), 2), np.uint32)
    for i, s in enumerate(seeds):
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or not 0 <= s <= MAX_SEED:
            raise ValueError(f"seed {s!r} is not allowed; use an int in [0, {MAX_SEED}] or None.")
        out[i, 1] = s
    return out


def _random_seeds(rng: np.random.Generator, n: int) -> list[int]:
    return [int(s) for s in rng.integers(0, MAX_SEED, size=n, dtype=np.uint64, endpoint=True)]


def _check_options(options: dict | None, allowed: tuple[str, ...]) -> dict:
    options = dict(options or {})
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ValueError(f"unknown reset option(s) {unknown}; allowed: {list(allowed)}")
    return options


def _observation_space(env: FetchEnv) -> spaces.Dict:
    shapes = env.observation_shapes
    return spaces.Dict({k: spaces.Box(-np.inf, np.inf, shapes[k], np.float32) for k in GOAL_KEYS})


def _action_space(env: FetchEnv) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, (env.action_size,), np.float32)


def _task_env(task: str, options: dict) -> FetchEnv:
    if "auto_reset" in options:
        raise ValueError(
            "auto_reset is set by the Gymnasium adapter (off: the adapter does the resets, "
            "as autoreset_mode says); do not pass it."
        )
    return _cached_env(task, tuple(sorted(options.items())))


@functools.cache
def _cached_env(task: str, options: tuple) -> FetchEnv:
    # One FetchEnv (and so one set of compiled functions) per configuration, shared by
    # every adapter instance: SyncVectorEnv of N single envs compiles once, not N times.
    return make(task, auto_reset=False, **dict(options))


def _step_outputs(state) -> tuple:
    return (
        _goal_obs(state.obs),
        state.reward,
        state.terminated,
        state.truncated,
        state.is_success,
        state.cost,
    )


@functools.cache
def _single_fns(env: FetchEnv):
    def reset(key):
        state = env.reset(key)
        return state, _goal_obs(state.obs)

    def step(state, action):
        state = env.step(state, action)
        return state, _step_outputs(state)

    return jax.jit(reset), jax.jit(step)


@functools.cache
def _vector_fns(env: FetchEnv):
    """One jitted reset and one jitted step serve all three autoreset modes (one compile each).

    ``env`` has ``auto_reset=False``; the modes differ only in traced masks:
    ``reset_first`` (NEXT_STEP: envs that ended on the previous step start a fresh episode
    instead of stepping) and ``same_step`` (SAME_STEP: envs that end now start afresh at
    once, keeping the step's reward and flags, exactly as jaxsafe's own auto-reset does).
    Fresh episodes start from the key each env carries, as in jaxsafe's auto-reset.
    """
    v_reset = jax.vmap(env.reset)
    v_step = jax.vmap(env.step)

    def select(mask, a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

    def where(mask, new, old):
        return jax.tree.map(functools.partial(select, mask), new, old)

    def where_state(mask, new, old):
        # The physics data through select_data: MuJoCo Warp's shared buffers stay old's.
        data = physics.select_data(mask, new.data, old.data, where=select)
        return where(mask, new.replace(data=None), old.replace(data=None)).replace(data=data)

    def reset(state, keys, mask):
        state = where_state(mask, v_reset(keys), state)
        return state, _goal_obs(state.obs)

    def step(state, actions, reset_first, same_step):
        stepped = v_step(state, actions)
        # Resets run only on the steps where some env needs one (a cond on the whole batch).
        stepped = jax.lax.cond(
            jnp.any(reset_first),
            lambda: where_state(reset_first, v_reset(state.key), stepped),
            lambda: stepped,
        )
        swap = jnp.logical_and(stepped.done, same_step)

        def swap_in_fresh():
            fresh = v_reset(stepped.key)
            return stepped.replace(
                data=physics.select_data(swap, fresh.data, stepped.data, where=select),
                obs=where(swap, fresh.obs, stepped.obs),
                goal=where(swap, fresh.goal, stepped.goal),
                step_count=jnp.where(swap, 0, stepped.step_count),
                key=where(swap, fresh.key, stepped.key),
            )

        state = jax.lax.cond(jnp.any(swap), swap_in_fresh, lambda: stepped)
        return state, (*_step_outputs(state), _goal_obs(state.final_obs))

    return jax.jit(reset), jax.jit(step)


def _as_batch(x: Any, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float32)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"{name} must have shape [..., 3], got {arr.shape}")
    return arr


def _compute_reward(env: FetchEnv, achieved_goal, desired_goal) -> np.ndarray:
    ag = _as_batch(achieved_goal, "achieved_goal")
    dg = _as_batch(desired_goal, "desired_goal")
    ag, dg = np.broadcast_arrays(ag, dg)
    batch = ag.shape[:-1]
    n = int(np.prod(batch))
    # Pad to a power of two so HER's varying batch sizes compile a few shapes only.
    padded = 1 << max(n - 1, 0).bit_length()
    pad = ((0, padded - n), (0, 0))
    fn = _reward_fn(env)
    r = np.asarray(fn(np.pad(ag.reshape(n, 3), pad), np.pad(dg.reshape(n, 3), pad)))[:n]
    return r.reshape(batch)[()]


@functools.cache
def _reward_fn(env: FetchEnv):
    return jax.jit(env.compute_reward)


def _compute_cost(achieved_goal, info) -> np.ndarray:
    """The safety cost does not depend on goals, so relabelling keeps the stored cost."""
    batch = _as_batch(achieved_goal, "achieved_goal").shape[:-1]
    if isinstance(info, dict):
        if "cost" not in info:
            raise ValueError(f"info has no 'cost' key (keys: {sorted(info)})")
        cost = np.asarray(info["cost"], np.float32)
    else:
        infos = np.asarray(info, dtype=object)
        if infos.shape != batch:
            raise ValueError(
                f"info must be a dict or an array of info dicts of shape {batch}, "
                f"got shape {infos.shape}"
            )
        cost = np.asarray([d["cost"] for d in infos.reshape(-1)], np.float32).reshape(batch)
    return np.broadcast_to(cost, batch).astype(np.float32)[()]


class JaxsafeGoalEnv(gym.Env):
    """One jaxsafe task as a ``gymnasium.Env`` (goal-env layout; see the module docstring).

    Args:
        task: a name in ``jaxsafe.envs.ENVS``.
        render_mode: only ``None`` (render with :mod:`jaxsafe.render`).
        **options: :class:`FetchConfig` fields except ``auto_reset``.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: str = "FetchPush", render_mode: str | None = None, **options):
        if render_mode is not None:
            raise ValueError(f"render_mode={render_mode!r} is not supported; use None.")
        self.task = task
        self.jaxsafe_env = _task_env(task, options)
        self.episode_length = self.jaxsafe_env.episode_length
        self.observation_space = _observation_space(self.jaxsafe_env)
        self.action_space = _action_space(self.jaxsafe_env)
        self._reset_fn, self._step_fn = _single_fns(self.jaxsafe_env)
        self._state = None

    @property
    def state(self):
        """The current :class:`jaxsafe.envs.EnvState` (None before the first reset)."""
        return self._state

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Starts an episode: from ``PRNGKey(seed)``, else from the key the last one carried.

        Returns:
            (observation dict, info ``{}``).
        """
        super().reset(seed=seed)
        _check_options(options, ())
        if seed is not None:
            key = seed_keys([seed])[0]
        elif self._state is not None:
            key = self._state.key
        else:
            key = seed_keys(_random_seeds(self.np_random, 1))[0]
        self._state, obs = self._reset_fn(key)
        return _host(obs), {}

    def step(self, action):
        """One control step. ``action``: float[4] in [-1, 1] (clipped; ``a[3]`` is ignored)."""
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, np.float32)
        if action.shape != self.action_space.shape:
            raise ValueError(
                f"action must have shape {self.action_space.shape}, got {action.shape}"
            )
        self._state, out = self._step_fn(self._state, action)
        obs, reward, terminated, truncated, is_success, cost = _host(out)
        info = dict(zip(STEP_INFO_KEYS, (float(is_success), float(cost)), strict=True))
        return obs, float(reward), bool(terminated), bool(truncated), info

    def compute_reward(self, achieved_goal, desired_goal, info=None) -> np.ndarray:
        """The task's reward for goal pairs; shapes ``[..., 3], [..., 3] -> [...]``."""
        return _compute_reward(self.jaxsafe_env, achieved_goal, desired_goal)

    def compute_cost(self, achieved_goal, desired_goal, info) -> np.ndarray:
        """The stored safety cost (goal-independent); ``info``: dict or array of dicts."""
        return _compute_cost(achieved_goal, info)

    def compute_terminated(self, achieved_goal, desired_goal, info=None) -> np.ndarray:
        """Always false: Fetch tasks end only by the time limit."""
        return np.zeros(_as_batch(achieved_goal, "achieved_goal").shape[:-1], bool)[()]

    def compute_truncated(self, achieved_goal, desired_goal, info=None) -> np.ndarray:
        """Always false: truncation depends on the step count, not on goals."""
        return np.zeros(_as_batch(achieved_goal, "achieved_goal").shape[:-1], bool)[()]


class JaxsafeVectorGoalEnv(VectorEnv):
    """N envs of one jaxsafe task stepped as one jitted ``vmap`` batch.

    Args:
        task: a name in ``jaxsafe.envs.ENVS``.
        num_envs: batch size N >= 1.
        autoreset_mode: a ``gymnasium.vector.AutoresetMode`` or its value string.
        max_episode_steps: alias of ``episode_length`` (``gymnasium.make_vec`` passes it).
        render_mode: only ``None``.
        **options: :class:`FetchConfig` fields except ``auto_reset``.
    """

    def __init__(
        self,
        task: str = "FetchPush",
        num_envs: int = 1,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
        **options,
    ):
        if render_mode is not None:
            raise ValueError(f"render_mode={render_mode!r} is not supported; use None.")
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} must be an int >= 1.")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ValueError(
                f"autoreset_mode={autoreset_mode!r} is not allowed; use one of "
                f"{[m.value for m in AutoresetMode]}."
            ) from None
        if max_episode_steps is not None:
            length = options.setdefault("episode_length", max_episode_steps)
            if length != max_episode_steps:
                raise ValueError(
                    f"max_episode_steps={max_episode_steps!r} and episode_length={length!r} "
                    "disagree; pass one of them."
                )
        if options.get("physics_impl") == "warp":  # MuJoCo Warp's contacts: one buffer
            options.setdefault("warp_max_worlds", num_envs)
        self.task = task
        self.num_envs = num_envs
        self.autoreset_mode = mode
        self.metadata = {"autoreset_mode": mode, "render_modes": []}
        self.jaxsafe_env = _task_env(task, options)
        self.episode_length = self.jaxsafe_env.episode_length
        self.single_observation_space = _observation_space(self.jaxsafe_env)
        self.single_action_space = _action_space(self.jaxsafe_env)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._reset_fn, self._step_fn = _vector_fns(self.jaxsafe_env)
        self._state = None
        self._done = np.zeros(num_envs, bool)

    @property
    def state(self):
        """The batched :class:`jaxsafe.envs.EnvState` (leading axis N; None before reset)."""
        return self._state

    def _keys(self, seed) -> np.ndarray:
        n = self.num_envs
        if seed is None:
            seeds = [None] * n
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            if not 0 <= seed <= MAX_SEED - (n - 1):
                raise ValueError(
                    f"seed {seed!r} is not allowed: env i gets seed + i, so use an int in "
                    f"[0, {MAX_SEED - (n - 1)}] for num_envs={n}."
                )
            seeds = [int(seed) + i for i in range(n)]
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(
                    f"a list of seeds must have num_envs={n} entries, got {len(seeds)}"
                )
        missing = [i for i, s in enumerate(seeds) if s is None]
        if missing and self._state is None:
            for i, s in zip(missing, _random_seeds(self.np_random, len(missing)), strict=True):
                seeds[i] = s
            missing = []
        keys = seed_keys([0 if s is None else s for s in seeds])
        if missing:
            keys[missing] = np.asarray(self._state.key)[missing]
        return keys

    def reset(self, *, seed=None, options: dict | None = None):
        """Resets all envs, or those in ``options["reset_mask"]`` (bool[N]).

        Args:
            seed: None, an int (env i gets ``seed + i``) or N ints/None.

        Returns:
            (batched observation dict, info ``{}``).
        """
        super().reset(seed=seed if isinstance(seed, (int, np.integer)) else None)
        options = _check_options(options, ("reset_mask",))
        keys = self._keys(seed)
        if "reset_mask" in options:
            mask = options["reset_mask"]
            if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_:
                raise TypeError(f"options['reset_mask'] must be a numpy bool array, got {mask!r}")
            if mask.shape != (self.num_envs,) or not mask.any():
                raise ValueError(
                    f"options['reset_mask'] must have shape ({self.num_envs},) with at least "
                    f"one True, got {mask!r}"
                )
            if self._state is None:
                raise RuntimeError("reset_mask needs a previous full reset()")
            state = self._state
        else:
            mask = np.ones(self.num_envs, bool)
            state = self._template()  # every env is replaced: only shapes matter
        self._state, obs = self._reset_fn(state, keys, mask)
        self._done = self._done & ~mask
        return _host(obs), {}

    def _template(self):
        shapes = jax.eval_shape(
            jax.vmap(self.jaxsafe_env.reset), jax.ShapeDtypeStruct((self.num_envs, 2), jnp.uint32)
        )
        return jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)

    def step(self, actions):
        """One control step of every env. ``actions``: float[N, 4] in [-1, 1].

        Returns:
            (obs dict of [N, ...], rewards float64[N], terminations bool[N],
            truncations bool[N], infos) in the layout of ``gymnasium.vector.SyncVectorEnv``.
        """
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, np.float32)
        if actions.shape != self.action_space.shape:
            raise ValueError(
                f"actions must have shape {self.action_space.shape}, got {actions.shape}"
            )
        mode = self.autoreset_mode
        if mode == AutoresetMode.DISABLED and self._done.any():
            raise RuntimeError(
                f"envs {np.flatnonzero(self._done).tolist()} ended their episode; with "
                "autoreset_mode=DISABLED reset them with reset(options={'reset_mask': m})."
            )
        reset_first = self._done if mode == AutoresetMode.NEXT_STEP else np.zeros_like(self._done)
        same_step = np.bool_(mode == AutoresetMode.SAME_STEP)
        self._state, out = self._step_fn(self._state, actions, reset_first, same_step)
        result = self._to_numpy(out, reset_first)
        self._done = result[2] | result[3]
        return result

    def _to_numpy(self, out, reset_first: np.ndarray):
        """The device outputs of one batched step as Gymnasium's vector step tuple.

        The one device-to-host transfer of the step, then ``SyncVectorEnv``'s info layout.
        """
        obs, reward, terminated, truncated, is_success, cost, final_obs = _host(out)
        values = dict(zip(STEP_INFO_KEYS, (is_success, cost), strict=True))
        done = terminated | truncated
        same_step = self.autoreset_mode == AutoresetMode.SAME_STEP
        # Gymnasium gives an env that was reset this step the reset's info ({}).
        has_info = ~(reset_first | (done & same_step))
        infos = _info_arrays(values, has_info)
        if same_step and done.any():
            final = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                final[i] = {k: v[i].copy() for k, v in final_obs.items()}
            infos["final_obs"], infos["_final_obs"] = final, done.copy()
            infos["final_info"], infos["_final_info"] = _info_arrays(values, done), done.copy()
        return obs, reward.astype(np.float64), terminated, truncated, infos

    def compute_reward(self, achieved_goal, desired_goal, info=None) -> np.ndarray:
        """The task's reward for goal pairs; shapes ``[..., 3], [..., 3] -> [...]``."""
        return _compute_reward(self.jaxsafe_env, achieved_goal, desired_goal)

    def compute_cost(self, achieved_goal, desired_goal, info) -> np.ndarray:
        """The stored safety cost (goal-independent); ``info``: dict or array of dicts."""
        return _compute_cost(achieved_goal, info)


def _info_arrays(values: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    """``SyncVectorEnv``'s info layout: float64 values (0 where masked out) and ``_key`` masks."""
    if not mask.any():
        return {}
    out = {}
    for k, v in values.items():
        out[k] = np.where(mask, v.astype(np.float64), 0.0)
        out[f"_{k}"] = mask.copy()
    return out


def register_gymnasium_envs() -> list[str]:
    """Registers ``jaxsafe/<task>-v0`` for every task in ``ENVS`` (idempotent).

    Returns:
        The ids registered by jaxsafe.
    """
    ids = []
    for task in ENVS:
        env_id = gymnasium_id(task)
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point=f"{__name__}:JaxsafeGoalEnv",
                vector_entry_point=f"{__name__}:JaxsafeVectorGoalEnv",
                kwargs={"task": task},
            )
        ids.append(env_id)
    return ids


GYMNASIUM_IDS = register_gymnasium_envs()

__all__ = [
    "GYMNASIUM_IDS",
    "JaxsafeGoalEnv",
    "JaxsafeVectorGoalEnv",
    "gymnasium_id",
    "register_gymnasium_envs",
    "seed_keys",
]
