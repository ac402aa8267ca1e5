"""``python -m jaxsafe.evaluate RUN``: evaluate the agents of a finished training run again.

Loads ``RUN/config.json`` and a checkpoint of ``RUN/checkpoints`` (the latest unless
``--step``), and evaluates every run of it with the final-evaluation code of
:mod:`jaxsafe.program` (SPEC F: success at the final step, one eval seed for all runs),
once per combination of the safety-evaluation settings given:

    python -m jaxsafe.evaluate runs/table54                        # as at the end of training
    python -m jaxsafe.evaluate runs/table54 --safety-eval-samples 1 2 5 10 \\
        --safety-threshold 0.0 0.05 0.1 0.2 0.5                   # Table 5.5's (n, delta) grid
    python -m jaxsafe.evaluate runs/teacher_push --best-actors   # Table 5.1: best_model actors
    python -m jaxsafe.evaluate runs/default --video eval.mp4     # a video instead of numbers

``--safety-eval-samples`` (n, static: one compiled evaluation per value) and
``--safety-threshold`` (delta, traced: set for every run) change the selector of the
``safety_evaluation`` runs only; the other runs act with tanh(mu), so their numbers do
not change across the grid. ``--policy deterministic`` evaluates every run with tanh(mu).
The replay buffer is not read. Writes ``RUN/evaluation.json`` (or ``--out``): one entry per
setting with the per-run results, the mean and, for ``--sweep.cost`` runs, ``by_cost_mode``,
and under ``arguments`` the options that chose the evaluation. The file is rewritten
after every setting, with ``complete`` false until the last, so a grid cut short (a time
limit, a signal) keeps the settings it finished. An existing default
``RUN/evaluation.json`` written with other options is not overwritten: the call stops
before evaluating and asks for ``--out``.

``--video PATH`` writes a video of ``--video-episodes`` evaluation episodes of run
``--video-run`` instead (its policy as in the evaluation, the eval seed's episodes,
MuJoCo's CPU renderer: the whole table at 480 x 480, real time; mp4, or gif without
``imageio-ffmpeg``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from jaxsafe import distributed
from jaxsafe import program as program_lib
from jaxsafe.best_actors import BestActors
from jaxsafe.checkpoint import CheckpointMismatchError
from jaxsafe.distributed import DistributedArgs
from jaxsafe.envs import FetchConfig
from jaxsafe.evaluation import default_policy
from jaxsafe.logging import write_json
from jaxsafe.policy import PolicyChoice


@dataclass(frozen=True)
class EvaluateArgs:
    """Evaluate the agents of a jaxsafe training run (all runs in one compiled program)."""

    run: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUN")]
    """The training run's output directory (its --out: config.json, checkpoints/)."""
    step: int | None = None
    """Checkpoint to load (env steps); default: the newest readable one."""
    episodes: int | None = None
    """Episodes per run and setting; default: the run's --final-eval-episodes."""
    num_eval_envs: int | None = None
    """Episodes played in parallel; default: the run's --num-eval-envs."""
    eval_seed: int | None = None
    """Seed of the evaluation episodes (shared by all runs); default: the run's."""
    policy: PolicyChoice = "default"
    """default: as the final evaluation of training (the selector for safety_evaluation
    runs, tanh(mu) otherwise); deterministic: tanh(mu) for every run; selector: the
    safety-evaluation selector for every evaluated run, whatever its cost mode (Safety
    Evaluation's deployment of agents trained otherwise, e.g. on r alone; needs a
    program of several cost modes or of safety_evaluation, and the cost critics)."""
    safety_eval_samples: tuple[int, ...] = ()
    """Selector candidates n to evaluate (each a separate compile); default: the run's."""
    safety_threshold: tuple[float, ...] = ()
    """Selector thresholds delta, set for every run; default: each run's own. n = 1 is
    played at the first one only (one candidate: delta cannot change the choice)."""
    runs: tuple[int, ...] = ()
    """Evaluate only these runs (indices in config.json's run table); default: all. The
    others' episodes are not played, e.g. Table 5.5's grid on the safety_evaluation runs
    of a 12-run Table 5.4 program."""
    cost_modes: tuple[str, ...] = ()
    """Evaluate only the runs of these cost modes (instead of --runs), e.g.
    safety_evaluation for Table 5.5's grid."""
    reward_type: Literal["dense", "sparse"] | None = None
    """Reward of the evaluation episodes (Fetch tasks); default: the run's. Only the
    reported return changes (observations, dynamics and success do not depend on it):
    for example the dense return of agents trained on the sparse reward, next to the
    thesis' dense-reward tables."""
    out: str | None = None
    """Output JSON; default: RUN/evaluation.json."""
    devices: int = 1
    """Local devices (GPUs) to split the runs over (0: all; per process with several
    processes); need not be the training's."""
    best_actors: bool = False
    """Act with each run's actor of its best periodic evaluation.
    They are in RUN/best_actors (trained with --save-best-actors);
    Table 5.1 evaluates the teachers so. The critics (used only by
    the safety-evaluation selector) stay the checkpoint's. A run directory
    without checkpoints/ (config.json and best_actors/ only, as the teachers
    kept in benchmarks/results/) is enough, except for that selector."""
    video: str | None = None
    """Write a video of evaluation episodes to this path (.mp4 or .gif) instead of
    evaluating; rendered with MuJoCo's CPU renderer (Fetch tasks)."""
    video_episodes: int = 1
    """Episodes in the video (played one after the other)."""
    video_run: int = 0
    """Which run of the program (index in config.json's run table) the video shows."""
    distributed: Annotated[DistributedArgs, tyro.conf.arg(name="")] = field(
        default_factory=DistributedArgs
    )
    """Several processes (hosts) in one program (jaxsafe.distributed); need not be the
    training's."""


