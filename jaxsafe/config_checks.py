"""The checks of a run config (:func:`validate_flat`) and the parsing it needs.

:class:`jaxsafe.config.TrainConfig` runs :func:`validate_flat` on its flat fields
(``TrainConfig.to_flat()``) whenever one is made, so a bad value fails at once with a
message that names it and what is allowed. Also here: :func:`parse_env_options` (the
``--env-options`` syntax) and :func:`check_goal_replay_options` (shared with
:mod:`jaxsafe.her`).
"""

from __future__ import annotations

import json
from types import SimpleNamespace
from typing import Any, Literal, get_args

from jaxsafe.algos.distributional import check_support
from jaxsafe.algos.hyperparams import RUN_COST_MODES as COST_MODES
from jaxsafe.algos.sac_types import check_target_entropy
from jaxsafe.envs.physics import PHYSICS_IMPLS
from jaxsafe.normalization import check_options

InitPolicy = Literal["random", "scripted"]
INIT_POLICIES: tuple[str, ...] = get_args(InitPolicy)
"""Actions of the warm-up steps (``--init-policy``)."""

HerStrategy = Literal["none", "future", "final", "episode"]
HER_STRATEGIES: tuple[str, ...] = get_args(HerStrategy)
ExploreGoals = Literal["none", "frontier"]
EXPLORE_GOALS: tuple[str, ...] = get_args(ExploreGoals)
"""Behaviour goals of the training episodes (:mod:`jaxsafe.goal_explore`): ``none``, the
task's; ``frontier``, a share of them sparse achieved goals from the replay."""
"""Hindsight replay strategies (``jaxsafe.her``): none (off); future, final, episode (where
the relabelled goal comes from in the sample's episode)."""


BestActorScore = Literal["thesis", "return_minus_cost"]
BEST_ACTOR_SCORES: tuple[str, ...] = get_args(BestActorScore)
"""What picks a run's best actor (``--best-actor-score``): thesis, the return, minus the
cost for cost mode ``reward`` (the original's best_model); return_minus_cost, the return
minus the cost for every run (a teacher chosen for its safety too)."""

RunMap = Literal["vmap", "sequential", "single"]
RUN_MAPS: tuple[str, ...] = get_args(RunMap)
"""How a program maps its runs (:func:`jaxsafe.sweep.make_sweep`): vmap (one batched
program), sequential (each run's own program in turn, in one loop) or single (one run per
device: the single-agent program itself, its run axis squeezed out and put back)."""

EvalPrecompile = Literal["auto", "on", "off"]
EVAL_PRECOMPILES: tuple[str, ...] = get_args(EvalPrecompile)
"""``--eval-precompile``: compile the evaluations in a background thread beside the
training chunk's compile (:mod:`jaxsafe.precompile`); auto, on except on the CPU backend."""

RunMapChoice = Literal["auto", "vmap", "sequential", "single"]
RUN_MAP_CHOICES: tuple[str, ...] = get_args(RunMapChoice)
"""``--run-map``: one of :data:`RUN_MAPS`, or auto (:func:`resolve_run_map`)."""


def resolve_run_map(run_map: str, pixels: bool, runs_per_device: int) -> str:
    """The run map a program uses: ``auto`` is single for one run per device, sequential
    for a pixel program of several runs per device and vmap otherwise.

    Measured (benchmarks/results/pixel_update_run_map_h200.json, one H200): the DrQ update
    of 3 agents runs at 59.5 updates/s per agent in turn against 42.1 vmapped, whose
    convolutions become grouped ones; state agents have no convolutions and are faster
    vmapped (benchmarks/results/train_throughput_cpu_run_map.json). One run needs neither
    a loop (sequential would count its replay twice in the memory check) nor the batching:
    vmapping a one-run program makes JAX batch every scan and loop of the env and the
    update, which took 1.66x the tracing and lowering time of the single program (median)
    (benchmarks/results/trace_time_cpu_run_map/)."""
    if run_map not in RUN_MAP_CHOICES:
        raise ValueError(f"unknown run_map {run_map!r}; choose one of {list(RUN_MAP_CHOICES)}")
    if run_map == "single" and runs_per_device != 1:
        raise ValueError(
            f"run_map 'single' maps one run per device, but this program has "
            f"{runs_per_device} runs per device; choose auto, vmap or sequential"
        )
    if run_map != "auto":
        return run_map
    if runs_per_device == 1:
        return "single"
    return "sequential" if pixels else "vmap"


