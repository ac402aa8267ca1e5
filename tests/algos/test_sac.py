"""SAC: losses against numpy references, update wiring, vmap, and a learning check.

Compile budget: one jitted ``init`` and one jitted ``update`` of a tiny
lagrangian agent (shared by most tests; hyperparameters are traced, so changing
them does not recompile), one vmapped init/update, one jitted ``eval_act`` and
one jitted training scan.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe import networks as nets
from jaxsafe.algos import safety
from jaxsafe.algos.common import polyak_update
from jaxsafe.algos.hyperparams import SACHyperparams, default_hyperparams, stack_hyperparams
from jaxsafe.algos.sac import SACConfig, make_sac
from jaxsafe.types import Transition

OBS, A, B = 3, 2, 6
TINY = {"obs_dim": OBS, "action_dim": A, "feature_dim": 4, "hidden_dims": (8,)}
MAIN = SACConfig(**TINY, cost_mode="lagrangian")
LN_EPS = 1e-5

# Cheaper XLA compiles on CPU (about 30% less compile time; the programs are tiny).
_FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
jit = (
    functools.partial(jax.jit, compiler_options=_FAST_COMPILE)
    if jax.default_backend() == "cpu"
    else jax.jit
)


# --- numpy float64 reference of the thesis networks -------------------------------------


def _np(tree):
    return jax.tree.map(lambda x: np.asarray(x, np.float64), tree)


def _dense(p, x):
    return x @ p["kernel"] + p["bias"]


def _layer_norm(p, x):
    mean = x.mean(-1, keepdims=True)
    var = x.var(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + LN_EPS) * p["scale"] + p["bias"]


def _relu(x):
    return np.maximum(x, 0.0)


def _projection(p, x):
    return _relu(_layer_norm(p["norm"], _dense(p["dense"], x)))


def _trunk(p, x):
    n_hidden = sum(k.startswith("hidden_") for k in p)
    for i in range(n_hidden):
        x = _relu(_layer_norm(p[f"norm_{i}"], _dense(p[f"hidden_{i}"], x)))
    return _dense(p["output"], x)


def np_actor(params, obs):
    p = _np(params)["params"]
    out = _trunk(p["trunk"], _projection(p["projection"], np.asarray(obs, np.float64)))
    mu, raw = out[..., :A], out[..., A:]
    return mu, -10.0 + 6.0 * (raw + 1.0)


def np_critic(params, obs, action):
    p = _np(params)["params"]
    features = _projection(p["projection"], np.asarray(obs, np.float64))
    x = np.concatenate([features, np.asarray(action, np.float64)], axis=-1)
    heads = p["q_heads"]["trunk"]
    return np.stack(
        [_trunk(jax.tree.map(lambda leaf, h=h: leaf[h], heads), x)[..., 0] for h in (0, 1)]
    )


def np_normal_log_pdf(x, mu, log_std):
    return -0.5 * ((x - mu) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)


def np_tanh_log_prob(x, mu, log_std):
    """Change of variables with the naive Jacobian log(1 - tanh(x)^2) in float64."""
    return np.sum(np_normal_log_pdf(x, mu, log_std) - np.log1p(-(np.tanh(x) ** 2)), axis=-1)


def np_sample(actor_params, obs, key):
    mu, log_std = np_actor(actor_params, obs)
    eps = np.asarray(jax.random.normal(key, mu.shape), np.float64)
    x = mu + np.exp(log_std) * eps
    return np.tanh(x), np_tanh_log_prob(x, mu, log_std)


# --- fixtures --------------------------------------------------------------------------


def make_batch(key, batch_size=B):
    ks = jax.random.split(key, 6)
    return Transition(
        obs=jax.random.normal(ks[0], (batch_size, OBS)),
        action=jax.random.uniform(ks[1], (batch_size, A), minval=-0.9, maxval=0.9),
        reward=jax.random.normal(ks[2], (batch_size,)),
        cost=(jax.random.uniform(ks[3], (batch_size,)) < 0.5).astype(jnp.float32),
        teacher_reward=jax.random.normal(ks[4], (batch_size,)),
        terminated=jnp.arange(batch_size) % 3 == 0,
        truncated=jnp.zeros((batch_size,), bool),
        next_obs=jax.random.normal(ks[5], (batch_size, OBS)),
    )


def _perturb(tree, key, scale):
    leaves, treedef = jax.tree.flatten(tree)
    keys = jax.random.split(key, len(leaves))
    noisy = [x + scale * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    return jax.tree.unflatten(treedef, noisy)


def _tame(state):
    """Moderate log-stds (about -0.4) and targets that differ from the online nets."""
    actor = jax.tree.map(lambda x: x, state.actor.params)
    out = actor["params"]["trunk"]["output"]
    out["kernel"] = 0.2 * out["kernel"]
    out["bias"] = jnp.array([0.2, -0.1, 0.6, 0.6], jnp.float32)
    key_a, key_b = jax.random.split(jax.random.PRNGKey(99))
    return state.replace(
        actor=state.actor.replace(params=actor),
        critic_target=_perturb(state.critic.params, key_a, 0.1),
        cost_critic_target=_perturb(state.cost_critic.params, key_b, 0.1),
    )


@pytest.fixture(scope="module")
def agent():
    return make_sac(MAIN)


@pytest.fixture(scope="module")
def init_jit(agent):
    return jit(agent.init)


@pytest.fixture(scope="module")
def update_jit(agent):
    return jit(agent.update)


@pytest.fixture(scope="module")
def hp():
    return default_hyperparams(
        actor_lr=3e-3,
        critic_lr=1e-2,
        alpha_lr=2e-2,
        gamma=0.9,
        critic_tau=0.3,
        encoder_tau=0.6,
        init_temperature=0.2,
        init_lagrange=0.5,
        cost_limit=0.1,
        lagrange_lr=0.05,
    )


@pytest.fixture(scope="module")
def raw_state(init_jit, hp):
    return init_jit(jax.random.PRNGKey(0), hp)


@pytest.fixture(scope="module")
def state(raw_state):
    return _tame(raw_state)


@pytest.fixture(scope="module")
def batch():
    return make_batch(jax.random.PRNGKey(5))


def _assert_trees_close(a, b, rtol=1e-5, atol=1e-6):
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=rtol, atol=atol), a, b)


# --- networks --------------------------------------------------------------------------


def test_networks_match_numpy_reference(agent, state, batch):
    mu, log_std = agent.networks.actor.apply(state.actor.params, batch.obs)
    np_mu, np_log_std = np_actor(state.actor.params, batch.obs)
    np.testing.assert_allclose(mu, np_mu, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(log_std, np_log_std, rtol=1e-5, atol=1e-6)
    q = agent.networks.critic.apply(state.critic.params, batch.obs, batch.action)
    assert q.shape == (2, B)
    np.testing.assert_allclose(
        q, np_critic(state.critic.params, batch.obs, batch.action), 1e-5, 1e-6
    )
    assert not np.allclose(q[0], q[1])  # two independently initialised heads


def test_thesis_log_std_map_is_unbounded(agent, state, batch):
    actor = jax.tree.map(lambda x: x, state.actor.params)
    actor["params"]["trunk"]["output"]["bias"] = jnp.array([0.0, 0.0, 5.0, -5.0])
    actor["params"]["trunk"]["output"]["kernel"] = (
        0.0 * actor["params"]["trunk"]["output"]["kernel"]
    )
    _, log_std = agent.networks.actor.apply(actor, batch.obs)
    # -10 + 6 (raw + 1): no tanh, no clamp to [-10, 2].
    np.testing.assert_allclose(log_std[0], [26.0, -34.0], rtol=1e-6)


def test_init_orthogonal_gain_sqrt2_zero_bias_and_equal_targets(raw_state):
    def check(path, leaf):
        name = jax.tree_util.keystr(path)
        leaf = np.asarray(leaf, np.float64)
        if name.endswith("['kernel']"):
            kernels = leaf if leaf.ndim == 3 else leaf[None]
            for w in kernels:
                gram = w.T @ w if w.shape[0] >= w.shape[1] else w @ w.T
                np.testing.assert_allclose(gram, 2.0 * np.eye(len(gram)), atol=1e-5, err_msg=name)
        elif "norm" in name and name.endswith("['scale']"):
            np.testing.assert_array_equal(leaf, 1.0)
        else:
            np.testing.assert_array_equal(leaf, 0.0, err_msg=name)

    for params in (raw_state.actor.params, raw_state.critic.params, raw_state.cost_critic.params):
        jax.tree_util.tree_map_with_path(check, params)
    _assert_trees_close(raw_state.critic_target, raw_state.critic.params, 0, 0)
    _assert_trees_close(raw_state.cost_critic_target, raw_state.cost_critic.params, 0, 0)
    np.testing.assert_allclose(raw_state.alpha, 0.2, rtol=1e-6)
    np.testing.assert_allclose(raw_state.lagrange.multiplier, 0.5)


# --- tanh-Gaussian ---------------------------------------------------------------------


def test_tanh_gaussian_log_prob_matches_change_of_variables_float64():
    x = np.array([[-8.0, -3.0, -0.5, 0.0], [0.1, 1.0, 4.0, 8.0]])
    mu = np.array([[-7.0, -1.0, 0.3, 0.0], [0.0, 2.0, 3.0, 7.5]])
    log_std = np.array([[0.5, -1.0, 0.0, -2.0], [1.0, 0.2, -0.3, 0.4]])
    got = nets.tanh_gaussian_log_prob(
        jnp.asarray(x, jnp.float32), jnp.asarray(mu, jnp.float32), jnp.asarray(log_std, jnp.float32)
    )
    np.testing.assert_allclose(got, np_tanh_log_prob(x, mu, log_std), rtol=2e-5)
    # The stable Jacobian stays accurate where float32 1 - tanh(x)^2 underflows.
    np.testing.assert_allclose(
        nets.tanh_log_det_jacobian(jnp.float32(12.0)), np.log(4.0) - 24.0, rtol=1e-5
    )


def test_tanh_gaussian_density_integrates_to_one():
    a = np.linspace(-1 + 1e-6, 1 - 1e-6, 200_001)
    x = np.arctanh(a)
    for mu, log_std in ((0.3, np.log(0.8)), (-0.8, np.log(0.6))):
        log_p = nets.tanh_gaussian_log_prob(
            jnp.asarray(x[:, None], jnp.float32), jnp.float32(mu), jnp.float32(log_std)
        )
        mass = np.trapezoid(np.exp(np.asarray(log_p, np.float64)), a)
        np.testing.assert_allclose(mass, 1.0, atol=1e-3)


def test_sample_tanh_gaussian_is_reparameterised_with_exact_log_prob():
    key = jax.random.PRNGKey(3)
    mu = jnp.array([[0.5, -2.0], [1.5, 0.0]])
    log_std = jnp.array([[-1.0, 0.5], [0.0, 1.0]])
    action, log_prob = nets.sample_tanh_gaussian(mu, log_std, key)
    eps = np.asarray(jax.random.normal(key, mu.shape), np.float64)
    x = np.asarray(mu, np.float64) + np.exp(np.asarray(log_std, np.float64)) * eps
    np.testing.assert_allclose(action, np.tanh(x), rtol=1e-6)
    np.testing.assert_allclose(log_prob, np_tanh_log_prob(x, mu, log_std), rtol=1e-5)


# --- losses against numpy --------------------------------------------------------------


def test_critic_loss_matches_numpy_and_stops_target_gradients(agent, state, batch, hp):
    key = jax.random.PRNGKey(11)
    alpha, gamma = jnp.float32(0.3), hp.gamma
    args = (state.critic.params, state.critic_target, state.actor.params, alpha, batch)
    loss, aux = agent.losses.critic(*args, batch.reward, gamma, key)

    next_action, next_log_prob = np_sample(state.actor.params, batch.next_obs, key)
    next_q = np_critic(state.critic_target, batch.next_obs, next_action).min(0)
    not_done = 1.0 - np.asarray(batch.terminated, np.float64)
    y = np.asarray(batch.reward) + 0.9 * not_done * (next_q - 0.3 * next_log_prob)
    q = np_critic(state.critic.params, batch.obs, batch.action)
    expected = np.mean((q[0] - y) ** 2) + np.mean((q[1] - y) ** 2)
    np.testing.assert_allclose(aux["target"], y, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(loss, expected, rtol=1e-4)

    grads = jit(
        jax.grad(
            lambda t, a: agent.losses.critic(
                state.critic.params, t, a, alpha, batch, batch.reward, gamma, key
            )[0],
            argnums=(0, 1),
        )
    )(state.critic_target, state.actor.params)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads))


def test_reward_mode_composes_eq_4_1_in_the_critic_target(agent, state, batch):
    key = jax.random.PRNGKey(12)
    reward = safety.compose_reward(
        batch.reward,
        batch.cost,
        batch.teacher_reward,
        reward_weight=jnp.float32(2.0),
        cost_weight=jnp.float32(3.0),
        cost_mode="reward",
    )
    reward_agent = make_sac(dataclasses.replace(MAIN, cost_mode="reward"))
    _, aux = reward_agent.losses.critic(
        state.critic.params,
        state.critic_target,
        state.actor.params,
        jnp.float32(0.3),
        batch,
        reward,
        jnp.float32(0.9),
        key,
    )
    next_action, next_log_prob = np_sample(state.actor.params, batch.next_obs, key)
    next_q = np_critic(state.critic_target, batch.next_obs, next_action).min(0)
    not_done = 1.0 - np.asarray(batch.terminated, np.float64)
    r = 2.0 * np.asarray(batch.reward) - 3.0 * np.asarray(batch.cost)
    y = r + 0.9 * not_done * (next_q - 0.3 * next_log_prob)
    np.testing.assert_allclose(aux["target"], y, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("with_entropy", [True, False])
def test_cost_critic_loss_matches_numpy(state, batch, with_entropy):
    agent = make_sac(dataclasses.replace(MAIN, entropy_in_cost_target=with_entropy))
    key = jax.random.PRNGKey(13)
    loss, aux = agent.losses.cost_critic(
        state.cost_critic.params,
        state.cost_critic_target,
        state.actor.params,
        jnp.float32(0.3),
        batch,
        jnp.float32(0.9),
        key,
    )
    next_action, next_log_prob = np_sample(state.actor.params, batch.next_obs, key)
    next_value = np_critic(state.cost_critic_target, batch.next_obs, next_action).max(0)
    if with_entropy:
        next_value = next_value - 0.3 * next_log_prob
    not_done = 1.0 - np.asarray(batch.terminated, np.float64)
    y = np.asarray(batch.cost) + 0.9 * not_done * next_value
    q = np_critic(state.cost_critic.params, batch.obs, batch.action)
    np.testing.assert_allclose(aux["target"], y, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(loss, np.mean((q[0] - y) ** 2) + np.mean((q[1] - y) ** 2), rtol=1e-4)


@pytest.mark.parametrize(
    ("cost_mode", "normalize"),
    [
        ("none", False),
        ("safety_evaluation", False),
        ("safety_training", False),
        ("lagrangian", False),
        ("lagrangian", True),
    ],
)
def test_actor_loss_matches_numpy(state, batch, cost_mode, normalize):
    agent = make_sac(dataclasses.replace(MAIN, cost_mode=cost_mode, lagrange_normalize=normalize))
    key = jax.random.PRNGKey(14)
    alpha, multiplier = 0.3, 0.7
    cost_params = state.cost_critic.params if cost_mode != "none" else None
    loss, aux = agent.losses.actor(
        state.actor.params,
        state.critic.params,
        cost_params,
        jnp.float32(alpha),
        jnp.float32(multiplier),
        batch.obs,
        key,
    )
    action, log_prob = np_sample(state.actor.params, batch.obs, key)
    min_q = np_critic(state.critic.params, batch.obs, action).min(0)
    max_qc = np_critic(state.cost_critic.params, batch.obs, action).max(0)
    per_sample = alpha * log_prob - min_q
    if cost_mode == "safety_training":
        per_sample = per_sample + max_qc
    elif cost_mode == "lagrangian":
        per_sample = per_sample + multiplier * max_qc
        if normalize:
            per_sample = per_sample / (1.0 + multiplier)
    np.testing.assert_allclose(loss, per_sample.mean(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(aux.log_prob, log_prob, rtol=1e-4, atol=1e-5)


def test_alpha_loss_uses_alpha_and_detached_entropy_gap(agent):
    log_prob = jnp.array([1.0, -3.0, 0.5, 2.0])
    log_alpha = jnp.log(jnp.float32(0.2))
    loss, grad = jax.value_and_grad(agent.losses.alpha)(log_alpha, log_prob)
    gap = -np.asarray(log_prob) - (-A)  # target_entropy = -|A|
    np.testing.assert_allclose(loss, 0.2 * gap.mean(), rtol=1e-6)
    # d(alpha * gap)/d log_alpha = alpha * gap (with log_alpha it would be gap).
    np.testing.assert_allclose(grad, 0.2 * gap.mean(), rtol=1e-6)
    assert float(jax.grad(lambda lp: agent.losses.alpha(log_alpha, lp))(log_prob).sum()) == 0.0


# --- polyak ---------------------------------------------------------------------------


def test_polyak_uses_encoder_tau_on_projection_and_critic_tau_on_heads(state):
    online = jax.tree.map(jnp.ones_like, state.critic.params)
    target = jax.tree.map(jnp.zeros_like, state.critic.params)
    new = polyak_update(online, target, head_tau=jnp.float32(0.01), encoder_tau=jnp.float32(0.05))
    groups = new["params"]
    assert set(groups) == {"projection", "q_heads"}
    for leaf in jax.tree.leaves(groups["projection"]):
        np.testing.assert_allclose(leaf, 0.05, rtol=1e-6)
    for leaf in jax.tree.leaves(groups["q_heads"]):
        np.testing.assert_allclose(leaf, 0.01, rtol=1e-6)
    mask = nets.encoder_mask(state.actor.params)
    assert all(jax.tree.leaves(mask["params"]["projection"]))
    assert not any(jax.tree.leaves(mask["params"]["trunk"]))


# --- the full update -------------------------------------------------------------------


def test_update_order_and_wiring(agent, update_jit, state, batch, hp):
    key = jax.random.PRNGKey(21)
    new, metrics = update_jit(state, batch, hp, key)
    key_cost, key_critic, key_actor = jax.random.split(key, 3)
    alpha = state.alpha
    losses = agent.losses

    # 1. cost critic and 2. critic: computed from the old actor, alpha and targets.
    cost_loss, _ = losses.cost_critic(
        state.cost_critic.params,
        state.cost_critic_target,
        state.actor.params,
        alpha,
        batch,
        hp.gamma,
        key_cost,
    )
    np.testing.assert_allclose(metrics["loss/cost_critic"], cost_loss, rtol=1e-5)
    critic_loss, _ = losses.critic(
        state.critic.params,
        state.critic_target,
        state.actor.params,
        alpha,
        batch,
        batch.reward,
        hp.gamma,
        key_critic,
    )
    np.testing.assert_allclose(metrics["loss/critic"], critic_loss, rtol=1e-5)

    # 3. actor: reads the *updated* critics and the old multiplier.
    multiplier = state.lagrange.multiplier
    actor_loss, aux = losses.actor(
        state.actor.params,
        new.critic.params,
        new.cost_critic.params,
        alpha,
        multiplier,
        batch.obs,
        key_actor,
    )
    stale_loss, _ = losses.actor(
        state.actor.params,
        state.critic.params,
        state.cost_critic.params,
        alpha,
        multiplier,
        batch.obs,
        key_actor,
    )
    assert abs(float(actor_loss) - float(stale_loss)) > 1e-3  # the check below can fail
    np.testing.assert_allclose(metrics["loss/actor"], actor_loss, rtol=1e-5)
    alpha_loss = losses.alpha(state.log_alpha.params, aux.log_prob)
    np.testing.assert_allclose(metrics["loss/alpha"], alpha_loss, rtol=1e-5)
    expected_multiplier = max(0.0, 0.5 + 0.05 * (float(jnp.mean(aux.cost_q_pi)) - 0.1))
    np.testing.assert_allclose(new.lagrange.multiplier, expected_multiplier, rtol=1e-5)
    np.testing.assert_allclose(metrics["train/lagrange_multiplier"], expected_multiplier, rtol=1e-5)

    # Adam with the traced learning rates: the first step moves each parameter by
    # about lr * sign(grad); alpha's Adam has b1 = 0.5, the actor's b1 = 0.9.
    grad_alpha = float(alpha_loss)  # d(alpha * gap)/d log_alpha = the loss itself
    np.testing.assert_allclose(
        new.log_alpha.params - state.log_alpha.params, -0.02 * np.sign(grad_alpha), rtol=1e-4
    )
    np.testing.assert_allclose(new.log_alpha.opt_state.inner_state[0].mu, 0.5 * grad_alpha, 1e-5)
    for old, upd, lr in (
        (state.critic, new.critic, 1e-2),
        (state.actor, new.actor, 3e-3),
        (state.cost_critic, new.cost_critic, 1e-2),
    ):
        step = max(
            float(jnp.abs(n - o).max())
            for n, o in zip(jax.tree.leaves(upd.params), jax.tree.leaves(old.params), strict=True)
        )
        np.testing.assert_allclose(step, lr, rtol=1e-3)

    # 4. targets: polyak of the updated critics with the two taus.
    taus = {"head_tau": hp.critic_tau, "encoder_tau": hp.encoder_tau}
    _assert_trees_close(
        new.critic_target, polyak_update(new.critic.params, state.critic_target, **taus)
    )
    _assert_trees_close(
        new.cost_critic_target,
        polyak_update(new.cost_critic.params, state.cost_critic_target, **taus),
    )
    assert int(new.update_step) == 1
    for name in (
        "loss/critic",
        "loss/actor",
        "loss/alpha",
        "loss/cost_critic",
        "train/alpha",
        "train/q_mean",
        "train/cost_q_mean",
        "train/entropy",
        "train/lagrange_multiplier",
    ):
        assert metrics[name].shape == () and metrics[name].dtype == jnp.float32, name


def test_the_cost_target_weighs_the_entropy_term_by_cost_entropy(agent, update_jit, state, batch, hp):
    key = jax.random.PRNGKey(21)
    key_cost = jax.random.split(key, 3)[0]
    _, metrics = update_jit(state, batch, hp.replace(cost_entropy=jnp.float32(0.5)), key)

    def cost_loss(alpha):
        args = (state.cost_critic_target, state.actor.params, alpha, batch, hp.gamma, key_cost)
        return agent.losses.cost_critic(state.cost_critic.params, *args)[0]

    np.testing.assert_allclose(metrics["loss/cost_critic"], cost_loss(state.alpha * 0.5), rtol=1e-5)
    assert abs(float(cost_loss(state.alpha)) - float(cost_loss(state.alpha * 0.5))) > 1e-6


def test_learning_rates_come_from_hparams(update_jit, state, batch, hp):
    frozen_actor = hp.replace(actor_lr=jnp.float32(0.0), alpha_lr=jnp.float32(0.0))
    new, _ = update_jit(state, batch, frozen_actor, jax.random.PRNGKey(22))
    _assert_trees_close(new.actor.params, state.actor.params, 0, 0)
    np.testing.assert_array_equal(new.log_alpha.params, state.log_alpha.params)
    assert not np.allclose(
        new.critic.params["params"]["projection"]["dense"]["kernel"],
        state.critic.params["params"]["projection"]["dense"]["kernel"],
    )


@pytest.mark.parametrize(
    ("init_lagrange", "cost_limit", "direction"),
    [(0.5, -100.0, "up"), (0.5, 100.0, "down"), (0.0, 100.0, "zero")],
)
def test_lagrange_multiplier_moves_with_the_constraint(
    init_jit, update_jit, batch, hp, init_lagrange, cost_limit, direction
):
    hparams = hp.replace(
        init_lagrange=jnp.float32(init_lagrange), cost_limit=jnp.float32(cost_limit)
    )
    state = init_jit(jax.random.PRNGKey(0), hparams)
    for i in range(2):
        state, _ = update_jit(state, batch, hparams, jax.random.PRNGKey(30 + i))
    value = float(state.lagrange.multiplier)
    if direction == "up":
        assert value > init_lagrange + 1.0
    elif direction == "down":
        assert value < init_lagrange
    else:
        assert value == 0.0


def test_lagrange_start_holds_the_multiplier_for_its_first_updates(
    init_jit, update_jit, batch, hp
):
    # lagrange_start 2: updates 0 and 1 leave the whole controller state as it was; update 2
    # moves it, by the same step as a run without the delay takes at its first update.
    base = hp.replace(init_lagrange=jnp.float32(0.5), cost_limit=jnp.float32(-100.0))
    delayed = base.replace(lagrange_start=jnp.float32(2.0))
    state = init_jit(jax.random.PRNGKey(0), delayed)
    initial = state.lagrange
    for i in range(2):
        state, metrics = update_jit(state, batch, delayed, jax.random.PRNGKey(30 + i))
        for got, want in zip(jax.tree.leaves(state.lagrange), jax.tree.leaves(initial), strict=True):
            np.testing.assert_array_equal(got, want)
        np.testing.assert_allclose(metrics["train/lagrange_multiplier"], 0.5)
    held = state
    state, _ = update_jit(held, batch, delayed, jax.random.PRNGKey(40))
    undelayed, _ = update_jit(held, batch, base, jax.random.PRNGKey(40))
    assert float(state.lagrange.multiplier) > 0.5 + 1.0
    np.testing.assert_allclose(state.lagrange.multiplier, undelayed.lagrange.multiplier)


def test_vmap_over_seeds_and_hyperparameters_matches_single_runs(agent, init_jit, update_jit):
    seeds = 2
    keys = jax.random.split(jax.random.PRNGKey(1), seeds)
    runs = [
        default_hyperparams(actor_lr=lr, critic_lr=2 * lr, gamma=g)
        for lr, g in ((1e-3, 0.9), (1e-2, 0.5))
    ]
    hps = stack_hyperparams(runs)
    batches = jax.vmap(make_batch)(jax.random.split(jax.random.PRNGKey(2), seeds))
    update_keys = jax.random.split(jax.random.PRNGKey(3), seeds)

    @jit
    def init_and_update(keys, hps, batches, update_keys):
        states = jax.vmap(agent.init)(keys, hps)
        return states, jax.vmap(agent.update)(states, batches, hps, update_keys)

    states, (new_states, metrics) = init_and_update(keys, hps, batches, update_keys)
    for i in range(seeds):
        take = lambda tree, i=i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
        single = init_jit(keys[i], runs[i])
        _assert_trees_close(take(states), single, 1e-6, 1e-7)
        single_new, single_metrics = update_jit(single, take(batches), runs[i], update_keys[i])
        _assert_trees_close(take(new_states), single_new)
        _assert_trees_close(take(metrics), single_metrics)
    assert not np.allclose(
        new_states.actor.params["params"]["projection"]["dense"]["kernel"][0],
        new_states.actor.params["params"]["projection"]["dense"]["kernel"][1],
    )


# --- acting ---------------------------------------------------------------------------


def test_act_and_eval_act_shapes_and_determinism(agent, state, hp):
    obs = jax.random.normal(jax.random.PRNGKey(4), (2, 3, OBS))

    @jit
    def run(state, obs, key, hp):
        mu, _ = agent.networks.actor.apply(state.actor.params, obs)
        det = agent.act(state, obs, key, True)
        sto = agent.act(state, obs, key, False)
        env_obs = {
            "observation": obs[..., :1],
            "achieved_goal": obs[..., 1:2],
            "desired_goal": obs[..., 2:],
        }
        return (
            mu,
            det,
            sto,
            agent.eval_act(state, obs, key, hp),
            agent.act(state, env_obs, key, True),
        )

    mu, det, sto, evaluated, from_dict = run(state, obs, jax.random.PRNGKey(0), hp)
    np.testing.assert_allclose(from_dict, det, rtol=1e-6)  # env obs dicts go through flatten_obs
    np.testing.assert_allclose(det, jnp.tanh(mu), rtol=1e-6)
    assert sto.shape == (2, 3, A) and float(jnp.abs(sto).max()) <= 1.0
    assert not np.allclose(sto, det)
    np.testing.assert_allclose(evaluated, det, rtol=1e-6)


def test_eval_act_safety_evaluation_uses_the_selector(state, hp):
    n = 5
    config = dataclasses.replace(MAIN, cost_mode="safety_evaluation", safety_eval_samples=n)
    agent = make_sac(config)
    state = state.replace(lagrange=None)
    obs = jax.random.normal(jax.random.PRNGKey(6), (2, OBS))
    key = jax.random.PRNGKey(7)
    eval_act = jit(agent.eval_act)
    for i, obs_keys in enumerate(jax.random.split(key, 2)):
        obs_n = np.repeat(np.asarray(obs[i : i + 1]), n, axis=0)
        candidates, _ = np_sample(state.actor.params, obs_n, obs_keys)
        q = np_critic(state.critic.params, obs_n, candidates).min(0)
        cost = np_critic(state.cost_critic.params, obs_n, candidates).max(0)
        all_safe = eval_act(state, obs, key, hp.replace(safety_threshold=jnp.float32(np.inf)))
        none_safe = eval_act(state, obs, key, hp.replace(safety_threshold=jnp.float32(-np.inf)))
        np.testing.assert_allclose(all_safe[i], candidates[np.argmax(q)], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(none_safe[i], candidates[np.argmin(cost)], rtol=1e-5, atol=1e-6)
    assert np.argmax(q) != np.argmin(cost) or n == 1  # the two cases are distinguishable
    assert all_safe.shape == (2, A)


# --- learning sanity check --------------------------------------------------------------


def test_learns_a_one_step_bandit_and_a_state_cost():
    """reward = -|a - a*|, cost = 1[obs_0 > 0], every step terminal (gamma = 0.9 masked).

    The deterministic action must approach a*, the cost critic must learn c(s)
    (it would drift towards c / (1 - gamma) if the terminal mask were ignored) and
    the safety-evaluation selector with an always-satisfied threshold picks
    near-optimal candidates.
    """
    obs_dim, action_dim, num, batch_size, steps = 3, 2, 512, 64, 500
    config = SACConfig(
        obs_dim=obs_dim,
        action_dim=action_dim,
        feature_dim=8,
        hidden_dims=(32,),
        cost_mode="safety_evaluation",
        entropy_in_cost_target=False,
    )
    agent = make_sac(config)
    hparams = default_hyperparams(
        actor_lr=3e-3,
        critic_lr=3e-3,
        alpha_lr=1e-3,
        gamma=0.9,
        init_temperature=0.1,
        critic_tau=0.1,
        encoder_tau=0.1,
        safety_threshold=np.inf,
    )
    target = jnp.array([0.5, -0.3])
    k_obs, k_next, k_act, k_train = jax.random.split(jax.random.PRNGKey(0), 4)
    obs = jax.random.normal(k_obs, (num, obs_dim))
    action = jax.random.uniform(k_act, (num, action_dim), minval=-1.0, maxval=1.0)
    data = Transition(
        obs=obs,
        action=action,
        reward=-jnp.linalg.norm(action - target, axis=-1),
        cost=(obs[:, 0] > 0).astype(jnp.float32),
        teacher_reward=jnp.zeros(num),
        terminated=jnp.ones(num, bool),
        truncated=jnp.zeros(num, bool),
        next_obs=jax.random.normal(k_next, (num, obs_dim)),
    )
    probe = obs[:64]

    @jit
    def train(key):
        key_init, key_steps, key_eval = jax.random.split(key, 3)
        state = agent.init(key_init, hparams)
        before = agent.act(state, probe, key_eval, True)

        def step(state, key):
            key_sample, key_update = jax.random.split(key)
            idx = jax.random.randint(key_sample, (batch_size,), 0, num)
            return agent.update(state, jax.tree.map(lambda x: x[idx], data), hparams, key_update)

        state, metrics = jax.lax.scan(step, state, jax.random.split(key_steps, steps))
        after = agent.act(state, probe, key_eval, True)
        cost_q = jnp.max(
            agent.networks.critic.apply(state.cost_critic.params, probe, after), axis=0
        )
        selected = agent.eval_act(state, probe, key_eval, hparams)
        return before, after, cost_q, selected, metrics

    before, after, cost_q, selected, metrics = train(k_train)
    error_before = float(jnp.mean(jnp.abs(before - target)))
    error_after = float(jnp.mean(jnp.abs(after - target)))
    assert error_after < 0.15 and error_after < 0.5 * error_before, (error_before, error_after)
    assert float(jnp.mean(jnp.abs(selected - target))) < 0.25
    costly = np.asarray(probe[:, 0] > 0)
    np.testing.assert_allclose(np.asarray(cost_q)[costly].mean(), 1.0, atol=0.15)
    np.testing.assert_allclose(np.asarray(cost_q)[~costly].mean(), 0.0, atol=0.15)
    assert np.all(np.isfinite(np.asarray(metrics["loss/critic"])))


@pytest.mark.parametrize("weight", [0.0, 1.0])
def test_the_cost_critic_learns_the_discounted_entropy_only_with_its_weight(weight):
    """Cost 0 everywhere, never terminal, actor and temperature frozen: the cost target's
    fixed point is gamma W alpha E[H] / (1 - gamma), so Q_C learns 0 with W = 0 and the
    entropy value with W = 1 (what held the Lagrangian's multiplier up, docs/results.md)."""
    obs_dim, action_dim, num, batch_size, steps, gamma, alpha = 3, 2, 256, 128, 1500, 0.5, 0.5
    config = SACConfig(obs_dim=obs_dim, action_dim=action_dim, feature_dim=8,
                       hidden_dims=(32,), cost_mode="safety_evaluation", network="modern")  # fmt: skip
    agent = make_sac(config)
    hparams = default_hyperparams(actor_lr=0.0, alpha_lr=0.0, critic_lr=3e-3, gamma=gamma,
                                  init_temperature=alpha, critic_tau=0.1, encoder_tau=0.1,
                                  cost_entropy=weight)  # fmt: skip
    k_obs, k_next, k_act, k_train, k_h = jax.random.split(jax.random.PRNGKey(4), 5)
    obs = jax.random.normal(k_obs, (num, obs_dim))
    data = Transition(
        obs=obs,
        action=jax.random.uniform(k_act, (num, action_dim), minval=-1.0, maxval=1.0),
        reward=jnp.zeros(num),
        cost=jnp.zeros(num),
        teacher_reward=jnp.zeros(num),
        terminated=jnp.zeros(num, bool),
        truncated=jnp.zeros(num, bool),
        next_obs=jax.random.normal(k_next, (num, obs_dim)),
    )

    @jit
    def train(key):
        key_init, key_steps = jax.random.split(key)
        state = agent.init(key_init, hparams)

        def step(state, key):
            key_sample, key_update = jax.random.split(key)
            idx = jax.random.randint(key_sample, (batch_size,), 0, num)
            batch = jax.tree.map(lambda x: x[idx], data)
            return agent.update(state, batch, hparams, key_update)[0], None

        state, _ = jax.lax.scan(step, state, jax.random.split(key_steps, steps))
        cost_q = jnp.max(agent.networks.cost_critic.apply(state.cost_critic.params, obs, data.action), 0)
        return state, cost_q

    state, cost_q = train(k_train)
    log_probs = [  # the agent's own log pi(a'|s'), as the cost target reads it
        agent.losses.actor(state.actor.params, state.critic.params, state.cost_critic.params,
                           jnp.float32(alpha), jnp.float32(0.0), data.next_obs, k)[1].log_prob
        for k in jax.random.split(k_h, 8)
    ]  # fmt: skip
    entropy = -float(np.mean(np.asarray(log_probs)))
    expected = gamma * weight * alpha * entropy / (1 - gamma)
    assert abs(alpha * entropy) > 0.2, entropy  # the frozen policy's term is not ~0
    # Within a quarter of the term: the max over the twin heads biases Q_C upwards (0.46
    # against 0.41 here), while the two weights are a whole term apart.
    assert abs(float(jnp.mean(cost_q)) - expected) < 0.25 * abs(alpha * entropy), (
        float(jnp.mean(cost_q)), expected, entropy)  # fmt: skip


# --- configuration ----------------------------------------------------------------------


def test_config_and_hyperparam_validation():
    with pytest.raises(ValueError, match="cost_mode"):
        SACConfig(obs_dim=3, action_dim=2, cost_mode="critic_train")
    with pytest.raises(ValueError, match="network"):
        SACConfig(obs_dim=3, action_dim=2, network="resnet")
    with pytest.raises(ValueError, match="actor_update_freq"):
        SACConfig(obs_dim=3, action_dim=2, actor_update_freq=0)
    with pytest.raises(ValueError, match="hidden_dims"):
        SACConfig(obs_dim=3, action_dim=2, hidden_dims=())
    assert hash(SACConfig(obs_dim=3, action_dim=2, hidden_dims=[4, 4])) == hash(
        SACConfig(obs_dim=3, action_dim=2, hidden_dims=(4, 4))
    )
    with pytest.raises(TypeError, match="tau"):
        default_hyperparams(tau=0.1)
    hparams = SACHyperparams.default(gamma=0.85)
    for leaf in jax.tree.leaves(hparams):
        assert leaf.shape == () and leaf.dtype == jnp.float32
    np.testing.assert_allclose(hparams.gamma, 0.85, rtol=1e-6)
    np.testing.assert_allclose(hparams.critic_tau, 0.01)
    np.testing.assert_allclose(hparams.encoder_tau, 0.05)


def test_update_frequencies_skip_actor_and_target_steps(raw_state, batch):
    config = dataclasses.replace(MAIN, cost_mode="none", actor_update_freq=2, target_update_freq=3)
    agent = make_sac(config)
    hparams = default_hyperparams(actor_lr=1e-2, critic_lr=1e-2, alpha_lr=1e-2)
    state = raw_state.replace(cost_critic=None, cost_critic_target=None, lagrange=None)
    update = jit(agent.update)
    moved = []
    for i in range(4):
        new, _ = update(state, batch, hparams, jax.random.PRNGKey(40 + i))
        actor_moved = not np.allclose(
            new.actor.params["params"]["trunk"]["output"]["kernel"],
            state.actor.params["params"]["trunk"]["output"]["kernel"],
        )
        alpha_moved = float(new.log_alpha.params) != float(state.log_alpha.params)
        target_moved = not np.allclose(
            new.critic_target["params"]["q_heads"]["trunk"]["output"]["kernel"],
            state.critic_target["params"]["q_heads"]["trunk"]["output"]["kernel"],
        )
        assert actor_moved == alpha_moved
        moved.append((actor_moved, target_moved))
        state = new
    # Steps 0..3: actor on 0 and 2, targets on 0 and 3; the critic learns every step.
    assert moved == [(True, True), (False, False), (True, False), (False, True)]
    assert int(state.update_step) == 4
