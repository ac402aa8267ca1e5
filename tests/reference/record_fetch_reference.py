"""Record CPU-MuJoCo reference trajectories of gymnasium-robotics' Fetch envs.

Run with the reference venv (see ``setup_refvenv.sh``)::

    .refvenv/bin/python tests/reference/record_fetch_reference.py

Writes ``tests/reference/data/fetch_reference.npz`` (arrays) and
``tests/reference/data/fetch_reference.json`` (metadata, array descriptions).
The parity test ``tests/envs/test_parity.py`` replays exactly the stored action
sequences in jaxsafe's MJX envs; it only reads the npz (never imports gymnasium).

Everything here is deterministic: the robot's reset state is a fixed snapshot, the
object is placed explicitly, and the action sequences are built from fixed rules and
``numpy.random.default_rng`` with fixed seeds.
"""

from __future__ import annotations

import argparse
import importlib.metadata as md
import json
import platform
import time
from pathlib import Path

import gymnasium as gym
import gymnasium_robotics
import mujoco
import numpy as np

gym.register_envs(gymnasium_robotics)

REACH_ID = "FetchReach-v4"
PUSH_ID = "FetchPush-v4"
RESET_SEED = 0
SEQ_LEN = 36  # steps per gripper action sequence
PUSH_LEN = 40  # steps per object-push case (N_PUSH pushing + rest zero)
N_PUSH = 20
DRIFT_LEN = 50
# Where the object is parked (relative to the reset grip xy) while the gripper-only
# sequences run in Push: a table corner none of the sequences reaches.
PARK_OFFSET = (-0.25, 0.30)
# The goal is moved here after placing things; it never affects the dynamics.
FAR_GOAL = np.array([0.0, 0.0, -1.0])

DATA_DIR = Path(__file__).resolve().parent / "data"


