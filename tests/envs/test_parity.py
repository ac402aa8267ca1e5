"""Parity of jaxsafe's MJX Fetch envs with gymnasium-robotics on CPU MuJoCo.

The reference is ``tests/reference/data/fetch_reference.npz``, recorded by
``tests/reference/record_fetch_reference.py`` from gymnasium-robotics 1.4.2
(FetchReach-v4 / FetchPush-v4, mujoco 3.11.0). See ``tests/reference/README.md``.
This module only reads the npz and never imports gymnasium.

Every stored action sequence is replayed in jaxsafe, from the same start state:
- the reset gripper;
- in Push, the object placed at the same xy, with ``state_with_object``.

Then the grip and object site paths are compared. jaxsafe replaces the Fetch arm by a
gravity-compensated box gripper on world-aligned slides (see ``jaxsafe/envs/fetch.py``),
so some differences are expected and measured:

- **Lag.** The weld lag is reproduced well.
- **Reach sag.** The reference gripper sags ~0.14 mm per step when holding still in
  Reach; jaxsafe's does not.
- **Push table press.** The reference Push gripper rises ~3.5 mm within the first steps
  (its settled pose pressed it into the table); jaxsafe's stays at the reset height.
- **Arm springback.** After fast +x motion the reference arm springs back (px_pulse:
  ~2 cm; px_far hits the arm's reach limit at x ~ 1.68 and springs back ~13 cm).
  A gripper-only model has no arm, so ``px_far`` is only compared on its first 4 steps,
  before the arm limit.
- **Object paths.** The pushing face of jaxsafe's box gripper differs from Fetch's finger
  meshes, so object paths differ by up to ~2.5 cm.

Tolerances are set a little above the deviations measured on 2025-12-12 (jaxsafe's
envs as then, mujoco-mjx 3.17.0 on CPU). The measured values are listed next to each
tolerance. Run this file as a script to print the current deviations:
``python tests/envs/test_parity.py``.

Cost: one jit per env (a 50-step ``lax.scan`` of ``env.step``, the start state built
inside), reused for every sequence; about 30-45 s on 2 CPU cores.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

jax = pytest.importorskip("jax")
import jax.numpy as jnp  # noqa: E402

import jaxsafe.envs as envs  # noqa: E402

REF_PATH = Path(__file__).resolve().parents[1] / "reference" / "data" / "fetch_reference.npz"
ROLL_LEN = 50  # every replay is padded with zero actions to this length (one jit per env)
FAR_GOAL = (0.0, 0.0, -1.0)  # as in the recording; irrelevant to the dynamics

# ---------------------------------------------------------------------------------------
# Tolerances: max over steps of the Euclidean grip-site distance (m), per sequence.
# Comment = max deviation measured on 2025-12-12.
# ---------------------------------------------------------------------------------------
REACH_GRIP_TOL = {
    "zero": 0.007,  # 5.0 mm (reference sags 0.14 mm/step)
    "px_pulse": 0.035,  # 26.0 mm (reference arm springs back after the pulse)
    "my_pulse": 0.007,  # 4.7 mm
    "px_const": 0.012,  # 9.0 mm
    "my_const": 0.005,  # 3.1 mm
    "pz_mz": 0.006,  # 4.0 mm
    "px_far": 0.005,  # steps 1-4 only: 2.7 mm (185 mm over all 36 steps: arm limit)
    "zigzag": 0.012,  # 9.0 mm
    "rand0": 0.012,  # 9.5 mm
    "rand1": 0.006,  # 4.1 mm
}
PUSH_GRIP_TOL = {
    "zero": 0.005,  # 3.6 mm (reference rises 3.5 mm off the table in the first steps)
    "px_pulse": 0.055,  # 42.6 mm (arm springback, as in Reach)
    "my_pulse": 0.009,  # 7.0 mm
    "px_const": 0.024,  # 18.0 mm
    "my_const": 0.009,  # 6.4 mm
    "pz_mz": 0.005,  # 3.7 mm
    "px_far": 0.013,  # steps 1-4 only: 9.6 mm (207 mm over all 36 steps: arm limit)
    "zigzag": 0.020,  # 15.1 mm
    "rand0": 0.011,  # 8.1 mm
    "rand1": 0.008,  # 5.8 mm
}
# Steps compared per sequence (default: all). px_far leaves the gripper-only model's
# validity at the reference arm's reach limit.
SEQ_STEPS = {"px_far": 4}

# Push cases: (grip tol, object tol, final object tol), metres.
PUSHCASE_TOL = {
    "push_mx": (0.009, 0.030, 0.028),  # grip 6.4, object 24.0 (sideways slip), final 21.9 mm
    "push_my": (0.008, 0.008, 0.007),  # grip 5.6, object 5.5, final 4.8 mm
    "push_py": (0.008, 0.020, 0.020),  # grip 5.9, object 15.2, final 15.2 mm
    "push_mx_fast": (0.009, 0.025, 0.006),  # grip 6.7, object 18.9, final 1.9 mm
}
DRIFT_OBJECT_TOL = 0.001  # 0.05 mm in 50 zero-action steps
DRIFT_GRIP_TOL = 0.005  # 3.6 mm (the reference gripper rises off the table, see above)
INITIAL_GRIP_TOL = 0.002  # measured 0.04 mm (Reach), 0.08 mm (Push)
HEIGHT_OFFSET_TOL = 0.001


@functools.lru_cache(maxsize=1)
def _ref() -> dict[str, np.ndarray]:
    with np.load(REF_PATH, allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


def _pad(actions: np.ndarray) -> jnp.ndarray:
    out = np.zeros((ROLL_LEN, 4), np.float32)
    out[: len(actions)] = actions
    return jnp.asarray(out)


@functools.lru_cache(maxsize=None)
def _env(name: str):
    return envs.make(name, auto_reset=False, episode_length=10_000)


@functools.lru_cache(maxsize=None)
def _rollout_fn(name: str):
    """jit(object_xy float32[2], actions float32[ROLL_LEN, 4]) -> (obs0 [O], obs [ROLL_LEN, O])."""
    env = _env(name)
    key = jax.random.PRNGKey(0)
    goal = jnp.asarray(FAR_GOAL, jnp.float32)

    def rollout(object_xy, actions):
        if env.has_object:
            state = env.state_with_object(key, object_xy, goal=goal)
        else:
            state = env.reset(key)

        def body(s, a):
            s = env.step(s, a)
            return s, s.obs["observation"]

        _, obs = jax.lax.scan(body, state, actions)
        return state.obs["observation"], obs

    return jax.jit(rollout)


def _replay(name: str, object_xy, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Returns (obs0 [O], obs [T, O]) for the T = len(actions) steps."""
    xy = jnp.asarray(np.zeros(2) if object_xy is None else object_xy, jnp.float32)
    obs0, obs = _rollout_fn(name)(xy, _pad(actions))
    return np.asarray(obs0, np.float64), np.asarray(obs, np.float64)[: len(actions)]