def check_eval_precompile(choice: str) -> None:
    """Raises ValueError for a ``--eval-precompile`` that is not one of
    :data:`EVAL_PRECOMPILES`."""
    if choice not in EVAL_PRECOMPILES:
        raise ValueError(
            f"unknown eval_precompile {choice!r}; choose one of {list(EVAL_PRECOMPILES)}"
        )


def check_goal_replay_options(her: str, her_ratio: float, n_step: int) -> None:
    """Raises ValueError for a bad hindsight strategy, relabel ratio or n-step length."""
    if her not in HER_STRATEGIES:
        raise ValueError(f"unknown her strategy {her!r}; choose one of {list(HER_STRATEGIES)}")
    if isinstance(her_ratio, bool) or not isinstance(her_ratio, int | float):
        raise ValueError(f"her_ratio must be a number in [0, 1], got {her_ratio!r}")
    if not 0.0 <= her_ratio <= 1.0:
        raise ValueError(f"her_ratio must be in [0, 1], got {her_ratio}")
    if isinstance(n_step, bool) or not isinstance(n_step, int) or n_step < 1:
        raise ValueError(f"n_step must be an int >= 1 (1: one-step targets), got {n_step!r}")


def check_explore_options(explore_goals: str, ratio: float, bandwidth: float) -> None:
    """Raises ValueError for an unknown --explore-goals or a ratio / bandwidth out of range."""
    if explore_goals not in EXPLORE_GOALS:
        raise ValueError(
            f"unknown explore_goals {explore_goals!r}; choose one of {list(EXPLORE_GOALS)}"
        )
    if not 0.0 <= ratio <= 1.0:  # also NaN
        raise ValueError(f"explore_goal_ratio must be in [0, 1], got {ratio}")
    if not bandwidth > 0.0:
        raise ValueError(f"explore_bandwidth must be > 0, got {bandwidth}")


def parse_env_options(options: tuple[str, ...]) -> dict[str, Any]:
    """``("a=1", "b=dense")`` -> ``{"a": 1, "b": "dense"}`` (values parsed as JSON)."""
    parsed = {}
    for item in options:
        if "=" not in item:
            raise ValueError(f"env option {item!r} is not of the form key=value")
        key, value = item.split("=", 1)
        try:
            parsed[key] = json.loads(value)
        except json.JSONDecodeError:
            parsed[key] = value
    return parsed


def merge_env_options(base: tuple[str, ...], given: tuple[str, ...]) -> tuple[str, ...]:
    """``base`` (a preset's or run's env options) with ``given`` (the command line's) laid
    over it: a key in ``given`` replaces ``base``'s entry in place, new keys follow.

    ``merge_env_options(("reward_type=sparse",), ("solver_loop=fixed",))`` is
    ``("reward_type=sparse", "solver_loop=fixed")``.
    """
    parse_env_options(base + given)  # every entry key=value

    def key(item: str) -> str:
        return item.split("=", 1)[0]

    latest = {key(item): item for item in given}  # a key given twice: the later entry
    merged = [latest.get(key(item), item) for item in base]
    known = {key(item) for item in base}
    return (*merged, *(item for name, item in latest.items() if name not in known))


def imitation_weights(hparam: float | None, sweep: tuple[float, ...] | list[float]) -> list[float]:
    """The non-zero teacher-imitation weights of a program's runs: the ``--sweep`` values
    where there are some, else the ``--hparams`` value (unset = 0). The one rule behind
    ``TrainConfig.imitates_teacher`` and the ``--teacher`` check."""
    values = list(sweep) or [hparam or 0.0]
    return [float(v) for v in values if v]


