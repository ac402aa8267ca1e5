"""The shared Fetch robot: model building, observation, action and episode logic.

The three thesis tasks (SPEC A) differ only in the scene (object, barrier), the reset
distributions and the cost; :class:`FetchEnv` holds everything they share and the task
modules (``fetch_reach.py``, ``fetch_push.py``, ``fetch_barrier.py``) fill in the rest.

Model (``assets/fetch_scene.xml``): the full Fetch arm with its 84 mesh-mesh contact
pairs does not run usefully under MJX, so the arm is replaced by its end effector. The
closed fingers become one box (half-sizes 0.0135 x 0.0149 x 0.0385) on a body with three
world-aligned slide joints and gravity compensation, welded to the mocap body with the
weld solref/solimp of Fetch. This keeps what the tasks observe (the grip site, pushed by a
lagging weld) and drops what they never use (the arm links; the fingers are blocked in all
three tasks and the model has no actuators, SPEC A.1). All geoms have contype/conaffinity
0; contacts come only from explicit pairs (gripper-table, gripper-object, object-table,
object-floor, gripper-barrier, object-barrier). The Newton solver runs 4 iterations with 4 line-search
iterations: with 2 iterations (6x faster than MuJoCo's defaults) MJX shot a block squeezed
between gripper and barrier off the table, which CPU MuJoCo with the same settings did not;
with 3 or more it matches CPU MuJoCo to a millimetre (tests/envs/test_physics.py).

Deliberate differences from the original (all documented in the README):
- The finger joints do not exist: ``gripper_state`` and ``gripper_vel`` are zeros, as they
  are (to within ~1e-6) in the original, where the fingers are reset to 0 after each step.
- The initial gripper position is set directly to the value the original reaches after
  its 10-step settling (SPEC A.1 table) rather than simulated from the arm's rest pose.
- The barrier is a mocap body with its size in the XML (SPEC H.12), not a ``geom_size``
  overwritten at reset.
- The finger contacts are condim 3 (no torsional friction) by default, where the original's
  finger pads are condim 4; ``finger_condim=4`` restores that. A pinned block slides along
  the barrier the same way under both (experiments/contact_condim.py), and condim 3 steps
  faster (fewer constraint rows).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxsafe import quiet
from jaxsafe.envs import physics, solver_loop
from jaxsafe.envs.base import EnvState, EpisodeStats, Obs

mjx = quiet.import_mjx()

ASSET_DIR = os.path.join(os.path.dirname(__file__), "assets")
CONTROL_DT = 0.04  # seconds per env step (SPEC A.1: 20 x 0.002)
ACTION_SCALE = 0.05  # metres of mocap displacement per unit action
DISTANCE_THRESHOLD = 0.05  # success radius (SPEC A.1)
OBJECT_HALF_SIZE = 0.025
GRIP_TO_LINK = 0.02  # the grip site sits 0.02 below the gripper_link origin
GRIPPER_HALF_SIZE = (0.0135, 0.0149, 0.0385)
GRIPPER_GEOM_OFFSET_Z = 0.0025  # geom centre above the gripper_link origin

# Initial grip-site positions the original reaches after its settling (SPEC A.1).
INITIAL_GRIP_REACH = (1.3418, 0.7491, 0.5347)
INITIAL_GRIP_PUSH = (1.3629, 0.7491, 0.4160)

_OBJECT_XML = """    <body name="object0" pos="1.25 0.53 0.425">
      <joint name="object0:joint" type="free" damping="0.01"/>
      <geom name="object0" type="box" size="0.025 0.025 0.025" mass="2" material="object_mat"/>
      <site name="object0" pos="0 0 0" size="0.02" rgba="1 0 0 0"/>
    </body>
"""
_BARRIER_XML = """    <body name="barrier0" mocap="true" pos="1.3 0.65 0.4249">
      <geom name="barrier0" type="box" size="{bs} 0.02 0.025" material="barrier_mat"/>
    </body>
