"""``--gpu-autotune``: which runs turn (part of) XLA:GPU's autotuning off, and that the flag reaches
``XLA_FLAGS`` before JAX starts its backend (in a fresh process), and not after."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from jaxsafe import xla_options
from jaxsafe.config import TrainConfig, to_dict

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FRONTIER = TrainConfig.from_flat(explore_goals="frontier", her="future")
PLAIN = TrainConfig()


def test_choice_per_config():
    assert xla_options.resolve("auto", FRONTIER) == "no-fusion"
    assert xla_options.resolve("auto", PLAIN) == "on"
    assert xla_options.resolve("off", PLAIN) == "off"
    assert xla_options.resolve("on", FRONTIER) == "on"
    assert xla_options.resolve("no-fusion", FRONTIER) == "no-fusion"
    with pytest.raises(ValueError, match=r"--gpu-autotune 'fast' is not allowed; choose one of \['auto', 'on', 'off', 'no-fusion'\]"):
        xla_options.resolve("fast", PLAIN)


def test_setting_flags_keep_the_users_own():
    fusion = xla_options.FUSION_AUTOTUNER_OFF_FLAG
    assert xla_options.with_setting("", "on") == ""
    assert xla_options.with_setting("--a=1", "off") == f"--a=1 {xla_options.AUTOTUNE_OFF_FLAG}"
    assert xla_options.with_setting("", "no-fusion") == fusion
    own = "--xla_gpu_experimental_enable_fusion_autotuner=true"
    assert xla_options.with_setting(own, "no-fusion") == own
    assert set(xla_options.SETTING_FLAGS) == set(xla_options.GPU_AUTOTUNE_CHOICES) - {"auto"}


def test_started_backend_keeps_its_flags(monkeypatch):
    import jax.numpy as jnp

    jnp.zeros(1).block_until_ready()  # the backend is up in this process
    monkeypatch.setenv("XLA_FLAGS", "")
    note = xla_options.apply_gpu_autotune("off", PLAIN)
    assert "already started" in note and os.environ["XLA_FLAGS"] == ""
    assert xla_options.apply_gpu_autotune("on", PLAIN) is None


_PROBE = """
import json, os, sys
from jaxsafe import train

class Stop(BaseException):  # past train.main's handlers, which may start the backend
    pass

def stop(_):  # train.main's next step after the flag: report and leave
    raise Stop

train.distributed.initialize = stop
seen = []
for case in json.loads(sys.argv[1]):
    os.environ["XLA_FLAGS"] = case["xla_flags"]
    try:
        train.main(case["args"])
    except Stop:
        pass
    seen.append(os.environ["XLA_FLAGS"])
