"""State SAC's recipe options: --no-layer-norm, --obs-norm and the C51 reward critic.

Numpy references reuse the float64 networks of ``tests/algos/test_sac.py``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe import normalization
from jaxsafe.algos.common import policy_params, with_policy_params
from jaxsafe.algos.hyperparams import default_hyperparams
from jaxsafe.algos.sac import SACConfig, make_sac
from jaxsafe.config import TrainConfig
from tests.algos.test_sac import (
    TINY,
    _dense,
    _np,
    _perturb,
    _projection,
    _relu,
    _tame,
    _trunk,
    jit,
    make_batch,
    np_sample,
)

HP = default_hyperparams(gamma=0.9, init_temperature=0.2, critic_lr=1e-2, actor_lr=3e-3)
ATOMS, V_MIN, V_MAX = 7, -3.0, 3.0
C51 = SACConfig(
    **TINY, cost_mode="safety_evaluation", num_atoms=ATOMS, v_min=V_MIN, v_max=V_MAX
)


def _paths(params):
    return [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(params)[0]]


# --- LayerNorm -------------------------------------------------------------------------


def test_no_layer_norm_gives_plain_mlps_and_the_default_keeps_them():
    plain = make_sac(SACConfig(**TINY, layer_norm=False))
    state = plain.init(jax.random.PRNGKey(0), HP)
    for params in (state.actor.params, state.critic.params):
        assert not [p for p in _paths(params) if "norm" in p]
    default = make_sac(SACConfig(**TINY)).init(jax.random.PRNGKey(0), HP)
    assert any("'norm_0'" in p for p in _paths(default.actor.params))
    assert any("'projection']['norm'" in p for p in _paths(default.critic.params))
    # Linear -> ReLU everywhere, and the same Linear parameters as with LayerNorm.
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, TINY["obs_dim"]))
    mu, _ = plain.networks.actor.apply(state.actor.params, obs)
    p = _np(state.actor.params)["params"]
    x = _relu(_dense(p["projection"]["dense"], np.asarray(obs, np.float64)))
    x = _relu(_dense(p["trunk"]["hidden_0"], x))
    np.testing.assert_allclose(mu, _dense(p["trunk"]["output"], x)[:, : TINY["action_dim"]],
                               rtol=1e-5, atol=1e-6)  # fmt: skip
    same = jax.tree.map(
        lambda a, b: bool(np.array_equal(a, b)),
        state.actor.params["params"]["trunk"]["hidden_0"],
        default.actor.params["params"]["trunk"]["hidden_0"],
    )
    assert all(jax.tree.leaves(same))


# --- C51 critic ------------------------------------------------------------------------


def _np_logits(params, obs, action):
    """[2, B, N] float64 logits of the categorical twin critic."""
    p = _np(params)["params"]
    features = _projection(p["projection"], np.asarray(obs, np.float64))
    x = np.concatenate([features, np.asarray(action, np.float64)], axis=-1)
    heads = p["q_heads"]["trunk"]
    return np.stack([_trunk(jax.tree.map(lambda leaf, h=h: leaf[h], heads), x) for h in (0, 1)])


def _np_softmax(logits):
    z = np.exp(logits - logits.max(-1, keepdims=True))
    return z / z.sum(-1, keepdims=True)


def _np_project(probs, reward, discount, offset):
    atoms = np.linspace(V_MIN, V_MAX, ATOMS)
    delta = atoms[1] - atoms[0]
    out = np.zeros_like(probs)
    for b in range(probs.shape[0]):
        for i in range(ATOMS):
            value = np.clip(reward[b] + discount[b] * (atoms[i] + offset[b]), V_MIN, V_MAX)
            out[b] += probs[b, i] * np.maximum(0.0, 1.0 - np.abs((value - atoms) / delta))
    return out


@pytest.fixture(scope="module")
def c51():
    agent = make_sac(C51)
    state = _tame(jit(agent.init)(jax.random.PRNGKey(0), HP))  # moderate log-stds
    state = state.replace(critic_target=_perturb(state.critic.params, jax.random.PRNGKey(3), 0.3))
    return agent, state


def test_categorical_critic_has_atom_logits_and_a_scalar_cost_critic(c51):
    agent, state = c51
    obs = jnp.zeros((4, TINY["obs_dim"]))
    action = jnp.zeros((4, TINY["action_dim"]))
    assert agent.networks.critic.apply(state.critic.params, obs, action).shape == (2, 4, ATOMS)
    cost = agent.networks.cost_critic.apply(state.cost_critic.params, obs, action)
    assert cost.shape == (2, 4)


def test_categorical_critic_loss_matches_numpy(c51):
    agent, state = c51
    batch = make_batch(jax.random.PRNGKey(5))
    reward = 0.5 * batch.reward
    key = jax.random.PRNGKey(11)
    alpha = jnp.float32(0.3)
    args = (state.critic.params, state.critic_target, state.actor.params, alpha, batch)
    loss, aux = agent.losses.critic(*args, reward, HP.gamma, key)

    next_action, next_log_prob = np_sample(state.actor.params, batch.next_obs, key)
    discount = 0.9 * (1.0 - np.asarray(batch.terminated, np.float64))
    next_probs = _np_softmax(_np_logits(state.critic_target, batch.next_obs, next_action))
    projected = np.stack(
        [_np_project(p, np.asarray(reward), discount, -0.3 * next_log_prob) for p in next_probs]
    )
    atoms = np.linspace(V_MIN, V_MAX, ATOMS)
    means = projected @ atoms  # [2, B]
    target = np.where((means[0] < means[1])[:, None], projected[0], projected[1])
    logits = _np_logits(state.critic.params, batch.obs, batch.action)
    log_p = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    expected = sum(np.mean(-np.sum(target * log_p[h], axis=-1)) for h in range(2))
    np.testing.assert_allclose(loss, expected, rtol=1e-4)
    np.testing.assert_allclose(aux["target"], target @ atoms, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(aux["q"], _np_softmax(logits) @ atoms, rtol=1e-4, atol=1e-5)
    assert not np.allclose(projected[0], projected[1])  # the min-mean choice matters here

    # The actor reads the expected values: q_pi = min over heads of sum_j p_j z_j.
    _, actor_aux = agent.losses.actor(
        state.actor.params, state.critic.params, state.cost_critic.params, alpha, 0.0,
        batch.obs, key,
    )  # fmt: skip
    action, _ = np_sample(state.actor.params, batch.obs, key)
    q_pi = (_np_softmax(_np_logits(state.critic.params, batch.obs, action)) @ atoms).min(0)
    np.testing.assert_allclose(actor_aux.q_pi, q_pi, rtol=1e-4, atol=1e-5)


def test_categorical_agent_learns_the_mean_of_a_one_step_return(c51):
    """Terminal one-step transitions with reward 1 +- 1: the critic's mean goes to ~1 and
    the selector (safety_evaluation) and the other agent functions run."""
    agent, state = c51
    update = jit(agent.update)
    hp = HP.replace(critic_lr=jnp.float32(3e-2))
    key = jax.random.PRNGKey(0)
    for _ in range(150):
        key, key_batch, key_update = jax.random.split(key, 3)
        batch = make_batch(key_batch, 32)
        noise = jnp.where(jnp.arange(32) % 2 == 0, 1.0, -1.0)
        batch = batch._replace(reward=1.0 + noise, terminated=jnp.ones((32,), bool))
        state, metrics = update(state, batch, hp, key_update)
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert abs(float(metrics["train/q_mean"]) - 1.0) < 0.15, metrics["train/q_mean"]
    assert abs(float(metrics["train/target_q_mean"]) - 1.0) < 1e-5  # terminal: just r
    obs = jax.random.normal(jax.random.PRNGKey(1), (3, TINY["obs_dim"]))
    actions = jit(agent.eval_act)(state, obs, jax.random.PRNGKey(2), hp)
    assert actions.shape == (3, TINY["action_dim"]) and np.all(np.abs(actions) <= 1.0)


# --- observation normalisation ---------------------------------------------------------


@pytest.mark.slow
def test_obs_norm_update_and_act_equal_the_plain_agent_on_normalised_observations():
    cfg = dict(TINY, cost_mode="safety_evaluation")
    normed = make_sac(SACConfig(**cfg, obs_norm=True, obs_norm_clip=2.0))
    plain = make_sac(SACConfig(**cfg))
    assert plain.observe is None and normed.observe is not None
    state = normed.init(jax.random.PRNGKey(0), HP)
    assert int(state.obs_norm.count) == 0
    stream = [3.0 + 2.0 * jax.random.normal(jax.random.PRNGKey(i), (5, TINY["obs_dim"]))
              for i in range(3)]  # fmt: skip
    for obs in stream:
        state = normed.observe(state, obs)
    everything = np.concatenate([np.asarray(o, np.float64) for o in stream])
    np.testing.assert_allclose(state.obs_norm.mean, everything.mean(0), rtol=1e-5)
    np.testing.assert_allclose(state.obs_norm.variance, everything.var(0), rtol=1e-4)

    def norm(x):
        return normalization.normalize(state.obs_norm, x, clip=2.0, eps=0.01)

    batch = make_batch(jax.random.PRNGKey(5))
    batch = batch._replace(obs=3.0 + 2.0 * batch.obs, next_obs=3.0 + 5.0 * batch.next_obs)
    key = jax.random.PRNGKey(7)
    new_normed, m_normed = jit(normed.update)(state, batch, HP, key)
    plain_state = state.replace(obs_norm=None)
    plain_batch = batch._replace(obs=norm(batch.obs), next_obs=norm(batch.next_obs))
    new_plain, m_plain = jit(plain.update)(plain_state, plain_batch, HP, key)
    # The update normalises obs and next_obs (so the targets) with the same statistics,
    # and leaves the statistics alone (the loop updates them from collected data).
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5),
        new_normed.replace(obs_norm=None),
        new_plain,
    )
    assert m_normed.keys() == m_plain.keys()
    jax.tree.map(np.testing.assert_array_equal, new_normed.obs_norm, state.obs_norm)

    obs = 3.0 + 4.0 * jax.random.normal(jax.random.PRNGKey(9), (4, TINY["obs_dim"]))
    for deterministic in (True, False):
        np.testing.assert_allclose(
            normed.act(state, obs, key, deterministic),
            plain.act(plain_state, norm(obs), key, deterministic),
            rtol=1e-6,
        )
    np.testing.assert_allclose(
        normed.eval_act(state, obs, key, HP), plain.eval_act(plain_state, norm(obs), key, HP),
        rtol=1e-6,
    )  # fmt: skip
    # The policy as the teacher and the best-actor store see it.
    tree = policy_params(state)
    assert set(tree) == {"actor", "obs_norm"}
    mu, _ = normed.policy_apply(tree, obs)
    np.testing.assert_allclose(mu, plain.networks.actor.apply(state.actor.params, norm(obs))[0])
    fresh = normed.init(jax.random.PRNGKey(1), HP)
    back = with_policy_params(fresh, tree)
    jax.tree.map(np.testing.assert_array_equal, back.obs_norm, state.obs_norm)
    jax.tree.map(np.testing.assert_array_equal, back.actor.params, state.actor.params)
    assert policy_params(plain_state) is plain_state.actor.params


# --- bad values ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"num_atoms": 1}, "num_atoms=1 is not a distribution; use 0 .* or >= 2"),
        ({"num_atoms": -2}, "num_atoms must be 0 \\(scalar critic\\) or an int >= 2"),
        ({"num_atoms": 51, "v_min": 0.0, "v_max": 0.0}, "v_min < v_max, got v_min=0.0"),
        ({"num_atoms": 51, "v_min": 5.0, "v_max": -5.0}, "v_min < v_max, got v_min=5.0"),
        ({"obs_norm_clip": 0.0}, "obs_norm_clip must be a finite number > 0, got 0.0"),
        ({"obs_norm_eps": -1e-3}, "obs_norm_eps must be a finite number > 0"),
    ],
)
def test_bad_values_are_refused_with_the_allowed_ones(fields, message):
    with pytest.raises(ValueError, match=message):
        SACConfig(**TINY, **fields)
    with pytest.raises(ValueError, match=message):
        TrainConfig.from_flat(**fields)


def test_flags_and_their_refusals():
    from jaxsafe.train import parse_args

    config = parse_args(
        ["--no-layer-norm", "--obs-norm", "--num-atoms", "51", "--v-min", "-20", "--v-max", "0"]
    ).config
    agent = config.agent
    assert (agent.layer_norm, agent.obs_norm, agent.num_atoms) == (False, True, 51)
    assert (agent.v_min, agent.v_max) == (-20.0, 0.0)
    default = TrainConfig()
    assert (default.agent.layer_norm, default.agent.obs_norm, default.agent.num_atoms) == (
        True,
        False,
        0,
    )
    for fields, flag in (
        ({"obs_norm": True}, "--obs-norm"),
        ({"num_atoms": 51}, "--num-atoms 51"),
        ({"layer_norm": False}, "--no-layer-norm"),
    ):
        with pytest.raises(ValueError, match=f"{flag}: supported by the state agent only"):
            default.replace(pixels=True, algo="drq", **fields)


# --- the flat optimiser ------------------------------------------------------------------


def assert_same_learners(state, other, rtol: float, atol: float) -> None:
    """The parameters of every learner of two agent states agree."""
    for name in ("actor", "critic", "cost_critic", "log_alpha"):
        jax.tree.map(
            lambda a, b: np.testing.assert_allclose(a, b, rtol=rtol, atol=atol),
            getattr(state, name).params,
            getattr(other, name).params,
        )


def test_flat_optimizer_makes_the_same_updates_with_one_vector_per_moment():
    """``flat_optimizer`` changes only the optimiser state's layout: three updates of the
    lagrangian agent (every Adam: actor, critic, cost critic, temperature) give the same
    parameters and metrics as the leaf-by-leaf Adam, and each moment is one vector."""
    cfg = dict(TINY, cost_mode="lagrangian")
    tree_agent, flat_agent = make_sac(SACConfig(**cfg)), make_sac(SACConfig(**cfg, flat_optimizer=True))
    tree_state = tree_agent.init(jax.random.PRNGKey(0), HP)
    flat_state = flat_agent.init(jax.random.PRNGKey(0), HP)
    jax.tree.map(np.testing.assert_array_equal, flat_state.critic.params, tree_state.critic.params)
    adam = flat_state.critic.opt_state.inner_state[0]
    size = sum(x.size for x in jax.tree.leaves(flat_state.critic.params))
    assert adam.mu.shape == adam.nu.shape == (size,)
    assert len(jax.tree.leaves(tree_state.critic.opt_state.inner_state[0].mu)) > 1
    tree_update, flat_update = jit(tree_agent.update), jit(flat_agent.update)
    for i in range(3):
        batch, key = make_batch(jax.random.PRNGKey(10 + i)), jax.random.PRNGKey(20 + i)
        tree_state, tree_metrics = tree_update(tree_state, batch, HP, key)
        flat_state, flat_metrics = flat_update(flat_state, batch, HP, key)
        assert_same_learners(flat_state, tree_state, rtol=1e-6, atol=1e-7)
        jax.tree.map(
            lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6),
            flat_metrics,
            tree_metrics,
        )
    moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))),
                         flat_state.critic.params, flat_agent.init(jax.random.PRNGKey(0), HP).critic.params)  # fmt: skip
    assert max(jax.tree.leaves(moved)) > 1e-4  # the updates did move the parameters
    with pytest.raises(ValueError, match="flat_optimizer must be True or False"):
        SACConfig(**cfg, flat_optimizer=1)
    with pytest.raises(ValueError, match="flat_optimizer must be true or false"):
        TrainConfig.from_flat(flat_optimizer="yes")
