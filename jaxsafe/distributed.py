"""Several processes (hosts) in one program: ``jax.distributed`` and the host-side helpers.

Off by default: a single process needs none of this, and every helper here then is the
plain single-process operation (``jax.device_get``, a no-op barrier, ...).

With ``--coordinator-address HOST:PORT --num-processes N --process-id I`` (the argument
names of ``jax.distributed.initialize``), or ``--distributed auto`` on a cluster JAX
detects (SLURM, Open MPI, TPU pods; ``--distributed slurm`` etc. names the method),
:func:`initialize` starts JAX's distributed runtime before the backend. Then:

- the runs (seeds x grid x cost modes) are split over one global mesh of every
  process's devices (:func:`jaxsafe.sweep.run_devices`: process 0's first, then process 1's, ...;
  each process contributes its first ``--devices`` local devices, 0: all), so process
  ``p`` holds a contiguous block of runs; each process runs its share, and nothing
  crosses devices inside a chunk;
- between chunks, the host values the loop needs (metrics, NaN flags, evaluation
  results) are gathered to every process (:func:`to_host`), so all processes take the
  same decisions; only process 0 (:func:`is_primary`) writes the run directory's
  files (config.json, metrics.jsonl, tb/, final.json, evaluation.json, best actors'
  meta.json); orbax writes the checkpoints in its multi-process mode (each process its
  own shards, into the same directory: ``--out`` must be on a file system every
  process sees);
- a process that dies is found by the coordination service's heartbeat: the others
  stop within about ``--heartbeat-timeout-seconds`` (a collective that reaches the dead
  process fails at once on CPU/gloo; the runtime aborts the survivors otherwise).

On the CPU backend the cross-process collectives are gloo's (``--cpu-collectives``).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import platform
import re
from dataclasses import dataclass
from typing import Any, Literal

import jax
import numpy as np

_ADDRESS = re.compile(r"^\[?[A-Za-z0-9_.:-]+\]?:\d{1,5}$")


@dataclass(frozen=True)
class DistributedArgs:
    """Multi-process options (``jax.distributed.initialize``); all absent: one process."""

    distributed: str | None = None
    """``auto``: let JAX detect the cluster (SLURM, Open MPI, TPU, ...); or the name
    of a JAX cluster detection method (``slurm``, ``ompi``, ``mpi4py``, ...). The
    flags below override what is detected. Absent: multi-process only if
    --coordinator-address/--num-processes/--process-id are given."""
    coordinator_address: str | None = None
    """HOST:PORT of process 0, where it starts the coordination service."""
    num_processes: int | None = None
    """Number of processes of the job."""
    process_id: int | None = None
    """This process's index, 0 .. num_processes - 1."""
    local_device_ids: tuple[int, ...] | None = None
    """Restrict this process to these local GPUs (JAX's default: all; under SLURM
    or Open MPI on GPUs one per process)."""
    heartbeat_timeout_seconds: int = 100
    """A process that sends no heartbeat for this long counts as dead: the others stop."""
    initialization_timeout: int = 300
    """Seconds to wait for all processes to connect to the coordinator."""
    shutdown_timeout_seconds: int = 300
    """Seconds a finishing process waits for the others to finish too."""
    cpu_collectives: Literal["gloo", "mpi", "none"] = "gloo"
    """Cross-process collectives of the CPU backend (the CPU-only jobs and tests)."""

    @property
    def requested(self) -> bool:
        """Whether these options ask for several processes."""
        explicit = (self.coordinator_address, self.num_processes, self.process_id)
        return self.distributed is not None or any(v is not None for v in explicit)


