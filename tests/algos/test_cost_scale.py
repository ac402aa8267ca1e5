"""``--hparams.cost-scale K --hparams.cost-scale-start N``: the cost's training weight times K
from update N on, in the shaped reward and in the actor loss.

Equivalences (same key, batches and update keys; tiny networks, XLA's cheap CPU pipeline):
a reward agent with K = 4 from the start is the agent with ``cost_weight`` 4; a Lagrangian
agent with a fixed multiplier 0.5 and K = 4 has the actor and critics of the one with
multiplier 2; with N = 2 the first two updates are those of K = 1 and the later ones
differ. The state SAC and the pixel agent (DrQ) share the step code and are both checked.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe import train
from jaxsafe.algos.common import actor_objective, cost_scale_at
from jaxsafe.algos.hyperparams import default_hyperparams, pixel_default_hyperparams
from jaxsafe.algos.pixel_sac import PixelSACConfig, make_drq
from jaxsafe.algos.sac import SACConfig, make_sac
from tests.per_run_checks import BASE_VALUES, jit, make_inputs, make_program

OBS, A, B, UPDATES = 3, 2, 8, 4
TINY = {"obs_dim": OBS, "action_dim": A, "feature_dim": 4, "hidden_dims": (8,)}
INPUTS = make_inputs(
    lambda key, lead: jax.random.normal(key, lead + (OBS,)), B, A, UPDATES, eval_obs=5
)
BASE = default_hyperparams(**BASE_VALUES)
REWARD = make_sac(SACConfig(**TINY, cost_mode="reward"))


_PROGRAMS = {}


def _run(agent, hparams, inputs=INPUTS):
    """The agent's program (compiled once per agent: the hyper-parameters are traced)."""
    if id(agent) not in _PROGRAMS:
        _PROGRAMS[id(agent)] = (agent, jit(make_program(agent)))
    key, batches, update_keys, obs, eval_key = inputs
    return _PROGRAMS[id(agent)][1](key, hparams, batches, update_keys, obs, eval_key)


def _assert_same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _f(**values):
    return {k: jnp.float32(v) for k, v in values.items()}


def test_scale_from_the_first_update_is_the_weight_times_the_scale():
    scaled, metrics, *_ = _run(REWARD, BASE.replace(**_f(cost_weight=1.0, cost_scale=4.0)))
    weighted, _, *_ = _run(REWARD, BASE.replace(**_f(cost_weight=4.0)))
    _assert_same(scaled, weighted)
    np.testing.assert_array_equal(metrics["train/cost_scale"], [4.0] * UPDATES)

    lagrangian = make_sac(SACConfig(**TINY, cost_mode="lagrangian"))
    fixed = _f(lagrange_lr=0.0)
    scaled, *_ = _run(lagrangian, BASE.replace(**fixed, **_f(init_lagrange=0.5, cost_scale=4.0)))
    heavier, *_ = _run(lagrangian, BASE.replace(**fixed, **_f(init_lagrange=2.0)))
    for field in ("actor", "critic", "cost_critic", "log_alpha"):
        _assert_same(getattr(scaled, field), getattr(heavier, field))
    assert float(scaled.lagrange.multiplier) == 0.5  # the multiplier itself is not scaled


def test_scale_starts_after_its_update_count():
    _, plain, *_ = _run(REWARD, BASE)
    _, late, *_ = _run(REWARD, BASE.replace(**_f(cost_scale=4.0, cost_scale_start=2.0)))
    np.testing.assert_array_equal(late["train/cost_scale"], [1.0, 1.0, 4.0, 4.0])
    for name in ("loss/critic", "loss/actor", "train/reward_mean"):
        np.testing.assert_array_equal(late[name][:2], plain[name][:2])
        assert not np.allclose(late[name][2:], plain[name][2:]), name


def test_initial_factor_applies_before_the_start():
    """``cost_scale_initial 0``: the reward alone until the start (the updates of a
    ``cost_weight 0`` agent), then the scaled weight."""
    curriculum = _f(cost_weight=1.0, cost_scale=4.0, cost_scale_start=2.0, cost_scale_initial=0.0)
    _, late, *_ = _run(REWARD, BASE.replace(**curriculum))
    _, free, *_ = _run(REWARD, BASE.replace(**_f(cost_weight=0.0)))
    _, heavy, *_ = _run(REWARD, BASE.replace(**_f(cost_weight=4.0)))
    np.testing.assert_array_equal(late["train/cost_scale"], [0.0, 0.0, 4.0, 4.0])
    for name in ("loss/critic", "loss/actor", "train/reward_mean"):
        np.testing.assert_array_equal(late[name][:2], free[name][:2])
        assert not np.allclose(late[name][2:], free[name][2:]), name
    np.testing.assert_array_equal(late["train/reward_mean"][2:], heavy["train/reward_mean"][2:])


