"""SAC's ``per_run`` cost mode: run r configured as mode m == the dedicated mode-m agent.

One vmapped ``per_run`` program trains the five cost modes side by side (each run with
``cost_mode_hyperparams(m)``); each run must match, after a few updates, the agent built
with ``cost_mode=m`` from the same key, batches and update keys: actor, critics, targets,
temperature, multiplier, metrics and the evaluation action (float tolerance: vmapped
matmuls may round differently). The checks: ``tests/per_run_checks.py`` (shared with the
pixel agents' ``tests/algos/test_pixel_per_run.py``).

Compile budget: one vmapped per_run program and one program per dedicated mode (tiny
networks, XLA's cheap CPU pipeline).
"""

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
)
from jaxsafe.algos.sac import SACConfig, make_sac
from tests.per_run_checks import (
    BASE_VALUES,
    assert_mode_matches,
    assert_modes_differ,
    make_inputs,
    run_single,
    run_vmapped,
)

OBS, A, B = 3, 2, 8
UPDATES = 4
TINY = {"obs_dim": OBS, "action_dim": A, "feature_dim": 4, "hidden_dims": (8,)}

BASE = default_hyperparams(**BASE_VALUES)
INPUTS = make_inputs(
    lambda key, lead: jax.random.normal(key, lead + (OBS,)), B, A, UPDATES, eval_obs=5
)

PER_RUN_AGENT = make_sac(SACConfig(**TINY, cost_mode=PER_RUN))


@pytest.fixture(scope="module")
def per_run_single():
    """The unvmapped per_run program (compiled once: the mode is traced), per mode."""
    return run_single(PER_RUN_AGENT, BASE, INPUTS)


@pytest.fixture(scope="module")
def per_run_results():
    """All five modes in ONE vmapped per_run program (shared key, batches and keys)."""
    return run_vmapped(PER_RUN_AGENT, BASE, INPUTS)


@pytest.mark.parametrize("mode", RUN_COST_MODES)
def test_per_run_mode_equals_the_dedicated_agent(per_run_single, per_run_results, mode):
    # Unvmapped: the same computation up to the reward blend's rounding (reward mode).
    assert_mode_matches(
        per_run_single,
        per_run_results,
        make_sac(SACConfig(**TINY, cost_mode=mode)),
        BASE,
        INPUTS,
        mode,
        RUN_COST_MODES,
        single_tol=(1e-6, 1e-7),
        vmap_tol=(1e-4, 1e-5),
    )


def test_the_modes_really_differ(per_run_results):
    """The equivalence test is not vacuous: the modes train different agents, except
    safety_evaluation, which trains as none and differs in its evaluation action."""
    assert_modes_differ(per_run_results)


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
    with pytest.raises(ValueError, match="unknown SACConfig.cost_mode 'penalty'.*per_run"):
        SACConfig(**TINY, cost_mode="penalty")
    assert set(COST_MODE_HYPERPARAMS) == set(RUN_COST_MODES)
    # The defaults of the per_run-only fields leave every dedicated mode as it was.
    assert float(default_hyperparams().cost_shaping) == 0.0
    assert float(default_hyperparams().safety_selector) == 0.0
