"""``FetchConfig.solver_loop``: MJX's Newton loop as a fixed-trip loop (jaxsafe.envs.solver_loop)."""

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsafe.envs as E
from jaxsafe.envs import solver_loop

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "benchmarks"))
import profile_phases  # noqa: E402  (its count of loops with and without a trip count)


def test_masked_loop_is_the_while_loop_when_it_ends_in_time():
    cond, body = (lambda x: x < 10), (lambda x: x + 3)
    assert int(jax.lax.while_loop(cond, body, 0)) == 12
    assert int(solver_loop.masked_loop(cond, body, 0, 4)) == 12  # 4 trips, the last kept
    assert int(solver_loop.masked_loop(cond, body, 0, 9)) == 12
    assert int(solver_loop.masked_loop(cond, body, 11, 3)) == 11  # never entered
    assert int(solver_loop.masked_loop(cond, body, 0, 2)) == 6  # cut short: documented
    batched = jax.vmap(lambda x: solver_loop.masked_loop(cond, body, x, 5))
    np.testing.assert_array_equal(batched(jnp.array([0, 5, 10])), [12, 11, 10])


def _rollout(loop: str):
    env = E.vmap_env(E.make("FetchPush", solver_loop=loop))
    keys = jax.random.split(jax.random.PRNGKey(3), 3)

    def run(state):
        def body(s, k):
            a = jax.random.uniform(k, (2, 4), minval=-1.0, maxval=1.0)
            return env.step(s, a), ()

        return jax.lax.scan(body, state, keys)[0]

    state = env.reset(jax.random.split(jax.random.PRNGKey(0), 2))
    # XLA's backend optimisations off: 5 s less of compile each; both loops alike
    compiled = jax.jit(run).lower(state).compile({"xla_backend_optimization_level": 0})
    return compiled(state), profile_phases.inner_loops(compiled.as_text())


def test_fixed_loop_gives_the_while_loops_physics_without_a_dynamic_loop():
    """Three vmapped FetchPush steps (the block rests on the table: contact rows) from the
    same start and actions: the same state with either loop, and the fixed program has no
    while loop of unknown trip count left (each Newton loop became one with a known count)."""
    plain, plain_loops = _rollout("while")
    fixed, fixed_loops = _rollout("fixed")
    assert plain_loops["dynamic"] >= 1, plain_loops  # MJX's Newton loop (one per substep)
    assert fixed_loops["dynamic"] == 0, fixed_loops
    known = "known_trip_count"
    assert fixed_loops[known] == plain_loops[known] + plain_loops["dynamic"]
    # the same operations on the same values: bit for bit (measured on the CPU)
    for a, b in zip(jax.tree.leaves(fixed), jax.tree.leaves(plain), strict=True):
        np.testing.assert_array_equal(a, b)


def test_bad_solver_loops_are_refused_with_the_allowed_values():
    with pytest.raises(ValueError, match=r"solver_loop='for' is not allowed; choose one of \['while', 'fixed'\]"):
        E.make("FetchReach", solver_loop="for")
    with pytest.raises(ValueError, match="solver_loop='fixed' needs physics_impl='jax'"):
        solver_loop.check_solver_loop("fixed", "warp")
    solver_loop.check_solver_loop("while", "warp")


def test_fixed_raises_when_no_newton_loop_was_traced():
    with pytest.raises(RuntimeError, match="found no Newton loop"):
        with solver_loop.fixed(4):
            jnp.zeros(3).block_until_ready()
    with solver_loop.fixed(1):  # one iteration: MJX runs the body once, no loop
        pass
