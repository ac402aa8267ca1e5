"""DrQ augmentation: shapes and dtypes, crops inside the padded image, per-image and per-key
randomness, edge padding, and independent obs / next-obs views (SPEC C.2, STYLE 12)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe.algos import augment
from jaxsafe.algos.drq import make_views
from jaxsafe.algos.pixel_sac import PixelSACConfig
from jaxsafe.types import Transition

PAD = 4

# Jitted (cheap XLA options on CPU): eager dispatch of the vmapped slices is slower.
_FAST = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
jit = functools.partial(jax.jit, compiler_options=_FAST if jax.default_backend() == "cpu" else None)
random_crop = jit(augment.random_crop, static_argnums=2)
random_crop_views = jit(augment.random_crop_views, static_argnums=(2, 3))
views_of = jit(make_views, static_argnums=0)


def _images(batch=6, size=12, channels=9, seed=0):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.integers(0, 256, (batch, size, size, channels), dtype=np.uint8))


def test_shapes_dtypes_and_edge_padding():
    images = _images()
    padded = augment.pad_edge(images, PAD)
    assert padded.shape == (6, 12 + 2 * PAD, 12 + 2 * PAD, 9) and padded.dtype == jnp.uint8
    p = np.asarray(padded)
    np.testing.assert_array_equal(p[:, PAD:-PAD, PAD:-PAD], np.asarray(images))
    # Replicate padding: the border rows/cols repeat the image's edge pixels.
    np.testing.assert_array_equal(p[:, 0, PAD:-PAD], np.asarray(images)[:, 0])
    np.testing.assert_array_equal(p[:, -1, -1], np.asarray(images)[:, -1, -1])
    out = random_crop(jax.random.PRNGKey(0), images, PAD)
    assert out.shape == images.shape and out.dtype == jnp.uint8
    views = random_crop_views(jax.random.PRNGKey(0), images, 3, PAD)
    assert views.shape == (3,) + images.shape and views.dtype == jnp.uint8
    assert augment.random_crop(jax.random.PRNGKey(0), images, 0) is images


def test_crop_is_the_padded_window_at_its_offset_and_stays_inside():
    images = _images(batch=64)
    key = jax.random.PRNGKey(3)
    offsets = np.asarray(augment.crop_offsets(key, 64, PAD))
    assert offsets.min() >= 0 and offsets.max() <= 2 * PAD  # window inside the padded image
    assert len({tuple(o) for o in offsets}) > 10  # per-image offsets
    out = np.asarray(random_crop(key, images, PAD))
    padded = np.asarray(augment.pad_edge(images, PAD))
    for b, (dy, dx) in enumerate(offsets):
        np.testing.assert_array_equal(out[b], padded[b, dy : dy + 12, dx : dx + 12])
    # The centre offset (PAD, PAD) is the identity.
    centred = augment.crop(images, jnp.full((64, 2), PAD, jnp.int32), PAD)
    np.testing.assert_array_equal(np.asarray(centred), np.asarray(images))


def test_different_keys_give_different_crops_and_vmap_over_seeds():
    images = _images(batch=16)
    a = random_crop(jax.random.PRNGKey(1), images, PAD)
    b = random_crop(jax.random.PRNGKey(2), images, PAD)
    assert not np.array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(
        np.asarray(a), np.asarray(random_crop(jax.random.PRNGKey(1), images, PAD))
    )
    # Nested under a seed vmap: seed i equals the unvmapped call with key i.
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    batched = jit(jax.vmap(lambda k: augment.random_crop(k, images, PAD)))(keys)
    np.testing.assert_array_equal(
        np.asarray(batched[1]), np.asarray(random_crop(keys[1], images, PAD))
    )


def _batch(images, next_images, robot, next_robot):
    b = images.shape[0]
    zeros = jnp.zeros((b,), jnp.float32)
    flags = jnp.zeros((b,), bool)
    return Transition(
        obs={"pixels": images, "robot": robot}, action=jnp.zeros((b, 2)), reward=zeros,
        cost=zeros, teacher_reward=zeros, terminated=flags, truncated=flags,
        next_obs={"pixels": next_images, "robot": next_robot},
    )


def test_agent_views_use_independent_keys_and_leave_the_batch_raw():
    """make_views: M obs and K next views, independent crops, the robot vector untouched,
    the stored batch itself never modified; the H.5 switch swaps views k >= 1 for obs."""
    config = PixelSACConfig.drq((12, 12, 9), 2, robot_dim=3, cnn_layers=2, q_augmentations=3)
    images, next_images = _images(batch=8, seed=1), _images(batch=8, seed=2)
    robot, next_robot = jnp.ones((8, 3)), 2 * jnp.ones((8, 3))
    batch = _batch(images, next_images, robot, next_robot)
    raw = jax.tree.map(np.asarray, batch)
    key = jax.random.PRNGKey(7)
    obs_views, next_views = views_of(config, batch, key)
    assert obs_views.pixels.shape == (3, 8, 12, 12, 9) and next_views.pixels.shape == (2, 8, 12, 12, 9)
    key_obs, key_next, key_bug = jax.random.split(key, 3)
    np.testing.assert_array_equal(
        obs_views.pixels, random_crop_views(key_obs, images, 3, PAD))
    np.testing.assert_array_equal(
        next_views.pixels, random_crop_views(key_next, next_images, 2, PAD))
    assert not np.array_equal(obs_views.pixels[0], obs_views.pixels[1])
    np.testing.assert_array_equal(obs_views.robot, np.ones((3, 8, 3)))
    np.testing.assert_array_equal(next_views.robot, 2 * np.ones((2, 8, 3)))
    # No augmentation leaks into the stored batch (it is what the buffer returned).
    for got, want in zip(jax.tree.leaves(batch), jax.tree.leaves(raw), strict=True):
        np.testing.assert_array_equal(np.asarray(got), want)

    buggy = PixelSACConfig.drq((12, 12, 9), 2, robot_dim=3, cnn_layers=2,
                               reproduce_drq_robot_bug=True)
    _, bug_views = views_of(buggy, batch, key)
    np.testing.assert_array_equal(
        bug_views.pixels[0], random_crop_views(key_next, next_images, 1, PAD)[0])
    np.testing.assert_array_equal(
        bug_views.pixels[1], random_crop_views(key_bug, images, 1, PAD)[0])
    np.testing.assert_array_equal(bug_views.robot[0], next_robot)
    np.testing.assert_array_equal(bug_views.robot[1], robot)
    # No augmentation: one view each, the raw batch.
    plain = PixelSACConfig((12, 12, 9), 2, robot_dim=3, cnn_layers=2)
    plain_obs, plain_next = views_of(plain, batch, key)
    np.testing.assert_array_equal(plain_obs.pixels, images[None])
    np.testing.assert_array_equal(plain_next.pixels, next_images[None])
