"""Where the time of one env step and one gradient update goes (issue: speed).

Two parts, each printed as a table and written to one JSON naming the device:

- **env**: the FetchPush (or ``--env``) step of ``--num-envs`` batched envs, split into the
  stages of ``mjx.step`` (kinematics, com/crb/factor_m, collision, constraint rows,
  velocity and actuation, smooth acceleration, the constraint solver, the integrator), each
  timed alone as a jitted ``lax.scan`` of ``--repeats`` calls on the same batch of states
  (taken after ``--warm-steps`` random steps, so contacts exist), next to one whole
  ``mjx.step`` and one whole env step (``n_substeps`` of them plus the observation).
- **update**: one SAC gradient update (``--network``/``--feature-dim``/``--hidden-dims``,
  ``--batch-size``) in a jitted scan of ``--repeats`` updates on a fixed batch.

For each compiled scan the script also counts the XLA operations of the loop body that
become GPU kernels (fusions, custom calls such as cuBLAS GEMMs, and other unfused ops),
and for the update it splits them by the named scope of ``jaxsafe.algos.sac``'s update they
came from (cost critic, reward critic, actor and temperature, target networks):
the launch count per update is what bounds a latency-bound update. With ``--trace DIR`` a
``jax.profiler`` trace of each timed part is written there (open it with xprof or
TensorBoard's profile plugin) and the kernels' device time is summed per phase from it.

GPU::

    python benchmarks/profile_phases.py --num-envs 1 1024 16384 --out \\
        benchmarks/results/profile_h100.json --trace /tmp/jaxsafe_trace

CPU check::

    python benchmarks/profile_phases.py --num-envs 4 --repeats 5 --hidden-dims 64 64 \\
        --feature-dim 32 --out /tmp/profile_cpu.json

Not part of the test suite.
"""

from __future__ import annotations

import collections
import dataclasses
import glob
import json
import os
import re
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import tyro
from bench_utils import device_info, write_json
from mujoco import mjx
from mujoco.mjx._src import collision_driver, constraint, forward, smooth, solver

from jaxsafe import loop, sweep
from jaxsafe import program as program_lib
from jaxsafe.algos import registry
from jaxsafe.config import TrainConfig
from jaxsafe.envs import solver_loop
from jaxsafe.types import Transition


@dataclass(frozen=True)
class Args:
    """Profile the env step's stages and the gradient update's phases."""

    env: str = "FetchPush"
    """Env name (state observations)."""
    env_options: tuple[str, ...] = ()
    """Env options of the env part, as ``--env-options`` of jaxsafe.train (e.g.
    ``solver_loop=fixed``; the ``solver`` and ``mjx_step`` stages follow it too)."""
    num_envs: tuple[int, ...] = (1, 1024)
    """Batch sizes of the env part."""
    repeats: int = 20
    """Calls per timed scan."""
    warm_steps: int = 10
    """Random env steps before the stage timings (so the object and contacts move)."""
    network: str = "thesis"
    """Network preset of the update part."""
    feature_dim: int = 1024
    """Projection width (thesis 1024)."""
    hidden_dims: tuple[int, ...] = (1024, 512, 256)
    """Hidden widths (thesis 1024 512 256)."""
    batch_size: int = 256
    """Update batch size."""
    cost: str = "safety_training"
    """Cost mode of the update (safety modes add the cost critic)."""
    flat_optimizer: bool = False
    """Adam on one flat parameter vector (--flat-optimizer of jaxsafe.train)."""
    parts: tuple[str, ...] = ("env", "update")
    """Which parts to run."""
    trace: str | None = None
    """Directory for jax.profiler traces (device time per phase from them)."""
    hlo_dir: str | None = None
    """Directory for the compiled HLO text of each timed scan (``LABEL.hlo``), to read which
    operations the kernel counts are made of."""
    out: str = "benchmarks/results/profile_phases.json"
    """Output JSON path."""


# ------------------------------------------------------------------ HLO kernel counting
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?(%?[\w.\-]+) = \S+ (\w[\w\-]*)\(")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_NOT_KERNELS = {
    "parameter", "constant", "get-tuple-element", "tuple", "bitcast", "while",
    "conditional", "call", "copy-start", "copy-done", "after-all", "opt-barrier",
}  # fmt: skip
UPDATE_PHASES = ("cost_critic_update", "critic_update", "actor_update", "target_update")
"""Phase of an update op: the first of these named scopes (jaxsafe.algos.sac) in its op_name."""


