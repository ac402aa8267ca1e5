"""The pixel agents' ``per_run`` cost mode: run r configured as mode m == the dedicated
mode-m pixel agent (as ``tests/algos/test_sac_per_run.py`` for state SAC).

DrQ (crops, K = M = 2 views, robot vector) on tiny 12 x 12 images: one vmapped ``per_run``
program trains the five cost modes side by side; each run must match, after a few updates,
the DrQ agent built with ``cost_mode=m`` from the same key, batches and update keys (actor,
shared encoder and critics, targets, temperature, multiplier, metrics, evaluation action);
SAC-AE (the autoencoder step) for one mode. The registry builds a per_run agent for every
pixel algo from ``--pixels --sweep.cost``.

Compile budget (CPU, cheap XLA options): the per_run DrQ program unvmapped and vmapped,
one DrQ program per mode, two SAC-AE programs, and ``eval_shape`` traces.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe import sweep
from jaxsafe.algos import registry
from jaxsafe.algos.hyperparams import PER_RUN, RUN_COST_MODES, PixelSACHyperparams
from jaxsafe.algos.hyperparams import pixel_default_hyperparams as default_hyperparams
from jaxsafe.algos.pixel_sac import PixelSACConfig, make_drq, make_sac_ae
from jaxsafe.config import SweepConfig, TrainConfig
from jaxsafe.types import Transition
from tests.per_run_checks import (
    BASE_VALUES,
    assert_mode_matches,
    assert_modes_differ,
    assert_run_matches,
    jit,
    make_inputs,
    make_program,
    run_single,
    run_vmapped,
)

jax.config.update("jax_compilation_cache_dir", os.path.join("/tmp", "jaxsafe_test_jax_cache"))

B, A, R = 5, 2, 3
UPDATES = 3
IMAGE = (12, 12, 6)  # two 12 x 12 frames; 2 conv layers: 12 -> 5 -> 3
TINY = dict(robot_dim=R, feature_dim=4, hidden_dims=(8,), robot_hidden_dims=(4,), cnn_layers=2,
            cnn_filters=4)  # fmt: skip
DRQ = PixelSACConfig.drq(IMAGE, A, image_pad=2, **TINY)

BASE = default_hyperparams(**BASE_VALUES, autoencoder_lr=1e-3)


def _obs(key, lead):
    key_pixels, key_robot = jax.random.split(key)
    pixels = jax.random.randint(key_pixels, lead + IMAGE, 0, 256).astype(jnp.uint8)
    return {"pixels": pixels, "robot": jax.random.normal(key_robot, lead + (R,))}


INPUTS = make_inputs(_obs, B, A, UPDATES, eval_obs=4)
# The vmapped program batches the convolutions, which round differently from the CPU's
# unbatched ones (by 2.5e-5 on an actor weight of -0.094 in a tensor reaching 65, on one
# 2-core machine of 2026-12-24): an absolute 1e-4 on parameters of that scale. The modes
# themselves differ by far more (test_the_drq_modes_really_differ).
TOLERANCES = dict(single_tol=(1e-6, 1e-7), vmap_tol=(1e-4, 1e-4))

PER_RUN_DRQ = make_drq(PixelSACConfig.drq(IMAGE, A, image_pad=2, cost_mode=PER_RUN, **TINY))


@pytest.fixture(scope="module")
def per_run_single():
    """The unvmapped per_run DrQ program (compiled once: the mode is traced), per mode."""
    return run_single(PER_RUN_DRQ, BASE, INPUTS)


@pytest.fixture(scope="module")
def per_run_results():
    """All five modes in ONE vmapped per_run DrQ program (shared key, batches and keys)."""
    return run_vmapped(PER_RUN_DRQ, BASE, INPUTS)


@pytest.mark.parametrize("mode", RUN_COST_MODES)
def test_per_run_drq_mode_equals_the_dedicated_agent(per_run_single, per_run_results, mode):
    dedicated = make_drq(PixelSACConfig.drq(IMAGE, A, image_pad=2, cost_mode=mode, **TINY))
    assert_mode_matches(
        per_run_single, per_run_results, dedicated, BASE, INPUTS, mode, RUN_COST_MODES,
        **TOLERANCES,
    )  # fmt: skip


def test_the_drq_modes_really_differ(per_run_results):
    """Not vacuous: the modes train different actors and critics (the critic includes the
    shared encoder), safety_evaluation as none; only it evaluates with the selector."""
    assert_modes_differ(per_run_results)
    states = per_run_results[0]
    assert states.cost_critic is not None and states.lagrange is not None
    np.testing.assert_allclose(states.lagrange.multiplier[:4], [0.0, 0.0, 1.0, 0.0])


def test_per_run_sac_ae_safety_training_equals_the_dedicated_agent():
    """SAC-AE (no crops; the autoencoder step trains the shared encoder): run
    safety_training of a per_run program, vmapped beside a none run, equals the dedicated
    agent."""
    modes = ("none", "safety_training")
    per_run = make_sac_ae(PixelSACConfig.sac_ae(IMAGE, A, cost_mode=PER_RUN, **TINY))
    dedicated = make_sac_ae(PixelSACConfig.sac_ae(IMAGE, A, cost_mode="safety_training", **TINY))
    vmapped = run_vmapped(per_run, BASE, INPUTS, modes)
    assert vmapped[0].autoencoder is not None
    expected = jit(make_program(dedicated))(INPUTS[0], BASE, *INPUTS[1:])
    run = jax.tree.map(lambda x: x[1], vmapped)
    assert_run_matches(run, expected, "safety_training", BASE, *TOLERANCES["vmap_tol"])


@pytest.mark.parametrize("algo", ["sac", "drq", "sac_ae"])
def test_sweep_cost_builds_a_per_run_pixel_agent(algo):
    """``--pixels --sweep.cost``: the registry accepts it for every pixel algo, the agent
    runs cost mode per_run (cost critic and multiplier in every run), and each run gets its
    mode's traced values (``eval_shape`` only: no compile)."""
    modes = ("reward", "safety_training", "safety_evaluation")
    config = TrainConfig.from_flat(
        algo=algo, pixels=True, network="thesis", feature_dim=4, hidden_dims=(8,),
        robot_hidden_dims=(4,), seeds=2,
    ).replace(sweep=SweepConfig(cost=modes))  # fmt: skip
    spec = registry.get_algo(algo, pixels=True)
    registry.check_cost_modes(config, spec)
    assert config.agent_cost_mode == PER_RUN
    runs = sweep.make_runs(config)
    hparams = sweep.make_run_hyperparams(config, runs, spec)
    assert [r.cost for r in runs] == list(modes) * 2
    np.testing.assert_array_equal(hparams.cost_shaping, [1, 0, 0] * 2)
    np.testing.assert_array_equal(hparams.init_lagrange, [0, 1, 0] * 2)
    np.testing.assert_array_equal(hparams.lagrange_lr, [0, 0, 0] * 2)
    np.testing.assert_array_equal(hparams.safety_selector, [0, 0, 1] * 2)
    assert isinstance(hparams, PixelSACHyperparams)  # the pixel agents' pytree

    obs = {"pixels": jax.ShapeDtypeStruct((16, 16, 6), jnp.uint8),
           "robot": jax.ShapeDtypeStruct((R,), jnp.float32)}  # fmt: skip
    agent = spec.make_agent(config, obs, A)
    assert agent.config.cost_mode == PER_RUN
    batch = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct((B,) + x.shape, x.dtype),
        Transition(obs, jnp.zeros(A), *[jnp.float32(0)] * 3, *[jnp.bool_(False)] * 2, obs),
    )
    keys = jax.ShapeDtypeStruct((len(runs), 2), jnp.uint32)
    state = jax.eval_shape(jax.vmap(agent.init), keys, hparams)
    assert state.cost_critic is not None and state.lagrange.multiplier.shape == (len(runs),)
    update = jax.vmap(agent.update, in_axes=(0, None, 0, 0))
    _, metrics = jax.eval_shape(update, state, batch, hparams, keys)
    assert {"loss/cost_critic", "train/lagrange_multiplier"} <= set(metrics)
    eval_obs = jax.tree.map(lambda x: jax.ShapeDtypeStruct((3,) + x.shape, x.dtype), obs)
    action = jax.eval_shape(jax.vmap(agent.eval_act, in_axes=(0, None, 0, 0)), state,
                            eval_obs, keys, hparams)  # fmt: skip
    assert action.shape == (len(runs), 3, A)


def test_per_run_pixel_validation():
    with pytest.raises(ValueError, match="lagrange_normalize is not supported"):
        PixelSACConfig(IMAGE, A, cost_mode=PER_RUN, lagrange_normalize=True, **TINY)
    with pytest.raises(ValueError, match="unknown PixelSACConfig.cost_mode 'penalty'.*per_run"):
        PixelSACConfig(IMAGE, A, cost_mode="penalty", **TINY)
    # Dedicated modes: the multiplier only where it is learned, as before.
    assert PixelSACConfig(IMAGE, A, cost_mode="lagrangian", **TINY).use_lagrange
    assert not DRQ.use_lagrange and not DRQ.use_cost_critic
    assert PER_RUN_DRQ.config.use_lagrange and PER_RUN_DRQ.config.use_cost_critic
