"""The groups of :class:`jaxsafe.config.TrainConfig`: one frozen dataclass per concern.

Each field's flat name is its CLI flag without the dashes (see :mod:`jaxsafe.config`); its
docstring is its ``--help`` text. :mod:`jaxsafe.config` re-exports every group.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import tyro

from jaxsafe.algos.hyperparams import CostMode
from jaxsafe.config_checks import (
    BestActorScore,
    EvalPrecompile,
    ExploreGoals,
    HerStrategy,
    InitPolicy,
    parse_env_options,
)
from jaxsafe.envs.physics import PhysicsImpl


@dataclass(frozen=True)
class EnvConfig:
    """The task: which env, its options and how many run in parallel per agent."""

    name: Annotated[str, tyro.conf.arg(name="env")] = field(
        default="FetchReach", metadata={"flag": "env"}
    )
    """Env name in ``jaxsafe.envs.ENVS`` (FetchReach, FetchPush, FetchPushBarrier), or
    ``module:factory`` for an env defined elsewhere (e.g. ``tests.probes:PointReach``)."""

    env_options: tuple[str, ...] = ()
    """Env options as ``key=value`` (value parsed as JSON, else kept as a string), e.g.
    ``episode_length=50 reward_type=sparse``. On the command line they are laid over a
    preset's (or a resumed run's) options: a key given replaces that key's entry, the
    others stay."""

    num_envs: int = 16
    """Parallel training envs per agent (E). The thesis used 1."""

    min_episode_length: int | None = None
    """Shortest episode the env produces, sizing the pixel replay's frame rings; None: the
    env's time limit (Fetch envs never terminate early). 1 is always safe."""

    physics_impl: PhysicsImpl = "jax"
    """Physics implementation (``jaxsafe.envs.physics``): jax (MJX's JAX pipeline) or warp
    (MuJoCo Warp; needs ``pip install -e ".[warp]"``)."""

    @property
    def option_dict(self) -> dict[str, Any]:
        """``env_options`` (and a non-default ``physics_impl``) as the env factory's kwargs."""
        options = parse_env_options(self.env_options)
        if self.physics_impl != "jax":
            options["physics_impl"] = self.physics_impl
        return options


@dataclass(frozen=True)
class AgentConfig:
    """The agent: algorithm, cost mode, networks and update frequencies."""

    algo: str = "sac"
    """Agent (``jaxsafe.algos.registry.ALGOS``): sac (state SAC; pixel SAC with --pixels), drq and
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

    flat_optimizer: bool = False
    """Run each Adam on one flat vector of its parameters (optax.flatten) instead of leaf
    by leaf: the same arithmetic in fewer, larger operations (for the launch-bound update
    on a GPU). Changes the optimiser state's layout, so a checkpoint of one setting does
    not restore into the other; exported and warm-started agents do not carry it."""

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
    """Lowest atom of the C51 support (--num-atoms > 0); targets outside are clipped: cover
    the discounted soft returns (benchmarks/results/recipe_reach_cpu). Static."""

    v_max: float = 50.0
    """Highest atom of the categorical critic's support (--num-atoms > 0)."""

    target_entropy: float | None = None
    """Entropy target of the temperature (alpha) loss. None: -|A| = -4 (SPEC C.2). A
    higher target (e.g. -2 or 0) keeps alpha, and so exploration, from collapsing. State
    SAC only."""



@dataclass(frozen=True)
class PixelConfig:
    """Pixel observations and the pixel agents' own settings (SPEC B, C.2)."""

    enabled: Annotated[bool, tyro.conf.arg(name="pixels")] = field(
        default=False, metadata={"flag": "pixels"}
    )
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

    def __bool__(self):
        raise TypeError("a PixelConfig is always truthy; test config.pixels.enabled")