def _entry_computations(hlo: str) -> dict[str, list[str]]:
    computations: dict[str, list[str]] = {}
    name = None
    for line in hlo.splitlines():
        header = re.match(r"^(?:ENTRY\s+)?(%?[\w.\-]+) .*\{\s*$", line)
        if header and not line.startswith(" "):
            name = header.group(1).lstrip("%")
            computations[name] = []
        elif name is not None and line.startswith(" "):
            computations[name].append(line)
    return computations


_LOOP_REFS = re.compile(r"(?:body|condition|true_computation|false_computation)=%?([\w.\-]+)")


def _loop_computations(hlo: str, computations: dict[str, list[str]]) -> set[str] | None:
    """The computations one iteration of the entry's outermost while loop runs: its body and
    condition and, transitively, the loops and branches inside them. None without a loop."""
    entry = re.search(r"^ENTRY\s+(%?[\w.\-]+)", hlo, re.MULTILINE)
    if entry is None:
        return None
    roots = [
        ref
        for line in computations.get(entry.group(1).lstrip("%"), [])
        if " while(" in line
        for ref in _LOOP_REFS.findall(line)
    ]
    if not roots:
        return None
    seen, todo = set(), roots
    while todo:
        name = todo.pop()
        if name in seen or name not in computations:
            continue
        seen.add(name)
        for line in computations[name]:
            todo += _LOOP_REFS.findall(line)
            branches = re.search(r"branch_computations=\{([^}]*)\}", line)
            if branches:
                todo += [b.strip().lstrip("%") for b in branches.group(1).split(",")]
    return seen


def _launching_ops(hlo: str) -> tuple[list[tuple[str, str, str, str]], set[str] | None]:
    """``(computation, instruction, opcode, op_name)`` of every op that launches work, in
    the computations that are not fusion bodies (fusion bodies run inside one kernel), and
    the computations of one loop iteration (:func:`_loop_computations`)."""
    computations = _entry_computations(hlo)
    fused = set(re.findall(r"calls=%?([\w.\-]+)", hlo)) - set(
        re.findall(r"(?:body|condition)=%?([\w.\-]+)", hlo)
    )
    fused |= set(re.findall(r"to_apply=%?([\w.\-]+)", hlo))
    ops = []
    for name, lines in computations.items():
        if name in fused:
            continue
        for line in lines:
            match = _INSTRUCTION.match(line)
            if not match or match.group(2) in _NOT_KERNELS:
                continue
            op_name = _OP_NAME.search(line)
            instruction = match.group(1).lstrip("%")
            ops.append((name, instruction, match.group(2), op_name.group(1) if op_name else ""))
    return ops, _loop_computations(hlo, computations)


def inner_loops(hlo: str) -> dict[str, int]:
    """The while loops that one iteration of the timed scan runs (the scan's own loop not
    counted), split by whether XLA knows their trip count. On XLA:GPU a loop with a known
    trip count runs its body that many times; one without makes the host read the
    condition's result back from the device on every trip (a synchronisation, unless CUDA
    graphs run the loop), which adds latency that no kernel count shows."""
    computations = _entry_computations(hlo)
    loop = _loop_computations(hlo, computations)
    counts = {"known_trip_count": 0, "dynamic": 0}
    for name, lines in computations.items():
        if loop is not None and name not in loop:
            continue
        for line in lines:
            if " while(" in line:
                counts["known_trip_count" if "known_trip_count" in line else "dynamic"] += 1
    return counts


def _in_iteration(ops, loop: set[str] | None) -> list[tuple[str, str, str]]:
    return [op[1:] for op in ops if loop is None or op[0] in loop]


def kernel_ops(hlo: str, per_iteration: bool = True) -> list[tuple[str, str, str]]:
    """``(instruction, opcode, op_name)`` of every op that launches work (fusion bodies run
    inside one kernel and do not count).

    With ``per_iteration`` (and a while loop in the entry computation, as in the timed
    scans) only the ops of one iteration count: the loop's body and condition and what they
    run, not the entry's own ops, which run once per scan (copies into the loop's buffers).
    An inner loop's body counts once, however many trips it makes."""
    ops, loop = _launching_ops(hlo)
    return _in_iteration(ops, loop if per_iteration else None)


def update_phase(op_name: str) -> str:
    for phase in UPDATE_PHASES:
        if phase in op_name:
            return phase
    return "other"


