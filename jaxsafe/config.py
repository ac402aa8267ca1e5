"""Run configuration: the static/traced split (STYLE 4.3, 6).

- :class:`TrainConfig` is **static**: shapes, loop lengths, intervals, network sizes,
  booleans that change the graph. It is frozen and hashable; ``make_train`` closes over
  it, so changing any field means a new compiled program.
- :class:`HyperparamsConfig` holds the host-side values of the **traced**
  hyper-parameters (``SACHyperparams``: learning rates, discounts, taus, cost weights).
  They enter the compiled program as an argument of ``init`` and live in
  ``TrainState.hparams``, so a sweep over them is a ``jax.vmap``, not a recompile.
- :class:`SweepConfig` lists values of those hyper-parameters, and optionally several
  cost modes; the run grid is the product of the listed cost modes and values times
  ``seeds`` (see :mod:`jaxsafe.sweep`). Several cost modes in one program use the
  agent's ``per_run`` cost mode (:attr:`TrainConfig.agent_cost_mode`), whose runs get
  their cost mode from traced hyper-parameters.

Every field's docstring is its ``--help`` text (tyro). Derived values are properties,
never written back.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any, Literal

CostMode = Literal["none", "reward", "safety_training", "safety_evaluation", "lagrangian"]
COST_MODES: tuple[str, ...] = (
    "none",
    "reward",
    "safety_training",
    "safety_evaluation",
    "lagrangian",
)
"""Cost handling of the agent (the contract of ``jaxsafe.algos.sac.COST_MODES``):
``none`` ignores cost; ``reward`` trains on r - c (SPEC C.3 CostWrapper); ``safety_training``
adds the cost critic to the actor loss; ``safety_evaluation`` trains the cost critic and
selects low-cost actions at evaluation; ``lagrangian`` learns a Lagrange multiplier."""


@dataclass(frozen=True)
class HyperparamsConfig:
    """Traced agent hyper-parameters (host values of ``SACHyperparams``).

    ``None`` leaves the agent's default (``jaxsafe.algos.sac.default_hyperparams``).
    The resolved values are written to ``config.json`` under ``hyperparams``.
    """

    actor_lr: float | None = None
    """Adam learning rate of the actor."""
    critic_lr: float | None = None
    """Adam learning rate of the reward critic (and the cost critic)."""
    alpha_lr: float | None = None
    """Adam learning rate of the entropy temperature (SPEC C.2: 1e-4)."""
    gamma: float | None = None
    """Discount factor (thesis state runs 0.99, pixel runs 0.85)."""
    critic_tau: float | None = None
    """Polyak rate of the Q heads (SPEC C.2: 0.01)."""
    encoder_tau: float | None = None
    """Polyak rate of the encoder/projection (SPEC C.2: 0.05)."""
    init_temperature: float | None = None
    """Initial entropy temperature alpha."""
    reward_weight: float | None = None
    """Weight of r in the shaped reward of cost mode ``reward`` (lambda_r)."""
    cost_weight: float | None = None
    """Weight of c in the shaped reward of cost mode ``reward`` (lambda_c)."""
    safety_threshold: float | None = None
    """delta of the safety-evaluation selector (SPEC C.3: 0.05)."""
    cost_limit: float | None = None
    """Cost limit of the Lagrangian mode."""
    lagrange_lr: float | None = None
    """Learning rate of the Lagrange multiplier."""
    init_lagrange: float | None = None
    """Initial Lagrange multiplier."""
    autoencoder_lr: float | None = None
    """Adam learning rate of the SAC-AE reconstruction step (pixel agents only; SPEC C.2:
    1e-5)."""

    def overrides(self) -> dict[str, float]:
        """The fields that are set, as ``default_hyperparams(**overrides)`` arguments."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


FAST_REACH_HPARAMS = HyperparamsConfig(
    actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, gamma=0.95, init_temperature=0.1
)
"""Hyper-parameters of the fast FetchReach default (jaxsafe's own, not the thesis')."""


