"""DrQ and the pixel agents: targets averaged over K views and the loss over M views (hand
computation on tiny nets), gradient flow into the shared encoder, every algo x cost mode
under a seed/hparam vmap, and a short DrQ training run through the compiled loop.

Compile budget (CPU): one jit of the two critic losses, one of the gradients, 15
``eval_shape`` traces, and one vmapped loop chunk (~20 s in all on 2 cores).
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe import loop, sweep
from jaxsafe import networks as nets
from jaxsafe import program as program_lib
from jaxsafe.algos import registry
from jaxsafe.algos.drq import PixelViews
from jaxsafe.algos.hyperparams import pixel_default_hyperparams as default_hyperparams
from jaxsafe.algos.pixel_sac import PixelSACConfig, make_pixel_sac
from jaxsafe.config import HyperparamsConfig, TrainConfig
from jaxsafe.types import Transition
from tests.pixel_probes import PixelPointReach

jax.config.update("jax_compilation_cache_dir", os.path.join("/tmp", "jaxsafe_test_jax_cache"))

_ON_CPU = jax.default_backend() == "cpu"
# Cheap XLA options on CPU: level 0 for programs run once, level 1 for the training loop
# (level 0 makes the convolutions ~15x slower to run).
jit = functools.partial(
    jax.jit,
    compiler_options={"xla_backend_optimization_level": 0,
                      "xla_llvm_disable_expensive_passes": True} if _ON_CPU else None,
)
jit_loop = functools.partial(
    jax.jit,
    compiler_options={"xla_backend_optimization_level": 1,
                      "xla_llvm_disable_expensive_passes": True} if _ON_CPU else None,
)

B, A, R = 5, 2, 3
IMAGE = (12, 12, 6)  # two 12 x 12 frames; 2 conv layers: 12 -> 5 -> 3
K, M = 2, 3  # different on purpose
TINY = dict(robot_dim=R, feature_dim=4, hidden_dims=(8,), robot_hidden_dims=(4,), cnn_layers=2,
            cnn_filters=4)


def _np(x):
    return np.asarray(x, np.float64)


def _views(rng, num):
    pixels = rng.integers(0, 256, (num, B) + IMAGE, dtype=np.uint8)
    robot = rng.normal(size=(num, B, R)).astype(np.float32)
    return PixelViews(jnp.asarray(pixels), jnp.asarray(robot))


@pytest.fixture(scope="module")
def setup():
    config = PixelSACConfig.drq(IMAGE, A, q_augmentations=M, cost_mode="safety_training", **TINY)
    agent = make_pixel_sac(config)
    hparams = default_hyperparams()
    init = jit(agent.init)
    state = init(jax.random.PRNGKey(0), hparams)
    other = init(jax.random.PRNGKey(1), hparams)  # distinct "target" parameters
    rng = np.random.default_rng(0)
    return dict(
        config=config, agent=agent, state=state,
        critic_target={"encoder": other.critic.params["encoder"],
                       "head": other.critic.params["head"]},
        cost_target=other.cost_critic.params,
        obs_views=_views(rng, M), next_views=_views(rng, K),
        action=jnp.asarray(rng.uniform(-1, 1, (B, A)).astype(np.float32)),
        reward=jnp.asarray(rng.normal(size=B).astype(np.float32)),
        cost=jnp.asarray(rng.uniform(0, 1, B).astype(np.float32)),
        terminated=jnp.asarray(np.array([False, True, False, False, False])),
        alpha=jnp.float32(0.3), gamma=jnp.float32(0.9), key=jax.random.PRNGKey(5),
    )


def _reference_parts(agent, state, critic_target, cost_target, obs_views, next_views, action, key):
    """Network outputs computed view by view (no batching over views)."""
    net = agent.networks
    enc = net.encoder.apply
    critic = state.critic.params
    eps = jax.random.normal(key, (K, B, A))  # documented: normal(key, [K, B, A])
    out = {"next_q": [], "next_cost_q": [], "log_prob": [], "q": [], "cost_q": []}
    for k in range(K):
        pixels, robot = next_views.pixels[k], next_views.robot[k]
        mu, log_std = net.actor.apply(state.actor.params, *enc(critic["encoder"], pixels, robot))
        x = mu + jnp.exp(log_std) * eps[k]
        # log pi from the noise (the change of variables of SPEC C.1, as sample_tanh_gaussian).
        normal = -0.5 * jnp.square(eps[k]) - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
        out["log_prob"].append(jnp.sum(normal - nets.tanh_log_det_jacobian(x), axis=-1))
        target_features = enc(critic_target["encoder"], pixels, robot)
        out["next_q"].append(net.critic.apply(critic_target["head"], *target_features, jnp.tanh(x)))
        out["next_cost_q"].append(net.critic.apply(cost_target, *target_features, jnp.tanh(x)))
    for m in range(M):
        features = enc(critic["encoder"], obs_views.pixels[m], obs_views.robot[m])
        out["q"].append(net.critic.apply(critic["head"], *features, action))
        out["cost_q"].append(net.critic.apply(state.cost_critic.params, *features, action))
    return out


def test_drq_targets_average_over_k_and_losses_sum_over_m(setup):
    s = setup
    agent, state = s["agent"], s["state"]
    not_done = 1.0 - s["terminated"].astype(jnp.float32)

    def losses(state):
        critic = agent.losses.critic(
            state.critic.params, s["critic_target"], state.actor.params, s["alpha"],
            s["obs_views"], s["next_views"], s["action"], s["reward"], not_done, s["gamma"], s["key"])
        cost = agent.losses.cost_critic(
            state.cost_critic.params, s["cost_target"], state.critic.params, s["critic_target"],
            state.actor.params, s["alpha"], s["obs_views"], s["next_views"], s["action"],
            s["cost"], s["terminated"], s["gamma"], s["key"])
        parts = _reference_parts(agent, state, s["critic_target"], s["cost_target"],
                                 s["obs_views"], s["next_views"], s["action"], s["key"])
        return critic, cost, parts

    (critic_loss, critic_aux), (cost_loss, cost_aux), parts = jit(losses)(state)
    parts = jax.tree.map(_np, parts)
    r, c, d = _np(s["reward"]), _np(s["cost"]), _np(s["terminated"])
    alpha, gamma = 0.3, float(s["gamma"])
    per_view = [r + gamma * (1 - d) * (np.min(parts["next_q"][k], 0) - alpha * parts["log_prob"][k])
                for k in range(K)]
    y = np.mean(per_view, axis=0)
    assert np.max(np.abs(per_view[0] - per_view[1])) > 1e-3  # the K views differ
    expected = sum(np.mean((parts["q"][m][i] - y) ** 2) for m in range(M) for i in range(2))
    np.testing.assert_allclose(_np(critic_aux["target"]), y, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(critic_loss), expected, rtol=1e-5)
    assert abs(expected - sum(np.mean((parts["q"][0][i] - y) ** 2) for i in range(2))) > 1e-3

    # Cost critic: max over the target heads, entropy term, same K / M structure (eq. 4.4).
    cost_view = [c + gamma * (1 - d) * (np.max(parts["next_cost_q"][k], 0)
                                        - alpha * parts["log_prob"][k]) for k in range(K)]
    y_cost = np.mean(cost_view, axis=0)
    expected_cost = sum(np.mean((parts["cost_q"][m][i] - y_cost) ** 2)
                        for m in range(M) for i in range(2))
    np.testing.assert_allclose(_np(cost_aux["target"]), y_cost, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(cost_loss), expected_cost, rtol=1e-5)


def _max_abs(tree):
    return max(float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(tree))


def test_only_the_reward_critic_reaches_the_shared_encoder(setup):
    """Gradients: actor and cost-critic losses give exactly zero to the shared CNN and robot
    encoder (stop_gradient, SPEC H.4 fixed); the critic loss does not."""
    s = setup
    agent, state = s["agent"], s["state"]
    not_done = 1.0 - s["terminated"].astype(jnp.float32)
    pixels, robot = s["obs_views"].pixels[0], s["obs_views"].robot[0]

    def grads(state):
        actor_grads = jax.grad(agent.losses.actor, argnums=(0, 1), has_aux=True)(
            state.actor.params, state.critic.params, state.cost_critic.params, s["alpha"],
            jnp.float32(0.0), pixels, robot, s["key"])[0]
        cost_grads = jax.grad(agent.losses.cost_critic, argnums=(0, 2), has_aux=True)(
            state.cost_critic.params, s["cost_target"], state.critic.params, s["critic_target"],
            state.actor.params, s["alpha"], s["obs_views"], s["next_views"], s["action"],
            s["cost"], s["terminated"], s["gamma"], s["key"])[0]
        critic_grads = jax.grad(agent.losses.critic, has_aux=True)(
            state.critic.params, s["critic_target"], state.actor.params, s["alpha"],
            s["obs_views"], s["next_views"], s["action"], s["reward"], not_done, s["gamma"],
            s["key"])[0]
        return actor_grads, cost_grads, critic_grads

    (actor_own, actor_to_critic), (cost_own, cost_to_critic), critic_grads = jit(grads)(state)
    for name in ("cnn", "robot_encoder"):
        assert _max_abs(actor_to_critic["encoder"][name]) == 0.0, name
        assert _max_abs(cost_to_critic["encoder"][name]) == 0.0, name
        assert _max_abs(critic_grads["encoder"][name]) > 0.0, name
    assert _max_abs(actor_own) > 0.0 and _max_abs(cost_own) > 0.0


ALL_COST_MODES = ("none", "reward", "safety_training", "safety_evaluation", "lagrangian")


@pytest.mark.parametrize(
    "algo,cost_modes",
    [("drq", ALL_COST_MODES), ("sac", ("safety_evaluation", "lagrangian")),
     ("sac_ae", ("safety_training", "safety_evaluation"))],
)
def test_cost_modes_under_seed_and_hparam_vmap(algo, cost_modes):
    """Registry agents trace vmapped init/update/act/eval_act (``eval_shape``): every cost
    mode with DrQ; the cost-critic paths (shared by all three agents) with SAC / SAC-AE."""
    seeds, image = 2, (16, 16, 6)  # the thesis' 4 conv layers need >= 15 pixels
    obs = {"pixels": jax.ShapeDtypeStruct((seeds, B) + image, jnp.uint8),
           "robot": jax.ShapeDtypeStruct((seeds, B, R), jnp.float32)}
    scalar = jax.ShapeDtypeStruct((seeds, B), jnp.float32)
    flag = jax.ShapeDtypeStruct((seeds, B), jnp.bool_)
    batch = Transition(obs, jax.ShapeDtypeStruct((seeds, B, A), jnp.float32), scalar, scalar,
                       scalar, flag, flag, obs)
    one_obs = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[2:], x.dtype), obs)
    keys = jax.ShapeDtypeStruct((seeds, 2), jnp.uint32)
    hparams = jax.tree.map(lambda x: jnp.stack([x, 2 * x]), default_hyperparams())
    spec = registry.get_algo(algo, pixels=True)
    for cost in cost_modes:
        config = TrainConfig.from_flat(algo=algo, pixels=True, cost=cost, network="thesis", feature_dim=4,
                             hidden_dims=(8,), robot_hidden_dims=(4,))
        agent = spec.make_agent(config, one_obs, A)
        assert agent.config.image_shape == image and agent.config.robot_dim == R
        assert agent.config.augmentation == ("crop" if algo == "drq" else "none")
        assert agent.config.autoencoder == (algo == "sac_ae")
        state = jax.eval_shape(jax.vmap(agent.init), keys, hparams)
        new_state, metrics = jax.eval_shape(jax.vmap(agent.update), state, batch, hparams, keys)
        assert jax.tree.structure(new_state) == jax.tree.structure(state)
        assert all(m.shape == (seeds,) for m in metrics.values())
        assert ("loss/cost_critic" in metrics) == (cost in ("safety_training",
                                                            "safety_evaluation", "lagrangian"))
        assert ("loss/autoencoder" in metrics) == (algo == "sac_ae")
        action = jax.eval_shape(jax.vmap(agent.eval_act), state, obs, keys, hparams)
        assert action.shape == (seeds, B, A)
        explore = functools.partial(agent.act, deterministic=False)
        act = jax.eval_shape(jax.vmap(explore), state, obs, keys)
        assert act.shape == (seeds, B, A)


def test_registry_needs_pixels_for_pixel_agents():
    with pytest.raises(ValueError, match="pass --pixels"):
        registry.get_algo("drq")
    with pytest.raises(ValueError, match="unknown pixel algo"):
        registry.get_algo("ppo", pixels=True)
    assert not registry.get_algo("sac").pixels and registry.get_algo("sac", pixels=True).pixels
    with pytest.raises(ValueError, match="pixel agents only"):
        TrainConfig.from_flat(hparams=HyperparamsConfig(autoencoder_lr=1e-4))


def test_cli_builds_the_pixel_env_agent_and_replay():
    """``--algo drq --pixels`` on FetchReach: PixelObsWrapper, the DrQ config, the frame-once
    replay (no compile: shapes only); a replay overflow metric stops the run."""
    from jaxsafe import train

    args = train.parse_args([
        "--algo", "drq", "--pixels", "--env", "FetchReach", "--cost", "safety_training",
        "--reproduce-drq-robot-bug", "--hparams.autoencoder-lr", "3e-5", "--network", "thesis",
        "--feature-dim", "50", "--robot-hidden-dims", "32", "64", "--num-envs", "4",
        "--replay-capacity", "1000", "--batch-size", "32"])
    config = args.config
    assert config.agent.algo == "drq" and config.pixels.enabled and config.pixels.reproduce_drq_robot_bug
    assert config.hparams.autoencoder_lr == 3e-5 and config.pixels.robot_hidden_dims == (32, 64)
    env = program_lib.make_env(config)
    assert type(env).__name__ == "PixelObsWrapper" and env.frame_stack == 3
    spec = registry.get_algo(config.agent.algo, config.pixels.enabled)
    agent_input = loop.observation_spec(env, spec.observation_fn)
    assert agent_input["pixels"].shape == (84, 84, 9) and agent_input["robot"].shape == (10,)
    agent = spec.make_agent(config, agent_input, env.action_size)
    assert agent.networks.feature_dim == 39200  # SPEC C.1: 32 x 35 x 35
    assert (agent.config.target_augmentations, agent.config.q_augmentations) == (2, 2)
    assert agent.config.image_pad == 4 and agent.config.reproduce_drq_robot_bug
    replay = loop.build_replay(config, env, spec)
    assert replay.capacity == 1000 and replay.frame_slots == 250 + 5 + 3  # episodes of 50
    runs = sweep.make_runs(config)
    train.check_replay([{"train/replay_frame_overflow": 0.0}], runs, 10)
    with pytest.raises(train.ReplayOverflowError, match="min-episode-length"):
        train.check_replay([{"train/replay_frame_overflow": 1.0}], runs, 10)


@pytest.mark.slow
def test_drq_training_run_lowers_the_critic_loss_and_stores_raw_frames():
    """DrQ (K = M = 2, robot vector) on the pixel probe, 2 vmapped seeds, through the loop:
    the critic loss falls, the frame rings never overflow, and the buffer holds the env's
    un-augmented frames."""
    config = TrainConfig.from_flat(
        env="tests.pixel_probes:PixelPointReach", algo="drq", pixels=True, network="modern",
        feature_dim=16, hidden_dims=(32,), robot_hidden_dims=(16,), num_envs=8,
        total_env_steps=320, batch_size=32, replay_capacity=2000, updates_per_iteration=2,
        init_steps=80, chunk_length=20, eval_interval=0, seeds=2,
        hparams=HyperparamsConfig(actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, gamma=0.9,
                                  init_temperature=0.1),
    )
    env = PixelPointReach(cost_center=None)
    parts = program_lib.make_train_parts(config, env)
    assert parts.replay.frame_slots == 250 + 25 + 3  # C_T + C_T / episode_length + k
    runs = sweep.make_runs(config)
    hparams = sweep.make_run_hyperparams(config, runs, registry.get_algo("drq", True))
    axes = sweep.state_axes()
    init = jit(jax.vmap(parts.init, in_axes=(0, 0), out_axes=axes))
    chunk = jit_loop(jax.vmap(parts.train_chunk, in_axes=(axes,), out_axes=(axes, 0)))
    state = init(sweep.run_keys(runs), hparams)
    state, first = chunk(state)
    state, second = chunk(state)
    assert np.all(np.asarray(first["train/updates"]) == 22)
    assert np.all(np.asarray(second["train/updates"]) == 40)
    first_loss, second_loss = np.asarray(first["loss/critic"]), np.asarray(second["loss/critic"])
    assert np.all(np.isfinite(second_loss)) and first_loss[0] != first_loss[1]
    assert np.all(second_loss < 0.5 * first_loss), (first_loss, second_loss)
    assert np.all(np.asarray(second["train/replay_frame_overflow"]) == 0)
    # The newest stored transitions: next_obs is the env's final_obs, bit for bit.
    replay = parts.replay
    run = sweep.select_run(state, 1)
    last_row = (int(run.replay.insert_position) - 1) % (replay.capacity // config.env.num_envs)
    stored = jit(replay.gather)(run.replay, last_row * config.env.num_envs + jnp.arange(config.env.num_envs))
    np.testing.assert_array_equal(np.asarray(stored.next_obs["pixels"]),
                                  np.asarray(run.env.final_obs["pixels"]))
    np.testing.assert_array_equal(np.asarray(stored.next_obs["robot"]),
                                  np.asarray(run.env.final_obs["robot"]))


def test_flat_optimizer_gives_the_pixel_agent_the_same_updates(setup):
    """``flat_optimizer`` on DrQ (encoder, heads, cost critic, temperature): two updates
    equal the leaf-by-leaf Adam's."""
    import dataclasses

    from tests.algos.test_sac_recipe import assert_same_learners

    config = setup["config"]
    flat_agent = make_pixel_sac(dataclasses.replace(config, flat_optimizer=True))
    hparams = default_hyperparams()
    rng = np.random.default_rng(3)
    obs, next_obs = _views(rng, 1), _views(rng, 1)
    batch = Transition(
        obs={"pixels": obs.pixels[0], "robot": obs.robot[0]}, action=setup["action"],
        reward=setup["reward"], cost=setup["cost"], teacher_reward=jnp.zeros(B),
        terminated=setup["terminated"], truncated=jnp.zeros(B, bool),
        next_obs={"pixels": next_obs.pixels[0], "robot": next_obs.robot[0]},
    )  # fmt: skip
    tree_state = setup["state"]
    flat_state = jit(flat_agent.init)(jax.random.PRNGKey(0), hparams)
    tree_update, flat_update = jit(setup["agent"].update), jit(flat_agent.update)
    for i in range(2):
        key = jax.random.PRNGKey(30 + i)
        tree_state, _ = tree_update(tree_state, batch, hparams, key)
        flat_state, _ = flat_update(flat_state, batch, hparams, key)
    assert_same_learners(flat_state, tree_state, rtol=1e-5, atol=1e-6)
    assert flat_state.critic.opt_state.inner_state[0].mu.ndim == 1