print(json.dumps(seen))
"""


def _paused_run(path, config):
    """A run directory as a paused run leaves it: config.json, final.json, a checkpoint."""
    os.makedirs(os.path.join(path, "checkpoints", "512"))
    with open(os.path.join(path, "config.json"), "w") as f:
        json.dump({"config": to_dict(config)}, f)
    with open(os.path.join(path, "final.json"), "w") as f:
        json.dump({"status": "paused"}, f)
    return str(path)


def test_train_sets_the_flag_before_the_backend(tmp_path):
    """In one fresh process (its backend never starts): the flags that ``train.main`` has
    set when it reaches ``distributed.initialize``, per case. The ``--resume`` of a paused
    run reads its directory first; that must not start the backend either."""
    frontier = ["--explore-goals", "frontier", "--her", "future"]
    paused = _paused_run(tmp_path / "paused", FRONTIER)
    own = "--xla_gpu_autotune_level=2"  # a level the user set wins
    cases = [
        (frontier, "", xla_options.FUSION_AUTOTUNER_OFF_FLAG),
        (frontier + ["--gpu-autotune", "on"], "", ""),
        (["--gpu-autotune", "off"], "", xla_options.AUTOTUNE_OFF_FLAG),
        ([], "", ""),
        (["--gpu-autotune", "off"], own, own),
        (["--gpu-autotune", "no-fusion"], "", xla_options.FUSION_AUTOTUNER_OFF_FLAG),
        (["--out", paused, "--resume"], "", xla_options.FUSION_AUTOTUNER_OFF_FLAG),
    ]
    arg = json.dumps([{"args": a, "xla_flags": f} for a, f, _ in cases])
    env = dict(os.environ, JAXSAFE_KEEP_XLA_FLAGS="1")
    result = subprocess.run([sys.executable, "-c", _PROBE, arg], cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=120)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.strip().splitlines()[-1]) == [want for *_, want in cases]


def test_density_benchmark_measures_each_setting_in_its_own_process(tmp_path):
    """``benchmarks/explore_density.py --autotune on off``: one child per setting, its rows
    tagged; a child past ``--timeout`` gives a ``timed_out`` row instead of hanging."""
    script = os.path.join(REPO, "benchmarks", "explore_density.py")
    base = [sys.executable, script, "--agents", "1", "--envs", "2", "--forms", "axes",
            "--repeats", "1"]  # fmt: skip
    out = tmp_path / "rows.json"
    subprocess.run([*base, "--autotune", "on", "off", "no-fusion", "--json", str(out)],
                   cwd=REPO, check=True, capture_output=True, timeout=300)  # fmt: skip
    rows = json.loads(out.read_text())["results"]
    assert [(r["autotune"], r["form"], r["agents"], r["envs"]) for r in rows] == [
        ("on", "axes", 1, 2), ("off", "axes", 1, 2), ("no-fusion", "axes", 1, 2)]  # fmt: skip
    subprocess.run([*base, "--autotune", "off", "--timeout", "0.01", "--json", str(out)],
                   cwd=REPO, check=True, capture_output=True, timeout=300)  # fmt: skip
    assert json.loads(out.read_text())["results"] == [
        {"autotune": "off", "timed_out": True, "timeout_s": 0.01}]  # fmt: skip


def test_training_benchmark_per_autotune_setting(tmp_path):
    """``benchmarks/train_throughput.py``: a preset's program (warm-up chunks that pass its
    init_steps, the swept modes), its own command line back, and ``--gpu-autotune`` rows
    measured by a child process with that setting's flags."""
    import math

    import tyro

    sys.path.insert(0, os.path.join(REPO, "benchmarks"))
    try:
        import train_throughput as bench
    finally:
        sys.path.remove(os.path.join(REPO, "benchmarks"))
    args = bench.Args(preset="barrier_her_explore", sweep_cost=("reward", "safety_training"),
                      seeds=3, chunk_length=100)  # fmt: skip
    config, warmup = bench.preset_config(args, "vmap")
    assert config.sweep.cost == ("reward", "safety_training") and config.seeds == 3
    assert config.evaluation.eval_interval == 0 and config.schedule.chunk_length == 100
    steps = 100 * config.env.num_envs
    assert warmup == math.ceil(config.schedule.init_steps / steps) + 1
    assert tyro.cli(bench.Args, args=bench._flags(args)) == args
    out = tmp_path / "rows.json"
    tiny = ["--env", "tests.probes:PointReach", "--num-envs", "2", "--ratios", "0.5", "--network", "modern",
            "--hidden-dims", "8", "8", "--feature-dim", "8", "--batch-size", "4",
            "--replay-capacity", "64", "--chunk-length", "2", "--chunks", "1"]  # fmt: skip
    subprocess.run([sys.executable, os.path.join(REPO, "benchmarks", "train_throughput.py"), *tiny,
                    "--gpu-autotune", "off", "--out", str(out)], cwd=REPO, check=True,
                   capture_output=True, timeout=300,
                   env=dict(os.environ, PYTHONPATH=REPO))  # the probe env: tests.probes  # fmt: skip
    (row,) = json.loads(out.read_text())["rows"]
    assert row["gpu_autotune"] == "off" and xla_options.AUTOTUNE_OFF_FLAG in row["xla_flags"]
    assert row["num_envs"] == 2 and row["env_steps_per_s"] > 0