# The options that decide what an evaluation measures (not where or on how many devices).
_DEFINING = (
    "step", "episodes", "eval_seed", "policy", "safety_eval_samples", "safety_threshold",
    "reward_type", "best_actors", "runs", "cost_modes",
)


def defining_arguments(args: EvaluateArgs) -> dict[str, Any]:
    """The options of ``args`` that choose the evaluation, as JSON values."""
    values = {name: getattr(args, name) for name in _DEFINING}
    return {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}


def check_default_output(args: EvaluateArgs) -> None:
    """Refuses to overwrite ``RUN/evaluation.json`` that holds an evaluation with other
    options (files written before the options were recorded are overwritten)."""
    if args.out is not None:
        return
    path = os.path.join(args.run, "evaluation.json")
    if not os.path.exists(path):
        return
    try:
        with open(path) as f:
            previous = json.load(f).get("arguments")
    except (OSError, ValueError):
        return
    current = defining_arguments(args)
    if previous is None:
        return
    # An option added since that file was written had its default value there.
    defaults = defining_arguments(EvaluateArgs(run=args.run))
    previous = {k: previous.get(k, defaults[k]) for k in current}
    if previous != current:
        changed = sorted(k for k in current if previous[k] != current[k])
        detail = ", ".join(f"{k}: {previous[k]!r} there, {current[k]!r} now" for k in changed)
        raise ValueError(
            f"{path} holds an evaluation with other options ({detail}); pass --out PATH "
            "to write this one elsewhere, or remove that file"
        )