def test_pixel_agent_scale_is_the_weight_times_the_scale():
    image, robot = (12, 12, 6), 3
    config = PixelSACConfig.drq(image, A, image_pad=2, robot_dim=robot, feature_dim=4,
                                hidden_dims=(8,), robot_hidden_dims=(4,), cnn_layers=2,
                                cnn_filters=4, cost_mode="reward")  # fmt: skip

    def obs(key, lead):
        key_pixels, key_robot = jax.random.split(key)
        pixels = jax.random.randint(key_pixels, lead + image, 0, 256).astype(jnp.uint8)
        return {"pixels": pixels, "robot": jax.random.normal(key_robot, lead + (robot,))}

    inputs = make_inputs(obs, 5, A, 2, eval_obs=3)
    base = pixel_default_hyperparams(**BASE_VALUES)
    agent = make_drq(config)
    scaled, *_ = _run(agent, base.replace(**_f(cost_weight=1.0, cost_scale=4.0)), inputs)
    weighted, *_ = _run(agent, base.replace(**_f(cost_weight=4.0)), inputs)
    _assert_same(scaled, weighted)


def test_actor_objective_scales_the_cost_term():
    log_prob, q_pi, cost_q_pi = (jnp.array(v) for v in ([0.5, -1.0], [2.0, 3.0], [1.0, 4.0]))
    alpha = jnp.float32(0.2)

    def objective(mode, multiplier, scale, normalize=False):
        config = SACConfig(**TINY, cost_mode=mode, lagrange_normalize=normalize)
        return float(actor_objective(config, alpha, log_prob, q_pi, cost_q_pi, multiplier, scale))

    base = np.mean(0.2 * np.array([0.5, -1.0]) - np.array([2.0, 3.0]))
    assert objective("safety_training", 0.0, 3.0) == pytest.approx(base + 3.0 * 2.5)
    assert objective("lagrangian", 0.5, 4.0) == pytest.approx(base + 2.0 * 2.5)
    assert objective("lagrangian", 0.5, 4.0, normalize=True) == pytest.approx((base + 5.0) / 3.0)
    assert objective("reward", 7.0, 4.0) == pytest.approx(base)  # no cost term
    hparams = BASE.replace(**_f(cost_scale=4.0, cost_scale_start=10.0))
    assert [float(cost_scale_at(hparams, jnp.int32(t))) for t in (0, 9, 10, 11)] == [1, 1, 4, 4]


def test_ramp_goes_linearly_from_the_initial_factor():
    hparams = BASE.replace(**_f(cost_scale=4.0, cost_scale_start=10.0, cost_scale_initial=0.0,
                                cost_scale_ramp=10.0))  # fmt: skip
    steps = (0, 9, 10, 15, 19, 20, 1000)
    factors = [float(cost_scale_at(hparams, jnp.int32(t))) for t in steps]
    np.testing.assert_allclose(factors, [0, 0, 0, 2, 3.6, 4, 4], rtol=1e-6)
    # In the update: the mean factor of the updates 0 to 3 with a ramp over updates 1 to 3.
    ramped = _f(cost_scale=4.0, cost_scale_start=1.0, cost_scale_initial=1.0, cost_scale_ramp=3.0)
    _, metrics, *_ = _run(REWARD, BASE.replace(**ramped))
    np.testing.assert_allclose(metrics["train/cost_scale"], [1.0, 1.0, 2.0, 3.0])


def test_cli_parses_sweeps_and_rejects_bad_values():
    args = train.parse_args(["--cost", "reward", "--sweep.cost-scale", "1", "4",
                             "--hparams.cost-scale-start", "25000"])  # fmt: skip
    assert args.config.sweep.cost_scale == (1.0, 4.0)
    assert args.config.hparams.cost_scale_start == 25000.0
    for bad, shown in (
        (["--hparams.cost-scale", "-1"], "--hparams.cost-scale -1: cost_scale must be >= 0"),
        (["--sweep.cost-scale-start", "0", "-2"], "--sweep.cost-scale-start -2: cost_scale_start must be >= 0"),
        (["--hparams.cost-scale-initial", "-0.5"], "--hparams.cost-scale-initial -0.5: cost_scale_initial must be >= 0"),
        (["--hparams.cost-scale-ramp", "-1"], "--hparams.cost-scale-ramp -1: cost_scale_ramp must be >= 0"),
    ):  # fmt: skip
        with pytest.raises(ValueError, match=shown):
            train.parse_args(bad)
