"""benchmarks/profile_phases.py: the kernel count of a compiled program (known values)."""

import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "benchmarks"))
import profile_phases  # noqa: E402

HLO = """HloModule m

%fused_add (p0: f32[4], p1: f32[4]) -> f32[4] {
  %p0 = f32[4]{0} parameter(0)
  %p1 = f32[4]{0} parameter(1)
  ROOT %add.1 = f32[4]{0} add(%p0, %p1), metadata={op_name="jit(f)/critic_update/add"}
}

%body (c: f32[4]) -> f32[4] {
  %c = f32[4]{0} parameter(0)
  %copy.1 = f32[4]{0} copy(%c)
  ROOT %fusion.1 = f32[4]{0} fusion(%copy.1, %c), kind=kLoop, calls=%fused_add, metadata={op_name="jit(f)/actor_update/add"}
}

%cond (c: f32[4]) -> pred[] {
  %c = f32[4]{0} parameter(0)
  ROOT %lt = pred[] constant(true)
}

ENTRY %main (x: f32[4]) -> f32[4] {
  %x = f32[4]{0} parameter(0)
  %dot.3 = f32[4]{0} custom-call(%x), custom_call_target="__cublas$gemm", metadata={op_name="jit(f)/critic_update/dot"}
  ROOT %w = f32[4]{0} while(%dot.3), condition=%cond, body=%body
}
"""


def test_kernel_ops_counts_launching_ops_outside_fusion_bodies():
    # The fusion body's add runs inside the fusion's kernel; parameter/constant/while launch
    # nothing; the loop body's copy and fusion and the entry's custom call launch one each.
    every = profile_phases.kernel_ops(HLO, per_iteration=False)
    assert sorted((op, profile_phases.update_phase(name)) for _, op, name in every) == [
        ("copy", "other"),
        ("custom-call", "critic_update"),
        ("fusion", "actor_update"),
    ]
    # One iteration of the loop runs the body's two; the entry's custom call runs once.
    ops = profile_phases.kernel_ops(HLO)
    assert sorted(op for _, op, _ in ops) == ["copy", "fusion"]


class _Compiled:
    def as_text(self):
        return HLO


def test_count_kernels_splits_by_kind_opcode_and_phase(tmp_path):
    counts, phase_of = profile_phases.count_kernels(_Compiled(), profile_phases.update_phase)
    assert counts == {
        "kernels": 2,
        "by_kind": {"other": 1, "fusion": 1},
        "by_opcode": {"copy": 1},
        "kernels_outside_loop": 1,
        "inner_loops": {"known_trip_count": 0, "dynamic": 0},
        "by_phase": {"other": 1, "actor_update": 1},
    }
    assert phase_of["fusion.1"] == "actor_update"
    profile_phases.save_hlo(str(tmp_path / "hlo"), "update", _Compiled())
    assert (tmp_path / "hlo" / "update.hlo").read_text() == HLO
    profile_phases.save_hlo(None, "update", _Compiled())  # no directory: writes nothing


def test_a_compiled_scan_has_at_least_its_fusions_counted():
    seconds, compiled, _ = profile_phases.time_scan(lambda c: jnp.tanh(c) * 2.0 + c, jnp.ones(8), 3)
    counts, _ = profile_phases.count_kernels(compiled)
    assert seconds > 0 and counts["kernels"] >= 1
    assert sum(counts["by_kind"].values()) == counts["kernels"]
    assert jax.devices()[0].platform == "cpu"


NESTED = """HloModule m

%inner_body (c: f32[4]) -> f32[4] {
  %c = f32[4]{0} parameter(0)
  ROOT %n = f32[4]{0} negate(%c)
}

%inner_cond (c: f32[4]) -> pred[] {
  %c = f32[4]{0} parameter(0)
  ROOT %t = pred[] constant(true)
}

%body (c: f32[4]) -> f32[4] {
  %c = f32[4]{0} parameter(0)
  %fixed = f32[4]{0} while(%c), condition=%inner_cond, body=%inner_body, backend_config={"known_trip_count":{"n":"20"}}
  ROOT %open = f32[4]{0} while(%fixed), condition=%inner_cond, body=%inner_body
}

%cond (c: f32[4]) -> pred[] {
  %c = f32[4]{0} parameter(0)
  ROOT %lt = pred[] constant(true)
}

ENTRY %main (x: f32[4]) -> f32[4] {
  %x = f32[4]{0} parameter(0)
  ROOT %w = f32[4]{0} while(%x), condition=%cond, body=%body, backend_config={"known_trip_count":{"n":"3"}}
}
"""


def test_inner_loops_split_by_known_trip_count():
    # The timed scan's own loop (in the entry) is not counted; of the two loops in its
    # body, one has a known trip count and one does not.
    assert profile_phases.inner_loops(NESTED) == {"known_trip_count": 1, "dynamic": 1}
    assert profile_phases.inner_loops(HLO) == {"known_trip_count": 0, "dynamic": 0}
    step = jax.jit(lambda x: jax.lax.while_loop(lambda c: c[0] < 5.0, lambda c: c + 1.0, x))
    _, compiled, _ = profile_phases.time_scan(step, jnp.zeros(2), 2)
    assert profile_phases.count_kernels(compiled)[0]["inner_loops"]["dynamic"] == 1