def validate_flat(fields: dict[str, Any]) -> None:
    """Eager checks of a run config with precise messages (STYLE 2). Raises ValueError.

    Args:
        fields: ``TrainConfig.to_flat()``: every field by its flat name (the CLI flag).
    """
    config = SimpleNamespace(**fields)
    config.episode_replay = config.her != "none" or config.n_step > 1
    if config.run_map not in RUN_MAP_CHOICES:
        raise ValueError(
            f"unknown run_map {config.run_map!r}; choose one of {list(RUN_MAP_CHOICES)}"
        )
    if config.cost not in COST_MODES:
        raise ValueError(f"unknown cost mode {config.cost!r}; choose one of {list(COST_MODES)}")
    if config.sweep.cost:
        unknown = [mode for mode in config.sweep.cost if mode not in COST_MODES]
        if unknown:
            raise ValueError(
                f"unknown cost mode(s) {unknown} in sweep.cost; choose from {list(COST_MODES)}"
            )
        if len(set(config.sweep.cost)) != len(config.sweep.cost) and not config.sweep.zip:
            raise ValueError(
                f"sweep.cost lists a cost mode twice: {list(config.sweep.cost)} (with "
                "--sweep.zip a mode may repeat, paired with other values)"
            )
        if config.cost != "none":
            raise ValueError(
                f"cost={config.cost!r} and sweep.cost={list(config.sweep.cost)} both set the "
                "cost mode; give the modes with --sweep.cost only (leave --cost at none)"
            )
    _validate_zip(config.sweep)
    if config.init_agent_runs and config.init_agent is None:
        raise ValueError(
            f"init_agent_runs {list(config.init_agent_runs)} needs --init-agent (the run "
            "whose agents start this program's)"
        )
    if any(isinstance(i, bool) or not isinstance(i, int) or i < 0 for i in config.init_agent_runs):
        raise ValueError(
            f"init_agent_runs {list(config.init_agent_runs)}: run indices must be ints >= 0"
        )
    positive = [
        "num_envs",
        "total_env_steps",
        "batch_size",
        "replay_capacity",
        "update_every",
        "seeds",
        "num_eval_envs",
        "final_eval_episodes",
        "eval_episodes",
        "log_interval",
        "keep_checkpoints",
        "actor_update_freq",
        "target_update_freq",
        "safety_eval_samples",
        "feature_dim",
    ]
    for name in positive:
        if getattr(config, name) <= 0:
            raise ValueError(f"{name} must be > 0, got {getattr(config, name)}")
    for name in [
        "updates_per_iteration",
        "init_steps",
        "eval_interval",
        "checkpoint_interval",
        "checkpoint_minutes",
    ]:
        if not getattr(config, name) >= 0:  # also NaN
            raise ValueError(f"{name} must be >= 0, got {getattr(config, name)}")
    if config.target_success is not None:
        if not 0.0 <= config.target_success <= 1.0:
            raise ValueError(f"target_success must be in [0, 1], got {config.target_success}")
        if config.eval_interval <= 0:
            raise ValueError(
                f"target_success={config.target_success} needs periodic evaluations; "
                f"eval_interval is {config.eval_interval} (set it > 0)"
            )
    if config.max_train_seconds is not None and config.max_train_seconds <= 0:
        raise ValueError(f"max_train_seconds must be > 0, got {config.max_train_seconds}")
    if config.chunk_length is not None:
        if config.chunk_length <= 0 or config.chunk_length % config.update_every:
            raise ValueError(
                f"chunk_length ({config.chunk_length}) must be a positive multiple of "
                f"update_every ({config.update_every})"
            )
    if config.batch_size > config.replay_capacity:
        raise ValueError(
            f"batch_size ({config.batch_size}) exceeds replay_capacity ({config.replay_capacity})"
        )
    if not config.hidden_dims or any(h <= 0 for h in config.hidden_dims):
        raise ValueError(f"hidden_dims must be positive widths, got {config.hidden_dims}")
    for name in ["frame_stack", "drq_target_augmentations", "drq_q_augmentations"]:
        if getattr(config, name) <= 0:
            raise ValueError(f"{name} must be > 0, got {getattr(config, name)}")
    if config.image_pad < 0 or config.ae_latent_penalty < 0:
        raise ValueError(
            f"image_pad ({config.image_pad}) and ae_latent_penalty ({config.ae_latent_penalty}) "
            "must be >= 0"
        )
    if config.cnn_conv not in ("auto", "xla", "slices"):
        raise ValueError(
            f"unknown cnn_conv {config.cnn_conv!r}; expected 'auto', 'xla' or 'slices'"
        )
    if config.cnn_dtype not in ("float32", "bfloat16"):
        raise ValueError(
            f"unknown cnn_dtype {config.cnn_dtype!r}; expected 'float32' or 'bfloat16'"
        )
    _validate_pr_alpha(config)
    _validate_ranges(config)
    if config.pr_reward_min >= 0.0:
        raise ValueError(f"pr_reward_min must be < 0 (R_max is 0), got {config.pr_reward_min}")
    if config.save_best_actors and config.eval_interval <= 0:
        raise ValueError("save_best_actors needs periodic evaluations; set eval_interval > 0")
    check_eval_precompile(config.eval_precompile)
    if config.best_actor_score not in BEST_ACTOR_SCORES:
        raise ValueError(
            f"unknown best_actor_score {config.best_actor_score!r}; "
            f"choose one of {list(BEST_ACTOR_SCORES)}"
        )
    if config.teacher_members and config.teacher is None:
        raise ValueError(
            f"teacher_members={list(config.teacher_members)} needs --teacher (a run directory)"
        )
    if config.min_episode_length is not None and config.min_episode_length <= 0:
        raise ValueError(f"min_episode_length must be > 0, got {config.min_episode_length}")
    if config.pixel_robot and (not config.robot_hidden_dims or min(config.robot_hidden_dims) <= 0):
        raise ValueError(
            f"robot_hidden_dims must be positive widths, got {config.robot_hidden_dims}"
        )
    if not config.pixels and (
        config.hparams.autoencoder_lr is not None or config.sweep.autoencoder_lr
    ):
        raise ValueError("autoencoder_lr applies to the pixel agents only (pass --pixels)")
    _validate_init_policy(config)
    check_goal_replay_options(config.her, config.her_ratio, config.n_step)
    if config.her != "none" and config.teacher is not None:
        raise ValueError(
            f"her={config.her!r} with --teacher: the teacher reward is computed for the "
            "episode's own goal and is not recomputed for a relabelled one; use --her none "
            "with a teacher, or train without --teacher"
        )
    weights = imitation_weights(config.hparams.imitation_weight, config.sweep.imitation_weight)
    if weights and config.teacher is None:
        raise ValueError(
            f"imitation_weight {' '.join(f'{w:g}' for w in weights)} needs --teacher RUN (the "
            "term imitates the teacher's actions); leave it at 0 without a teacher"
        )
    if config.pixels and config.episode_replay:
        raise ValueError(
            f"her={config.her!r} / n_step={config.n_step} apply to the state agents only "
            "(a pixel agent's goal is drawn in its image); use --her none --n-step 1 with "
            "--pixels"
        )
    check_explore_options(config.explore_goals, config.explore_goal_ratio, config.explore_bandwidth)
    if config.explore_goals != "none" and config.her == "none":
        raise ValueError(
            f"explore_goals={config.explore_goals!r} needs hindsight replay (--her future, "
            "final or episode): without relabelling the behaviour goals teach nothing about "
            "the task's goals"
        )
    _validate_recipe(config)
    _validate_physics_impl(config)