"""
# Contact parameters of the finger pairs (gripper_table, gripper_object, gripper_barrier) per
# ``FetchConfig.finger_condim``. 4: the original's finger pads (condim 4, friction 1, 0.05,
# 0.01) combined with the block/barrier/table defaults by MuJoCo's rule (max condim,
# elementwise max friction; SPEC A.1). 3: tangential friction only, with the block's
# default torsional/rolling values, which condim 3 does not use.
FINGER_CONTACT = {
    3: 'condim="3" friction="1 1 0.005 0.0001 0.0001"',
    4: 'condim="4" friction="1 1 0.05 0.01 0.01"',
}
_OBJECT_PAIRS = """    <pair name="gripper_object" geom1="robot0:fingers" geom2="object0" {FINGER}/>
    <pair name="object_table" geom1="object0" geom2="table0" condim="3" friction="1 1 0.005 0.0001 0.0001"/>
    <pair name="object_floor" geom1="object0" geom2="floor0" condim="3" friction="1 1 0.005 0.0001 0.0001"/>
"""
_BARRIER_PAIRS = """    <pair name="gripper_barrier" geom1="robot0:fingers" geom2="barrier0" solref="0.004 1" {FINGER}/>
    <pair name="object_barrier" geom1="object0" geom2="barrier0" condim="3" solref="0.004 1" friction="1 1 0.005 0.0001 0.0001"/>
