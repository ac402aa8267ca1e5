"""A peer agent on both implementations: Stable-Baselines3 SAC + HER, same hyper-parameters,
trained on gymnasium-robotics' Fetch task and on jaxsafe's through the Gymnasium adapter.

Not part of CI. The two backends need different environments: gymnasium-robotics 1.4.2 runs
only with mujoco <= 3.11 (the reference venv, ``bash tests/reference/setup_refvenv.sh``),
jaxsafe needs the project's venv. Both need ``pip install torch==2.13.0 stable-baselines3``.
One run per backend writes JSON; ``--plot`` draws every JSON given into one figure::

    .refvenv/bin/python experiments/sb3_her_compare.py --backend robotics --task FetchReach \\
        --seeds 0 1 --timesteps 8000 --eval-episodes 10 --out runs/sb3_her/robotics_FetchReach.json
    .venv/bin/python experiments/sb3_her_compare.py --backend jaxsafe --task FetchReach \\
        --seeds 0 1 --timesteps 8000 --eval-episodes 10 --out runs/sb3_her/jaxsafe_FetchReach.json
    .venv/bin/python experiments/sb3_her_compare.py --plot runs/sb3_her/*_FetchReach.json \\
        --figure runs/sb3_her/FetchReach.png

Both tasks are made alike: sparse reward, 50 steps per episode (gymnasium-robotics' v4
defaults; jaxsafe's Push default is 100 steps, so it is set to 50 here). Success is the
``is_success`` of the final step of deterministic evaluation episodes, on a separate env.
The same seed gives both backends the same network initialisation and the same warm-up
actions, so runs of one seed are coupled across backends (only the tasks differ).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

# One place for the agent's settings, used unchanged on both backends: rl-baselines3-zoo's
# SAC + HER settings for FetchReach (observation normalisation, one 64x64 critic).
HPARAMS = {
    "learning_rate": 1e-3,
    "buffer_size": 1_000_000,
    "learning_starts": 1000,
    "batch_size": 256,
    "gamma": 0.95,
    "tau": 0.005,
    "ent_coef": "auto",
    "train_freq": 1,
    "gradient_steps": 1,
    "net_arch": [64, 64],
    "n_critics": 1,
    "normalize_obs": True,
    "n_sampled_goal": 4,
    "goal_selection_strategy": "future",
}
EPISODE_LENGTH = 50
ROBOTICS_IDS = {"FetchReach": "FetchReach-v4", "FetchPush": "FetchPush-v4"}


def make_env(backend: str, task: str):
    import gymnasium as gym

    if backend == "robotics":
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        return gym.make(ROBOTICS_IDS[task], max_episode_steps=EPISODE_LENGTH)
    from jaxsafe.envs import gymnasium_adapter

    return gym.make(
        gymnasium_adapter.gymnasium_id(task), reward_type="sparse", episode_length=EPISODE_LENGTH
    )


def evaluate(model, env, episodes: int, normalize) -> dict:
    """Deterministic episodes; success and goal distance at the final step.

    ``normalize``: the training ``VecNormalize`` (its running statistics, frozen here) or None.
    """
    successes, distances = [], []
    for _ in range(episodes):
        obs, _ = env.reset()
        done = False
        while not done:
            policy_obs = obs if normalize is None else normalize.normalize_obs(obs)
            action, _ = model.predict(policy_obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        successes.append(float(info["is_success"]))
        distances.append(float(np.linalg.norm(obs["achieved_goal"] - obs["desired_goal"])))
    return {"success_rate": float(np.mean(successes)), "final_distance": float(np.mean(distances))}


def train(backend: str, task: str, seed: int, timesteps: int, eval_every: int, episodes: int):
    import torch
    from stable_baselines3 import SAC, HerReplayBuffer
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    torch.set_num_threads(1)
    h = HPARAMS
    env = DummyVecEnv([lambda: Monitor(make_env(backend, task))])
    env.seed(seed)
    normalize = None
    if h["normalize_obs"]:
        env = normalize = VecNormalize(env, norm_obs=True, norm_reward=False, gamma=h["gamma"])
    eval_env = make_env(backend, task)
    eval_env.reset(seed=10_000 + seed)
    model = SAC(
        "MultiInputPolicy",
        env,
        learning_rate=h["learning_rate"],
        buffer_size=h["buffer_size"],
        learning_starts=h["learning_starts"],
        batch_size=h["batch_size"],
        gamma=h["gamma"],
        tau=h["tau"],
        ent_coef=h["ent_coef"],
        train_freq=h["train_freq"],
        gradient_steps=h["gradient_steps"],
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={
            "n_sampled_goal": h["n_sampled_goal"],
            "goal_selection_strategy": h["goal_selection_strategy"],
        },
        policy_kwargs={"net_arch": h["net_arch"], "n_critics": h["n_critics"]},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    curve = []
    t0, c0 = time.perf_counter(), time.process_time()

    def record(step: int) -> None:
        row = {"timesteps": step, **evaluate(model, eval_env, episodes, normalize)}
        buf = list(model.ep_success_buffer) if model.ep_success_buffer is not None else []
        row["train_success_rate"] = float(np.mean(buf)) if buf else None
        row["wall_s"] = time.perf_counter() - t0
        curve.append(row)
        print(f"{backend} {task} seed {seed} step {step}: {row}", flush=True)

    class Every(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % eval_every == 0:
                record(self.num_timesteps)
            return True

    record(0)
    model.learn(total_timesteps=timesteps, callback=Every())
    return {
        "seed": seed,
        "curve": curve,
        "wall_s": time.perf_counter() - t0,
        "cpu_s": time.process_time() - c0,
    }


def versions(backend: str) -> dict:
    import importlib.metadata as md

    names = ["gymnasium", "stable-baselines3", "torch", "mujoco", "numpy"]
    names += ["gymnasium-robotics"] if backend == "robotics" else ["jax", "mujoco-mjx"]
    return {n: md.version(n) for n in names}


def plot(paths: list[str], figure: str) -> None:
    """Eval success and final goal distance against env steps, one line per JSON."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = {"robotics": "gymnasium-robotics {}-v4", "jaxsafe": "jaxsafe/{}-v0 (adapter)"}
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for k, path in enumerate(paths):
        with open(path) as f:
            run = json.load(f)
        steps = np.array([r["timesteps"] for r in run["runs"][0]["curve"]])
        label = f"{names[run['backend']].format(run['task'])}, {len(run['runs'])} seeds"
        for ax, key in zip(axes, ("success_rate", "final_distance"), strict=True):
            y = np.array([[r[key] for r in s["curve"]] for s in run["runs"]])
            (line,) = ax.plot(
                steps, y.mean(0), label=label, linestyle=("-", "--", ":")[k % 3], marker="o"
            )
            ax.fill_between(steps, y.min(0), y.max(0), color=line.get_color(), alpha=0.2)
    axes[0].set_ylabel("eval success rate (mean; band: min-max over seeds)")
    axes[0].set_ylim(-0.02, 1.02)
    axes[1].set_ylabel("eval final goal distance, m")
    for ax in axes:
        ax.set_xlabel("env steps")
        ax.legend()
    fig.suptitle("Stable-Baselines3 SAC + HER, same hyper-parameters on both")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(figure)), exist_ok=True)
    fig.savefig(figure, dpi=120)
    print(f"wrote {figure}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", choices=["robotics", "jaxsafe"])
    ap.add_argument("--task", choices=sorted(ROBOTICS_IDS), default="FetchReach")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--timesteps", type=int, default=8000)
    ap.add_argument("--eval-every", type=int, default=1000)
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--out", default=None, help="JSON file for the run")
    ap.add_argument("--plot", nargs="+", default=None, help="JSON files to draw")
    ap.add_argument("--figure", default="runs/sb3_her/success.png")
    args = ap.parse_args()
    if args.plot:
        plot(args.plot, args.figure)
        return
    if args.backend is None:
        ap.error("--backend is required unless --plot is given")
    runs = [
        train(args.backend, args.task, s, args.timesteps, args.eval_every, args.eval_episodes)
        for s in args.seeds
    ]
    out = {
        "experiment": "sb3_her_compare",
        "backend": args.backend,
        "task": args.task,
        "episode_length": EPISODE_LENGTH,
        "reward_type": "sparse",
        "hparams": HPARAMS,
        "timesteps": args.timesteps,
        "eval_episodes": args.eval_episodes,
        "versions": versions(args.backend),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "loadavg_1min_end": os.getloadavg()[0],
        "command": " ".join(sys.argv),
        "runs": runs,
    }
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(out, f, indent=2)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
