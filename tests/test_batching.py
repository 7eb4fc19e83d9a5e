"""map_batched (jaxnmpc/batching.py) on one device: a batch of one runs unbatched, so that its
`cond`s branch; a larger batch is vmapped; both give each row's own result."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from jaxnmpc import batching


def branchy(scale, row):
    """A `cond` on the row's data: under vmap it becomes a select that computes both sides."""
    return {"y": jax.lax.cond(row["x"] > 0, lambda x: scale * jnp.sin(x), jnp.cos, row["x"])}


def lowered(rows) -> str:
    mesh = Mesh(np.asarray(jax.local_devices()[:1]), ("batch",))
    return jax.jit(batching.local_map(branchy, mesh)).lower(2.0, rows).as_text()


def test_a_batch_of_one_runs_unbatched_and_equals_its_row_in_a_batch():
    one, two = {"x": np.array([0.5])}, {"x": np.array([0.5, -0.5])}
    assert "stablehlo.case" in lowered(one)  # the cond branches
    assert "stablehlo.case" not in lowered(two)  # vmapped: a select of both sides
    alone, _ = batching.map_batched(branchy, 2.0, one, devices=jax.local_devices()[:1])
    both, _ = batching.map_batched(branchy, 2.0, two, devices=jax.local_devices()[:1])
    assert alone["y"].shape == (1,)
    np.testing.assert_allclose(alone["y"], both["y"][:1], rtol=1e-15)
    np.testing.assert_allclose(both["y"], [2.0 * np.sin(0.5), np.cos(-0.5)], rtol=1e-15)