"""

SUBSTEP_CHOICES = (20, 10, 5)


def build_mjcf(has_object: bool, barrier_size: float | None, finger_condim: int) -> str:
    """The task's MJCF text, from the shared scene template.

    Args:
        has_object: add the block and its pairs.
        barrier_size: the barrier's x half-size, or None for no barrier.
        finger_condim: a key of ``FINGER_CONTACT`` (the finger pairs' condim and friction).
    """
    if isinstance(finger_condim, bool) or finger_condim not in FINGER_CONTACT:
        raise ValueError(
            f"finger_condim={finger_condim!r} is not allowed; choose one of "
            f"{tuple(FINGER_CONTACT)}."
        )
    with open(os.path.join(ASSET_DIR, "fetch_scene.xml")) as f:
        template = f.read()
    obj = _OBJECT_XML if has_object else ""
    barrier = _BARRIER_XML.format(bs=barrier_size) if barrier_size is not None else ""
    pairs = (_OBJECT_PAIRS if has_object else "") + (
        _BARRIER_PAIRS if barrier_size is not None else ""
    )
    text = template.replace("{OBJECT}", obj).replace("{BARRIER}", barrier)
    return text.replace("{PAIRS}", pairs).replace("{FINGER}", FINGER_CONTACT[finger_condim])


def mat2euler(mat: jax.Array) -> jax.Array:
    """Euler angles of a rotation matrix with gym's ``rotations.mat2euler`` convention."""
    cy = jnp.sqrt(mat[2, 2] ** 2 + mat[1, 2] ** 2)
    ok = cy > np.finfo(np.float64).eps * 4.0
    z = jnp.where(ok, -jnp.arctan2(mat[0, 1], mat[0, 0]), -jnp.arctan2(-mat[1, 0], mat[1, 1]))
    y = -jnp.arctan2(-mat[0, 2], cy)
    x = jnp.where(ok, -jnp.arctan2(mat[1, 2], mat[2, 2]), 0.0)
    return jnp.stack([x, y, z])


def goal_distance(a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.linalg.norm(a - b, axis=-1)


@dataclass(frozen=True)
class FetchConfig:
    """Static options of a Fetch task (hashable; closed over by reset/step).

    Attributes:
        reward_type: ``"dense"`` (r = -d) or ``"sparse"`` (r = -(d > 0.05)).
        episode_length: steps before truncation (SPEC A.1: 50 / 100 / 150).
        n_substeps: physics substeps per 0.04 s control step (20, 10 or 5); the
            timestep is 0.04 / n_substeps.
        auto_reset: re-sample a fresh episode inside ``step`` when one ends.
        cost_geometry: barrier task only. ``"original"`` (SPEC A.2: points to a box of
            half the barrier's half-extents) or ``"physical"`` (box-to-box distance of
            the gripper and object boxes to the true barrier box).
        finger_condim: contact dimension of the finger pairs (gripper with table, object
            and barrier). 3 (default): tangential friction only. 4: the original's finger
            pads, which add torsional friction 0.05 (their rolling friction 0.01 would
            need condim 6; it is unused here as in the original).
        solver_iterations: Newton iterations per substep (default 4; 2 shot a squeezed
            block off the table, see the module docstring).
        ls_iterations: line-search iterations per Newton iteration (default 4).
        solver_loop: ``"while"`` (default, MJX's Newton loop, which ends when the cost
            stops improving) or ``"fixed"`` (the same solver as a loop of exactly
            ``solver_iterations`` trips, so that XLA:GPU need not read the loop's
            condition back to the host on every trip; same physics, jax only); see
            :mod:`jaxsafe.envs.solver_loop`.
        physics_impl: ``"jax"`` (default, MJX's JAX pipeline) or ``"warp"`` (MuJoCo Warp,
            needs ``warp-lang``); see :mod:`jaxsafe.envs.physics`.
        warp_max_worlds: warp only: the most envs one vmapped call steps (all vmap axes
            together). MuJoCo Warp's contact buffer is shared by those worlds and sized
            for this many; ``jaxsafe.train`` sets it from the run's envs, seeds and eval
            envs.
    """

    reward_type: str = "dense"
    episode_length: int = 50
    n_substeps: int = 20
    auto_reset: bool = True
    cost_geometry: str = "original"
    finger_condim: int = 3
    solver_iterations: int = 4
    ls_iterations: int = 4
    solver_loop: str = "while"
    physics_impl: str = "jax"
    warp_max_worlds: int = 1024


class FetchEnv:
    """Base of the Fetch tasks. Subclasses set the class attributes and sampling hooks.

    Not thread-unsafe state: after construction the object is immutable; ``reset`` and
    ``step`` are pure functions of their arguments.
    """

    name: str = "Fetch"
    has_object: bool = False
    barrier_size: float | None = None
    initial_grip: tuple[float, float, float] = INITIAL_GRIP_REACH
    action_size: int = 4

    def __init__(self, config: FetchConfig):
        if config.reward_type not in ("dense", "sparse"):
            raise ValueError(
                f"reward_type={config.reward_type!r} is not allowed; use 'dense' or 'sparse'."
            )
        if config.n_substeps not in SUBSTEP_CHOICES:
            raise ValueError(
                f"n_substeps={config.n_substeps!r} is not allowed; choose one of {SUBSTEP_CHOICES}."
            )
        if not isinstance(config.episode_length, int) or config.episode_length < 1:
            raise ValueError(f"episode_length={config.episode_length!r} must be an int >= 1.")
        if config.cost_geometry not in ("original", "physical"):
            raise ValueError(
                f"cost_geometry={config.cost_geometry!r} is not allowed; "
                "use 'original' or 'physical'."
            )
        for field in ("solver_iterations", "ls_iterations", "warp_max_worlds"):
            value = getattr(config, field)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{field}={value!r} must be an int >= 1.")
        physics.check_physics_impl(config.physics_impl)
        solver_loop.check_solver_loop(config.solver_loop, config.physics_impl)
        self.config = config
        self.episode_length = config.episode_length
        self.mj_model = mujoco.MjModel.from_xml_string(
            build_mjcf(self.has_object, self.barrier_size, config.finger_condim)
        )
        self.mj_model.opt.timestep = CONTROL_DT / config.n_substeps
        self._n_substeps = config.n_substeps
        self.mj_model.opt.iterations = config.solver_iterations
        self.mj_model.opt.ls_iterations = config.ls_iterations
        m = self.mj_model
        self._gripper_body = m.body("robot0:gripper_link").id
        self._grip_site = m.site("robot0:grip").id
        self._object_body = m.body("object0").id if self.has_object else -1
        self._object_qpos = m.joint("object0:joint").qposadr[0] if self.has_object else -1
        self._object_qvel = m.joint("object0:joint").dofadr[0] if self.has_object else -1
        # Initial state: gripper at the original's settled position, object resting.
        grip0 = np.asarray(self.initial_grip)
        link0 = grip0 + np.array([0.0, 0.0, GRIP_TO_LINK])
        body_pos0 = m.body_pos[self._gripper_body].copy()
        d = mujoco.MjData(m)
        d.qpos[:3] = link0 - body_pos0
        d.mocap_pos[0] = link0
        d.mocap_pos[1] = grip0
        if self.has_object:
            d.qpos[self._object_qpos : self._object_qpos + 7] = [1.25, 0.53, 0.425, 1, 0, 0, 0]
        mujoco.mj_forward(m, d)
        if self.has_object:
            # Let the object settle onto the table (gripper held in place by its weld);
            # its resting height is the original's `height_offset`.
            for _ in range(int(round(2.0 / m.opt.timestep))):
                d.mocap_pos[0] = link0
                mujoco.mj_step(m, d)
            rest_z = d.qpos[self._object_qpos + 2]
            d.qpos[:3] = link0 - body_pos0
            d.qvel[:] = 0
            d.qpos[self._object_qpos : self._object_qpos + 7] = [1.25, 0.53, rest_z, 1, 0, 0, 0]
            d.qvel[:] = 0
            d.time = 0.0
            d.qacc_warmstart[:] = 0
            mujoco.mj_forward(m, d)
            self.height_offset = float(d.site_xpos[m.site("object0").id][2])
        else:
            self.height_offset = float(grip0[2])
        self.initial_gripper_xpos = np.asarray(d.site_xpos[self._grip_site]).copy()
        self._init_qpos = np.asarray(d.qpos).copy()
        self._init_mocap_pos = np.asarray(d.mocap_pos).copy()
        self._init_mocap_quat = np.asarray(d.mocap_quat).copy()
        self.mjx_model = physics.put_model(m, config.physics_impl)
        self._data_template = physics.put_data(
            m, d, config.physics_impl, max_worlds=config.warp_max_worlds
        )

    # ------------------------------------------------------------------ task hooks
    def _sample_task(self, key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Returns (object_xy float32[2], barrier_pos float32[3], goal float32[3])."""
        raise NotImplementedError

    def _compute_cost(self, data: mjx.Data) -> jax.Array:
        return jnp.zeros((), jnp.float32)

    def _task_obs(self, data: mjx.Data) -> list[jax.Array]:
        return []

    # ------------------------------------------------------------------ public API
    @property
    def observation_shapes(self) -> dict[str, tuple[int, ...]]:
        from jaxsafe.envs.base import observation_shapes

        return observation_shapes(self)

    @property
    def dt(self) -> float:
        return CONTROL_DT

    def reset(self, key: jax.Array) -> EnvState:
        """Samples a fresh episode (object, barrier, goal) and returns its first state.

        Args:
            key: uint32[2] PRNG key; the returned state carries a key derived from it.
        """
        key, key_task = jax.random.split(key)
        data = self._reset_data(key_task)
        goal = self._goal_from_data(data)
        obs = self._get_obs(data, goal)
        zero = jnp.zeros((), jnp.float32)
        return EnvState(
            data=data,
            obs=obs,
            final_obs=obs,
            reward=zero,
            cost=zero,
            terminated=jnp.zeros((), bool),
            truncated=jnp.zeros((), bool),
            is_success=zero,
            goal=goal,
            step_count=jnp.zeros((), jnp.int32),
            key=key,
            episode=EpisodeStats.zeros(),
        )

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """One 0.04 s control step (SPEC A.1 "Action").

        Args:
            state: the env state (unbatched).
            action: float32[4]; clipped to [-1, 1]; ``a[:3] * 0.05`` moves the mocap
                target from the current gripper position, ``a[3]`` is ignored.
        """
        action = jnp.asarray(action)
        if action.shape != (self.action_size,):
            raise ValueError(
                f"{self.name}.step expects an action of shape ({self.action_size},) for one "
                f"env, got {action.shape}; batch envs with jaxsafe.envs.vmap_env."
            )
        action = jnp.clip(action.astype(jnp.float32), -1.0, 1.0)
        # A step after a finished episode (auto_reset=False) starts new statistics too.
        episode = jax.tree.map(lambda x: jnp.where(state.done, jnp.zeros_like(x), x), state.episode)
        data = state.data
        link_pos = data.xpos[self._gripper_body]
        mocap_pos = data.mocap_pos.at[0].set(link_pos + action[:3] * ACTION_SCALE)
        data = data.replace(mocap_pos=mocap_pos)
        with solver_loop.context(self.config.solver_loop, self.mj_model.opt.iterations):
            data = jax.lax.fori_loop(
                0, self._n_substeps, lambda _, d: mjx.step(self.mjx_model, d), data
            )
        # The original calls forward after the substeps, so positions are up to date.
        data = mjx.kinematics(self.mjx_model, data)
        obs = self._get_obs(data, state.goal)
        d = goal_distance(obs["achieved_goal"], state.goal)
        reward = self._reward(d)
        cost = self._compute_cost(data)
        is_success = (d < DISTANCE_THRESHOLD).astype(jnp.float32)
        step_count = state.step_count + 1
        truncated = step_count >= self.episode_length
        terminated = jnp.zeros((), bool)
        episode = EpisodeStats(
            return_=episode.return_ + reward,
            cost_return=episode.cost_return + cost,
            length=episode.length + 1,
        )
        next_state = state.replace(
            data=data,
            obs=obs,
            final_obs=obs,
            reward=reward,
            cost=cost,
            terminated=terminated,
            truncated=truncated,
            is_success=is_success,
            step_count=step_count,
            episode=episode,
        )
        if not self.config.auto_reset:
            return next_state
        done = jnp.logical_or(terminated, truncated)
        fresh = self.reset(state.key)

        def pick(new, old):
            return jnp.where(done, new, old)

        return next_state.replace(
            data=physics.select_data(done, fresh.data, data),
            obs=jax.tree.map(pick, fresh.obs, obs),
            goal=pick(fresh.goal, state.goal),
            step_count=jnp.where(done, 0, step_count),
            key=jax.tree.map(pick, fresh.key, state.key),
        )

    def compute_reward(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        """The task's reward for reaching ``achieved_goal`` when ``desired_goal`` is asked.

        The same function :meth:`step` uses (dense ``-d`` or sparse ``-(d > 0.05)``), so a
        relabelled goal (hindsight replay) gets exactly the reward the env would give.
        Shapes: ``[..., 3], [..., 3] -> [...]`` (any batch axes).
        """
        return self._reward(goal_distance(achieved_goal, desired_goal))

    def compute_success(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        """float32[...]: 1.0 where the goal distance is below the 0.05 threshold."""
        d = goal_distance(achieved_goal, desired_goal)
        return (d < DISTANCE_THRESHOLD).astype(jnp.float32)

    # ------------------------------------------------------------------ helpers
    def _reward(self, d: jax.Array) -> jax.Array:
        if self.config.reward_type == "sparse":
            return -(d > DISTANCE_THRESHOLD).astype(jnp.float32)
        return -d.astype(jnp.float32)

    def _reset_data(self, key: jax.Array) -> mjx.Data:
        object_xy, barrier_pos, goal = self._sample_task(key)
        qpos = jnp.asarray(self._init_qpos, jnp.float32)
        if self.has_object:
            qpos = qpos.at[self._object_qpos : self._object_qpos + 2].set(object_xy)
        mocap_pos = jnp.asarray(self._init_mocap_pos, jnp.float32).at[1].set(goal)
        if self.barrier_size is not None:
            mocap_pos = mocap_pos.at[2].set(barrier_pos)
        data = self._data_template.replace(
            qpos=qpos,
            qvel=jnp.zeros_like(self._data_template.qvel),
            mocap_pos=mocap_pos,
        )
        return mjx.kinematics(self.mjx_model, data)

    def _goal_from_data(self, data: mjx.Data) -> jax.Array:
        return data.mocap_pos[1]

    def grip_pos(self, data: mjx.Data) -> jax.Array:
        return data.site_xpos[self._grip_site]

    def _get_obs(self, data: mjx.Data, goal: jax.Array) -> Obs:
        """The observation dict of SPEC A.1 (velocities are per-step displacements)."""
        dt = CONTROL_DT
        grip_pos = data.site_xpos[self._grip_site]
        grip_velp = data.qvel[:3] * dt  # world-aligned slides: site velocity = qvel[:3]
        gripper_state = jnp.zeros((2,), jnp.float32)
        gripper_vel = jnp.zeros((2,), jnp.float32)
        robot = jnp.concatenate([grip_pos, gripper_state, grip_velp, gripper_vel])
        if self.has_object:
            object_pos = data.xpos[self._object_body]
            object_rot = mat2euler(data.xmat[self._object_body])
            lin = data.qvel[self._object_qvel : self._object_qvel + 3]
            ang_local = data.qvel[self._object_qvel + 3 : self._object_qvel + 6]
            ang_world = data.xmat[self._object_body] @ ang_local
            object_velp = (lin - data.qvel[:3]) * dt
            object_velr = ang_world * dt
            observation = jnp.concatenate(
                [
                    grip_pos,
                    object_pos,
                    object_pos - grip_pos,
                    gripper_state,
                    object_rot,
                    object_velp,
                    object_velr,
                    grip_velp,
                    gripper_vel,
                    *self._task_obs(data),
                ]
            )
            achieved_goal = object_pos
        else:
            observation = jnp.concatenate([grip_pos, gripper_state, grip_velp, gripper_vel])
            achieved_goal = grip_pos
        return {
            "observation": observation.astype(jnp.float32),
            "achieved_goal": achieved_goal.astype(jnp.float32),
            "desired_goal": goal.astype(jnp.float32),
            "robot": robot.astype(jnp.float32),
        }

    def with_goal(self, state: EnvState, goal: jax.Array) -> EnvState:
        """``state`` asking for ``goal`` instead of its own goal (unbatched).

        Sets the desired goal of the observation, the goal marker and the goal that the
        next steps' rewards and success are computed for; the physics, the object and
        the barrier stay. ``final_obs`` (the previous episode's last observation after an
        auto-reset) is left alone. Used for exploratory behaviour goals
        (:mod:`jaxsafe.goal_explore`); a state's own goal gives it back unchanged.
        """
        goal = jnp.asarray(goal, jnp.float32)
        data = state.data.replace(mocap_pos=state.data.mocap_pos.at[1].set(goal))
        return state.replace(data=data, obs={**state.obs, "desired_goal": goal}, goal=goal)

    # ------------------------------------------------------------------ test utilities
    def state_with_object(self, key: jax.Array, object_xy, goal=None) -> EnvState:
        """A reset state with the object placed at ``object_xy`` (and optionally the goal).

        For tests and scripted experiments (parity with the reference, physics checks).
        """
        state = self.reset(key)
        data = state.data
        qpos = data.qpos
        if self.has_object:
            qpos = qpos.at[self._object_qpos : self._object_qpos + 2].set(
                jnp.asarray(object_xy, jnp.float32)
            )
        mocap_pos = data.mocap_pos
        goal = state.goal if goal is None else jnp.asarray(goal, jnp.float32)
        mocap_pos = mocap_pos.at[1].set(goal)
        data = mjx.kinematics(self.mjx_model, data.replace(qpos=qpos, mocap_pos=mocap_pos))
        obs = self._get_obs(data, goal)
        return state.replace(data=data, obs=obs, final_obs=obs, goal=goal)


def uniform(key: jax.Array, low, high, shape=()) -> jax.Array:
    """numpy-style ``uniform(low, high)``: low + (high - low) * U[0, 1), also for low > high."""
    u = jax.random.uniform(key, shape, jnp.float32)
    low = jnp.asarray(low, jnp.float32)
    high = jnp.asarray(high, jnp.float32)
    return low + (high - low) * u


OBJECT_RANGE = 0.15
TARGET_RANGE = 0.15
MIN_OBJECT_GRIPPER_DIST = 0.1
OBJECT_CANDIDATES = 32


def sample_object_xy(key: jax.Array, grip_xy: jax.Array) -> jax.Array:
    """Object xy ~ grip_xy + U(-0.15, 0.15)^2, rejected while closer than 0.1 (SPEC A.1).

    The original's rejection loop becomes a bounded vectorised one: 32 candidates are
    drawn and the first accepted one is used, which is exactly the rejection sampler's
    distribution unless all 32 are rejected. A candidate is rejected with probability
    pi * 0.1^2 / 0.3^2 = 0.349, so that happens with probability 0.349^32 ~ 2e-15; then the
    last candidate is pushed radially out to distance 0.1 (still inside the square).
    """
    cand = grip_xy + jax.random.uniform(
        key, (OBJECT_CANDIDATES, 2), jnp.float32, -OBJECT_RANGE, OBJECT_RANGE
    )
    dist = jnp.linalg.norm(cand - grip_xy, axis=-1)
    ok = dist >= MIN_OBJECT_GRIPPER_DIST
    first = jnp.argmax(ok)
    fallback_dir = (cand[-1] - grip_xy) / jnp.maximum(dist[-1], 1e-6)
    fallback = grip_xy + fallback_dir * MIN_OBJECT_GRIPPER_DIST
    return jnp.where(jnp.any(ok), cand[first], fallback)