def _validate_physics_impl(config: SimpleNamespace) -> None:
    if config.physics_impl not in PHYSICS_IMPLS:
        raise ValueError(
            f"physics_impl={config.physics_impl!r} is not allowed; choose one of "
            f"{list(PHYSICS_IMPLS)}"
        )
    if "physics_impl" in parse_env_options(config.env_options):
        raise ValueError(
            "physics_impl is given in --env-options; set it with --physics-impl "
            f"{'|'.join(PHYSICS_IMPLS)} instead"
        )


def _validate_pr_alpha(config: SimpleNamespace) -> None:
    """What ``--sweep.pr-alpha`` needs (its range is in ``_HPARAM_RANGES``)."""
    if config.sweep.pr_alpha and config.teacher is None:
        raise ValueError(
            f"--sweep.pr-alpha {' '.join(f'{v:g}' for v in config.sweep.pr_alpha)} needs "
            "--teacher RUN: without a teacher every alpha trains the same agent"
        )
    if config.sweep.pr_alpha and config.pr_alpha_schedule != "constant":
        raise ValueError(
            f"--sweep.pr-alpha needs --pr-alpha-schedule constant, not "
            f"{config.pr_alpha_schedule!r}: the other schedules ignore the constant alpha"
        )


_HPARAM_RANGES = {
    "lagrange_lr": ("must be >= 0", lambda v: v >= 0.0),
    "lagrange_kp": ("must be >= 0", lambda v: v >= 0.0),
    "lagrange_kd": ("must be >= 0", lambda v: v >= 0.0),
    "lagrange_ema": ("must be in [0, 1)", lambda v: 0.0 <= v < 1.0),
    "lagrange_start": ("must be >= 0 (gradient updates)", lambda v: v >= 0.0),
    "cost_scale": ("must be >= 0 (a factor on the cost's weight)", lambda v: v >= 0.0),
    "cost_scale_start": ("must be >= 0 (gradient updates)", lambda v: v >= 0.0),
    "cost_scale_initial": ("must be >= 0 (a factor on the cost's weight)", lambda v: v >= 0.0),
    "cost_scale_ramp": ("must be >= 0 (gradient updates)", lambda v: v >= 0.0),
    "cost_entropy": ("must be in [0, 1] (the entropy term's weight)", lambda v: 0.0 <= v <= 1.0),
    "pr_alpha": ("must be in [0, 1] (the Preference-Reward alpha)", lambda v: 0.0 <= v <= 1.0),
    "imitation_weight": ("must be >= 0 (the teacher-imitation term's weight)", lambda v: v >= 0.0),
}