# --------------------------------------------------------------------------------------
# Action sequences (deterministic)
# --------------------------------------------------------------------------------------
def gripper_sequences() -> tuple[list[str], np.ndarray, dict[str, str]]:
    """Return names, actions (S, SEQ_LEN, 4) and a description per sequence."""
    T = SEQ_LEN
    seqs: dict[str, np.ndarray] = {}
    desc: dict[str, str] = {}

    def blank():
        return np.zeros((T, 4))

    a = blank()
    desc["zero"] = "all-zero actions (hold still; checks the reset state is at rest)"
    seqs["zero"] = a

    a = blank()
    a[:6, 0] = 1.0
    seqs["px_pulse"] = a
    desc["px_pulse"] = "a=(+1,0,0,0) for 6 steps (full speed +x), then zeros for 30 (stop/settle)"

    a = blank()
    a[:6, 1] = -1.0
    seqs["my_pulse"] = a
    desc["my_pulse"] = "a=(0,-1,0,0) for 6 steps (full speed -y), then zeros for 30"

    a = blank()
    a[:, 0] = 0.15
    seqs["px_const"] = a
    desc["px_const"] = "a=(+0.15,0,0,0) for all 36 steps (constant slow +x)"

    a = blank()
    a[:, 1] = -0.15
    seqs["my_const"] = a
    desc["my_const"] = "a=(0,-0.15,0,0) for all 36 steps (constant slow -y)"

    a = blank()
    a[:6, 2] = 1.0
    a[6:12, 2] = -1.0
    seqs["pz_mz"] = a
    desc["pz_mz"] = (
        "a=(0,0,+1,0) for 6 steps, a=(0,0,-1,0) for 6 steps, then zeros for 24 "
        "(Push: lifts off the table and comes back down onto it)"
    )

    a = blank()
    a[:12, 0] = 1.0
    seqs["px_far"] = a
    desc["px_far"] = (
        "a=(+1,0,0,0) for 12 steps, then zeros for 24: drives the grip ~0.33 m in +x, to the "
        "arm's reach limit (x ~ 1.68), after which the arm springs back ~0.13 m; exercises the "
        "full arm model, not only the gripper"
    )

    a = blank()
    t = np.arange(T)
    a[:, 0] = 0.15
    a[:, 1] = np.where((t // 6) % 2 == 0, 0.6, -0.6)
    seqs["zigzag"] = a
    desc["zigzag"] = "a=(+0.15, +0.6 or -0.6, 0, 0): y sign flips every 6 steps (+,-,+,-,+,-)"

    for seed in (0, 1):
        name = f"rand{seed}"
        seqs[name] = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(T, 4))
        desc[name] = (
            f"numpy.random.default_rng({seed}).uniform(-1, 1, size=({T}, 4)) "
            "(a[3], the gripper command, is ignored by the env)"
        )

    names = list(seqs)
    return names, np.stack([seqs[n] for n in names]), desc


def push_cases() -> tuple[list[str], np.ndarray, np.ndarray, dict[str, str]]:
    """Return names, object xy offsets (C, 2) from the reset grip xy, actions (C, PUSH_LEN, 4)."""
    cases = {
        # name: (offset xy, push action, description)
        "push_mx": ((-0.10, 0.0), (-0.3, 0.0, 0.0, 0.0), "object at grip xy + (-0.10, 0); push -x"),
        "push_my": ((0.0, -0.10), (0.0, -0.3, 0.0, 0.0), "object at grip xy + (0, -0.10); push -y"),
        "push_py": ((0.0, 0.10), (0.0, 0.3, 0.0, 0.0), "object at grip xy + (0, +0.10); push +y"),
        "push_mx_fast": (
            (-0.10, 0.0),
            (-1.0, 0.0, 0.0, 0.0),
            "object at grip xy + (-0.10, 0); full-speed -x push for 6 steps then zeros "
            "(the object slides on after the gripper stops)",
        ),
    }
    names, offs, acts, desc = [], [], [], {}
    for name, (off, act, d) in cases.items():
        a = np.zeros((PUSH_LEN, 4))
        n = 6 if name == "push_mx_fast" else N_PUSH
        a[:n] = act
        names.append(name)
        offs.append(off)
        acts.append(a)
        if name != "push_mx_fast":
            d += f" with a={act} for {n} steps, then zeros for {PUSH_LEN - n}"
        desc[name] = d
    return names, np.array(offs, dtype=float), np.stack(acts), desc


# --------------------------------------------------------------------------------------
# Env helpers
# --------------------------------------------------------------------------------------
def place_object(env, xy) -> np.ndarray:
    """Put the object at ``xy`` (z and orientation as after reset), zero its velocity.

    Returns the object's joint qpos (7,) after placing.
    """
    u = env.unwrapped
    q = u._utils.get_joint_qpos(u.model, u.data, "object0:joint").copy()
    q[:2] = xy
    u._utils.set_joint_qpos(u.model, u.data, "object0:joint", q)
    u._utils.set_joint_qvel(u.model, u.data, "object0:joint", np.zeros(6))
    mujoco.mj_forward(u.model, u.data)
    return u._utils.get_joint_qpos(u.model, u.data, "object0:joint").copy()


def current_obs(env) -> np.ndarray:
    return env.unwrapped._get_obs()["observation"].copy()


def rollout(env, actions: np.ndarray, first_obs: np.ndarray) -> np.ndarray:
    """Step through ``actions`` (T, 4); return observations (T+1, D) with index 0 = first_obs."""
    out = [first_obs]
    for a in actions:
        obs, _, terminated, truncated, _ = env.step(a)
        assert not terminated
        out.append(obs["observation"].copy())
    return np.stack(out)


def make_env(env_id: str):
    # The TimeLimit of 50 steps never triggers: no rollout here is longer than 50 steps.
    env = gym.make(env_id, max_episode_steps=1000)
    return env


def reset_info(env, prefix: str, has_object: bool) -> dict[str, np.ndarray]:
    obs, _ = env.reset(seed=RESET_SEED)
    u = env.unwrapped
    d = {
        f"{prefix}_obs_sizes": np.array(
            [obs["observation"].size, obs["achieved_goal"].size, obs["desired_goal"].size]
        ),
        f"{prefix}_initial_obs": obs["observation"].copy(),
        f"{prefix}_initial_achieved_goal": obs["achieved_goal"].copy(),
        f"{prefix}_initial_desired_goal": obs["desired_goal"].copy(),
        f"{prefix}_initial_grip": obs["observation"][:3].copy(),
        f"{prefix}_initial_gripper_xpos": np.array(u.initial_gripper_xpos, dtype=float),
        f"{prefix}_reset_qpos": u.data.qpos.copy(),
        f"{prefix}_reset_qvel": u.data.qvel.copy(),
    }
    if has_object:
        d[f"{prefix}_height_offset"] = np.array(float(u.height_offset))
    # Reset state must not depend on the seed (only the object xy and goal do).
    obs2, _ = env.reset(seed=RESET_SEED + 123)
    assert np.allclose(obs2["observation"][:3], obs["observation"][:3], atol=1e-12)
    return d


# --------------------------------------------------------------------------------------
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DATA_DIR / "fetch_reference.npz")
    args = ap.parse_args()
    t0 = time.perf_counter()

    seq_names, seq_actions, seq_desc = gripper_sequences()
    case_names, case_offsets, case_actions, case_desc = push_cases()
    arrays: dict[str, np.ndarray] = {
        "seq_names": np.array(seq_names),
        "seq_actions": seq_actions,
        "pushcase_names": np.array(case_names),
        "pushcase_offsets": case_offsets,
        "pushcase_actions": case_actions,
    }

    # ---------------- Reach ----------------
    reach = make_env(REACH_ID)
    ru = reach.unwrapped
    arrays.update(reset_info(reach, "reach", has_object=False))
    reach_obs = []
    for a in seq_actions:
        reach.reset(seed=RESET_SEED)
        ru.goal = FAR_GOAL.copy()
        reach_obs.append(rollout(reach, a, current_obs(reach)))
    arrays["reach_seq_obs"] = np.stack(reach_obs)
    arrays["reach_seq_grip"] = arrays["reach_seq_obs"][..., :3]

    # ---------------- Push ----------------
    push = make_env(PUSH_ID)
    pu = push.unwrapped
    arrays.update(reset_info(push, "push", has_object=True))
    g0 = arrays["push_initial_grip"]

    # gripper-only sequences, object parked in a table corner
    push_obs, park_q = [], None
    for a in seq_actions:
        push.reset(seed=RESET_SEED)
        park_q = place_object(push, g0[:2] + np.array(PARK_OFFSET))
        pu.goal = FAR_GOAL.copy()
        push_obs.append(rollout(push, a, current_obs(push)))
    arrays["push_seq_obs"] = np.stack(push_obs)
    arrays["push_seq_grip"] = arrays["push_seq_obs"][..., :3]
    arrays["push_seq_object"] = arrays["push_seq_obs"][..., 3:6]
    arrays["push_seq_object_qpos0"] = park_q
    park_move = np.abs(arrays["push_seq_object"] - arrays["push_seq_object"][:, :1]).max()
    assert park_move < 1e-3, f"parked object was disturbed ({park_move:.4f} m)"

    # object-push cases
    case_obs, case_q = [], []
    for off, a in zip(case_offsets, case_actions, strict=True):
        push.reset(seed=RESET_SEED)
        case_q.append(place_object(push, g0[:2] + off))
        pu.goal = FAR_GOAL.copy()
        case_obs.append(rollout(push, a, current_obs(push)))
    arrays["pushcase_obs"] = np.stack(case_obs)
    arrays["pushcase_grip"] = arrays["pushcase_obs"][..., :3]
    arrays["pushcase_object"] = arrays["pushcase_obs"][..., 3:6]
    arrays["pushcase_object_qpos0"] = np.stack(case_q)
    # the object must stay on the table (no fall off an edge) in every case
    assert np.abs(arrays["pushcase_object"][..., 2] - arrays["push_height_offset"]).max() < 0.01

    # drift check: object at grip xy + (+0.10, 0), zero actions
    drift_off = np.array([0.10, 0.0])
    push.reset(seed=RESET_SEED)
    arrays["drift_object_qpos0"] = place_object(push, g0[:2] + drift_off)
    pu.goal = FAR_GOAL.copy()
    arrays["drift_offset"] = drift_off
    arrays["drift_actions"] = np.zeros((DRIFT_LEN, 4))
    arrays["drift_obs"] = rollout(push, arrays["drift_actions"], current_obs(push))
    arrays["drift_grip"] = arrays["drift_obs"][:, :3]
    arrays["drift_object"] = arrays["drift_obs"][:, 3:6]

    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **arrays)
    elapsed = time.perf_counter() - t0

    # ---------------- metadata ----------------
    S, T = len(seq_names), SEQ_LEN
    C = len(case_names)
    descriptions = {
        "seq_names": f"({S},) str: names of the gripper action sequences",
        "seq_actions": f"({S}, {T}, 4) float64: actions in [-1,1]^4 (same for Reach and Push)",
        "pushcase_names": f"({C},) str: names of the object-push cases",
        "pushcase_offsets": f"({C}, 2) m: object xy minus the reset grip xy (push_initial_grip[:2])",
        "pushcase_actions": f"({C}, {PUSH_LEN}, 4): actions of each push case",
        "pushcase_obs": f"({C}, {PUSH_LEN + 1}, 25): Push observation; index 0 = after placing "
        "the object, index t = after step t",
        "pushcase_grip": f"({C}, {PUSH_LEN + 1}, 3) m: grip site position (= pushcase_obs[..., :3])",
        "pushcase_object": f"({C}, {PUSH_LEN + 1}, 3) m: object site position (= pushcase_obs[..., 3:6])",
        "pushcase_object_qpos0": f"({C}, 7): object free-joint qpos (pos, quat wxyz) after placing",
        "drift_offset": "(2,) m: object xy minus the reset grip xy in the drift check",
        "drift_actions": f"({DRIFT_LEN}, 4): zero actions",
        "drift_obs": f"({DRIFT_LEN + 1}, 25): Push observation, index 0 = after placing the object",
        "drift_grip": f"({DRIFT_LEN + 1}, 3) m: grip site position",
        "drift_object": f"({DRIFT_LEN + 1}, 3) m: object site position",
        "drift_object_qpos0": "(7,): object free-joint qpos after placing",
        "push_seq_object_qpos0": "(7,): object qpos while the gripper sequences run in Push "
        f"(parked at reset grip xy + {PARK_OFFSET})",
    }
    for p, D in (("reach", 10), ("push", 25)):
        descriptions.update(
            {
                f"{p}_obs_sizes": "(3,) int: sizes of observation, achieved_goal, desired_goal",
                f"{p}_initial_obs": f"({D},): observation right after env.reset(seed={RESET_SEED})"
                + (" (object at its seeded random position)" if p == "push" else ""),
                f"{p}_initial_achieved_goal": "(3,) m: achieved_goal after reset",
                f"{p}_initial_desired_goal": f"(3,) m: desired_goal after reset(seed={RESET_SEED})",
                f"{p}_initial_grip": "(3,) m: grip site after reset (= initial_obs[:3]); "
                "deterministic, independent of the seed",
                f"{p}_initial_gripper_xpos": "(3,) m: env.unwrapped.initial_gripper_xpos (grip site "
                "read right after the 10 settling env steps of _env_setup; it lags the reset "
                "state by one physics substep, hence the small difference to initial_grip)",
                f"{p}_reset_qpos": "(nq,): data.qpos right after reset (see json joint_names)",
                f"{p}_reset_qvel": "(nv,): data.qvel right after reset",
                f"{p}_seq_obs": f"({S}, {T + 1}, {D}): observation; index 0 = before the first "
                "action, index t = after step t",
                f"{p}_seq_grip": f"({S}, {T + 1}, 3) m: grip site position (= {p}_seq_obs[..., :3])",
            }
        )
    descriptions["push_seq_object"] = f"({S}, {T + 1}, 3) m: object site position (parked, unmoved)"
    descriptions["push_height_offset"] = (
        "() m: env.unwrapped.height_offset (object site z at setup)"
    )

    def joint_names(u):
        return [
            mujoco.mj_id2name(u.model, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(u.model.njnt)
        ]

    meta = {
        "description": "CPU-MuJoCo reference trajectories of gymnasium-robotics Fetch envs for "
        "jaxsafe's parity tests (tests/envs/test_parity.py).",
        "generated_by": "tests/reference/record_fetch_reference.py",
        "versions": {
            "mujoco": mujoco.__version__,
            "gymnasium": gym.__version__,
            "gymnasium-robotics": md.version("gymnasium-robotics"),
            "numpy": np.__version__,
            "python": platform.python_version(),
        },
        "envs": {
            "reach": {
                "id": REACH_ID,
                "class": type(ru).__name__,
                "dt": float(ru.dt),
                "n_substeps": int(ru.n_substeps),
                "timestep": float(ru.model.opt.timestep),
                "joint_names": joint_names(ru),
            },
            "push": {
                "id": PUSH_ID,
                "class": type(pu).__name__,
                "dt": float(pu.dt),
                "n_substeps": int(pu.n_substeps),
                "timestep": float(pu.model.opt.timestep),
                "joint_names": joint_names(pu),
            },
        },
        "protocol": {
            "reset": f"env.reset(seed={RESET_SEED}) before every rollout; the robot reset state is a "
            "fixed snapshot (seed only changes the object xy and the goal)",
            "object_placement": "object0:joint qpos[:2] := reset grip xy + offset (z, quat kept from "
            "the reset), object qvel := 0, then mj_forward (gymnasium-robotics' own "
            "_utils.set_joint_qpos / set_joint_qvel)",
            "goal": f"env.unwrapped.goal := {FAR_GOAL.tolist()} after placing (irrelevant to dynamics)",
            "push_gripper_sequences": f"object parked at reset grip xy + {list(PARK_OFFSET)} "
            "(checked to stay still)",
            "action_scale": "mocap target = gripper_link pose + 0.05 * a[:3] each step; a[3] ignored",
        },
        "seq_descriptions": seq_desc,
        "pushcase_descriptions": case_desc,
        "arrays": {k: descriptions.get(k, "") for k in arrays},
        "record_seconds": round(elapsed, 2),
    }
    missing = [k for k, v in meta["arrays"].items() if not v]
    assert not missing, missing
    args.out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    print(
        f"wrote {args.out} ({args.out.stat().st_size / 1024:.1f} KiB) and .json in {elapsed:.2f} s"
    )


if __name__ == "__main__":
    main()
