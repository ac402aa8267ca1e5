"""Checks shared by the ``per_run`` cost-mode tests of the state and the pixel agents
(``tests/algos/test_sac_per_run.py``, ``tests/algos/test_pixel_per_run.py``).

A program is ``init``, ``U`` updates and the evaluation action of one agent; the per_run
agent's program runs once per cost mode unvmapped (one compile: the mode is traced) and
once with all modes vmapped, and run r configured as mode m must equal the dedicated
mode-m agent's program from the same key, batches and update keys.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe.algos.hyperparams import (
    COST_MODE_HYPERPARAMS,
    RUN_COST_MODES,
    cost_mode_hyperparams,
    stack_hyperparams,
)
from jaxsafe.types import Transition

FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
jit = (
    functools.partial(jax.jit, compiler_options=FAST_COMPILE)
    if jax.default_backend() == "cpu"
    else jax.jit
)
"""``jax.jit`` with XLA's cheap CPU pipeline (the programs run once)."""


# Non-default values everywhere, so that a value that leaks into the wrong mode shows:
# reward_weight != 1 (only `reward` may use it), a lagrangian run with its own start and
# step, a safety threshold that splits the selector's candidates.
BASE_VALUES = dict(
    actor_lr=3e-3,
    critic_lr=1e-2,
    alpha_lr=2e-2,
    gamma=0.9,
    critic_tau=0.3,
    encoder_tau=0.6,
    init_temperature=0.2,
    reward_weight=0.7,
    cost_weight=2.0,
    init_lagrange=0.5,
    lagrange_lr=0.05,
    cost_limit=0.1,
    safety_threshold=0.5,
)
"""The base hyper-parameters of the per_run tests (each mode's values go on top)."""


def make_batch(key, obs, batch_size: int, action_dim: int) -> Transition:
    """Random transitions ``[B]``; ``obs(key, lead)`` draws observations ``lead + [...]``."""
    ks = jax.random.split(key, 5)
    return Transition(
        obs=obs(ks[0], (batch_size,)),
        action=jax.random.uniform(ks[1], (batch_size, action_dim), minval=-0.9, maxval=0.9),
        reward=jax.random.normal(ks[2], (batch_size,)),
        cost=(jax.random.uniform(ks[3], (batch_size,)) < 0.5).astype(jnp.float32),
        teacher_reward=jnp.zeros((batch_size,)),
        terminated=jnp.arange(batch_size) % 3 == 0,
        truncated=jnp.zeros((batch_size,), bool),
        next_obs=obs(ks[4], (batch_size,)),
    )


def make_inputs(obs, batch_size: int, action_dim: int, updates: int, eval_obs: int) -> tuple:
    """The program inputs ``(key, batches [U], update_keys [U], obs [eval_obs], eval_key)``."""
    batches = jax.vmap(lambda key: make_batch(key, obs, batch_size, action_dim))(
        jax.random.split(jax.random.PRNGKey(4), updates)
    )
    return (
        jax.random.PRNGKey(3),
        batches,
        jax.random.split(jax.random.PRNGKey(5), updates),
        obs(jax.random.PRNGKey(6), (eval_obs,)),
        jax.random.PRNGKey(7),
    )


def make_program(agent):
    """``(key, hparams, batches [U], update_keys [U], obs, eval_key) -> (state, metrics [U],
    eval action, deterministic action)``: init, ``U`` updates, ``eval_act`` and
    ``act(..., deterministic=True)`` at ``obs``."""

    def program(key, hparams, batches, update_keys, obs, eval_key):
        def step(state, inputs):
            batch, update_key = inputs
            return agent.update(state, batch, hparams, update_key)

        state, metrics = jax.lax.scan(step, agent.init(key, hparams), (batches, update_keys))
        eval_action = agent.eval_act(state, obs, eval_key, hparams)
        return state, metrics, eval_action, agent.act(state, obs, eval_key, True)

    return program


def mode_hyperparams(base, mode: str):
    """``base`` with the traced values that make a per_run run act as ``mode``."""
    return base.replace(**{k: jnp.float32(v) for k, v in cost_mode_hyperparams(mode).items()})


