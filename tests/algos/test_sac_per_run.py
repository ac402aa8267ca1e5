"""SAC's ``per_run`` cost mode: run r configured as mode m == the dedicated mode-m agent.

One vmapped ``per_run`` program trains the five cost modes side by side (each run with
``cost_mode_hyperparams(m)``); each run must match, after a few updates, the agent built
with ``cost_mode=m`` from the same key, batches and update keys: actor, critics, targets,
temperature, multiplier, metrics and the evaluation action (float tolerance: vmapped
matmuls may round differently).

Compile budget: one vmapped per_run program and one program per dedicated mode (tiny
networks, XLA's cheap CPU pipeline).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe.algos import safety
from jaxsafe.algos.hyperparams import (
    COST_MODE_HYPERPARAMS,
    PER_RUN,
    RUN_COST_MODES,
    cost_mode_hyperparams,
    default_hyperparams,
    stack_hyperparams,
)
from jaxsafe.algos.pixel_sac import PixelSACConfig
from jaxsafe.algos.sac import SACConfig, make_sac
from jaxsafe.types import Transition

OBS, A, B = 3, 2, 8
UPDATES = 4
TINY = {"obs_dim": OBS, "action_dim": A, "feature_dim": 4, "hidden_dims": (8,)}

_FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
jit = (
    functools.partial(jax.jit, compiler_options=_FAST_COMPILE)
    if jax.default_backend() == "cpu"
    else jax.jit
)

# Non-default values everywhere, so that a value that leaks into the wrong mode shows:
# reward_weight != 1 (only `reward` may use it), a lagrangian run with its own start and
# step, a safety threshold that splits the selector's candidates.
BASE = default_hyperparams(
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


def make_batch(key):
    ks = jax.random.split(key, 5)
    return Transition(
        obs=jax.random.normal(ks[0], (B, OBS)),
        action=jax.random.uniform(ks[1], (B, A), minval=-0.9, maxval=0.9),
        reward=jax.random.normal(ks[2], (B,)),
        cost=(jax.random.uniform(ks[3], (B,)) < 0.5).astype(jnp.float32),
        teacher_reward=jnp.zeros((B,)),
        terminated=jnp.arange(B) % 3 == 0,
        truncated=jnp.zeros((B,), bool),
        next_obs=jax.random.normal(ks[4], (B, OBS)),
    )


def make_program(agent):
    """``(key, hparams, batches [U], update_keys [U], obs, eval_key) -> (state, metrics [U],
    eval action)``: init, ``U`` updates, one evaluation action."""

    def program(key, hparams, batches, update_keys, obs, eval_key):
        def step(state, inputs):
            batch, update_key = inputs
            return agent.update(state, batch, hparams, update_key)

        state, metrics = jax.lax.scan(step, agent.init(key, hparams), (batches, update_keys))
        return state, metrics, agent.eval_act(state, obs, eval_key, hparams)

    return program


INPUTS = (
    jax.random.PRNGKey(3),
    jax.vmap(make_batch)(jax.random.split(jax.random.PRNGKey(4), UPDATES)),
    jax.random.split(jax.random.PRNGKey(5), UPDATES),
    jax.random.normal(jax.random.PRNGKey(6), (5, OBS)),
    jax.random.PRNGKey(7),
)


def _as_arrays(mode):
    return {k: jnp.float32(v) for k, v in cost_mode_hyperparams(mode).items()}


def _hparams(mode):
    return BASE.replace(**_as_arrays(mode))


PER_RUN_AGENT = make_sac(SACConfig(**TINY, cost_mode=PER_RUN))


@pytest.fixture(scope="module")
def per_run_single():
    """The unvmapped per_run program (compiled once: the mode is traced), per mode."""
    program = jit(make_program(PER_RUN_AGENT))
    return {mode: program(INPUTS[0], _hparams(mode), *INPUTS[1:]) for mode in RUN_COST_MODES}


@pytest.fixture(scope="module")
def per_run_results():
    """All five modes in ONE vmapped per_run program (shared key, batches and keys)."""
    hparams = stack_hyperparams([_hparams(mode) for mode in RUN_COST_MODES])
    key, batches, update_keys, obs, eval_key = INPUTS
    program = jax.vmap(make_program(PER_RUN_AGENT), in_axes=(None, 0, None, None, None, None))
    return jit(program)(key, hparams, batches, update_keys, obs, eval_key)


def _close(a, b, name, rtol, atol):
    leaves_a, tree_a = jax.tree.flatten(a)
    leaves_b, tree_b = jax.tree.flatten(b)
    assert tree_a == tree_b, name
    for x, y in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol, err_msg=name)


def assert_run_matches(per_run, dedicated, mode, rtol, atol):
    """Run of the per_run agent == the dedicated agent: every field the dedicated state
    has, every metric it reports, the evaluation action; the multiplier as the mode says."""
    states, metrics, eval_actions = per_run
    state, dedicated_metrics, dedicated_eval = dedicated
    close = functools.partial(_close, rtol=rtol, atol=atol)
    for field in ("actor", "critic", "critic_target", "log_alpha", "update_step"):
        close(getattr(states, field), getattr(state, field), field)
    if state.cost_critic is not None:
        close(states.cost_critic, state.cost_critic, "cost_critic")
        close(states.cost_critic_target, state.cost_critic_target, "cost_critic_target")
    if state.lagrange is not None:  # lagrangian: learned from its own init_lagrange / lr
        close(states.lagrange, state.lagrange, "lagrange")
        assert float(state.lagrange.multiplier) != float(BASE.init_lagrange)
    else:  # fixed: 1 for safety_training, 0 for the others, exactly
        expected = COST_MODE_HYPERPARAMS[mode]["init_lagrange"]
        assert float(states.lagrange.multiplier) == expected
    assert set(dedicated_metrics) <= set(metrics)
    for key, values in dedicated_metrics.items():
        close(metrics[key], values, key)
    close(eval_actions, dedicated_eval, "eval_act")


@pytest.mark.parametrize("mode", RUN_COST_MODES)
def test_per_run_mode_equals_the_dedicated_agent(per_run_single, per_run_results, mode):
    agent = make_sac(SACConfig(**TINY, cost_mode=mode))
    dedicated = jit(make_program(agent))(INPUTS[0], BASE, *INPUTS[1:])
    # Unvmapped: the same computation up to the reward blend's rounding (reward mode).
    assert_run_matches(per_run_single[mode], dedicated, mode, rtol=1e-6, atol=1e-7)
    # Run r of the one vmapped program (batched matmuls round differently).
    run = RUN_COST_MODES.index(mode)
    vmapped = jax.tree.map(lambda x: x[run], per_run_results)
    assert_run_matches(vmapped, dedicated, mode, rtol=1e-4, atol=1e-5)


def test_the_modes_really_differ(per_run_results):
    """The equivalence test is not vacuous: the modes train different agents, except
    safety_evaluation, which trains as none and differs in its evaluation action."""
    states, metrics, eval_actions = per_run_results
    params = jnp.concatenate(
        [
            x.reshape(len(RUN_COST_MODES), -1)
            for x in jax.tree.leaves((states.actor, states.critic))
        ],
        axis=1,
    )
    index = {mode: i for i, mode in enumerate(RUN_COST_MODES)}
    for i in range(len(RUN_COST_MODES)):
        for j in range(i):
            gap = float(jnp.max(jnp.abs(params[i] - params[j])))
            if {RUN_COST_MODES[i], RUN_COST_MODES[j]} == {"none", "safety_evaluation"}:
                assert gap == 0.0
            else:
                assert gap > 1e-3, (RUN_COST_MODES[i], RUN_COST_MODES[j], gap)
    # Only the safety_evaluation run evaluates with the selector; the others with tanh(mu).
    mu, _ = jax.vmap(PER_RUN_AGENT.networks.actor.apply, in_axes=(0, None))(
        states.actor.params, INPUTS[3]
    )
    for mode, i in index.items():
        deterministic = np.allclose(eval_actions[i], jnp.tanh(mu[i]), rtol=1e-6, atol=1e-7)
        assert deterministic == (mode != "safety_evaluation"), mode


def test_per_run_reward_blend_is_exact_at_zero_and_one():
    reward, cost = jax.random.normal(jax.random.PRNGKey(0), (2, 16))
    weights = {"reward_weight": jnp.float32(0.7), "cost_weight": jnp.float32(2.0)}

    def compose(mode, shaping=0.0):
        return safety.compose_reward(
            reward, cost, jnp.zeros_like(reward), cost_mode=mode, cost_shaping=shaping, **weights
        )

    np.testing.assert_array_equal(compose(PER_RUN, jnp.float32(0.0)), compose("none"))
    np.testing.assert_array_equal(compose(PER_RUN, jnp.float32(1.0)), compose("reward"))
    np.testing.assert_allclose(
        compose(PER_RUN, jnp.float32(0.25)),
        0.75 * reward + 0.25 * (0.7 * reward - 2.0 * cost),
        rtol=1e-6,
    )


def test_per_run_validation():
    with pytest.raises(ValueError, match="lagrange_normalize"):
        SACConfig(**TINY, cost_mode=PER_RUN, lagrange_normalize=True)
    with pytest.raises(ValueError, match="unknown cost mode 'penalty'.*safety_training"):
        cost_mode_hyperparams("penalty")
    with pytest.raises(ValueError, match="pixel agents do not support cost_mode 'per_run'") as info:
        PixelSACConfig(image_shape=(16, 16, 3), action_dim=A, cost_mode=PER_RUN)
    assert "safety_evaluation" in str(info.value)  # names the allowed modes
    assert set(COST_MODE_HYPERPARAMS) == set(RUN_COST_MODES)
    # The defaults of the per_run-only fields leave every dedicated mode as it was.
    assert float(default_hyperparams().cost_shaping) == 0.0
    assert float(default_hyperparams().safety_selector) == 0.0