def _dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a - b, axis=-1)


# ---------------------------------------------------------------------------------------
# Deviation computations (shared by the tests and the __main__ report)
# ---------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def seq_deviations(env_name: str) -> dict[str, float]:
    """Max grip-site distance (m) per gripper sequence, over the compared steps."""
    r = _ref()
    pre = "reach" if env_name == "FetchReach" else "push"
    park_xy = r["push_seq_object_qpos0"][:2] if pre == "push" else None
    out = {}
    for i, name in enumerate(r["seq_names"]):
        _, obs = _replay(env_name, park_xy, r["seq_actions"][i])
        n = SEQ_STEPS.get(str(name), obs.shape[0])
        out[str(name)] = float(_dist(obs[:n, :3], r[f"{pre}_seq_grip"][i, 1 : n + 1]).max())
    return out


@functools.lru_cache(maxsize=None)
def pushcase_deviations() -> dict[str, tuple[float, float, float]]:
    """Per push case: (max grip distance, max object distance, final object distance), m."""
    r = _ref()
    out = {}
    for i, name in enumerate(r["pushcase_names"]):
        _, obs = _replay("FetchPush", r["pushcase_object_qpos0"][i, :2], r["pushcase_actions"][i])
        dg = _dist(obs[:, :3], r["pushcase_grip"][i, 1:])
        do = _dist(obs[:, 3:6], r["pushcase_object"][i, 1:])
        out[str(name)] = (float(dg.max()), float(do.max()), float(do[-1]))
    return out


# ---------------------------------------------------------------------------------------
# Tests
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("env_name,pre,size", [("FetchReach", "reach", 10), ("FetchPush", "push", 25)])
def test_observation_sizes(env_name, pre, size):
    r = _ref()
    assert tuple(r[f"{pre}_obs_sizes"]) == (size, 3, 3)
    shapes = _env(env_name).observation_shapes
    assert shapes["observation"] == (size,)
    assert shapes["achieved_goal"] == (3,)
    assert shapes["desired_goal"] == (3,)