@dataclass(frozen=True)
class SweepConfig:
    """Hyper-parameter grid: every listed value is trained, in ONE compiled program.

    Example: ``--sweep.critic-lr 1e-4 3e-4 --sweep.gamma 0.95 0.99`` with ``--seeds 3``
    trains 2 x 2 x 3 = 12 agents (seed-major: run index = seed_index * grid + grid_index).
    An empty list keeps the value of ``--hparams.*``. ``--sweep.cost`` is the grid's
    first (slowest) axis.
    """

    cost: tuple[CostMode, ...] = ()
    """Cost modes trained side by side in one program (state SAC only), e.g. ``reward
    safety_training safety_evaluation lagrangian``; replaces ``--cost`` (leave it at
    none). Each run's mode fixes the traced parameters that define it (``safety_training``:
    Lagrange multiplier fixed at 1; ``none``/``reward``/``safety_evaluation``: fixed at 0;
    ``lagrangian``: --hparams.init-lagrange/lagrange-lr), so those cannot be swept
    alongside. Empty: every run has ``--cost``."""
    actor_lr: tuple[float, ...] = ()
    critic_lr: tuple[float, ...] = ()
    alpha_lr: tuple[float, ...] = ()
    gamma: tuple[float, ...] = ()
    critic_tau: tuple[float, ...] = ()
    encoder_tau: tuple[float, ...] = ()
    init_temperature: tuple[float, ...] = ()
    reward_weight: tuple[float, ...] = ()
    cost_weight: tuple[float, ...] = ()
    safety_threshold: tuple[float, ...] = ()
    cost_limit: tuple[float, ...] = ()
    lagrange_lr: tuple[float, ...] = ()
    init_lagrange: tuple[float, ...] = ()
    autoencoder_lr: tuple[float, ...] = ()

    def axes(self) -> dict[str, tuple[float, ...]]:
        """The swept hyper-parameters and their values, in field order (not ``cost``)."""
        return {
            k: tuple(v) for k, v in dataclasses.asdict(self).items() if k != "cost" and len(v) > 0
        }


