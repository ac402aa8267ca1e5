"""Finger contact dimension 3 vs 4 (``FetchConfig.finger_condim``): pinned slides and pushes.

    python experiments/contact_condim.py --out benchmarks/results/contact_condim_cpu.json

The original's finger pads are condim 4 with friction (1, 0.05, 0.01) (SPEC A.1), so its
finger/block contact has torsional friction 0.05; jaxsafe's merged finger box had condim 3.
This script measures what the difference does, deterministically, with scripted actions on
one env (``jax.jit(env.step)``, stepped from Python):

- ``barrier_drag_*``: FetchPushBarrier. The block stands against the barrier's face on the
  gripper's side (its -x edge flush with the barrier's -x end), the gripper against the
  block's other face. The gripper presses the block into the barrier (action y = press)
  for ``PRESS_STEPS`` steps, then keeps pressing while moving along the face (action
  x = move: 0.1 is 5 mm per step) for ``--steps`` steps.
- ``push_*``: FetchPush, no barrier. The gripper pushes the block along +y (centred, and
  2 cm off its centre line) for ``--steps`` steps, then lets it coast for ``COAST_STEPS``.

Figures of the measured phase: block x (or y) travel, block yaw change, largest tilt
(roll/pitch), gripper-minus-block travel along the motion (slip), and in the barrier cases
the fraction of steps with block-barrier contact (the pair's smallest contact distance
below 0). Each case also runs from ``--jitter`` start positions moved by up to 0.1 mm, the
sensitivity of the contacts to tiny changes (tests/envs/test_parity.py): a condim effect
smaller than that spread is not a physical difference worth matching. One env step is
timed for both settings, and the constraint rows (nefc) are given, the speed cost on GPU.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

import jaxsafe.envs as E
from jaxsafe.envs.fetch import GRIPPER_HALF_SIZE, OBJECT_HALF_SIZE, FetchEnv
from jaxsafe.envs.fetch_barrier import BARRIER_HALF_Y

CONDIMS = (3, 4)
PRESS_STEPS = 3  # barrier cases: press before dragging
COAST_STEPS = 10  # push cases: zero actions after the push
CONTACT_GAP = 0.002  # start gap between gripper and block (m)
JITTER = 1e-4  # start positions moved by up to this (m)
# name -> (env, press: action y into the barrier, move: action along the motion,
#          object x offset from the grip site in m)
CASES = {
    "drag_slow_press0.2": ("FetchPushBarrier", 0.2, 0.1, 0.0),
    "drag_slow_press0.6": ("FetchPushBarrier", 0.6, 0.1, 0.0),
    "drag_fast_press0.6": ("FetchPushBarrier", 0.6, 0.3, 0.0),
    "push_centre": ("FetchPush", 0.0, 0.3, 0.0),
    "push_offcentre": ("FetchPush", 0.0, 0.3, 0.02),
}


def make_step(env: FetchEnv) -> Callable:
    """jit(state, action) -> (state, probe): one env step and what the figures need.

    probe: ``grip`` float32[3], ``object`` float32[3], ``rot`` float32[3] (the object's
    Euler angles, SPEC A.1), ``barrier_gap`` float32[] (smallest contact distance of the
    object-barrier pair; +inf without a barrier).
    """
    m = env.mj_model
    obj_geom = m.geom("object0").id
    barrier_geom = m.geom("barrier0").id if env.barrier_size is not None else -1

    def step(state, action):
        state = env.step(state, action)
        obs = state.obs["observation"]
        contact = state.data._impl.contact
        geom = contact.geom
        pair = ((geom[:, 0] == obj_geom) & (geom[:, 1] == barrier_geom)) | (
            (geom[:, 0] == barrier_geom) & (geom[:, 1] == obj_geom)
        )
        gap = jnp.min(jnp.where(pair, contact.dist, jnp.inf))
        return state, {"grip": obs[0:3], "object": obs[3:6], "rot": obs[11:14], "barrier_gap": gap}

    return jax.jit(step)


@functools.partial(jax.jit, static_argnums=0)
def start_state(env: FetchEnv, object_xy, barrier_pos=None):
    """The reset state of key 0 with the object at ``object_xy`` and the barrier moved."""
    state = env.state_with_object(jax.random.PRNGKey(0), jnp.asarray(object_xy, jnp.float32))
    if barrier_pos is None:
        return state
    mocap = state.data.mocap_pos.at[2].set(jnp.asarray(barrier_pos, jnp.float32))
    return state.replace(data=state.data.replace(mocap_pos=mocap))


def case_setup(env: FetchEnv, press: float, move: float, x_offset: float, steps: int):
    """(object_xy float64[2], barrier_pos float64[3] | None, actions float32[T, 4], axis, t0).

    ``axis`` is the motion's direction (0: x, 1: y); the figures use steps ``t0..T``.
    """
    g = np.asarray(env.initial_gripper_xpos, np.float64)
    obj_y = g[1] + GRIPPER_HALF_SIZE[1] + OBJECT_HALF_SIZE + CONTACT_GAP
    object_xy = np.array([g[0] + x_offset, obj_y])
    if env.barrier_size is not None:
        barrier_y = obj_y + OBJECT_HALF_SIZE + BARRIER_HALF_Y
        barrier_x = object_xy[0] - OBJECT_HALF_SIZE + env.barrier_size
        barrier = np.array([barrier_x, barrier_y, env.height_offset])
        actions = [[0.0, press, 0.0, 0.0]] * PRESS_STEPS + [[move, press, 0.0, 0.0]] * steps
        return object_xy, barrier, np.asarray(actions, np.float32), 0, PRESS_STEPS
    actions = [[0.0, move, 0.0, 0.0]] * steps + [[0.0, 0.0, 0.0, 0.0]] * COAST_STEPS
    return object_xy, None, np.asarray(actions, np.float32), 1, 0


def rollout(step: Callable, state, actions: np.ndarray) -> dict[str, np.ndarray]:
    """Runs ``actions`` [T, 4] and stacks the probes: arrays [T + 1, ...] (row 0: start)."""
    obs = state.obs["observation"]
    rows = [{"grip": obs[0:3], "object": obs[3:6], "rot": obs[11:14], "barrier_gap": jnp.inf}]
    for action in actions:
        state, probe = step(state, jnp.asarray(action))
        rows.append(probe)
    rows = jax.device_get(rows)
    return {k: np.stack([np.asarray(r[k], np.float64) for r in rows]) for k in rows[0]}


def figures(trace: dict[str, np.ndarray], axis: int, t0: int) -> dict[str, float]:
    """The figures of the phase ``t0..T`` of a rollout (see the module docstring).

    Args:
        trace: :func:`rollout`'s arrays, ``grip``/``object``/``rot`` [T + 1, 3] and
            ``barrier_gap`` [T + 1].
        axis: 0 (x) or 1 (y), the direction of the gripper's motion.
        t0: first row of the measured phase.
    """
    obj, grip = trace["object"][t0:], trace["grip"][t0:]
    yaw = np.unwrap(trace["rot"][t0:, 2])
    travel = obj[-1, axis] - obj[0, axis]
    gap = trace["barrier_gap"][t0 + 1 :]
    return {
        "block_travel": float(travel),
        "grip_travel": float(grip[-1, axis] - grip[0, axis]),
        "block_yaw_change": float(yaw[-1] - yaw[0]),
        "block_max_tilt": float(np.abs(trace["rot"][t0:, :2]).max()),
        "slip": float((grip[-1, axis] - grip[0, axis]) - travel),
        "block_rise": float(obj[:, 2].max() - obj[0, 2]),
        "barrier_contact_fraction": float(np.mean(gap < 0.0)) if np.isfinite(gap).any() else None,
    }


def run_case(env: FetchEnv, step: Callable, case: str, steps: int, jitters: np.ndarray):
    """Figures of one case at the nominal start and at the jittered ones.

    Args:
        jitters: float[J, 2] start-position offsets of the object (row 0 is the nominal).
    Returns:
        {"nominal": figures, and "jitter_min", "jitter_max", "jitter_mean", "jitter_std":
        each figure over all J starts}.
    """
    _, press, move, x_offset = CASES[case]
    object_xy, barrier, actions, axis, t0 = case_setup(env, press, move, x_offset, steps)
    runs = []
    for offset in jitters:
        state = start_state(env, object_xy + offset, barrier)
        runs.append(figures(rollout(step, state, actions), axis, t0))
    keys = [k for k in runs[0] if runs[0][k] is not None]
    return {
        "nominal": runs[0],
        "jitter_min": {k: min(r[k] for r in runs) for k in keys},
        "jitter_max": {k: max(r[k] for r in runs) for k in keys},
        "jitter_mean": {k: float(np.mean([r[k] for r in runs])) for k in keys},
        "jitter_std": {k: float(np.std([r[k] for r in runs])) for k in keys},
    }


def time_step(step: Callable, state, repeats: int) -> dict[str, float]:
    """Median and min wall time (ms) of one jitted env step (already compiled)."""
    action = jnp.asarray([0.3, 0.3, 0.0, 0.0], jnp.float32)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        state, probe = step(state, action)
        jax.block_until_ready(probe)
        times.append(time.perf_counter() - start)
    return {"median_ms": 1e3 * float(np.median(times)), "min_ms": 1e3 * float(np.min(times))}


def measure(steps: int, n_jitter: int, repeats: int, cases=tuple(CASES)) -> dict:
    """All cases for both condims; see the module docstring."""
    rng = np.random.default_rng(0)
    jitters = np.concatenate([np.zeros((1, 2)), rng.uniform(-JITTER, JITTER, (n_jitter, 2))])
    results, timing = {}, {}
    for name in dict.fromkeys(CASES[c][0] for c in cases):
        for condim in CONDIMS:
            env = E.make(name, finger_condim=condim, auto_reset=False, episode_length=10_000)
            step = make_step(env)
            start = time.perf_counter()
            state = start_state(env, env.initial_gripper_xpos[:2] + np.array([0.0, 0.1]))
            jax.block_until_ready(step(state, jnp.zeros(4)))
            compile_s = time.perf_counter() - start
            timed = time_step(step, state, repeats)
            data = step(state, jnp.zeros(4))[0].data
            timing[f"{name}/condim{condim}"] = {
                **timed,
                "compile_s": compile_s,
                "nefc": int(data._impl.nefc),
                "ncon": int(data._impl.ncon),
            }
            for case in cases:
                if CASES[case][0] == name:
                    results.setdefault(case, {})[f"condim{condim}"] = run_case(
                        env, step, case, steps, jitters
                    )
    return {"cases": results, "step_timing": timing}


def print_table(result: dict) -> None:
    """Nominal figure [min, max over the jittered starts], then mean +- std of the travel."""
    cols = [
        ("block_travel", 1e3, "travel mm"),
        ("block_yaw_change", 1.0, "yaw rad"),
        ("block_max_tilt", 1.0, "tilt rad"),
        ("slip", 1e3, "slip mm"),
        ("block_rise", 1e3, "rise mm"),
        ("barrier_contact_fraction", 1.0, "contact"),
    ]
    head = "".join(f"{c[2]:>24}" for c in cols)
    print(f"{'case':<23}{'condim':>7}{head}{'travel mean+-std mm':>22}")
    for case, by_condim in result["cases"].items():
        for condim, r in by_condim.items():
            cells = []
            for key, scale, _ in cols:
                nominal = r["nominal"][key]
                if nominal is None:
                    cells.append(f"{'-':>24}")
                    continue
                lo, hi = r["jitter_min"][key] * scale, r["jitter_max"][key] * scale
                cells.append(f"{nominal * scale:>8.3f} [{lo:6.3f},{hi:6.3f}]".rjust(24))
            mean, std = (
                r["jitter_mean"]["block_travel"] * 1e3,
                r["jitter_std"]["block_travel"] * 1e3,
            )
            cells.append(f"{mean:>14.3f} +-{std:6.3f}")
            print(f"{case:<23}{condim[-1]:>7}" + "".join(cells))
    print("\none env step (jit, one env):")
    for key, t in result["step_timing"].items():
        print(
            f"  {key:<28} median {t['median_ms']:7.2f} ms  min {t['min_ms']:7.2f} ms  "
            f"nefc {t['nefc']:4d}  ncon {t['ncon']:3d}  compile {t['compile_s']:5.1f} s"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10, help="drag / push steps per case")
    parser.add_argument("--jitter", type=int, default=16, help="jittered starts per case")
    parser.add_argument("--repeats", type=int, default=100, help="timed env steps")
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--out", default=None, help="also write the JSON here")
    args = parser.parse_args()
    result = measure(args.steps, args.jitter, args.repeats, tuple(args.cases))
    print_table(result)
    if args.out:
        payload = {
            "device": jax.devices()[0].device_kind,
            "steps": args.steps,
            "jitter_starts": args.jitter,
            "jitter_m": JITTER,
            **result,
            "command": " ".join(sys.argv),
        }
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(payload, f, indent=2)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