def _validate_ranges(config: SimpleNamespace) -> None:
    """The ranges of ``_HPARAM_RANGES`` (the multiplier's gains, averaging decay and start,
    the cost's scale and its start, the cost target's entropy weight, the Preference-Reward
    alpha), in ``--hparams`` and ``--sweep`` (NaN fails every range)."""
    for name, (allowed, ok) in _HPARAM_RANGES.items():
        single = getattr(config.hparams, name)
        flag = name.replace("_", "-")
        for prefix, values in (
            ("--hparams", () if single is None else (single,)),
            ("--sweep", getattr(config.sweep, name)),
        ):
            bad = [v for v in values if not ok(v)]
            if bad:
                raise ValueError(
                    f"{prefix}.{flag} {' '.join(f'{v:g}' for v in bad)}: {name} {allowed}"
                )


def _validate_zip(sweep) -> None:
    """``--sweep.zip``: every list given (cost modes included) has one length, and no
    setting appears twice."""
    if not sweep.zip:
        return
    lists = {f"--sweep.{k.replace('_', '-')}": v for k, v in sweep.axes().items()}
    if sweep.cost:
        lists = {"--sweep.cost": sweep.cost, **lists}
    if not lists:
        raise ValueError("--sweep.zip pairs the --sweep.* lists, but none is given")
    lengths = {name: len(values) for name, values in lists.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(
            f"--sweep.zip pairs the lists entry by entry, so they need one length; got "
            f"{', '.join(f'{name} {n}' for name, n in lengths.items())}"
        )
    settings = list(zip(*lists.values(), strict=True))
    repeated = sorted({s for s in settings if settings.count(s) > 1})
    if repeated:
        raise ValueError(
            f"--sweep.zip lists the setting {dict(zip(lists, repeated[0], strict=True))} "
            "twice; each setting trains once per seed (--seeds for repeats)"
        )


def _validate_init_policy(config) -> None:
    if config.init_policy not in INIT_POLICIES:
        raise ValueError(
            f"unknown init_policy {config.init_policy!r}; choose one of {list(INIT_POLICIES)}"
        )
    if not config.init_noise >= 0:  # also NaN
        raise ValueError(f"init_noise must be >= 0, got {config.init_noise}")
    if config.init_policy == "scripted" and config.pixels:
        raise ValueError(
            "init_policy='scripted' acts on the state observation; it is for state agents "
            "(without --pixels) only"
        )


def _validate_recipe(config) -> None:
    """Checks of --layer-norm, --obs-norm, --flat-optimizer and --num-atoms/--v-min/--v-max."""
    for name in ("layer_norm", "obs_norm", "flat_optimizer"):
        if not isinstance(getattr(config, name), bool):
            raise ValueError(f"{name} must be true or false, got {getattr(config, name)!r}")
    check_options(config.obs_norm_clip, config.obs_norm_eps)
    check_support(config.num_atoms, config.v_min, config.v_max)
    check_target_entropy(config.target_entropy)
    if config.pixels:
        changed = [
            flag
            for flag, on in (
                ("--no-layer-norm", not config.layer_norm),
                ("--obs-norm", config.obs_norm),
                (f"--num-atoms {config.num_atoms}", config.num_atoms != 0),
                (f"--target-entropy {config.target_entropy}", config.target_entropy is not None),
            )
            if on
        ]
        if changed:
            raise ValueError(
                f"{', '.join(changed)}: supported by the state agent only (--algo sac "
                "without --pixels); the pixel agents keep LayerNorm, raw pixels and a "
                "scalar critic (--layer-norm, no --obs-norm, --num-atoms 0)"
            )