def run_single(agent, base, inputs, modes=RUN_COST_MODES) -> dict:
    """The unvmapped program of the per_run ``agent`` (compiled once), per mode."""
    program = jit(make_program(agent))
    return {mode: program(inputs[0], mode_hyperparams(base, mode), *inputs[1:]) for mode in modes}


def run_vmapped(agent, base, inputs, modes=RUN_COST_MODES):
    """All ``modes`` in ONE vmapped program of the per_run ``agent`` (shared key, batches,
    update keys, obs and eval key; run r has mode ``modes[r]``)."""
    hparams = stack_hyperparams([mode_hyperparams(base, mode) for mode in modes])
    key, batches, update_keys, obs, eval_key = inputs
    program = jax.vmap(make_program(agent), in_axes=(None, 0, None, None, None, None))
    return jit(program)(key, hparams, batches, update_keys, obs, eval_key)


def _close(a, b, name, rtol, atol):
    leaves_a, tree_a = jax.tree.flatten(a)
    leaves_b, tree_b = jax.tree.flatten(b)
    assert tree_a == tree_b, name
    for x, y in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol, err_msg=name)


def assert_run_matches(per_run, dedicated, mode, base, rtol, atol):
    """Run of the per_run agent == the dedicated agent: every field the dedicated state
    has, every metric it reports, the evaluation action; the multiplier as the mode says."""
    states, metrics, eval_actions, _ = per_run
    state, dedicated_metrics, dedicated_eval, _ = dedicated
    close = functools.partial(_close, rtol=rtol, atol=atol)
    for field in dataclasses.fields(state):
        value = getattr(state, field.name)
        if field.name != "lagrange" and value is not None:
            close(getattr(states, field.name), value, field.name)
    if state.lagrange is not None:  # lagrangian: learned from its own init_lagrange / lr
        close(states.lagrange, state.lagrange, "lagrange")
        assert float(state.lagrange.multiplier) != float(base.init_lagrange)
    else:  # fixed: 1 for safety_training, 0 for the others, exactly
        expected = COST_MODE_HYPERPARAMS[mode]["init_lagrange"]
        assert float(states.lagrange.multiplier) == expected
    assert set(dedicated_metrics) <= set(metrics)
    for key, values in dedicated_metrics.items():
        close(metrics[key], values, key)
    close(eval_actions, dedicated_eval, "eval_act")


def assert_mode_matches(single, vmapped, agent, base, inputs, mode, modes, single_tol, vmap_tol):
    """The dedicated ``agent`` (cost mode ``mode``) against the unvmapped per_run program of
    ``mode`` (``single``, tolerances ``single_tol = (rtol, atol)``) and run ``mode`` of the
    vmapped one (``vmap_tol``; batched matmuls and convolutions round differently)."""
    dedicated = jit(make_program(agent))(inputs[0], base, *inputs[1:])
    assert_run_matches(single[mode], dedicated, mode, base, *single_tol)
    run = modes.index(mode)
    vmapped_run = jax.tree.map(lambda x: x[run], vmapped)
    assert_run_matches(vmapped_run, dedicated, mode, base, *vmap_tol)


def assert_modes_differ(vmapped, modes=RUN_COST_MODES, fields=("actor", "critic")):
    """The equivalence is not vacuous: the runs of the vmapped program train different
    ``fields``, except safety_evaluation, which trains as none (identically) and differs in
    its evaluation action; only it evaluates with the selector, the others with tanh(mu)."""
    states, _, eval_actions, deterministic = vmapped
    leaves = jax.tree.leaves(tuple(getattr(states, f) for f in fields))
    params = jnp.concatenate([x.reshape(len(modes), -1) for x in leaves], axis=1)
    for i in range(len(modes)):
        for j in range(i):
            gap = float(jnp.max(jnp.abs(params[i] - params[j])))
            if {modes[i], modes[j]} == {"none", "safety_evaluation"}:
                assert gap == 0.0
            else:
                assert gap > 1e-3, (modes[i], modes[j], gap)
    for i, mode in enumerate(modes):
        same = np.allclose(eval_actions[i], deterministic[i], rtol=1e-6, atol=1e-7)
        assert same == (mode != "safety_evaluation"), mode