def validate(args: DistributedArgs) -> None:
    """Raises ValueError naming the bad flag value."""
    if args.distributed is not None and not args.distributed.strip():
        raise ValueError("--distributed must be 'auto' or a JAX cluster detection method")
    address = args.coordinator_address
    if address is not None and not _ADDRESS.match(address):
        raise ValueError(
            f"--coordinator-address {address!r}: expected HOST:PORT (e.g. 10.0.0.1:1234)"
        )
    if args.num_processes is not None and args.num_processes < 1:
        raise ValueError(f"--num-processes must be >= 1, got {args.num_processes}")
    if args.process_id is not None:
        if args.process_id < 0:
            raise ValueError(f"--process-id must be >= 0, got {args.process_id}")
        if args.num_processes is not None and args.process_id >= args.num_processes:
            raise ValueError(
                f"--process-id {args.process_id} must be < --num-processes "
                f"{args.num_processes} (ids are 0 .. {args.num_processes - 1})"
            )
    if args.distributed is None and args.requested:
        missing = [
            flag
            for flag, value in (
                ("--coordinator-address", args.coordinator_address),
                ("--num-processes", args.num_processes),
                ("--process-id", args.process_id),
            )
            if value is None
        ]
        if missing:
            raise ValueError(
                f"multi-process mode needs {', '.join(missing)} as well (or --distributed "
                "auto on a cluster that JAX detects, e.g. SLURM)"
            )
    for name in ("heartbeat_timeout_seconds", "initialization_timeout", "shutdown_timeout_seconds"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")


def initialize(args: DistributedArgs) -> bool:
    """Starts ``jax.distributed`` if ``args`` ask for it; returns whether it is on.

    Must run before anything creates a JAX array or asks for devices (the backend then
    starts with the other processes' devices). Raises ValueError for bad flags (and, from
    JAX, when the cluster cannot be detected or the coordinator is not reached within
    ``initialization_timeout``).
    """
    validate(args)
    if not args.requested:
        return False
    if args.cpu_collectives != "none":
        jax.config.update("jax_cpu_collectives_implementation", args.cpu_collectives)
    method = None if args.distributed in (None, "auto") else args.distributed
    jax.distributed.initialize(
        coordinator_address=args.coordinator_address,
        num_processes=args.num_processes,
        process_id=args.process_id,
        local_device_ids=list(args.local_device_ids) if args.local_device_ids else None,
        cluster_detection_method=method,
        initialization_timeout=args.initialization_timeout,
        heartbeat_timeout_seconds=args.heartbeat_timeout_seconds,
        shutdown_timeout_seconds=args.shutdown_timeout_seconds,
    )
    return True


def is_primary() -> bool:
    """Process 0, the one that writes the run directory's files."""
    return jax.process_index() == 0


RECORDED_PACKAGES = ("jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "orbax-checkpoint")
"""The packages whose versions :func:`device_info` records (besides jax)."""


def package_versions() -> dict[str, str | None]:
    """``{package: version}`` of :data:`RECORDED_PACKAGES` (None: not installed)."""
    versions: dict[str, str | None] = {}
    for name in RECORDED_PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def device_info() -> dict[str, Any]:
    """The default JAX device and the software around it: platform, device kind, device
    count, CPU count, jax, Python and package versions, ``XLA_FLAGS`` (for every results
    file)."""
    device = jax.devices()[0]
    return {
        "platform": device.platform,
        "device_kind": device.device_kind,
        "num_devices": jax.device_count(),
        "jax": jax.__version__,
        "packages": package_versions(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def describe() -> dict[str, Any]:
    """``{"num_processes", "process_devices"}`` for config.json / final.json."""
    counts: dict[int, int] = {}
    for device in jax.devices():
        counts[device.process_index] = counts.get(device.process_index, 0) + 1
    return {
        "num_processes": jax.process_count(),
        "process_devices": [counts[p] for p in sorted(counts)],
    }


def to_host(tree: Any) -> Any:
    """``jax.device_get`` that also works for arrays split over several processes.

    Leaves that this process cannot address are gathered from the processes that hold
    them (one collective for the whole tree; every process must call it at the same
    point); the others are copied as ``jax.device_get`` does. Returns numpy leaves.
    """
    leaves, treedef = jax.tree.flatten(tree)
    remote = [
        i
        for i, x in enumerate(leaves)
        if isinstance(x, jax.Array) and not x.is_fully_addressable and not x.is_fully_replicated
    ]
    host = [None] * len(leaves)
    if remote:
        gathered = _replicate(tuple(leaves[i] for i in remote))
        for i, x in zip(remote, gathered, strict=True):
            host[i] = np.asarray(x.addressable_data(0))
    for i, x in enumerate(leaves):
        if host[i] is None:
            if isinstance(x, jax.Array) and not x.is_fully_addressable:
                host[i] = np.asarray(x.addressable_data(0))  # replicated: any copy
            else:
                host[i] = np.asarray(jax.device_get(x))
    return jax.tree.unflatten(treedef, host)


def _replicate(arrays: tuple[jax.Array, ...]) -> tuple[jax.Array, ...]:
    def replicated(x: jax.Array) -> jax.sharding.Sharding:
        mesh = getattr(x.sharding, "mesh", None)
        if mesh is None:
            devices = sorted(x.sharding.device_set, key=lambda d: d.id)
            mesh = jax.sharding.Mesh(np.asarray(devices), ("all",))
        return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())

    shardings = tuple(replicated(x) for x in arrays)
    return jax.jit(lambda *xs: xs, out_shardings=shardings)(*arrays)


def _gather_local(value: np.ndarray) -> np.ndarray:
    """``[P, ...]``: every process's ``value`` (same shape and dtype on all)."""
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(np.asarray(value)))


def any_process(flag: bool) -> bool:
    """True on every process if ``flag`` is True on any (a collective; one process: flag)."""
    if jax.process_count() == 1:
        return bool(flag)
    return bool(np.any(_gather_local(np.asarray([bool(flag)]))))


def primary_value(value: float) -> float:
    """Process 0's ``value`` on every process (e.g. a wall-clock decision)."""
    if jax.process_count() == 1:
        return float(value)
    return float(_gather_local(np.asarray([float(value)], np.float64))[0, 0])


def check_same(value: Any, what: str) -> None:
    """Raises ValueError on every process if the JSON of ``value`` differs between them.

    E.g. the config: processes started with different flags would otherwise train
    different programs and wait for each other forever.
    """
    if jax.process_count() == 1:
        return
    text = json.dumps(value, sort_keys=True, default=str)
    digest = np.frombuffer(hashlib.sha256(text.encode()).digest(), np.uint8)
    digests = _gather_local(digest)
    differ = [p for p in range(len(digests)) if not np.array_equal(digests[p], digests[0])]
    if differ:
        raise ValueError(
            f"the {what} of process(es) {differ} differ from process 0's: start every "
            "process with the same flags"
        )


def barrier(name: str) -> None:
    """All processes wait here for each other (one process: nothing)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def error_message(error: BaseException) -> str:
    """``error: ...`` for a CLI; with several processes it names this process, and an
    error of a collective says that another process may have failed."""
    if jax.process_count() == 1:
        return f"error: {error}"
    where = f"process {jax.process_index()} of {jax.process_count()}"
    text = str(error)
    if any(word in text for word in ("Gloo", "NCCL", "heartbeat", "Connection reset")):
        text += " (another process probably failed or was stopped: see its log)"
    return f"error ({where}): {text}"


def stop_on_error(error: BaseException) -> bool:
    """With several processes: prints ``error`` (traceback and :func:`error_message`) and
    ends this process at once (status 1); one process: returns False (re-raise it)."""
    if jax.process_count() == 1:
        return False
    import sys
    import traceback

    traceback.print_exception(error, file=sys.stderr)
    print(error_message(error), file=sys.stderr)
    exit_status(1)
    return True  # not reached


def exit_status(code: int, at_once: bool = False) -> int:
    """A CLI's exit status; after an error (or a Ctrl-C) with several processes, or with
    ``at_once`` (a computation still running that the interpreter's exit would wait
    for), exits at once.

    JAX's normal shutdown would wait for every process at a barrier (up to
    ``--shutdown-timeout-seconds``), which a failed or stopped process never reaches.
    Stops that all processes agreed on (a signal seen by :func:`any_process` after a
    chunk) return their status normally instead.
    """
    if code != 0 and (at_once or jax.process_count() > 1):
        import sys

        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code
