"""Runs the multi-device checks in a process with 2 host CPU devices (``tests/test_multi_device.py``).

``python -m tests.multi_device_check OUT_DIR`` must start before JAX does: the device count
(``--xla_force_host_platform_device_count``) is read once, when the backend starts. It
writes ``OUT_DIR/result.json``; the test makes the assertions.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys

os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
).strip()

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_compilation_cache_dir", "/tmp/jaxsafe_test_jax_cache")

from jaxsafe import evaluate, loop, sweep, train  # noqa: E402
from jaxsafe import program as program_lib  # noqa: E402
from jaxsafe.algos import registry  # noqa: E402
from tests.probes import TINY_CLI_ARGS  # noqa: E402

# The CLI tests' tiny run with 2 seeds x 2 cost modes = 4 runs (the selector runs also
# get the tanh(mu) evaluation); later flags override earlier ones.
ARGS = [*TINY_CLI_ARGS, "--sweep.cost", "reward", "safety_evaluation", "--no-tensorboard"]


def max_difference(a, b) -> dict:
    """Largest |a - b| over float leaves; whether all other leaves are equal."""
    worst, exact = 0.0, True
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if x.shape != y.shape:
            return {"float": float("inf"), "exact": False}
        if np.issubdtype(x.dtype, np.floating):
            worst = max(worst, float(np.max(np.abs(x - y), initial=0.0)))
        else:
            exact = exact and bool(np.array_equal(x, y))
    return {"float": worst, "exact": exact}


def program_check() -> dict:
    # The CLI runs' own config: their programs then come from the compilation cache.
    config = train.parse_args([*ARGS, "--total-env-steps", "96"]).config
    env = program_lib.make_env(config)
    runs = sweep.make_runs(config)
    spec = registry.get_algo(config.agent.algo, config.pixels.enabled)
    hparams = sweep.make_run_hyperparams(config, runs, spec)
    keys = sweep.run_keys(runs)
    results, layout = {}, {}
    for count in (1, 2):
        replay = loop.build_replay(config, env, spec, num_buffers=len(runs) // count)
        parts = program_lib.make_train_parts(config, env, replay=replay)
        swept = sweep.make_sweep(parts.init, parts.train_chunk, devices=sweep.local_devices(count))
        state = swept.init(keys, hparams)
        if count == 2:  # a restored state (the restore target's layout) lowers the same
            lowered = [swept.train_chunk.lower(s).as_text()
                       for s in (state, swept.abstract_state(keys, hparams))]  # fmt: skip
            fresh_is_restored = lowered[0] == lowered[1]
        for _ in range(3):
            state, metrics = swept.train_chunk(state)
        if count == 2:
            leaf = jax.tree.leaves(state.agent)[0]
            layout = {
                "agent_devices": len(leaf.sharding.device_set),
                "agent_shard_rows": [int(s.data.shape[0]) for s in leaf.addressable_shards],
                "replay_shard_rows": [
                    int(s.data.shape[0])
                    for s in jax.tree.leaves(state.replay)[0].addressable_shards
                ],
                "iteration_replicated": bool(state.iteration.sharding.is_fully_replicated),
                "iteration": int(state.iteration),
                "iterations_per_chunk": int(config.iterations_per_chunk),
                "fresh_lowers_as_restored": fresh_is_restored,
            }
            # map_runs on all runs (split) and on 3 of them (not splittable over 2).
            # Per-run values (runs of one seed share the key, hence the index).
            words = (state.key[:, 0] % 1024).astype(np.float32) + 2048.0 * np.arange(len(runs))
            doubled = swept.map_runs(lambda w: 2.0 * w)
            layout["map_all"] = np.asarray(doubled(words)).tolist()
            layout["map_all_devices"] = len(doubled(words).sharding.device_set)
            layout["map_subset"] = np.asarray(doubled(words[np.array([0, 1, 3])])).tolist()
            layout["words"] = np.asarray(words).tolist()
        results[count] = (jax.device_get(state), jax.device_get(metrics))
    return {"difference": max_difference(results[1], results[2]), "layout": layout}


def cli_check(root: str) -> dict:
    one, two = os.path.join(root, "one"), os.path.join(root, "two")
    codes = [
        train.main([*ARGS, "--total-env-steps", "96", "--devices", "1", "--out", one]),
        # Resumed for two chunks: the second runs on the first's output layout.
        train.main([*ARGS, "--total-env-steps", "32", "--devices", "2", "--out", two]),
        train.main(
            [*ARGS, "--total-env-steps", "96", "--devices", "2", "--resume", "--out", two]
        ),
        evaluate.main([two, "--devices", "2"]),
    ]
    # A checkpoint without buffers resumes with empty ones, made on the runs' devices.
    light = os.path.join(root, "light")
    light_args = [*ARGS, "--devices", "2", "--no-checkpoint-replay", "--out", light]
    codes += [
        train.main([*light_args, "--total-env-steps", "64"]),
        train.main([*light_args, "--total-env-steps", "96", "--resume"]),
    ]
    with open(os.path.join(light, "metrics.jsonl")) as f:
        light_records = [json.loads(line) for line in f]
    finals = {}
    for name, out in (("one", one), ("two", two)):
        with open(os.path.join(out, "final.json")) as f:
            finals[name] = json.load(f)
    with open(os.path.join(two, "evaluation.json")) as f:
        evaluation = json.load(f)
    with open(os.path.join(two, "metrics.jsonl")) as f:
        last_two = json.loads(f.readlines()[-1])
    with open(os.path.join(one, "metrics.jsonl")) as f:
        last_one = json.loads(f.readlines()[-1])
    keys = ["eval/success_rate", "eval/episode_return", "eval/episode_cost"]

    def table(runs, extra=()):
        return [[run.get(k) for k in (*keys, *extra)] for run in runs]

    return {
        "codes": codes,
        "num_devices": [finals["one"]["num_devices"], finals["two"]["num_devices"]],
        "env_steps": [finals["one"]["env_steps"], finals["two"]["env_steps"]],
        "final_one": table(finals["one"]["runs"], ["eval_deterministic/episode_cost"]),
        "final_two": table(finals["two"]["runs"], ["eval_deterministic/episode_cost"]),
        "evaluation_two": table(evaluation["settings"][0]["runs"]),
        "evaluation_devices": evaluation["num_devices"],
        "loss_one": last_one["per_run"]["loss/critic"],
        "loss_two": last_two["per_run"]["loss/critic"],
        "light_replay_sizes": [r["train/replay_size"] for r in light_records],
        "light_steps": [r["env_steps"] for r in light_records],
    }


def error_check(root: str) -> dict:
    messages = {}
    for name, extra in {
        "too_many_devices": ["--devices", "3"],
        "uneven_split": ["--seeds", "3", "--sweep.cost", "reward", "--devices", "2"],
    }.items():
        stderr = io.StringIO()
        with contextlib.redirect_stderr(stderr):
            code = train.main([*ARGS, "--out", os.path.join(root, name), *extra])
        messages[name] = {"code": code, "stderr": stderr.getvalue()}
    return messages


def teacher_check(root: str) -> dict:
    """A student with the ensemble teacher (its state split per run) on 1 and 2 devices."""
    teacher = os.path.join(root, "teacher")
    codes = [train.main([*TINY_CLI_ARGS, "--no-tensorboard", "--out", teacher])]
    student = [*TINY_CLI_ARGS, "--no-tensorboard", "--teacher", teacher,
               "--pr-alpha-schedule", "reward_based"]  # fmt: skip
    outputs = {}
    for devices in (1, 2):
        out = os.path.join(root, f"student_{devices}")
        codes.append(train.main([*student, "--devices", str(devices), "--out", out]))
        with open(os.path.join(out, "metrics.jsonl")) as f:
            records = [json.loads(line) for line in f]
        with open(os.path.join(out, "final.json")) as f:
            final = json.load(f)
        outputs[devices] = {
            "teacher_reward": [r["train/teacher_reward"] for r in records],
            "pr_alpha": [r["train/pr_alpha"] for r in records],
            "final_return": [r["eval/episode_return"] for r in final["runs"]],
            "num_devices": final["num_devices"],
        }
    return {"codes": codes, "one": outputs[1], "two": outputs[2]}


def main(root: str) -> None:
    result = {
        "devices": len(jax.local_devices()),
        "program": program_check(),
        "cli": cli_check(root),
        "errors": error_check(root),
        "teacher": teacher_check(root),
    }
    with open(os.path.join(root, "result.json"), "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
