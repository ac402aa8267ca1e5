"""The multi-process options and helpers in one process (:mod:`jaxsafe.distributed`).

The 2-process jobs themselves are in ``tests/test_multi_process.py``.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tyro

from jaxsafe import distributed, evaluate, sweep, train
from jaxsafe.distributed import DistributedArgs

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (dict(coordinator_address="localhost"), "expected HOST:PORT"),
        (dict(num_processes=0), "--num-processes must be >= 1, got 0"),
        (dict(process_id=-1), "--process-id must be >= 0"),
        (
            dict(coordinator_address="h:1", num_processes=2, process_id=2),
            "--process-id 2 must be < --num-processes 2 (ids are 0 .. 1)",
        ),
        (dict(num_processes=2), "needs --coordinator-address, --process-id as well"),
        (dict(distributed="auto", heartbeat_timeout_seconds=0), "--heartbeat-timeout-seconds"),
        (dict(distributed=" "), "--distributed must be 'auto'"),
    ],
)
def test_bad_options_are_named(args, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        distributed.validate(DistributedArgs(**args))


def test_requested_only_with_flags():
    assert not DistributedArgs().requested
    assert DistributedArgs(distributed="auto").requested
    assert DistributedArgs(coordinator_address="10.0.0.1:1234").requested
    distributed.validate(DistributedArgs(distributed="slurm"))  # the rest is detected
    distributed.validate(
        DistributedArgs(coordinator_address="[::1]:1234", num_processes=4, process_id=3)
    )
    assert distributed.initialize(DistributedArgs()) is False  # nothing to start


def test_single_process_helpers_are_the_plain_operations():
    tree = {"a": jnp.arange(3.0), "b": (jnp.ones((2, 2), jnp.int32), np.float32(2.0))}
    host = distributed.to_host(tree)
    assert all(isinstance(x, np.ndarray) for x in jax.tree.leaves(host))
    np.testing.assert_array_equal(host["a"], [0.0, 1.0, 2.0])
    assert host["b"][0].dtype == np.int32 and host["b"][1] == 2.0
    assert distributed.any_process(True) and not distributed.any_process(False)
    assert distributed.primary_value(1.5) == 1.5
    distributed.check_same({"x": 1}, "config")
    distributed.barrier("test")
    assert distributed.is_primary()
    assert distributed.describe() == {
        "num_processes": 1,
        "process_devices": [len(jax.devices())],
    }
    assert distributed.error_message(ValueError("bad")) == "error: bad"
    assert distributed.exit_status(1) == 1  # one process: no hard exit
    assert distributed.stop_on_error(RuntimeError("x")) is False


def test_run_devices_of_one_process_are_the_local_ones():
    assert sweep.run_devices(1) == jax.local_devices()[:1]
    assert sweep.run_devices(0) == jax.local_devices()
    with pytest.raises(ValueError, match="but this machine has"):
        sweep.run_devices(len(jax.local_devices()) + 1)
    assert sweep.devices_for_runs(1, 3, local=True) == jax.local_devices()[:1]


def test_clis_take_the_flags(tmp_path):
    flags = ["--coordinator-address", "10.0.0.1:1234", "--num-processes", "2",
             "--process-id", "1", "--heartbeat-timeout-seconds", "30"]  # fmt: skip
    args = train.parse_args(flags)
    assert args.distributed == DistributedArgs(
        coordinator_address="10.0.0.1:1234",
        num_processes=2,
        process_id=1,
        heartbeat_timeout_seconds=30,
    )
    parsed = tyro.cli(evaluate.EvaluateArgs, args=["runs/x", "--distributed", "auto"])
    assert parsed.distributed.distributed == "auto"
    sys.path.insert(0, os.path.join(REPO, "benchmarks"))
    try:
        import train_throughput

        bench = tyro.cli(train_throughput.Args, args=["--distributed", "slurm"])
        assert bench.distributed.distributed == "slurm"
    finally:
        sys.path.remove(os.path.join(REPO, "benchmarks"))
    # A bad combination fails before anything starts, naming the flags.
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        code = train.main(["--num-processes", "2", "--out", str(tmp_path / "x")])
    assert code == 1
    assert "needs --coordinator-address, --process-id as well" in stderr.getvalue()


def test_device_info_records_the_package_versions(monkeypatch):
    import importlib.metadata

    info = distributed.device_info()
    assert info["jax"] == jax.__version__
    assert info["packages"]["mujoco-mjx"] == importlib.metadata.version("mujoco-mjx")
    assert set(info["packages"]) == set(distributed.RECORDED_PACKAGES)
    monkeypatch.setattr(distributed, "RECORDED_PACKAGES", ("no-such-package-jaxsafe",))
    assert distributed.package_versions() == {"no-such-package-jaxsafe": None}
