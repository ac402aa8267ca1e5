"""``--eval-precompile``: the evaluations compile in a background thread while training
chunks run, so that the trainer's calls of them compile nothing."""

from __future__ import annotations

import functools
import os
import threading

import jax
import pytest

from jaxsafe import precompile, train
from jaxsafe import program as program_lib
from tests.probes import metrics_without_timings, tiny_train_config

jax.config.update("jax_compilation_cache_dir", os.path.join("/tmp", "jaxsafe_test_jax_cache"))

# Lowering precedes every compile, also one read from the persistent compilation cache;
# a call that finds its program in the in-memory cache lowers nothing.
COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)
_main_thread_compiles: list[str] = []


def _listener(event: str, duration: float, **_) -> None:
    if event in COMPILE_EVENTS and threading.current_thread() is threading.main_thread():
        _main_thread_compiles.append(event)


jax.monitoring.register_event_duration_secs_listener(_listener)


def _counting_evaluators(monkeypatch) -> list[tuple[str, int]]:
    """Wraps every evaluation function the trainer makes; returns the list of its calls
    as ``(prefix and episodes, compile events in the call)``."""
    calls: list[tuple[str, int]] = []
    make = program_lib.make_evaluator

    def make_counting(*args, **kwargs):
        evaluator = make(*args, **kwargs)

        @functools.cache
        def counting(episodes: int, policy: str, prefix: str):
            fn = evaluator(episodes, policy, prefix)

            def call(*call_args):
                before = len(_main_thread_compiles)
                out = jax.block_until_ready(fn(*call_args))
                calls.append((f"{prefix}/{episodes}", len(_main_thread_compiles) - before))
                return out

            call.lower = fn.lower
            return call

        return counting

    monkeypatch.setattr(program_lib, "make_evaluator", make_counting)
    return calls


def _tiny(choice: str):
    # 4 chunks of 16 env steps; periodic evaluations at 32 and 64 (4 episodes), then the
    # final evaluation (8 episodes: another program).
    return tiny_train_config(
        eval_interval=32, eval_episodes=4, final_eval_episodes=8, num_eval_envs=4,
        eval_precompile=choice,
    )  # fmt: skip


def test_precompiled_evaluations_compile_nothing_when_called(monkeypatch, tmp_path):
    calls = _counting_evaluators(monkeypatch)
    final_on = train.run(_tiny("on"), str(tmp_path / "on"), progress=False)
    assert [name for name, _ in calls] == ["eval/4", "eval/4", "eval/8"]
    assert all(count == 0 for _, count in calls), calls
    # Off: the first call of each program compiles it (as before); the results agree.
    calls.clear()
    final_off = train.run(_tiny("off"), str(tmp_path / "off"), progress=False)
    (_, first), (_, second), (_, last) = calls
    assert first > 0 and second == 0 and last > 0
    assert final_on["runs"] == final_off["runs"]
    assert metrics_without_timings(tmp_path / "on") == metrics_without_timings(tmp_path / "off")


def test_auto_is_off_on_cpu_and_bad_values_are_named():
    assert jax.default_backend() == "cpu"
    assert not precompile.enabled("auto") and precompile.enabled("on")
    assert not precompile.enabled("off")
    with pytest.raises(ValueError, match=r"'sometimes'.*\['auto', 'on', 'off'\]"):
        tiny_train_config(eval_precompile="sometimes")
    with pytest.raises(ValueError, match=r"'sometimes'.*\['auto', 'on', 'off'\]"):
        precompile.enabled("sometimes")


def test_a_failed_background_compile_leaves_a_note_and_the_call_compiles(capsys):
    def bad(x):
        raise RuntimeError("no program here")

    fn = jax.jit(lambda x: x + 1)
    precompiler = precompile.Precompiler()
    assert precompiler.submit(jax.jit(bad), "broken program", jax.numpy.ones(2))
    assert precompiler.submit(fn, "good program", jax.numpy.ones(3))
    assert not precompiler.submit(lambda x: x, "plain function", 1)  # no lower: skipped
    precompiler.start()
    precompiler.wait(fn)
    assert capsys.readouterr().err == ""
    precompiler.wait(precompiler._jobs[0].fn)
    precompiler.wait(precompiler._jobs[0].fn)  # the note comes once
    err = capsys.readouterr().err
    assert err.count("note:") == 1
    assert "broken program" in err and "RuntimeError: no program here" in err
