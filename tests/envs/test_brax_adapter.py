"""brax interop: the adapter meets brax's Env interface and brax's SAC trains on it."""

import jax
import numpy as np
import pytest

from jaxsafe.envs.brax_adapter import install_brax_jax_compat, make_brax_env


@pytest.mark.slow
def test_adapter_interface_and_brax_sac_runs():
    install_brax_jax_compat()
    from brax.training.agents.sac import train as brax_sac

    env = make_brax_env("FetchReach")
    assert env.observation_size == 16 and env.action_size == 4
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))  # eager: seconds of op-by-op compiles
    assert state.obs.shape == (16,)
    assert not env.jaxsafe_env.config.auto_reset  # brax's wrappers do the resets

    progress = []
    _, params, _ = brax_sac.train(
        environment=env,
        num_timesteps=400,
        episode_length=50,
        num_envs=8,
        num_eval_envs=8,
        batch_size=32,
        min_replay_size=64,
        max_replay_size=1024,
        num_evals=1,
        seed=0,
        progress_fn=lambda step, metrics: progress.append(metrics),
    )
    reward = float(progress[-1]["eval/episode_reward"])
    # 50 steps of -distance, distances of at most ~0.5 m in reach: a finite, plausible sum.
    assert np.isfinite(reward) and -50.0 < reward < 0.0
    leaves = jax.tree.leaves(params)
    assert leaves and all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