@dataclass(frozen=True)
class TrainConfig:
    """Everything static about a training run (frozen, hashable).

    The defaults are the fast FetchReach setting (preset ``reach_fast``, not a thesis
    setting): 16 envs, small "modern" networks (feature 64, hidden 128 128), 8 updates
    per iteration (0.5 per env step), lr 1e-3, gamma 0.95, initial alpha 0.1, 8k env
    steps; it reaches >= 0.9 eval success in a few minutes on a 2-core CPU.
    """

    env: str = "FetchReach"
    """Env name in ``jaxsafe.envs.ENVS`` (FetchReach, FetchPush, FetchPushBarrier), or
    ``module:factory`` for an env defined elsewhere (e.g. ``tests.probes:PointReach``)."""
    env_options: tuple[str, ...] = ()
    """Env options as ``key=value`` (value parsed as JSON, else kept as a string), e.g.
    ``episode_length=50 reward_type=sparse``."""
    algo: str = "sac"
    """Agent (``jaxsafe.loop.ALGOS``): sac (state SAC; pixel SAC with --pixels), drq and
    sac_ae (pixel agents, need --pixels)."""
    cost: CostMode = "none"
    """Cost mode: none, reward (r - c), safety_training, safety_evaluation, lagrangian.
    Several modes in one program: --sweep.cost instead."""

    network: str = "modern"
    """Network family of the agent (``SACConfig.network``; ``thesis`` = SPEC C.1)."""
    feature_dim: int = 64
    """Width of the projection layer (``encoder_feature_dim``; thesis state runs 1024)."""
    hidden_dims: tuple[int, ...] = (128, 128)
    """Hidden layer widths of actor and critics (thesis state runs 1024 512 256)."""
    entropy_in_cost_target: bool = True
    """Keep the -alpha log pi term in the cost-critic target (SPEC C.3)."""
    safety_eval_samples: int = 10
    """n: stochastic actions scored by the safety-evaluation selector (SPEC C.3)."""
    actor_update_freq: int = 1
    """Update the actor every n gradient steps."""
    target_update_freq: int = 1
    """Polyak-update the targets every n gradient steps."""
    layer_norm: bool = True
    """LayerNorm between each hidden Linear and its ReLU in the state agent's actor and
    critics, projection layer included (the thesis' networks, SPEC C.1, have them; so has
    FastSAC's critic). --no-layer-norm: plain MLPs (state SAC only)."""
    obs_norm: bool = False
    """Normalise the state agent's flat observation with a running mean and variance
    (jaxsafe.normalization), updated from every collected observation; the statistics
    live in the agent state, so checkpoints, evaluation and a teacher built from the run
    use them. State SAC only."""
    obs_norm_clip: float = 5.0
    """Bound of a normalised observation value, in standard deviations (--obs-norm)."""
    obs_norm_eps: float = 0.01
    """Smallest standard deviation the normaliser divides by (--obs-norm)."""
    num_atoms: int = 0
    """0: scalar reward critic. N >= 2: a categorical (C51) reward critic on N atoms
    spread evenly over [v_min, v_max] (FastTD3 uses 101); the cost critic stays scalar.
    State SAC only."""
    v_min: float = -50.0
    """Lowest atom of the categorical critic's support (--num-atoms > 0); target values
    outside [v_min, v_max] are clipped to it. Pick it to cover the discounted soft
    returns: on FetchReach (dense, gamma 0.95) -10..10 with 51 atoms learned as fast as
    the scalar critic, the default -50..50 with 101 atoms slower
    (benchmarks/results/recipe_reach_cpu). Static (not sweepable)."""
    v_max: float = 50.0
    """Highest atom of the categorical critic's support (--num-atoms > 0)."""

    teacher: str | None = None
    """Preference Reward (SPEC D): a finished state-SAC run of the same env.
    Its runs (seeds) are the ensemble teacher's members.
    Train one with e.g. ``--preset teacher_push``."""
    teacher_members: tuple[int, ...] = ()
    """Run indices of --teacher used as members (default: all its runs)."""
    teacher_checkpoint: Literal["latest", "best"] = "latest"
    """The teacher's weights: latest (its last checkpoint) or best.
    best: each member's actor of its best periodic evaluation
    (the teacher was trained with --save-best-actors)."""
    pr_alpha_schedule: Literal["constant", "steps_based", "reward_based"] = "constant"
    """Preference-reward alpha, set per env at each episode start.
    constant: --pr-alpha. steps_based: 1 - env steps / total_env_steps.
    reward_based: the thesis' adaptive alpha, clip(m / R_min, 0, 1),
    m the EMA of the episode returns (0 for an env's first 2 episodes)."""
    pr_alpha: float = 1.0
    """alpha of the constant schedule: r_pr = (1 - alpha) r_env - alpha r_teacher."""
    pr_reward_min: float = -20.0
    """R_min of the reward_based schedule (thesis -20; the original code's default -15)."""

    pixels: bool = False
    """Pixel observations (SPEC B): the env is wrapped with ``PixelObsWrapper`` (84 x 84,
    ``frame_stack`` frames, the pure-JAX renderer) unless its obs already has ``pixels``;
    --algo sac / drq / sac_ae then train the pixel agents (``jaxsafe.algos.pixel_sac``)
    and the replay stores every frame once (``jaxsafe.pixel_replay``)."""
    frame_stack: int = 3
    """Frames per pixel observation (SPEC B: 3)."""
    pixel_robot: bool = True
    """Feed ``obs['robot']`` (10 floats) to the pixel agents through the RobotEncoder (the
    thesis' ``--robot_shape 10``; every Push/Barrier pixel run)."""
    robot_hidden_dims: tuple[int, ...] = (64, 128)
    """RobotEncoder widths (thesis Push/Barrier 64 128, Reach 32 64)."""
    cnn_dtype: Literal["float32", "bfloat16"] = "float32"
    """Compute dtype of the pixel agents' CNN: float32 (the original) or bfloat16 (mixed
    precision, float32 parameters; faster on GPUs, see benchmarks/pixel_throughput.py)."""
    cnn_conv: Literal["auto", "xla", "slices"] = "auto"
    """How the pixel agents' CNN convolves: xla (lax.conv_general_dilated), slices
    (shifted slices and a matmul; XLA's CPU backend runs convolution gradients inside
    the training loop many times slower, jax-ml/jax#12868) or auto (slices on the CPU,
    xla elsewhere). The parameters are the same, and so are the checkpoints."""
    image_pad: int = 4
    """DrQ replicate padding of the random crop (SPEC C.5: 4)."""
    drq_target_augmentations: int = 2
    """DrQ K: augmented next observations averaged in the target (SPEC C.2: 2)."""
    drq_q_augmentations: int = 2
    """DrQ M: augmented observations in the critic loss (SPEC C.2: 2)."""
    reproduce_drq_robot_bug: bool = False
    """SPEC H.5: compute DrQ's second target at an augmented copy of the *current* obs, as
    the original does with a robot vector (off: use next_obs, the correct DrQ)."""
    ae_latent_penalty: float = 0.0
    """SAC-AE latent L2 weight (the thesis code has none; the SAC-AE paper 1e-6)."""
    min_episode_length: int | None = None
    """Shortest episode the env produces, sizing the pixel replay's frame rings; None: the
    env's time limit (Fetch envs never terminate early). 1 is always safe."""

    num_envs: int = 16
    """Parallel training envs per agent (E). The thesis used 1."""
    total_env_steps: int = 8_000
    """Env steps per agent (summed over envs); rounded up to whole chunks."""
    batch_size: int = 256
    """Gradient-update batch size."""
    replay_capacity: int = 100_000
    """Replay buffer capacity in transitions, per agent."""
    updates_per_iteration: int = 8
    """Gradient updates after every ``update_every`` iterations (one iteration steps all
    envs once). Updates per env step = updates_per_iteration / (update_every * num_envs)."""
    update_every: int = 1
    """Iterations between update rounds (gives fractional update ratios)."""
    init_steps: int = 1_000
    """Env steps (per agent) with uniform random actions before the actor acts; no
    update runs before this many env steps and before ``batch_size`` transitions."""
    init_burst: bool = False
    """Run ``init_steps`` gradient updates at once when ``init_steps`` is reached
    (SPEC C.2, the original loop) instead of the regular round."""

    chunk_length: int | None = None
    """Iterations per compiled chunk (the host logs/evaluates/checkpoints between
    chunks). None: ``log_interval / num_envs`` rounded up to whole update rounds."""
    log_interval: int = 1_000
    """Env steps between metrics.jsonl/TensorBoard records (granularity: one chunk)."""
    eval_interval: int = 4_000
    """Env steps between evaluations during training; 0 disables them."""
    eval_episodes: int = 100
    """Episodes per evaluation during training."""
    final_eval_episodes: int = 1_000
    """Episodes of the final evaluation (SPEC F: 1000)."""
    num_eval_envs: int = 100
    """Parallel eval envs; an evaluation runs ceil(episodes / num_eval_envs) batches."""
    target_success: float | None = None
    """Stop training at the first periodic evaluation whose success rate (mean over the
    runs) is >= this, then run the final evaluation; final.json records the env steps and
    seconds it took. None: train for ``total_env_steps``. Needs ``eval_interval > 0``."""
    max_train_seconds: float | None = None
    """Stop training once this much wall-clock has passed (checked between chunks; compile
    included), then run the final evaluation. None: no limit."""
    checkpoint_interval: int = 0
    """Env steps between checkpoints; 0: only at the end and on Ctrl-C."""
    checkpoint_replay: bool = True
    """Include the replay buffer in checkpoints (exact resume). Turn off for large
    (pixel) buffers; a resumed run then refills an empty buffer before updating."""
    keep_checkpoints: int = 2
    """How many checkpoints to keep."""
    save_best_actors: bool = False
    """Keep each run's actor of its best periodic evaluation.
    Written to out/best_actors/; the score is the return, minus the cost
    for cost mode reward. It is the original's best_model, which the
    thesis' teachers are (--teacher-checkpoint best)."""

    seed: int = 0
    """Base seed; agent i of ``--seeds N`` uses seed + i."""
    seeds: int = 1
    """Independent agents trained in one program (vmapped)."""
    seed_list: tuple[int, ...] = ()
    """Explicit seeds (overrides --seed/--seeds), e.g. the thesis' 211755 368011 771143."""
    eval_seed: int = 865110
    """Seed of the final evaluation's env resets (SPEC F, Reach: 865110)."""

    hparams: HyperparamsConfig = field(default_factory=lambda: FAST_REACH_HPARAMS)
    """Traced hyper-parameters (default: the fast FetchReach values; unset fields take
    the agent's defaults, i.e. the thesis state values)."""
    sweep: SweepConfig = field(default_factory=SweepConfig)
    """Hyper-parameter grid (vmapped)."""

    def __post_init__(self):
        validate(self)

    # Derived values (never written back).
    @property
    def iterations_per_chunk(self) -> int:
        """Iterations per ``train_chunk`` call, a multiple of ``update_every``."""
        if self.chunk_length is not None:
            return self.chunk_length
        iterations = math.ceil(self.log_interval / self.num_envs)
        return math.ceil(iterations / self.update_every) * self.update_every

    @property
    def agent_cost_mode(self) -> str:
        """The agent's static cost mode: ``cost``, or ``per_run`` when ``sweep.cost`` lists
        modes (``jaxsafe.algos.sac.PER_RUN``: each run's mode is traced)."""
        return "per_run" if self.sweep.cost else self.cost

    @property
    def run_seeds(self) -> tuple[int, ...]:
        """The seeds of the agents: ``seed_list`` or ``seed, seed + 1, ...``."""
        if self.seed_list:
            return tuple(self.seed_list)
        return tuple(self.seed + i for i in range(self.seeds))

    @property
    def env_steps_per_chunk(self) -> int:
        return self.iterations_per_chunk * self.num_envs

    @property
    def num_chunks(self) -> int:
        """Chunks to reach ``total_env_steps`` (rounded up)."""
        return max(1, math.ceil(self.total_env_steps / self.env_steps_per_chunk))

    @property
    def env_option_dict(self) -> dict[str, Any]:
        return parse_env_options(self.env_options)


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


