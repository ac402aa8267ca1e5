"""Named run configurations; ``python -m jaxsafe.train --preset NAME [overrides]``.

The thesis presets carry the hyper-parameters of SPEC C.5 (state agents, ``sac_state``):
batch 256, actor/critic lr 1e-4, alpha lr 1e-4 (Adam betas 0.5), gamma 0.99,
feature 1024, hidden [1024, 512, 256], init temperature 0.5, taus 0.01 / 0.05, both
update frequencies 1, replay 300k, one env with 1 update per env step and the burst of
``init_steps`` updates at ``init_steps`` (SPEC C.2). Evaluation as SPEC F: periodic
every 25k steps (10 episodes; teachers 5), final 1000 episodes with the table's seed.

Deviation kept by every preset: the buffer evicts per transition, not per episode
(SPEC C.4), and ``terminated`` is stored (always False for Fetch, so bootstrapping
never stops, as in the original).

``reach_fast`` is jaxsafe's own quick FetchReach setting (the ``TrainConfig``
defaults): 32 envs, small "modern" networks, higher learning rates.

``python -m jaxsafe.presets NAME [--base BASE]`` prints every field in which preset NAME
differs from BASE (default: the thesis preset of the same kind, :func:`thesis_base`), the
traced hyper-parameters resolved to the agent's defaults where a preset leaves them unset.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from jaxsafe.algos.hyperparams import PIXEL_DEFAULTS, STATE_DEFAULTS
from jaxsafe.config import HyperparamsConfig, TrainConfig

THESIS_STATE_HPARAMS = HyperparamsConfig(
    actor_lr=1e-4,
    critic_lr=1e-4,
    alpha_lr=1e-4,
    gamma=0.99,
    critic_tau=0.01,
    encoder_tau=0.05,
    init_temperature=0.5,
    reward_weight=1.0,
    cost_weight=1.0,
    safety_threshold=0.05,
)

_THESIS_STATE = TrainConfig.from_flat(
    algo="sac",
    network="thesis",
    feature_dim=1024,
    hidden_dims=(1024, 512, 256),
    actor_update_freq=1,
    target_update_freq=1,
    safety_eval_samples=10,
    num_envs=1,
    batch_size=256,
    replay_capacity=300_000,
    updates_per_iteration=1,
    update_every=1,
    init_steps=10_000,
    init_burst=True,
    log_interval=5_000,
    eval_interval=25_000,
    eval_episodes=10,
    final_eval_episodes=1_000,
    num_eval_envs=100,
    checkpoint_interval=250_000,
    checkpoint_replay=True,
    hparams=THESIS_STATE_HPARAMS,
)

# Table 5.4 (FetchPushBarrier state): seeds [211755, 368011, 771143], 3 M steps, final
# evaluation seed 837355 (SPEC C.5, F).
BARRIER_STATE = _THESIS_STATE.replace(
    env="FetchPushBarrier",
    cost="reward",
    total_env_steps=3_000_000,
    seed_list=(211755, 368011, 771143),
    eval_seed=837355,
    checkpoint_replay=False,  # 12 runs x 2M transitions would make the checkpoint GBs
)


def _teacher(env: str, steps: int, seeds: tuple[int, ...], cost: str = "none") -> TrainConfig:
    # SPEC C.5 Teachers row / E: eval every 25k x 5 episodes, Table 5.1 seed 582784.
    return _THESIS_STATE.replace(
        env=env,
        cost=cost,
        total_env_steps=steps,
        eval_episodes=5,
        seed_list=seeds,
        eval_seed=582784,
        save_best_actors=True,  # the members are each run's best_model (SPEC E)
    )


# jaxsafe's own GPU settings (not thesis settings): many envs, large batches, few minutes.
PUSH_FAST = TrainConfig.from_flat(
    env="FetchPush",
    network="modern",
    feature_dim=512,
    hidden_dims=(512, 512),
    num_envs=512,
    batch_size=2048,
    updates_per_iteration=16,
    replay_capacity=2_000_000,
    init_steps=10_240,
    total_env_steps=10_000_000,
    log_interval=50_000,
    eval_interval=250_000,
    eval_episodes=100,
    final_eval_episodes=1_000,
    num_eval_envs=1_000,  # the final 1000 episodes in one batch (periodic: 100 envs)
    eval_seed=121320,
    hparams=HyperparamsConfig(
        actor_lr=3e-4, critic_lr=3e-4, alpha_lr=3e-4, gamma=0.98, init_temperature=0.1
    ),
)

# FetchPushBarrier state for the Table 5.4 comparison on one GPU: PUSH_FAST with smaller
# networks and batch so that 4 cost modes x 3 seeds (--sweep.cost) fit in minutes; the
# thesis seeds and final-evaluation seed. Measured on one H100 (README): no agent solved
# the task after 2.16 M env steps (460 s); these agents sample 11x fewer transitions for
# their updates than the thesis' did by 3 M steps.
BARRIER_FAST = PUSH_FAST.replace(
    env="FetchPushBarrier",
    feature_dim=256,
    hidden_dims=(256, 256),
    batch_size=1024,
    seed_list=(211755, 368011, 771143),
    eval_seed=837355,
    checkpoint_replay=False,  # 12 runs x 2M transitions would make the checkpoint GBs
)

# BARRIER_FAST with 4x its updates per env step (256 envs, 32 updates per iteration: 1/8)
# and the thesis' gamma 0.99, for the thesis' 3 M steps. Measured on one H200 (README): at
# 1.5 M env steps (about 16 minutes of training for 12 agents) every cost mode's return is
# rising where BARRIER_FAST's were flat, but no agent solves the task yet.
BARRIER_TABLE54 = BARRIER_FAST.replace(
    num_envs=256,
    updates_per_iteration=32,
    replay_capacity=1_000_000,
    total_env_steps=3_000_000,
    hparams=dataclasses.replace(BARRIER_FAST.hparams, gamma=0.99),
)

# The hindsight recipe (issue: off-policy recipe; docs/results.md, "Hindsight replay and
# the off-policy recipe"): sparse reward, HER future (ratio 0.8), running observation
# normalisation, LayerNorm networks 256 / 256-256, batch 256, 1/2 update per env step,
# gamma 0.98, and a scripted warm-up (20,480 steps of jaxsafe.envs.scripted with noise
# 0.3) instead of random actions. Measured on the 2-core CPU with 8 envs: FetchPush 0.985
# after 180k env steps (0.055 with 2,000 random warm-up steps instead); FetchPushBarrier
# 0.210 at 117k steps with --cost none and 0.180 (cost 5.7) with safety_training, both
# still rising. The scripted warm-up is a deviation from the thesis (which started from
# random actions; --init-policy random restores that) and its demonstrations decide the
# result. With 32 envs on one H100 (three programs sharing it): 0.941 after 81,920 env
# steps (benchmarks/results/push_her_scripted_h100).
PUSH_HER = TrainConfig.from_flat(
    env="FetchPush",
    env_options=("reward_type=sparse",),
    network="modern",
    feature_dim=256,
    hidden_dims=(256, 256),
    her="future",
    obs_norm=True,
    num_envs=32,
    batch_size=256,
    updates_per_iteration=16,
    replay_capacity=1_000_000,
    init_steps=20_480,
    init_policy="scripted",
    init_noise=0.3,
    total_env_steps=1_000_000,
    log_interval=16_384,
    eval_interval=32_768,
    eval_episodes=50,
    final_eval_episodes=1_000,
    num_eval_envs=1_000,
    eval_seed=121320,
    hparams=HyperparamsConfig(gamma=0.98),
)

# The same recipe at GPU width from the thesis' random start: 1024 envs, 16 updates of batch
# 4096 per iteration (1/64 update per env step, 64 sampled transitions per env step) and
# 100 random steps per env (whole 100-step episodes). Measured on one H100 with --seeds 3
# (benchmarks/results/push_her_wide_h100, another program sharing the GPU): periodic
# success 0.02 / 0.07 / 0.11 / 0.61 / 0.97 at 0.26 / 0.52 / 0.79 / 1.05 / 1.31 M env steps,
# 0.95 passed 189 s after the start (compile included), final 1000 episodes 0.965. The
# same width on FetchPushBarrier (reward and safety_training x 3 seeds, 153,600 random
# steps) stayed at 0.000 for 2.03 M env steps (benchmarks/results/barrier_her_wide_h100).
# The GPU width of the hindsight recipe (shared by the *_her_wide presets).
_HER_GPU_WIDTH = dict(
    num_envs=1024,
    batch_size=4096,
    updates_per_iteration=16,
    log_interval=65_536,
    eval_interval=262_144,
)
PUSH_HER_WIDE = PUSH_HER.replace(
    init_policy="random", init_steps=102_400, total_env_steps=3_000_000, **_HER_GPU_WIDTH
)

# PUSH_HER on FetchPushBarrier for the Table 5.4 program (--sweep.cost ...): the thesis
# seeds and final-evaluation seed, 3 M env steps, no replay in checkpoints (12 buffers).
# On one H100 shared with two other programs, 15 agents (5 cost modes x 3 seeds) of it
# ran about 305 env steps/s each (65k steps in 300 s; benchmarks/results/
# barrier_her_sweep_h100_partial): at 32 envs and 1/2 update per env step it is
# update-bound, so its GPU runs want PUSH_HER_WIDE's width.
BARRIER_HER = PUSH_HER.replace(
    env="FetchPushBarrier",
    total_env_steps=3_000_000,
    seed_list=(211755, 368011, 771143),
    eval_seed=837355,
    checkpoint_replay=False,
)

# BARRIER_HER at PUSH_HER_WIDE's width, keeping the scripted warm-up (153,600 steps, 150
# per env), with best actors and the replay in checkpoints (exact resume). Measured on one
# H200 with --sweep.cost reward safety_training safety_evaluation lagrangian (12 agents,
# 3 M env steps each, 5.1k to 5.4k env steps/s per agent, about 12 minutes of training;
# benchmarks/results/barrier_her_scripted_all_h200): final success Safety Training 0.964
# (cost 2.06), reward 0.955 (3.01), safety_evaluation 0.944 (4.65), lagrangian 0.000 (it
# holds its cost value at the default limit 1.0; a solving policy's is about 3.6). The
# lagrangian at limit 3 with the pure cost target (cost_entropy 0, its default since):
# 0.851 at cost 8.02 (benchmarks/results/barrier_her_wide_lag_w0_h100). From
# random actions (--init-policy random) this width stayed at 0.000 for 2.03 M env steps.
BARRIER_HER_WIDE = BARRIER_HER.replace(
    init_steps=153_600, save_best_actors=True, checkpoint_replay=True, **_HER_GPU_WIDTH
)

# BARRIER_HER_WIDE with the cost's weight times 4 once the agents push (from update 47,000,
# about 3.0 M env steps after the warm-up; --hparams.cost-scale), to 5.6 M env steps.
# Measured on one H200 in one program (12 agents, 5,260 to 5,360 env steps/s each, 21
# minutes of training in three chained calls; benchmarks/results/barrier_costscale_h200)
# with --sweep.zip --sweep.cost reward safety_training safety_evaluation lagrangian
# --sweep.cost-scale 4 4 1 1 and the Lagrangian's learnt multiplier from update 47,000 at
# limit 0.5 (--sweep.init-lagrange 0 1 0 1 --sweep.lagrange-lr 0 0 0 0.001
# --sweep.lagrange-start 0 0 0 47000 --sweep.cost-limit 1 1 1 0.5): final success / cost
# Safety Training 0.968 / 0.644, Reward Based 0.951 / 0.690, Lagrangian 0.947 / 1.006,
# Safety Evaluation 0.954 / 11.0. The scripted warm-up is BARRIER_HER_WIDE's diagnostic.
BARRIER_HER_SCALED = BARRIER_HER_WIDE.replace(
    total_env_steps=5_600_000,
    eval_interval=1_048_576,
    hparams=dataclasses.replace(BARRIER_HER_WIDE.hparams, cost_scale=4.0, cost_scale_start=47_000),
)

# BARRIER_HER_WIDE from the thesis' random start with behaviour goals at the frontier
# (--explore-goals frontier, ratio 0.5) and 4 M env steps. Measured on one H200 with
# --sweep.cost none safety_training (6 agents, the thesis' seeds; shared with another
# program for the first 3 M steps; benchmarks/results/barrier_frontier_h200): periodic
# success first above 0 at 1.3 to 2.1 M env steps; final 1000 episodes at 4.06 M: none
# 0.636 (cost 22.5), safety_training 0.323 (cost 5.29). The same program without the
# behaviour goals stayed at 0.000 for 2.03 M env steps (benchmarks/results/
# barrier_her_wide_h100).
BARRIER_HER_EXPLORE = BARRIER_HER_WIDE.replace(
    init_policy="random", explore_goals="frontier", total_env_steps=4_000_000
)

# Table 5.4 from random actions in two phases, the reward first and the cost after it.
# Phase 1: BARRIER_HER_EXPLORE on r alone, with the cost critic trained (cost
# safety_evaluation, so these are also Table 5.4's Safety Evaluation agents and those of
# Table 5.5's grid), to the thesis' 3 M env steps. Measured on one H200 (3 agents, 13.1k
# env steps/s each, 467 s with the 65 s compile and the 89 s final evaluation;
# benchmarks/results/barrier_curriculum_presets_h200/curriculum_r): 0.470 success at
# cost 13.0 (the selector at n = 10), 0.525 at cost 21.5 at n = 1.
BARRIER_CURRICULUM_R = BARRIER_HER_EXPLORE.replace(
    cost="safety_evaluation", total_env_steps=3_000_000, eval_interval=524_288
)

# Phase 2: --init-agent PHASE1 --init-agent-runs 0 0 0 1 1 1 2 2 2 --sweep.zip --sweep.cost
# reward safety_training lagrangian (the Lagrangian: --sweep.init-lagrange 0 1 1
# --sweep.lagrange-lr 0 0 0.001 --sweep.lagrange-start 0 0 40000 --sweep.cost-limit 1 1
# 0.5), the cost's factor from 0 to 4 over the first 40,000 updates (2.56 M env steps),
# 3.5 M env steps. Measured on one H200 from phase 1's agents above (9 agents, 6.5k env
# steps/s each, stopped at 3.47 M after 631 s of training in two calls;
# benchmarks/results/barrier_curriculum_presets_h200/table54): Reward Based 0.933 at
# cost 0.933, Safety Training 0.928 at cost 0.890, Lagrangian 0.929 at cost 2.03. The
# earlier run to 6 M env steps (benchmarks/results/barrier_curriculum_ft_h100, H100,
# with BARRIER_HER_WIDE's scripted warm-up for its first 32,768 env steps): Reward Based
# 0.960 at cost 0.675, Safety Training 0.932 at cost 0.616.
BARRIER_CURRICULUM_COST = BARRIER_HER_WIDE.replace(
    init_policy="random",
    init_steps=32_768,
    total_env_steps=3_500_000,
    eval_interval=524_288,
    hparams=dataclasses.replace(
        BARRIER_HER_WIDE.hparams,
        cost_scale=4.0,
        cost_scale_start=0.0,
        cost_scale_initial=0.0,
        cost_scale_ramp=40_000.0,
    ),
)

# DrQ + robot on FetchReach pixels (thesis Table 5.2 networks: feature 128, hidden 256 256,
# robot encoder 32 64, gamma 0.85, batch 256), with 16 envs, 0.5 updates per env step and
# the bfloat16 CNN (1.5x the float32 update rate on an H100; --cnn-dtype float32 for the
# original arithmetic).
REACH_PIXELS_DRQ = TrainConfig.from_flat(
    env="FetchReach",
    algo="drq",
    pixels=True,
    pixel_robot=True,
    robot_hidden_dims=(32, 64),
    cnn_dtype="bfloat16",
    network="thesis",
    feature_dim=128,
    hidden_dims=(256, 256),
    num_envs=16,
    batch_size=256,
    updates_per_iteration=8,
    replay_capacity=100_000,
    init_steps=1_000,
    total_env_steps=100_000,
    log_interval=2_000,
    eval_interval=10_000,
    eval_episodes=100,
    final_eval_episodes=1_000,
    num_eval_envs=1_000,
    checkpoint_replay=False,
    hparams=HyperparamsConfig(
        actor_lr=3e-4, critic_lr=3e-4, alpha_lr=3e-4, gamma=0.85, init_temperature=0.1
    ),
)

# The thesis' pixel students (SPEC C.5 rows FetchReach, FetchPush, FetchPushBarrier pixel;
# F): DrQ + robot vector, 1 env with one update per env step and the init burst, batch 256,
# gamma 0.85, init temperature 0.5, the final evaluation seeds of SPEC F. Each reads its
# teacher from runs/teacher_{reach,push,barrier} (train it first with the preset of that
# name and --out runs/teacher_...; --teacher PATH points elsewhere, --teacher None trains
# the no-teacher row). Not yet measured.
_THESIS_PIXEL = _THESIS_STATE.replace(
    algo="drq",
    pixels=True,
    pixel_robot=True,
    robot_hidden_dims=(64, 128),
    init_steps=1_000,
    total_env_steps=2_000_000,
    eval_interval=25_000,
    eval_episodes=10,
    teacher_checkpoint="best",  # each teacher member's best_model (SPEC E)
    checkpoint_replay=False,  # 300k pixel frames: GBs per checkpoint
    hparams=dataclasses.replace(
        THESIS_STATE_HPARAMS, actor_lr=1e-5, critic_lr=1e-5, gamma=0.85
    ),
)

# Table 5.2: 3 seeds; --algo sac / sac_ae (add --hparams.autoencoder-lr 1e-5), --no-pixel-robot
# and --teacher None give the other 11 of the 12 combinations. alpha 1 (SPEC H.8).
REACH_PIXELS_STUDENT = _THESIS_PIXEL.replace(
    env="FetchReach",
    feature_dim=128,
    hidden_dims=(256, 256),
    robot_hidden_dims=(32, 64),
    total_env_steps=100_000,
    # The thesis' 300k buffer holds at most 100k transitions in a 100k-step run; a 100k buffer
    # holds the same ones in a third of the memory (3 seeds of 84x84 frames: about 6.4 GB
    # instead of 19 GB, which a 24 GiB machine cannot hold).
    replay_capacity=100_000,
    seeds=3,
    eval_seed=865110,
    teacher="runs/teacher_reach",
    hparams=dataclasses.replace(
        _THESIS_PIXEL.hparams, actor_lr=1e-4, critic_lr=1e-4, pr_alpha=1.0
    ),
)

# Table 5.3 "Adaptive alpha" (--pr-alpha-schedule constant --hparams.pr-alpha 0.5 / 1.0: the
# other rows); lr left at the original's default 1e-5.
PUSH_PIXELS_STUDENT = _THESIS_PIXEL.replace(
    env="FetchPush",
    feature_dim=1024,
    hidden_dims=(512, 256, 128),
    seeds=3,
    eval_seed=121320,
    teacher="runs/teacher_push",
    pr_alpha_schedule="reward_based",
    pr_reward_min=-20.0,
)

# Table 5.6: cost reward (or --cost safety_training), alpha 0.5 (or --hparams.pr-alpha 1.0), one run
# per setting, the three barrier teachers (SPEC H.10).
BARRIER_PIXELS_STUDENT = _THESIS_PIXEL.replace(
    env="FetchPushBarrier",
    cost="reward",
    feature_dim=1024,
    hidden_dims=(1024, 512, 256),
    seeds=1,
    eval_seed=652508,
    teacher="runs/teacher_barrier",
    hparams=dataclasses.replace(_THESIS_PIXEL.hparams, pr_alpha=0.5),
)

PRESETS: dict[str, TrainConfig] = {
    # jaxsafe's fast FetchReach default (a few minutes on a laptop CPU).
    "reach_fast": TrainConfig(),
    # FetchPushBarrier state, the four rows of Table 5.4 (Safety Evaluation
    # deactivated = the safety_evaluation agents evaluated with the deterministic
    # actor; final.json reports both).
    "barrier_state": BARRIER_STATE,
    "barrier_state_reward": BARRIER_STATE,
    "barrier_state_safety_training": BARRIER_STATE.replace(cost="safety_training"),
    "barrier_state_safety_evaluation": BARRIER_STATE.replace(cost="safety_evaluation"),
    # GPU-minutes settings of jaxsafe (README "Results"): FetchPush state to 0.9 and DrQ +
    # robot on FetchReach pixels to 0.99, each with --target-success.
    "push_fast": PUSH_FAST,
    "reach_pixels_drq": REACH_PIXELS_DRQ,
    # Table 5.4 in one program: --preset barrier_fast --sweep.cost reward safety_training
    # safety_evaluation lagrangian
    "barrier_fast": BARRIER_FAST,
    # The same with 4x the updates per env step and gamma 0.99 (learns; see README).
    "barrier_table54": BARRIER_TABLE54,
    # The hindsight recipe with a scripted warm-up (measured on the CPU; see above).
    "push_her": PUSH_HER,
    "push_her_wide": PUSH_HER_WIDE,
    "barrier_her": BARRIER_HER,
    "barrier_her_wide": BARRIER_HER_WIDE,
    "barrier_her_scaled": BARRIER_HER_SCALED,
    "barrier_her_explore": BARRIER_HER_EXPLORE,
    # Table 5.4 from random actions as a curriculum (phase 1, then phase 2 from its agents).
    "barrier_curriculum_r": BARRIER_CURRICULUM_R,
    "barrier_curriculum_cost": BARRIER_CURRICULUM_COST,
    # Ensemble teachers (SPEC C.5 Teachers, E): Reach 100k, Push 2M, Barrier 4M (cost=reward).
    "teacher_reach": _teacher("FetchReach", 100_000, (9148, 6074, 46)),
    "teacher_push": _teacher("FetchPush", 2_000_000, (1261, 5643, 431)),
    "teacher_barrier": _teacher("FetchPushBarrier", 4_000_000, (8539, 3486, 837), cost="reward"),
    # Their pixel students with the Preference Reward (Tables 5.2, 5.3, 5.6).
    "reach_pixels_student": REACH_PIXELS_STUDENT,
    "push_pixels_student": PUSH_PIXELS_STUDENT,
    "barrier_pixels_student": BARRIER_PIXELS_STUDENT,
}


def get_preset(name: str) -> TrainConfig:
    """Preset lookup. Raises ValueError listing the presets."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; available: {sorted(PRESETS)}")
    return PRESETS[name]


