"""Regressions for jax 0.10's CPU-runtime deadlock on small machines (2 cores).

Each case runs in a subprocess with a timeout, so a regression fails instead of hanging
the suite. The subprocesses use the tests' compilation cache: the deadlocks are in running
the programs (the cache key includes the XLA flags, so a missing flag is a cache miss).
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest


@pytest.mark.slow
def test_batched_thesis_init_does_not_deadlock():
    # jax 0.10's CPU runtime deadlocks (2 cores) when two batched LAPACK QRs run at once,
    # which a vmapped init of thesis-size SAC networks used to do. Run in a subprocess so
    # that a regression fails here instead of hanging the suite.
    code = textwrap.dedent(
        """
        import jax, jax.numpy as jnp
        jax.config.update("jax_compilation_cache_dir", "/tmp/jaxsafe_test_jax_cache")
        from jaxsafe.algos import hyperparams, sac
        cfg = sac.SACConfig(obs_dim=31, action_dim=4, network="thesis",
                            cost_mode="safety_training")
        agent = sac.make_sac(cfg)
        hp = jax.tree.map(lambda x: jnp.stack([x, x]), hyperparams.default_hyperparams())
        keys = jax.random.split(jax.random.PRNGKey(0), 2)
        jax.block_until_ready(jax.jit(jax.vmap(agent.init))(keys, hp))
        print("ok")
        """
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=240
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().endswith("ok")


@pytest.mark.slow
def test_many_fetch_push_envs_step_on_cpu():
    # Regression for the same jax 0.10 CPU deadlock in MJX's solver: 1,024 batched
    # FetchPush envs used to hang on 2 cores. jaxsafe sets the XLA flag on import.
    code = textwrap.dedent(
        """
        import os
        import jaxsafe.envs as E
        import jax, jax.numpy as jnp
        jax.config.update("jax_compilation_cache_dir", "/tmp/jaxsafe_test_jax_cache")
        assert "concurrency_optimized_scheduler=false" in os.environ["XLA_FLAGS"]
        env = E.make("FetchPush")
        state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 1024))
        state = jax.jit(jax.vmap(env.step))(state, jnp.zeros((1024, 4)))
        jax.block_until_ready(state)
        print("ok")
        """
    )
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXSAFE_KEEP_XLA_FLAGS")}
    env["JAX_PLATFORMS"] = "cpu"
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().endswith("ok")
