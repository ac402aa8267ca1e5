"""``--trace-cache on``: the training chunk exported once, deserialised by later runs
instead of traced (jaxsafe.trace_cache)."""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe import trace_cache, train
from tests.probes import metrics_without_timings, tiny_train_config


@pytest.fixture
def cache_dir(tmp_path):
    trace_cache.configure(str(tmp_path / "cache"))
    yield tmp_path / "cache" / trace_cache.SUBDIR
    trace_cache.configure(None)


def test_runs_through_the_trace_cache_equal_a_traced_run(tmp_path, cache_dir):
    # a periodic evaluation (compiled in the background) and the final one
    config = tiny_train_config(eval_interval=32, eval_episodes=4, final_eval_episodes=8,
                               eval_precompile="on")  # fmt: skip
    trace_cache.configure(None)
    plain = train.run(config, str(tmp_path / "plain"), progress=False, tensorboard=False)
    trace_cache.configure(str(tmp_path / "cache"))
    first = train.run(config, str(tmp_path / "first"), progress=False, tensorboard=False)
    second = train.run(config, str(tmp_path / "second"), progress=False, tensorboard=False)
    assert (plain["trace_cache"], first["trace_cache"], second["trace_cache"]) == (
        "off", "written", "read",
    )  # fmt: skip
    # the training chunk and both evaluations, written by the first run, read by the second
    names = sorted(os.listdir(cache_dir))
    assert [os.path.splitext(n)[1] for n in names] == [".exported", ".json"] * 3
    described = [json.load(open(cache_dir / n))["name"] for n in names if n.endswith(".json")]
    assert sorted(described) == [
        "evaluate_4_deterministic_eval", "evaluate_8_deterministic_eval", "train_chunk",
    ]  # fmt: skip
    assert metrics_without_timings(tmp_path / "plain") == metrics_without_timings(tmp_path / "first")
    assert metrics_without_timings(tmp_path / "first") == metrics_without_timings(tmp_path / "second")
    assert plain["mean"] == first["mean"] == second["mean"]


class _Opaque:
    """Static data whose repr names its address, as MJX's contact fields do."""

    def __eq__(self, other):
        return isinstance(other, _Opaque)

    def __hash__(self):
        return 0


@jax.tree_util.register_pytree_node_class
class _Node:
    def __init__(self, x, aux):
        self.x, self.aux = x, aux

    def tree_flatten(self):
        return (self.x,), self.aux

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(children[0], aux)


def _step(node, scale):
    return _Node(node.x * scale + 1.0, node.aux), jnp.sum(node.x)


def test_the_key_follows_config_and_shapes_but_not_addresses(cache_dir):
    args = (_Node(jnp.ones(3), _Opaque()), jnp.float32(2.0))
    same = (_Node(jnp.ones(3), _Opaque()), jnp.float32(5.0))
    assert "at 0x" in str(jax.tree.structure(args))
    base = trace_cache.key("step", {"a": 1}, args)
    assert trace_cache.key("step", {"a": 1}, same) == base  # another process's objects
    assert trace_cache.key("step", {"a": 2}, args) != base
    assert trace_cache.key("other", {"a": 1}, args) != base
    assert trace_cache.key("step", {"a": 1}, (_Node(jnp.ones(4), _Opaque()), 2.0)) != base
    # a time budget or checkpoint setting of a chained --resume: the same entry
    config = {"schedule": {"total_env_steps": 8, "max_train_seconds": 60.0}, "seed": 0}
    key = trace_cache.key("step", config, args)
    later = {"schedule": {"total_env_steps": 8, "max_train_seconds": 500.0},
             "checkpoint": {"checkpoint_minutes": 1.0}, "seed": 0}  # fmt: skip
    assert trace_cache.key("step", later, args) == key
    longer = {"schedule": {"total_env_steps": 9, "max_train_seconds": 60.0}, "seed": 0}
    assert trace_cache.key("step", longer, args) != key


def test_written_and_read_compute_the_traced_function(cache_dir, capsys):
    fn = jax.jit(_step)
    args = (_Node(jnp.arange(3.0), _Opaque()), jnp.float32(2.0))
    expect = fn(*args)
    statuses = []
    for _ in range(2):
        lowered, status = trace_cache.lower(fn, args, name="step", config={}, donate=False)
        out = lowered.compile()(*args)
        np.testing.assert_array_equal(out[0].x, expect[0].x)
        np.testing.assert_array_equal(out[1], expect[1])
        assert isinstance(out[0], _Node)
        statuses.append(status)
    assert statuses == ["written", "read"]
    (entry,) = [n for n in os.listdir(cache_dir) if n.endswith(".exported")]
    with open(cache_dir / entry, "wb") as f:
        f.write(b"cut short")
    lowered, status = trace_cache.lower(fn, args, name="step", config={}, donate=False)
    assert status == "written" and "is unreadable" in capsys.readouterr().err
    np.testing.assert_array_equal(lowered.compile()(*args)[0].x, expect[0].x)


def test_a_program_that_cannot_be_exported_is_traced_as_before(cache_dir, capsys):
    def with_callback(x):
        return jax.pure_callback(lambda v: v * 2, jax.ShapeDtypeStruct((2,), jnp.float32), x)

    fn, args = jax.jit(with_callback), (jnp.ones(2),)
    lowered, status = trace_cache.lower(fn, args, name="cb", config={}, donate=False)
    assert status == "off" and "not exported" in capsys.readouterr().err
    np.testing.assert_array_equal(lowered.compile()(*args), [2.0, 2.0])


def test_teacher_runs_and_an_unset_cache_are_not_cached(cache_dir):
    args = (jnp.ones(2),)
    assert trace_cache.eligible({"teacher": {"run": None}}, args)
    assert not trace_cache.eligible({"teacher": {"run": "runs/teacher"}}, args)
    trace_cache.configure(None)
    assert not trace_cache.eligible({}, args)
    lowered, status = trace_cache.lower(jax.jit(jnp.sin), args, name="s", config={}, donate=False)
    assert status == "off"


def test_trace_cache_on_without_a_compilation_cache_is_refused(tmp_path, capsys):
    argv = ["--trace-cache", "on", "--compilation-cache", "None", "--out", str(tmp_path / "r")]
    assert train.main(argv) == 1
    assert "--trace-cache on keeps its exported programs" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_the_host_only_fields_are_config_fields_that_no_traced_module_reads():
    from jaxsafe.config import TrainConfig, to_dict

    config = to_dict(TrainConfig())
    root = os.path.dirname(trace_cache.__file__)
    traced = ("loop.py", "sweep.py", "evaluation.py", "her.py", "replay.py", "teacher.py")
    sources = "".join(open(os.path.join(root, name)).read() for name in traced)
    for group, fields in trace_cache.HOST_ONLY.items():
        assert isinstance(config[group], dict)
        for field in config[group] if fields == "*" else fields:
            assert field in config[group], (group, field)
            assert field not in sources, (group, field)


def test_compile_only_and_the_background_compile_fill_and_read_the_trace_cache(tmp_path, cache_dir):
    config = tiny_train_config(eval_interval=32, eval_episodes=4, final_eval_episodes=4,
                               eval_precompile="on")  # fmt: skip
    compiled = train.compile_only(config)
    assert compiled["status"] == "compiled"
    written = sorted(os.listdir(cache_dir))
    # the chunk and one evaluation program (periodic and final share 4 episodes)
    assert len(written) == 4
    result = train.run(config, str(tmp_path / "run"), progress=False, tensorboard=False)
    assert result["trace_cache"] == "read" and sorted(os.listdir(cache_dir)) == written
