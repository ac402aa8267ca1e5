"""``--gpu-autotune``: which runs turn XLA:GPU's autotuning off, and that the flag reaches
``XLA_FLAGS`` before JAX starts its backend (in a fresh process), and not after."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from jaxsafe import xla_options
from jaxsafe.config import TrainConfig

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FRONTIER = TrainConfig.from_flat(explore_goals="frontier", her="future")
PLAIN = TrainConfig()


def test_choice_per_config():
    assert xla_options.autotune_off("auto", FRONTIER)
    assert not xla_options.autotune_off("auto", PLAIN)
    assert xla_options.autotune_off("off", PLAIN)
    assert not xla_options.autotune_off("on", FRONTIER)
    with pytest.raises(ValueError, match=r"--gpu-autotune 'fast' is not allowed; choose one of \['auto', 'on', 'off'\]"):
        xla_options.autotune_off("fast", PLAIN)


def test_started_backend_keeps_its_flags(monkeypatch):
    import jax.numpy as jnp

    jnp.zeros(1).block_until_ready()  # the backend is up in this process
    monkeypatch.setenv("XLA_FLAGS", "")
    note = xla_options.apply_gpu_autotune("off", PLAIN)
    assert "already started" in note and os.environ["XLA_FLAGS"] == ""
    assert xla_options.apply_gpu_autotune("on", PLAIN) is None


_PROBE = """
import os, sys
from jaxsafe import train
def stop(_):  # train.main's next step after the flag: report and leave
    print("XLA_FLAGS=" + os.environ.get("XLA_FLAGS", ""))
    sys.exit(0)
train.distributed.initialize = stop
train.main(sys.argv[1:])
"""


def _flags_seen_by_train(args, xla_flags=""):
    env = dict(os.environ, XLA_FLAGS=xla_flags, JAXSAFE_KEEP_XLA_FLAGS="1")
    result = subprocess.run([sys.executable, "-c", _PROBE, *args], cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=120)  # fmt: skip
    assert result.returncode == 0, result.stderr
    return result.stdout.strip().removeprefix("XLA_FLAGS=")


def test_train_sets_the_flag_before_the_backend():
    assert _flags_seen_by_train(["--explore-goals", "frontier", "--her", "future"]) == xla_options.AUTOTUNE_OFF_FLAG
    assert _flags_seen_by_train(["--explore-goals", "frontier", "--her", "future", "--gpu-autotune", "on"]) == ""
    assert _flags_seen_by_train(["--gpu-autotune", "off"]) == xla_options.AUTOTUNE_OFF_FLAG
    assert _flags_seen_by_train([]) == ""
    # A level the user set wins.
    own = "--xla_gpu_autotune_level=2"
    assert _flags_seen_by_train(["--gpu-autotune", "off"], own) == own