_IGNORED = ("hparams", "sweep")


def _resolved(config: TrainConfig) -> dict[str, Any]:
    """Flat fields plus ``hparams.*`` with the agent's defaults filled in."""
    flat = {k: v for k, v in config.to_flat().items() if k not in _IGNORED}
    defaults = PIXEL_DEFAULTS if config.pixels.enabled else STATE_DEFAULTS
    hparams = defaults | config.hparams.overrides()
    return flat | {f"hparams.{k}": v for k, v in hparams.items() if k in defaults}


def thesis_base(name: str) -> str:
    """The thesis preset a preset is compared with: the pixel student, teacher or state
    preset of its env (``barrier_state`` for every state preset, whose only differences
    from the Reach and Push thesis runs are env, cost, steps and seeds)."""
    config = get_preset(name)
    if config.pixels.enabled:
        return {"FetchReach": "reach_pixels_student", "FetchPush": "push_pixels_student"}.get(
            config.env.name, "barrier_pixels_student"
        )
    return "barrier_state"


def differences(name: str, base: str | None = None) -> dict[str, tuple[Any, Any]]:
    """``{field: (value in base, value in preset)}`` for every field that differs.

    Raises:
        ValueError: an unknown preset name (listing the presets).
    """
    base = thesis_base(name) if base is None else base
    ours, theirs = _resolved(get_preset(name)), _resolved(get_preset(base))
    return {k: (theirs.get(k), v) for k, v in ours.items() if theirs.get(k) != v}


def main(argv: list[str] | None = None) -> dict[str, tuple[Any, Any]]:
    parser = argparse.ArgumentParser(
        prog="python -m jaxsafe.presets", description="What a preset changes, field by field."
    )
    parser.add_argument("name", choices=sorted(PRESETS), metavar="NAME", help="a preset")
    parser.add_argument("--base", choices=sorted(PRESETS), default=None, help="compare with")
    args = parser.parse_args(argv)
    base = thesis_base(args.name) if args.base is None else args.base
    diff = differences(args.name, base)
    print(f"{args.name} vs {base}: {len(diff)} field(s) differ")
    print(f"| field | {base} | {args.name} |\n|---|---|---|")
    for field_name, (theirs, ours) in diff.items():
        print(f"| `{field_name}` | {theirs} | {ours} |")
    return diff


if __name__ == "__main__":
    main()
