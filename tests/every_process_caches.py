"""``python -m tests.every_process_caches MODULE ARGS``: ``python -m MODULE ARGS`` with the
tests' persistent compilation cache, written by every process of a multi-process job.

JAX writes cache entries from process 0 only (``jax._src.compiler._cache_write``), and the
other processes' programs have other cache keys (on the CPU backend, process 1's
``jit_train_chunk`` never has process 0's key), so process 1 of every 2-process job of
:mod:`tests.multi_process_check` compiled its programs again on each suite run. Here every
process writes its own entries (different keys, so no two processes write one file); the
programs and what the jobs check are unchanged. Without the private hook (another JAX),
processes other than 0 compile as before.
"""

from __future__ import annotations

import inspect
import runpy
import sys
import warnings

import jax

CACHE_DIR = "/tmp/jaxsafe_test_jax_cache"


def _parameters(function) -> tuple[str, ...]:
    return tuple(inspect.signature(function).parameters)


def write_from_every_process() -> bool:
    """Lets processes other than 0 write their cache entries; False if JAX has no hook."""
    try:
        from jax._src import compilation_cache, compiler, distributed
    except ImportError:
        return False
    original = getattr(compiler, "_cache_write", None)
    put = getattr(compilation_cache, "put_executable_and_time", None)
    # Only the signatures this wrapper was written against (another JAX: no patch).
    if original is None or put is None or (_parameters(original), _parameters(put)) != (
        ("cache_key", "compile_time_secs", "module_name", "backend", "executable",
         "host_callbacks"),
        ("cache_key", "module_name", "executable", "backend", "compile_time"),
    ):  # fmt: skip
        return False

    def cache_write(cache_key, compile_time_secs, module_name, backend, executable, callbacks):
        if (
            distributed.global_state.process_id == 0
            or callbacks
            or compile_time_secs < jax.config.jax_persistent_cache_min_compile_time_secs
        ):
            return original(
                cache_key, compile_time_secs, module_name, backend, executable, callbacks
            )
        try:
            compilation_cache.put_executable_and_time(
                cache_key, module_name, executable, backend, int(compile_time_secs)
            )
        except Exception as error:  # a cache problem must not fail the job
            warnings.warn(f"cache entry for {module_name!r} not written: {error}", stacklevel=1)
        return None

    compiler._cache_write = cache_write
    return True


def main(argv: list[str]) -> None:
    module, args = argv[0], argv[1:]
    jax.config.update("jax_compilation_cache_dir", CACHE_DIR)  # also for jaxsafe.evaluate
    write_from_every_process()
    sys.argv = [module, *args]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main(sys.argv[1:])