def count_kernels(compiled, phase_of=None) -> dict:
    hlo = compiled.as_text()
    every, loop = _launching_ops(hlo)
    ops = _in_iteration(every, loop)
    outside = len(every) - len(ops)
    by_kind = collections.Counter(
        "fusion" if op == "fusion" else "custom-call" if op == "custom-call" else "other"
        for _, op, _ in ops
    )
    by_opcode = collections.Counter(op for _, op, _ in ops if op != "fusion")
    result = {"kernels": len(ops), "by_kind": dict(by_kind), "by_opcode": dict(by_opcode),
              "kernels_outside_loop": outside, "inner_loops": inner_loops(hlo)}  # fmt: skip
    if phase_of is not None:
        result["by_phase"] = dict(collections.Counter(phase_of(name) for _, _, name in ops))
    return result, {instr: phase_of(name) if phase_of else "all" for instr, _, name in ops}


# ------------------------------------------------------------------ timing
def time_scan(fn, carry, repeats: int, trace_dir: str | None = None, label: str = ""):
    """Seconds per call of ``fn`` (carry -> carry) in a jitted scan; compile excluded."""

    def body(c, _):
        return fn(c), None

    scanned = jax.jit(lambda c: jax.lax.scan(body, c, None, length=repeats)[0])
    compiled = scanned.lower(carry).compile()
    jax.block_until_ready(compiled(carry))
    start = time.perf_counter()
    jax.block_until_ready(compiled(carry))
    seconds = (time.perf_counter() - start) / repeats
    device_ns = None
    if trace_dir is not None:
        path = os.path.join(trace_dir, label)
        with jax.profiler.trace(path):
            jax.block_until_ready(compiled(carry))
        device_ns = _device_kernel_ns(path)
    return seconds, compiled, device_ns


def save_hlo(hlo_dir: str | None, label: str, compiled) -> None:
    """Write ``compiled``'s HLO text to ``hlo_dir/label.hlo`` (nothing when ``hlo_dir`` is None)."""
    if hlo_dir is not None:
        os.makedirs(hlo_dir, exist_ok=True)
        with open(os.path.join(hlo_dir, f"{label}.hlo"), "w") as f:
            f.write(compiled.as_text())


def _device_kernel_ns(path: str) -> dict[str, int] | None:
    """Device time per kernel name from the newest trace under ``path`` (GPU planes)."""
    files = sorted(glob.glob(os.path.join(path, "**", "*.xplane.pb"), recursive=True))
    if not files:
        return None
    data = jax.profiler.ProfileData.from_file(files[-1])
    totals: dict[str, int] = collections.defaultdict(int)
    for plane in data.planes:
        if not plane.name.startswith("/device:GPU"):
            continue
        for line in plane.lines:
            if "XLA Ops" not in line.name:
                continue
            for event in line.events:
                totals[event.name] += int(event.duration_ns)
    return dict(totals) or None


def _per_phase(device_ns, phase_of_instr, repeats) -> dict[str, float] | None:
    if not device_ns:
        return None
    phases: dict[str, float] = collections.defaultdict(float)
    for name, ns in device_ns.items():
        phases[phase_of_instr.get(name, "unmatched")] += ns / repeats / 1e3
    return {k: round(v, 2) for k, v in sorted(phases.items())}


# ------------------------------------------------------------------ the two parts
ENV_STAGES = {
    "kinematics": lambda m, d: smooth.kinematics(m, d),
    "com_crb_factor": lambda m, d: smooth.factor_m(m, smooth.crb(m, smooth.com_pos(m, d))),
    "collision": lambda m, d: collision_driver.collision(m, d),
    "make_constraint": lambda m, d: constraint.make_constraint(m, d),
    "velocity_actuation": lambda m, d: forward.fwd_actuation(m, forward.fwd_velocity(m, d)),
    "acceleration": lambda m, d: forward.fwd_acceleration(m, d),
    "solver": lambda m, d: solver.solve(m, d),
    "integrator": lambda m, d: forward.euler(m, d),
    "mjx_step": lambda m, d: mjx.step(m, d),
}
SOLVING_STAGES = ("solver", "mjx_step")  # the stages that run the Newton loop


def profile_env(args: Args, num_envs: int) -> dict:
    config = TrainConfig.from_flat(env=args.env, num_envs=num_envs, env_options=args.env_options)
    env = program_lib.make_env(config)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    state = reset(jax.random.split(jax.random.PRNGKey(0), num_envs))
    key = jax.random.PRNGKey(1)
    for _ in range(args.warm_steps):
        key, sub = jax.random.split(key)
        state = step(state, jax.random.uniform(sub, (num_envs, env.action_size), minval=-1))
    action = jnp.zeros((num_envs, env.action_size))
    rows = {}
    seconds, compiled, _ = time_scan(lambda s: step(s, action), state, args.repeats)
    rows["env_step"] = {"us": seconds * 1e6, **count_kernels(compiled)[0]}
    save_hlo(args.hlo_dir, f"env_step_{num_envs}", compiled)
    model = env.mjx_model
    newton_loop, trips = env.config.solver_loop, env.mj_model.opt.iterations
    for name, stage in ENV_STAGES.items():
        fn = jax.vmap(lambda d, stage=stage: stage(model, d))
        newton = name in SOLVING_STAGES
        with solver_loop.context(newton_loop if newton else "while", trips):
            seconds, compiled, _ = time_scan(fn, state.data, args.repeats)
        rows[name] = {"us": seconds * 1e6, **count_kernels(compiled)[0]}
        save_hlo(args.hlo_dir, f"{name}_{num_envs}", compiled)
    return {
        "num_envs": num_envs, "n_substeps": getattr(env, "_n_substeps", None),
        "env_steps_per_s": num_envs / (rows["env_step"]["us"] / 1e6), "stages": rows,
    }  # fmt: skip