def _validate(args: EvaluateArgs) -> None:
    for name in ("episodes", "num_eval_envs"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {value}")
    if args.video_episodes <= 0:
        raise ValueError(f"--video-episodes must be > 0, got {args.video_episodes}")
    bad = [n for n in args.safety_eval_samples if n < 1]
    if bad:
        raise ValueError(f"--safety-eval-samples must be >= 1, got {bad}")


def _chosen_runs(args: EvaluateArgs, runs) -> list[int]:
    """The run indices ``args.runs`` or ``args.cost_modes`` pick (all by default),
    checked against ``runs``."""
    if args.runs and args.cost_modes:
        raise ValueError("give --runs or --cost-modes, not both")
    if args.cost_modes:
        present = sorted({r.cost for r in runs})
        unknown = [m for m in args.cost_modes if m not in present]
        if unknown:
            raise ValueError(
                f"--cost-modes {unknown} not in {args.run}, whose runs have cost modes {present}"
            )
        return [i for i, r in enumerate(runs) if r.cost in args.cost_modes]
    if not args.runs:
        return list(range(len(runs)))
    chosen = [int(i) for i in args.runs]
    if len(set(chosen)) != len(chosen) or not all(0 <= i < len(runs) for i in chosen):
        raise ValueError(
            f"--runs {list(args.runs)} must be distinct run indices of {args.run}, which has "
            f"runs 0..{len(runs) - 1}: " + ", ".join(f"{r.index}={r.name}" for r in runs)
        )
    return chosen


def evaluate_run(
    args: EvaluateArgs, progress: Callable[[dict[str, Any]], None] | None = None
) -> dict[str, Any]:
    """Restores the run's checkpoint and evaluates it at every requested setting (host).

    ``progress`` is called after every setting with the result so far (``complete``
    False), so a grid cut short keeps the settings it finished; the returned result has
    ``complete`` True."""
    _validate(args)
    distributed.check_same(  # every process must evaluate the same
        {k: v for k, v in dataclasses.asdict(args).items() if k != "distributed"}, "flags"
    )
    overrides = {
        name: value
        for name, value in (
            ("final_eval_episodes", args.episodes),
            ("num_eval_envs", args.num_eval_envs),
            ("eval_seed", args.eval_seed),
        )
        if value is not None
    }
    # A run kept as config.json + best_actors/ only (a committed teacher) has no
    # checkpoint: its actors go into a zero state of the same layout (step -1).
    restored = program_lib.restore_for_actors(
        args.run, best_actors=args.best_actors, step=args.step, devices=args.devices,
        overrides=overrides,
    )  # fmt: skip
    best_only = restored.step < 0
    base, runs, state = restored.config, restored.runs, restored.state
    chosen = _chosen_runs(args, runs)
    subset = None if chosen == list(range(len(runs))) else np.asarray(chosen)
    runs = [runs[i] for i in chosen]
    env, parts, program = restored.program.env, restored.parts, restored.program.sweep
    if args.policy == "selector":
        hparams = program_lib.selector_everywhere(args.run, restored, runs, state.hparams)
        state = program.place(state.replace(hparams=hparams))
    if args.policy == "default":
        program_lib.check_selector_has_critics(args.run, restored, runs)
    best_meta = None
    if args.best_actors:
        store = BestActors(args.run)
        best_meta = store.read_meta()
        state = program.place(state.replace(agent=store.into_agent(state.agent)))
    has_selector = args.policy == "selector" or any(r.cost == "safety_evaluation" for r in runs)
    if (args.safety_eval_samples or args.safety_threshold) and not has_selector:
        print(
            "note: no run of this program uses the safety-evaluation selector; "
            "--safety-eval-samples/--safety-threshold change nothing",
            file=sys.stderr,
        )
    samples = args.safety_eval_samples or (base.agent.safety_eval_samples,)
    thresholds: tuple[float | None, ...] = args.safety_threshold or (None,)
    if 1 in samples and len(thresholds) > 1:
        print(
            f"note: n = 1 has one candidate, which the selector takes whatever delta is; "
            f"n = 1 is played once, at delta {thresholds[0]}",
            file=sys.stderr,
        )

    # Without a checkpoint the run's length is the newest best actor's step.
    env_steps = (
        max((s for s in best_meta["env_steps"] if s is not None), default=0)
        if best_only
        else int(state.env_steps.value())
    )
    reward_type = base.env.option_dict.get("reward_type", FetchConfig.reward_type)
    if args.reward_type is not None and ":" in base.env.name:
        raise ValueError(
            f"--reward-type applies to the registered Fetch tasks, not the factory env "
            f"{base.env.name!r} of {args.run}"
        )
    if args.reward_type is not None and args.reward_type != reward_type:
        reward_type = args.reward_type
        options = [o for o in base.env.env_options if not o.startswith("reward_type=")]
        base = base.replace(env_options=(*options, f"reward_type={reward_type}"))
        env = program_lib.make_env(base)

    check_default_output(args)  # after the checkpoint and options are known good
    settings: list[dict[str, Any]] = []
    header = {
        "run": os.path.normpath(args.run),  # as given: no machine's absolute path
        "checkpoint_step": None if best_only else restored.step,
        "best_actors": best_meta,
        "env_steps": env_steps,
        "policy_option": args.policy,
        "reward_type": reward_type,
        "arguments": defining_arguments(args),
        "device": jax.devices()[0].device_kind,
        "num_devices": restored.program.num_devices,
        **distributed.describe(),
    }
    cache: dict = {}  # the tanh(mu) evaluation, the same at every (n, delta)
    selects = (lambda run: True) if args.policy == "selector" else None
    for n in samples:
        config = base.replace(safety_eval_samples=int(n))
        # Same parameters; only the (static) selector differs.
        parts_n = (
            parts
            if n == base.agent.safety_eval_samples
            else program_lib.make_train_parts(config, env, replay=restored.program.replay)
        )
        if args.policy == "deterministic":
            policy = "deterministic"
        elif args.policy == "selector":
            policy = "safety"
        else:
            policy = default_policy(config.agent_cost_mode)
        evaluator = program_lib.make_evaluator(config, env, parts_n, program.map_runs)
        for delta in thresholds[:1] if n == 1 else thresholds:
            run_state = state
            if delta is not None:
                threshold = jnp.full_like(state.hparams.safety_threshold, float(delta))
                run_state = program.place(
                    state.replace(hparams=state.hparams.replace(safety_threshold=threshold))
                )
            if subset is not None:  # the chosen rows of the placed state
                agent, hparams = jax.tree.map(
                    lambda x: x[subset], (run_state.agent, run_state.hparams)
                )
                run_state = run_state.replace(agent=agent, hparams=hparams)
            final = program_lib.final_evaluation(
                config, run_state, runs, policy, evaluator, cache, selects=selects
            )
            final.pop("status", None)
            settings.append(
                {
                    "safety_eval_samples": int(n),
                    "safety_threshold": None if delta is None else float(delta),
                    **final,
                }
            )
            if progress is not None:
                progress({**header, "settings": list(settings), "complete": False})
    return {**header, "settings": settings, "complete": True}


def write_run_video(args: EvaluateArgs) -> str:
    """Plays ``args.video_episodes`` episodes of run ``args.video_run`` and writes the
    video to ``args.video``; returns the path written (host, one process)."""
    from jaxsafe.policy import load_policy, play_episodes, without_auto_reset
    from jaxsafe.render.video import episode_frames, write_video

    _validate(args)
    policy = load_policy(
        args.run, run=args.video_run, step=args.step, best_actor=args.best_actors,
        policy=args.policy,
    )  # fmt: skip
    env = program_lib.make_env(without_auto_reset(policy.config))
    scene = env
    while not hasattr(scene, "mj_model") and hasattr(scene, "env"):
        scene = scene.env  # e.g. the pixel wrapper around a Fetch task
    if not hasattr(scene, "mj_model"):
        raise ValueError(
            f"env {policy.config.env.name!r} has no MuJoCo model (mj_model) to render; "
            "--video needs a Fetch task"
        )
    seed = policy.config.evaluation.eval_seed if args.eval_seed is None else args.eval_seed
    states = play_episodes(env, policy.act, jax.random.PRNGKey(seed), args.video_episodes)
    frames = [episode_frames(scene, states, env_index=i) for i in range(args.video_episodes)]
    return write_video(args.video, np.concatenate(frames), fps=1.0 / scene.dt)


def _summary(result: dict[str, Any]) -> str:
    lines = [f"{result['run']} at env step {result['env_steps']}:"]
    lines.append(f"{'n':>3} {'delta':>7}  {'group':<22} {'success':>8} {'return':>9} {'cost':>8}")
    for setting in result["settings"]:
        delta = setting["safety_threshold"]
        groups = setting.get("by_cost_mode") or {"all runs": {"mean": setting["mean"]}}
        for name, group in groups.items():
            mean = group["mean"]
            lines.append(
                f"{setting['safety_eval_samples']:>3} {'own' if delta is None else delta:>7}  "
                f"{name:<22} {mean['eval/success_rate']:>8.3f} "
                f"{mean['eval/episode_return']:>9.3f} {mean['eval/episode_cost']:>8.3f}"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit status."""
    args = tyro.cli(EvaluateArgs, args=argv)
    try:
        distributed.initialize(args.distributed)  # before JAX starts its backend
        if args.video is not None:
            path = write_run_video(args)
            print(
                f"wrote {path} ({args.video_episodes} episode(s) of run {args.video_run})",
                file=sys.stderr,
            )
            return 0
        out = args.out or os.path.join(args.run, "evaluation.json")

        def progress(partial: dict[str, Any]) -> None:  # process 0 writes the run's files
            if distributed.is_primary():
                write_json(out, partial)
                done = partial["settings"][-1]
                print(
                    f"setting {len(partial['settings'])} done (n {done['safety_eval_samples']}, "
                    f"delta {done['safety_threshold']}); wrote {out}",
                    file=sys.stderr,
                )

        result = evaluate_run(args, progress)
    except (ValueError, CheckpointMismatchError, FileNotFoundError) as error:
        print(distributed.error_message(error), file=sys.stderr)
        return distributed.exit_status(1)
    except Exception as error:  # several processes: this one stops now, naming the cause
        if not distributed.stop_on_error(error):
            raise
    if not distributed.is_primary():  # every process has the result; process 0 writes it
        return 0
    write_json(out, result)
    print(_summary(result), file=sys.stderr)
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
