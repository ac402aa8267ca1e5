"""The physics implementation switch (``physics_impl``: MJX's JAX pipeline or MuJoCo Warp)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsafe.envs as E
from jaxsafe import quiet
from jaxsafe.config import TrainConfig
from jaxsafe.config_checks import validate_flat
from jaxsafe.envs import physics

WARP = quiet.warp_available()


def test_an_unknown_physics_impl_is_refused_with_the_allowed_ones():
    with pytest.raises(ValueError, match=r"physics_impl='cuda'.*\['jax', 'warp'\]"):
        E.make("FetchReach", physics_impl="cuda")


def test_warp_without_warp_lang_says_how_to_install_it(monkeypatch):
    monkeypatch.setattr(quiet, "warp_available", lambda: False)
    with pytest.raises(ValueError, match=r'pip install -e "\.\[warp\]"'):
        E.make("FetchReach", physics_impl="warp")


def test_the_cli_field_is_checked_and_reaches_the_env_factory():
    assert TrainConfig.from_flat(physics_impl="warp").env.option_dict == {"physics_impl": "warp"}
    assert "physics_impl" not in TrainConfig.from_flat().env.option_dict
    with pytest.raises(ValueError, match=r"physics_impl='cuda' is not allowed"):
        validate_flat(TrainConfig.from_flat(physics_impl="cuda").to_flat())
    with pytest.raises(ValueError, match="set it with --physics-impl"):
        validate_flat(TrainConfig.from_flat(env_options=("physics_impl=warp",)).to_flat())


def _with_warp_impl(data, value: float):
    """``data`` with a MuJoCo Warp ``_impl`` whose every field holds ``value``."""
    from mujoco.mjx.warp.types import DataWarp

    impl = DataWarp(
        **{f.name: jnp.full((2,), value) for f in dataclasses.fields(DataWarp) if f.init}
    )
    return data.replace(_impl=impl)


def test_select_data_takes_the_shared_warp_buffers_from_old():
    from mujoco.mjx.warp.types import DATA_NON_VMAP

    template = E.make("FetchReach", physics_impl="jax")._data_template
    old = _with_warp_impl(template.replace(qpos=jnp.zeros_like(template.qpos)), 0.0)
    new = _with_warp_impl(template.replace(qpos=jnp.ones_like(template.qpos)), 1.0)
    picked = physics.select_data(jnp.array(True), new, old)
    np.testing.assert_array_equal(picked.qpos, new.qpos)
    for f in dataclasses.fields(picked._impl):
        expected = 0.0 if f.name in DATA_NON_VMAP else 1.0
        np.testing.assert_array_equal(getattr(picked._impl, f.name), expected, err_msg=f.name)
    kept = physics.select_data(jnp.array(False), new, old)
    np.testing.assert_array_equal(kept.qpos, old.qpos)
    assert all(float(x) == 0.0 for x in jax.tree.leaves(jax.tree.map(jnp.max, kept._impl)))


def test_select_data_of_the_jax_impl_is_the_plain_select():
    env = E.make("FetchReach", physics_impl="jax")
    both = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 2)).data
    first, second = (jax.tree.map(lambda x, i=i: x[i], both) for i in (0, 1))
    for pred, expected in ((True, first), (False, second)):
        picked = physics.select_data(jnp.array(pred), first, second)
        for x, y in zip(jax.tree.leaves(picked), jax.tree.leaves(expected), strict=True):
            np.testing.assert_array_equal(x, y)


@pytest.mark.skipif(not WARP, reason="warp-lang is not installed (pip install -e '.[warp]')")
def test_warp_auto_reset_under_vmap_and_scan_matches_the_jax_impl():
    """Two resets in 12 steps of 4 vmapped envs: the observations of both impls agree."""
    acts = jax.random.uniform(jax.random.PRNGKey(1), (12, 4, 4), minval=-1.0, maxval=1.0)
    out = {}
    for impl in physics.PHYSICS_IMPLS:
        env = E.make("FetchPush", physics_impl=impl, episode_length=5)
        state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 4))

        def body(s, a, env=env):
            s = jax.vmap(env.step)(s, a)
            return s, (s.obs["observation"], s.final_obs["observation"], s.truncated)

        out[impl] = jax.jit(lambda s, body=body: jax.lax.scan(body, s, acts)[1])(state)
    for jax_leaf, warp_leaf in zip(out["jax"], out["warp"], strict=True):
        np.testing.assert_allclose(np.asarray(warp_leaf), np.asarray(jax_leaf), atol=1e-4)
    assert int(out["jax"][2].sum()) == 8  # both resets happened in every env


def test_a_warp_run_sizes_the_shared_contact_buffer_for_all_its_worlds(monkeypatch):
    """``jaxsafe.train`` asks for seeds x max(train envs, eval envs) worlds."""
    from jaxsafe import program

    with pytest.raises(ValueError, match="warp_max_worlds=0 must be an int >= 1"):
        E.make("FetchReach", warp_max_worlds=0)
    made = {}
    monkeypatch.setattr(program.envs, "make", lambda name, **options: made.update(options))
    config = TrainConfig.from_flat(
        physics_impl="warp", seeds=3, num_envs=64, num_eval_envs=100, env="FetchPush"
    )
    program.make_env(config)
    assert made == {"physics_impl": "warp", "warp_max_worlds": 300}