@pytest.mark.parametrize("env_name,pre", [("FetchReach", "reach"), ("FetchPush", "push")])
def test_initial_grip_position(env_name, pre):
    """Reset grip site within 2 mm of the reference (measured 0.04 / 0.08 mm)."""
    r = _ref()
    xy = r["push_seq_object_qpos0"][:2] if pre == "push" else None
    obs0, _ = _replay(env_name, xy, np.zeros((1, 4)))
    assert _dist(obs0[:3], r[f"{pre}_initial_grip"]) < INITIAL_GRIP_TOL
    env = _env(env_name)
    assert _dist(np.asarray(env.initial_gripper_xpos), r[f"{pre}_initial_gripper_xpos"]) < INITIAL_GRIP_TOL
    if pre == "push":
        assert abs(env.height_offset - float(r["push_height_offset"])) < HEIGHT_OFFSET_TOL


def test_push_initial_object_placement():
    """state_with_object puts the object where the reference placed it (< 1 mm)."""
    r = _ref()
    for i in range(len(r["pushcase_names"])):
        obs0, _ = _replay("FetchPush", r["pushcase_object_qpos0"][i, :2], np.zeros((1, 4)))
        assert _dist(obs0[3:6], r["pushcase_object"][i, 0]) < 1e-3


@pytest.mark.parametrize("seq", list(REACH_GRIP_TOL))
def test_reach_gripper_path(seq):
    """FetchReach grip path vs reference; tolerances and measured values in REACH_GRIP_TOL."""
    dev = seq_deviations("FetchReach")[seq]
    assert dev < REACH_GRIP_TOL[seq], f"{seq}: max grip deviation {dev * 1e3:.2f} mm"


@pytest.mark.parametrize("seq", list(PUSH_GRIP_TOL))
def test_push_gripper_path(seq):
    """FetchPush grip path vs reference (object parked); values in PUSH_GRIP_TOL."""
    dev = seq_deviations("FetchPush")[seq]
    assert dev < PUSH_GRIP_TOL[seq], f"{seq}: max grip deviation {dev * 1e3:.2f} mm"


@pytest.mark.parametrize("case", list(PUSHCASE_TOL))
def test_push_object_path(case):
    """Object pushed by the gripper: grip path, object path and final object position.

    Measured max deviations (grip / object / final object): push_mx 6.4 / 24.0 / 21.9 mm
    (jaxsafe's object slips ~2 cm sideways in y along the box gripper's narrow face),
    push_my 5.6 / 5.5 / 4.8 mm, push_py 5.9 / 15.2 / 15.2 mm, push_mx_fast
    6.7 / 18.9 / 1.9 mm.
    """
    dg, do, dfinal = pushcase_deviations()[case]
    tg, to, tfinal = PUSHCASE_TOL[case]
    msg = f"{case}: grip {dg * 1e3:.2f} mm, object {do * 1e3:.2f} mm, final {dfinal * 1e3:.2f} mm"
    assert dg < tg, msg
    assert do < to, msg
    assert dfinal < tfinal, msg


def test_push_object_at_rest_does_not_drift():
    """50 zero-action steps with the object beside the gripper.

    Reference drift ~2e-8 m; jaxsafe measured 0.05 mm (object) and 3.6 mm (grip).
    """
    r = _ref()
    _, obs = _replay("FetchPush", r["drift_object_qpos0"][:2], r["drift_actions"])
    assert _dist(obs[:, 3:6], r["drift_object"][1:]).max() < DRIFT_OBJECT_TOL
    assert _dist(obs[:, 3:6], obs[:1, 3:6]).max() < DRIFT_OBJECT_TOL
    assert _dist(obs[:, :3], r["drift_grip"][1:]).max() < DRIFT_GRIP_TOL


def test_push_parked_object_stays_put():
    """The parked object is not touched by any gripper sequence, in jaxsafe as in the reference."""
    r = _ref()
    for i in range(len(r["seq_names"])):
        _, obs = _replay("FetchPush", r["push_seq_object_qpos0"][:2], r["seq_actions"][i])
        assert _dist(obs[:, 3:6], r["push_seq_object"][i, 1:]).max() < 1e-3, r["seq_names"][i]


if __name__ == "__main__":
    import time

    t0 = time.perf_counter()
    for env_name in ("FetchReach", "FetchPush"):
        print(env_name, "max grip deviation per sequence (mm):")
        for k, v in seq_deviations(env_name).items():
            print(f"  {k:<10} {v * 1e3:8.2f}")
    print("FetchPush push cases, max grip / max object / final object deviation (mm):")
    for k, (a, b, c) in pushcase_deviations().items():
        print(f"  {k:<12} {a * 1e3:7.2f} {b * 1e3:7.2f} {c * 1e3:7.2f}")
    print(f"{time.perf_counter() - t0:.1f} s")