@dataclass(frozen=True)
class TeacherConfig:
    """The ensemble teacher and the Preference Reward (SPEC D, E)."""

    run: Annotated[str | None, tyro.conf.arg(name="teacher")] = field(
        default=None, metadata={"flag": "teacher"}
    )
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
    constant: --hparams.pr-alpha (traced: --sweep.pr-alpha trains several). steps_based: 1 - env steps / total_env_steps.
    reward_based: the thesis' adaptive alpha, clip(m / R_min, 0, 1),
    m the EMA of the episode returns (0 for an env's first 2 episodes)."""

    pr_reward_min: float = -20.0
    """R_min of the reward_based schedule (thesis -20; the original code's default -15)."""

    def __bool__(self):
        raise TypeError("a TeacherConfig is always truthy; test config.teacher.enabled")

    @property
    def enabled(self) -> bool:
        """A teacher is set (``--teacher RUN``)."""
        return self.run is not None


@dataclass(frozen=True)
class ReplayConfig:
    """The replay buffer: capacity, hindsight relabelling and n-step returns."""

    replay_capacity: int = 100_000
    """Replay buffer capacity in transitions, per agent."""

    her: HerStrategy = "none"
    """Hindsight experience replay (state SAC): relabel --her-ratio of every sampled batch
    with an achieved goal of the same episode. future: of a uniformly drawn step from this
    one to the episode's newest stored step; final: of that newest stored step; episode: of
    any stored step of the episode; none: off. The reward is recomputed with the env's
    compute_reward for the new goal, the cost is kept. Not with --teacher (its reward is
    not recomputed) nor --pixels (the goal is in the image)."""

    her_ratio: float = 0.8
    """Share of each batch whose goal --her relabels (exactly round(ratio * batch_size)
    samples; 0.8 is the original HER's k = 4)."""

    n_step: int = 1
    """n-step returns: discounted sums of up to N consecutive stored steps of the same
    episode, bootstrapped with gamma^n from the last one's next observation (a truncation
    bootstraps, a termination does not). 1: one-step targets. State SAC only."""

    explore_goals: ExploreGoals = "none"
    """Behaviour goals (state SAC, with --her): frontier gives --explore-goal-ratio of the
    episodes that start a goal of their own, the sparsest of 16 achieved goals drawn from
    the replay (a kernel density estimate over 1024 others), so that the agent pushes the
    edge of what it has achieved outwards; none: every episode aims at the task's goal.
    Evaluation always uses the task's goals."""

    explore_goal_ratio: float = 0.5
    """Share of the starting episodes that --explore-goals gives a behaviour goal."""

    explore_bandwidth: float = 0.2
    """Kernel width of --explore-goals' density estimate, in units of the achieved goals'
    spread (the root mean square of their per-axis standard deviations)."""

    @property
    def episode_replay(self) -> bool:
        """The replay stores ``episode_step`` and samples with :mod:`jaxsafe.her`
        (hindsight replay or n-step returns)."""
        return self.her != "none" or self.n_step > 1


@dataclass(frozen=True)
class ScheduleConfig:
    """How long to train, how often to update, and when to stop (SPEC C.2)."""

    total_env_steps: int = 8_000
    """Env steps per agent (summed over envs); rounded up to whole chunks."""

    batch_size: int = 256
    """Gradient-update batch size."""

    updates_per_iteration: int = 8
    """Gradient updates after every ``update_every`` iterations (one iteration steps all
    envs once). Updates per env step = updates_per_iteration / (update_every * num_envs)."""

    update_every: int = 1
    """Iterations between update rounds (gives fractional update ratios)."""

    init_steps: int = 1_000
    """Env steps (per agent) with uniform random actions before the actor acts; no
    update runs before this many env steps and before ``batch_size`` transitions."""

    init_policy: InitPolicy = "random"
    """Actions of the first ``init_steps`` env steps: ``random`` (uniform in [-1, 1]) or
    ``scripted``: the env's hand-written policy (``jaxsafe.envs.scripted``) plus Gaussian
    noise of std ``--init-noise``, clipped. A diagnostic of whether discovery is what stops
    an agent (docs/results.md), not the method behind reported results. State agents
    only."""

    init_noise: float = 0.3
    """Std of the Gaussian noise added to the scripted actions (--init-policy scripted)."""

    init_burst: bool = False
    """Run ``init_steps`` gradient updates at once when ``init_steps`` is reached
    (SPEC C.2, the original loop) instead of the regular round."""

    init_agent: str | None = None
    """Warm start (fine-tuning): a training directory whose agents start this program's,
    from its newest checkpoint or its evaluation-only export (written by
    ``jaxsafe.export``): actors, critics, temperatures and observation statistics. The
    target networks start as the copied critics; optimisers, Lagrange multipliers, update
    counters, envs and replay start anew. Networks and observations must match
    (``jaxsafe.warm_start``)."""

    init_agent_runs: tuple[int, ...] = ()
    """With ``--init-agent``: the source run of each run of this program, in run order
    (e.g. ``3 3 9 9`` starts runs 0 and 1 from source run 3). Empty: run i from source
    run i (the run counts must be equal)."""

    chunk_length: int | None = None
    """Iterations per compiled chunk (the host logs/evaluates/checkpoints between
    chunks). None: ``log_interval / num_envs`` rounded up to whole update rounds."""

    log_interval: int = 1_000
    """Env steps between metrics.jsonl/TensorBoard records (granularity: one chunk)."""

    target_success: float | None = None
    """Stop training at the first periodic evaluation whose success rate (mean over the
    runs) is >= this, then run the final evaluation; final.json records the env steps and
    seconds it took. None: train for ``total_env_steps``. Needs ``eval_interval > 0``."""

    max_train_seconds: float | None = None
    """Stop training once this much wall-clock has passed (checked between chunks; compile
    included), then run the final evaluation. None: no limit."""

    eval_at_time_limit: bool = True
    """Run the final evaluation when --max-train-seconds stops the run. Off
    (--no-eval-at-time-limit): the stop is a pause for a later --resume, and final.json
    says ``"status": "paused"`` with no evaluation, which saves its time in chained jobs."""



@dataclass(frozen=True)
class EvaluationConfig:
    """Periodic and final evaluations (SPEC F)."""

    eval_interval: int = 4_000
    """Env steps between evaluations during training; 0 disables them."""

    eval_episodes: int = 100
    """Episodes per evaluation during training."""

    final_eval_episodes: int = 1_000
    """Episodes of the final evaluation (SPEC F: 1000)."""

    num_eval_envs: int = 100
    """Parallel eval envs; an evaluation runs ceil(episodes / num_eval_envs) batches."""

    eval_seed: int = 865110
    """Seed of the final evaluation's env resets (SPEC F, Reach: 865110)."""

    eval_precompile: EvalPrecompile = "off"
    """Compile the periodic and the final evaluation in a background thread beside the
    training chunk's compile, so that their compile is not inside the training loop:
    on, off, or auto (on except on the CPU backend, where it would take the cores of the
    training). The programs and results are the same either way. Off by default until
    a GPU measurement shows the gain (docs/performance.md, "Evaluation compiles")."""


@dataclass(frozen=True)
class CheckpointConfig:
    """Checkpoints and the best actors kept on disk."""

    checkpoint_interval: int = 0
    """Env steps between checkpoints; 0: none by steps (also: the two below, the end)."""
    checkpoint_at_eval: bool = True
    """A checkpoint after every periodic evaluation."""
    checkpoint_minutes: float = 5.0
    """Wall-clock minutes between checkpoints (checked after each chunk); 0: none."""
    checkpoint_replay: bool = True
    """Include the replay buffer in checkpoints (exact resume). Turn off for large (pixel)
    buffers; a resumed run then refills an empty buffer before updating."""
    keep_checkpoints: int = 2
    """How many checkpoints to keep."""
    checkpoint_background: bool = True
    """Write checkpoints in a background thread: training goes on once the state is copied
    to host memory (the files follow while the next chunks run). Off: every checkpoint
    blocks until its files are written."""
    save_best_actors: bool = False
    """Keep each run's actor of its best periodic evaluation in out/best_actors/ (score:
    --best-actor-score): the original's best_model, which the thesis' teachers are
    (--teacher-checkpoint best)."""
    best_actor_score: BestActorScore = "thesis"
    """What makes an evaluation the best: thesis, the return, minus the cost for cost mode
    reward (the original's eval reward of those runs); return_minus_cost, the return minus
    the cost for every run, so that a Safety Training teacher is picked for its cost too."""
