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
  meshes. While pushing, object paths agree within ~1 cm. After a fast push, jaxsafe's
  object slides on 1-5 cm further than the reference's, and it is much more sensitive
  to its start position (see PUSHCASE_TOL).

Tolerances are set a little above the deviations measured on 2026-12-12 (jaxsafe's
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
# Comment = max deviation measured on 2026-12-12 (Newton 4 iterations / 4 line search).
# ---------------------------------------------------------------------------------------
REACH_GRIP_TOL = {
    "zero": 0.007,  # 5.0 mm (the reference sags 0.14 mm/step; all of it is in z)
    "px_pulse": 0.033,  # 26.0 mm (the reference arm springs back 2 cm after the pulse)
    "my_pulse": 0.006,  # 4.7 mm
    "px_const": 0.012,  # 9.0 mm (the reference slows near its reach limit, x > 1.5)
    "my_const": 0.005,  # 3.1 mm
    "pz_mz": 0.006,  # 4.0 mm
    "px_far": 0.004,  # steps 1-4 only: 2.7 mm (185 mm over all 36 steps: arm limit)
    "zigzag": 0.012,  # 9.0 mm
    "rand0": 0.012,  # 9.5 mm
    "rand1": 0.006,  # 4.1 mm
}
PUSH_GRIP_TOL = {
    "zero": 0.005,  # 3.6 mm (the reference rises 3.5 mm off the table in the first steps)
    "px_pulse": 0.053,  # 42.6 mm (arm springback, as in Reach)
    "my_pulse": 0.009,  # 7.0 mm
    "px_const": 0.023,  # 18.0 mm (reach limit, as in Reach)
    "my_const": 0.008,  # 6.4 mm
    "pz_mz": 0.005,  # 3.7 mm
    "px_far": 0.012,  # steps 1-4 only: 9.6 mm (207 mm over all 36 steps: arm limit)
    "zigzag": 0.019,  # 15.1 mm
    "rand0": 0.010,  # 8.1 mm
    "rand1": 0.008,  # 5.8 mm
}
# Steps compared per sequence (default: all). px_far leaves the gripper-only model's
# validity at the reference arm's reach limit.
SEQ_STEPS = {"px_far": 4}

# Push cases: (grip, object while pushing, object over all steps), max distance in m.
# Object contacts are sensitive to tiny changes: jittering the object's start xy by
# +-0.1 mm (``python tests/envs/test_parity.py --sensitivity 16``), or compiling with
# another XLA optimisation level, changes the object deviation by a factor of up to ~6.
# The reference itself moves by up to 5 mm under the same jitter. So the object
# tolerances sit above the measured jitter range (given in brackets), not above the one
# nominal run.
PUSHCASE_TOL = {
    "push_mx": (0.008, 0.008, 0.009),  # grip 5.6, pushing 3.7 [3.1-5.4], all 3.7 [3.3-6.3] mm
    "push_my": (0.008, 0.012, 0.012),  # grip 5.6, pushing 7.1 [3.0-8.7], all 7.1 [3.0-8.7] mm
    "push_py": (0.008, 0.013, 0.014),  # grip 5.9, pushing 8.8 [3.2-9.7], all 9.1 [3.2-10.2] mm
    # After the fast push, jaxsafe's object slides 1-5 cm further than the reference's
    # (1.5 cm) and turns up to 0.17 rad in yaw: all 20.9 [8.9-51.1] mm.
    "push_mx_fast": (0.009, 0.013, 0.065),  # grip 6.7, pushing 8.8 [7.7-9.6] mm
}
DRIFT_OBJECT_TOL = 0.001  # 0.01 mm in 50 zero-action steps
DRIFT_GRIP_TOL = 0.005  # 3.6 mm (the reference gripper rises off the table, see above)
INITIAL_GRIP_TOL = 0.002  # measured 0.04 mm (Reach), 0.08 mm (Push)
HEIGHT_OFFSET_TOL = 0.001


@functools.cache
def _ref() -> dict[str, np.ndarray]:
    with np.load(REF_PATH, allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


def _pad(actions: np.ndarray) -> jnp.ndarray:
    out = np.zeros((ROLL_LEN, 4), np.float32)
    out[: len(actions)] = actions
    return jnp.asarray(out)


@functools.cache
def _env(name: str):
    return envs.make(name, auto_reset=False, episode_length=10_000)


@functools.cache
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
@functools.cache
def seq_rollouts(env_name: str) -> tuple[np.ndarray, np.ndarray]:
    """jaxsafe replay of every gripper sequence: (obs0 [S, O], obs [S, T, O]).

    In Push the object is parked where the reference parked it.
    """
    r = _ref()
    park_xy = r["push_seq_object_qpos0"][:2] if env_name == "FetchPush" else None
    runs = [_replay(env_name, park_xy, a) for a in r["seq_actions"]]
    return np.stack([o0 for o0, _ in runs]), np.stack([o for _, o in runs])


@functools.cache
def seq_deviations(env_name: str) -> dict[str, float]:
    """Max grip-site distance (m) per gripper sequence, over the compared steps."""
    r = _ref()
    pre = "reach" if env_name == "FetchReach" else "push"
    _, obs = seq_rollouts(env_name)
    out = {}
    for i, name in enumerate(r["seq_names"]):
        n = SEQ_STEPS.get(str(name), obs.shape[1])
        out[str(name)] = float(_dist(obs[i, :n, :3], r[f"{pre}_seq_grip"][i, 1 : n + 1]).max())
    return out


@functools.cache
def pushcase_rollouts() -> tuple[np.ndarray, np.ndarray]:
    """jaxsafe replay of every push case: (obs0 [C, 25], obs [C, T, 25])."""
    r = _ref()
    runs = [
        _replay("FetchPush", q[:2], a)
        for q, a in zip(r["pushcase_object_qpos0"], r["pushcase_actions"], strict=True)
    ]
    return np.stack([o0 for o0, _ in runs]), np.stack([o for _, o in runs])


def _push_steps(actions: np.ndarray) -> int:
    """Number of leading steps with a non-zero action (the pushing phase)."""
    return int(np.nonzero(np.abs(actions).sum(-1))[0].max()) + 1


def _pushcase_dev(i: int, obs: np.ndarray) -> tuple[float, float, float]:
    r = _ref()
    n = _push_steps(r["pushcase_actions"][i])
    dg = _dist(obs[:, :3], r["pushcase_grip"][i, 1:])
    do = _dist(obs[:, 3:6], r["pushcase_object"][i, 1:])
    return float(dg.max()), float(do[:n].max()), float(do.max())


@functools.cache
def pushcase_deviations() -> dict[str, tuple[float, float, float]]:
    """Per push case: max grip distance, max object distance while pushing, max object
    distance over all steps (m)."""
    r = _ref()
    _, obs = pushcase_rollouts()
    return {str(name): _pushcase_dev(i, obs[i]) for i, name in enumerate(r["pushcase_names"])}


# ---------------------------------------------------------------------------------------
# Tests
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "env_name,pre,size", [("FetchReach", "reach", 10), ("FetchPush", "push", 25)]
)
def test_observation_sizes(env_name, pre, size):
    r = _ref()
    assert tuple(r[f"{pre}_obs_sizes"]) == (size, 3, 3)
    shapes = _env(env_name).observation_shapes
    assert shapes["observation"] == (size,)
    assert shapes["achieved_goal"] == (3,)
    assert shapes["desired_goal"] == (3,)


@pytest.mark.slow
@pytest.mark.parametrize("env_name,pre", [("FetchReach", "reach"), ("FetchPush", "push")])
def test_initial_grip_position(env_name, pre):
    """Reset grip site within 2 mm of the reference (measured 0.04 / 0.08 mm)."""
    r = _ref()
    obs0 = seq_rollouts(env_name)[0][0]
    assert _dist(obs0[:3], r[f"{pre}_initial_grip"]) < INITIAL_GRIP_TOL
    env = _env(env_name)
    assert (
        _dist(np.asarray(env.initial_gripper_xpos), r[f"{pre}_initial_gripper_xpos"])
        < INITIAL_GRIP_TOL
    )
    if pre == "push":
        assert abs(env.height_offset - float(r["push_height_offset"])) < HEIGHT_OFFSET_TOL


def test_push_initial_object_placement():
    """state_with_object puts the object where the reference placed it (< 1 mm)."""
    r = _ref()
    obs0 = pushcase_rollouts()[0]
    assert _dist(obs0[:, 3:6], r["pushcase_object"][:, 0]).max() < 1e-3
    obs0 = seq_rollouts("FetchPush")[0]
    assert _dist(obs0[:, 3:6], r["push_seq_object"][:, 0]).max() < 1e-3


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
    """Object pushed by the gripper: grip path, object path while pushing, over all steps.

    Tolerances and measured values: PUSHCASE_TOL.
    """
    dg, dpush, dall = pushcase_deviations()[case]
    tg, tpush, tall = PUSHCASE_TOL[case]
    msg = f"{case}: grip {dg * 1e3:.2f} mm, object {dpush * 1e3:.2f} mm while pushing, "
    msg += f"{dall * 1e3:.2f} mm over all steps"
    assert dg < tg, msg
    assert dpush < tpush, msg
    assert dall < tall, msg


def test_push_object_at_rest_does_not_drift():
    """50 zero-action steps with the object beside the gripper.

    Reference drift ~2e-8 m; jaxsafe measured 0.01 mm (object) and 3.6 mm (grip).
    """
    r = _ref()
    _, obs = _replay("FetchPush", r["drift_object_qpos0"][:2], r["drift_actions"])
    assert _dist(obs[:, 3:6], r["drift_object"][1:]).max() < DRIFT_OBJECT_TOL
    assert _dist(obs[:, 3:6], obs[:1, 3:6]).max() < DRIFT_OBJECT_TOL
    assert _dist(obs[:, :3], r["drift_grip"][1:]).max() < DRIFT_GRIP_TOL


def test_push_parked_object_stays_put():
    """The parked object is not touched by any gripper sequence, in jaxsafe as in the reference."""
    r = _ref()
    _, obs = seq_rollouts("FetchPush")
    dev = _dist(obs[..., 3:6], r["push_seq_object"][:, 1:]).max(axis=1)
    assert (dev < 1e-3).all(), dict(zip(r["seq_names"], dev, strict=True))


def _sensitivity(n: int, eps: float = 1e-4) -> None:
    """Spread of the push-case deviations when the object start xy is jittered by +-eps."""
    r = _ref()
    rng = np.random.default_rng(0)
    print(f"push cases, object start xy jittered by +-{eps * 1e3:.2f} mm, {n} samples (mm):")
    for i, name in enumerate(r["pushcase_names"]):
        res = []
        for k in range(n):
            xy = r["pushcase_object_qpos0"][i, :2] + (rng.uniform(-eps, eps, 2) if k else 0.0)
            _, obs = _replay("FetchPush", xy, r["pushcase_actions"][i])
            res.append(_pushcase_dev(i, obs))
        a = np.array(res) * 1e3
        print(
            f"  {name:<12} grip {a[:, 0].min():5.1f}-{a[:, 0].max():5.1f}"
            f"  object (pushing) {a[:, 1].min():5.1f}-{a[:, 1].max():5.1f}"
            f"  object (all) {a[:, 2].min():5.1f}-{a[:, 2].max():5.1f}"
        )


if __name__ == "__main__":
    import sys
    import time

    t0 = time.perf_counter()
    for env_name in ("FetchReach", "FetchPush"):
        print(env_name, "max grip deviation per sequence (mm):")
        for k, v in seq_deviations(env_name).items():
            print(f"  {k:<10} {v * 1e3:8.2f}")
    print("FetchPush push cases, max grip / object while pushing / object all steps (mm):")
    for k, (a, b, c) in pushcase_deviations().items():
        print(f"  {k:<12} {a * 1e3:7.2f} {b * 1e3:7.2f} {c * 1e3:7.2f}")
    _, drift = _replay("FetchPush", _ref()["drift_object_qpos0"][:2], _ref()["drift_actions"])
    print(
        "drift: object {:.3f} mm, grip {:.2f} mm".format(
            _dist(drift[:, 3:6], _ref()["drift_object"][1:]).max() * 1e3,
            _dist(drift[:, :3], _ref()["drift_grip"][1:]).max() * 1e3,
        )
    )
    if "--sensitivity" in sys.argv:
        _sensitivity(int(sys.argv[sys.argv.index("--sensitivity") + 1]))
    print(f"{time.perf_counter() - t0:.1f} s")
