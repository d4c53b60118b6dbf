"""The stacked-pytree helpers: one program per structure, exact data movement, bad indices named."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reforma_jax import treeutil
from reforma_jax.treeutil import index, stack


def _trees(n):
    return [{"w": jnp.arange(6.0).reshape(2, 3) * i, "step": jnp.int32(i), "none": None} for i in range(n)]


def test_stack_and_index_move_data_exactly():
    s = stack(_trees(4))
    assert s["w"].shape == (4, 2, 3) and s["step"].dtype == jnp.int32 and s["none"] is None
    np.testing.assert_array_equal(index(s, 2)["w"], np.arange(6.0).reshape(2, 3) * 2)
    assert int(index(s, -1)["step"]) == 3
    np.testing.assert_array_equal(index(s, np.array([3, 0]))["step"], [3, 0])
    np.testing.assert_array_equal(jax.jit(lambda t, i: index(t, i)["step"])(s, 1), 1)  # a traced index
    # the same structure and shapes again: no new program
    n = treeutil._stacked._cache_size()
    stack(_trees(4))
    assert treeutil._stacked._cache_size() == n


@pytest.mark.parametrize("bad, error", [(4, IndexError), (-5, IndexError), ([0, 7], IndexError), (1.5, TypeError)])
def test_a_bad_index_is_an_error_not_a_clamp(bad, error):
    with pytest.raises(error, match="index: "):
        index(stack(_trees(4)), bad)


def test_stack_of_nothing_is_an_error():
    with pytest.raises(ValueError, match="no trees"):
        stack([])