def validate(config: TrainConfig) -> None:
    """Eager checks with precise messages (STYLE 4.2). Raises ValueError."""
    if config.cost not in COST_MODES:
        raise ValueError(f"unknown cost mode {config.cost!r}; choose one of {list(COST_MODES)}")
    if config.sweep.cost:
        unknown = [mode for mode in config.sweep.cost if mode not in COST_MODES]
        if unknown:
            raise ValueError(
                f"unknown cost mode(s) {unknown} in sweep.cost; choose from {list(COST_MODES)}"
            )
        if len(set(config.sweep.cost)) != len(config.sweep.cost):
            raise ValueError(f"sweep.cost lists a cost mode twice: {list(config.sweep.cost)}")
        if config.cost != "none":
            raise ValueError(
                f"cost={config.cost!r} and sweep.cost={list(config.sweep.cost)} both set the "
                "cost mode; give the modes with --sweep.cost only (leave --cost at none)"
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
    for name in ["updates_per_iteration", "init_steps", "eval_interval", "checkpoint_interval"]:
        if getattr(config, name) < 0:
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
    if not 0.0 <= config.pr_alpha <= 1.0:
        raise ValueError(f"pr_alpha must be in [0, 1], got {config.pr_alpha}")
    if config.pr_reward_min >= 0.0:
        raise ValueError(f"pr_reward_min must be < 0 (R_max is 0), got {config.pr_reward_min}")
    if config.save_best_actors and config.eval_interval <= 0:
        raise ValueError("save_best_actors needs periodic evaluations; set eval_interval > 0")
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
    _validate_recipe(config)
    parse_env_options(config.env_options)


def _validate_recipe(config: TrainConfig) -> None:
    """Checks of --layer-norm, --obs-norm and --num-atoms/--v-min/--v-max."""
    from jaxsafe.algos.distributional import check_support
    from jaxsafe.normalization import check_options

    for name in ("layer_norm", "obs_norm"):
        if not isinstance(getattr(config, name), bool):
            raise ValueError(f"{name} must be true or false, got {getattr(config, name)!r}")
    check_options(config.obs_norm_clip, config.obs_norm_eps)
    check_support(config.num_atoms, config.v_min, config.v_max)
    if config.pixels:
        changed = [
            flag
            for flag, on in (
                ("--no-layer-norm", not config.layer_norm),
                ("--obs-norm", config.obs_norm),
                (f"--num-atoms {config.num_atoms}", config.num_atoms != 0),
            )
            if on
        ]
        if changed:
            raise ValueError(
                f"{', '.join(changed)}: supported by the state agent only (--algo sac "
                "without --pixels); the pixel agents keep LayerNorm, raw pixels and a "
                "scalar critic (--layer-norm, no --obs-norm, --num-atoms 0)"
            )


def to_dict(config: TrainConfig) -> dict[str, Any]:
    """JSON-ready dict of a config (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def from_dict(data: dict[str, Any]) -> TrainConfig:
    """Inverse of :func:`to_dict`; unknown keys raise ValueError naming them."""
    data = dict(data)
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown TrainConfig field(s) {unknown}")
    hparams = HyperparamsConfig(**data.pop("hparams", {}))
    sweep = SweepConfig(**{k: tuple(v) for k, v in data.pop("sweep", {}).items()})
    for key in ("env_options", "hidden_dims", "seed_list", "robot_hidden_dims", "teacher_members"):
        if key in data:
            data[key] = tuple(data[key])
    return TrainConfig(**data, hparams=hparams, sweep=sweep)