def profile_update(args: Args) -> dict:
    config = TrainConfig.from_flat(
        env=args.env, cost=args.cost, network=args.network, feature_dim=args.feature_dim,
        hidden_dims=args.hidden_dims, batch_size=args.batch_size, num_envs=1,
        flat_optimizer=args.flat_optimizer,
    )  # fmt: skip
    env = program_lib.make_env(config)
    spec = registry.get_algo(config.agent.algo, config.pixels.enabled)
    parts = program_lib.make_train_parts(config, env)
    obs_dim = loop.observation_dim(env, spec.observation_fn)
    hparams = jax.tree.map(
        lambda x: x[0], sweep.make_run_hyperparams(config, sweep.make_runs(config), spec)
    )
    agent = parts.agent
    key = jax.random.PRNGKey(0)
    agent_state = agent.init(key, hparams)
    b = args.batch_size
    keys = jax.random.split(key, 4)
    batch = Transition(
        obs=jax.random.normal(keys[0], (b, obs_dim)),
        action=jax.random.uniform(keys[1], (b, env.action_size), minval=-1),
        reward=-jax.random.uniform(keys[2], (b,)),
        cost=(jax.random.uniform(keys[3], (b,)) < 0.1).astype(jnp.float32),
        teacher_reward=jnp.zeros((b,)),
        terminated=jnp.zeros((b,), bool),
        truncated=jnp.zeros((b,), bool),
        next_obs=jax.random.normal(keys[1], (b, obs_dim)),
    )

    def one(carry):
        st, k = carry
        k, sub = jax.random.split(k)
        st, _ = agent.update(st, batch, hparams, sub)
        return st, k

    seconds, compiled, device_ns = time_scan(
        one, (agent_state, key), args.repeats, args.trace, "update"
    )
    counts, phase_of_instr = count_kernels(compiled, update_phase)
    save_hlo(args.hlo_dir, "update", compiled)
    return {
        "batch_size": b, "cost": args.cost, "flat_optimizer": args.flat_optimizer,
        "updates_per_s": 1.0 / seconds,
        "us_per_update": seconds * 1e6, **counts,
        "device_us_per_phase": _per_phase(device_ns, phase_of_instr, args.repeats),
    }  # fmt: skip


def main(args: Args) -> dict:
    device = jax.devices()[0]
    result = {"device": device.device_kind, "device_info": device_info(),
              "args": json.loads(json.dumps(dataclasses.asdict(args)))}  # fmt: skip
    if "env" in args.parts:
        result["env"] = [profile_env(args, n) for n in args.num_envs]
        for row in result["env"]:
            print(f"\n{args.env} step, {row['num_envs']} envs on {device.device_kind}: "
                  f"{row['env_steps_per_s']:,.0f} env steps/s")  # fmt: skip
            print(f"{'stage':>20} {'us/call':>10} {'kernels':>8}")
            for name, stage in row["stages"].items():
                print(f"{name:>20} {stage['us']:>10.1f} {stage['kernels']:>8}")
    if "update" in args.parts:
        row = result["update"] = profile_update(args)
        print(f"\nSAC update ({args.network} {args.feature_dim} {args.hidden_dims}, batch "
              f"{row['batch_size']}, cost {row['cost']}) on {device.device_kind}: "
              f"{row['updates_per_s']:,.0f} updates/s, {row['kernels']} kernels per update")  # fmt: skip
        for phase, count in sorted(row["by_phase"].items()):
            device_us = (row["device_us_per_phase"] or {}).get(phase)
            extra = "" if device_us is None else f" {device_us:>9.1f} us on device"
            print(f"{phase:>20} {count:>6} kernels{extra}")
        print("  not fused:", ", ".join(f"{op} {n}" for op, n in sorted(row["by_opcode"].items())))
    write_json(args.out, result)
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
