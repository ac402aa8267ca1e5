"""Network initialisers: jaxsafe's orthogonal init equals flax's, also under vmap."""

from __future__ import annotations

import flax.linen as nn
import jax
import numpy as np
import pytest

from jaxsafe import networks


@pytest.mark.parametrize("shape", [(31, 64), (64, 31), (3, 3, 9, 32), (2, 5, 7)])
def test_orthogonal_equals_flax(shape):
    key = jax.random.PRNGKey(3)
    ours = networks.orthogonal(scale=2.0)(key, shape)
    flax_init = nn.initializers.orthogonal(scale=2.0)(key, shape)
    np.testing.assert_allclose(ours, flax_init, rtol=1e-6, atol=1e-6)
    # Columns (or rows, for wide matrices) are orthogonal with norm = scale.
    flat = np.asarray(ours).reshape(-1, shape[-1])
    gram = flat.T @ flat if flat.shape[0] >= flat.shape[1] else flat @ flat.T
    np.testing.assert_allclose(gram, 4.0 * np.eye(gram.shape[0]), atol=1e-4)


def test_vmapped_orthogonal_equals_per_key():
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    init = networks.orthogonal(scale=1.0)
    batched = jax.jit(jax.vmap(lambda k: init(k, (40, 24))))(keys)
    for i, key in enumerate(keys):
        np.testing.assert_allclose(batched[i], init(key, (40, 24)), rtol=1e-5, atol=1e-6)
