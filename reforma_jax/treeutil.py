"""Small pytree helpers shared by the herd (a stack of learners) and the trainer (a stack of seeds).

Both are one compiled program per tree structure and shapes, not one eager op per leaf: a run's carry has hundreds of
leaves, and each eager op of a new shape is compiled on its own (on a GPU, tens of milliseconds each)."""

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


@jax.jit
def _stacked(trees: tuple) -> Any:
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


@jax.jit
def _indexed(tree: Any, i: jax.Array) -> Any:
    return jax.tree.map(lambda x: x[i], tree)


def stack(trees: Sequence[Any]) -> Any:
    """Stack equal-structure pytrees on a new leading axis."""
    if not trees:
        raise ValueError("stack: no trees to stack")
    return _stacked(tuple(trees))


def index(tree: Any, i: int | Sequence[int] | np.ndarray) -> Any:
    """Entry i of a stacked pytree, or the entries `i` (a sequence of indices) stacked; negative i counts from the
    end. An index outside the leading axis is an IndexError (a traced index would be clamped silently)."""
    if isinstance(i, jax.core.Tracer):  # inside a traced function: no host check, the same program inlined
        return _indexed(tree, i)
    leaves = jax.tree.leaves(tree)
    if not leaves:
        return tree
    n, idx = leaves[0].shape[0], np.asarray(i)
    if idx.dtype.kind not in "iu":
        raise TypeError(f"index: integer indices expected, got {idx.dtype} ({i!r})")
    if idx.size and (idx.min() < -n or idx.max() >= n):
        raise IndexError(f"index: {i!r} is out of range for a leading axis of {n}")
    return _indexed(tree, jnp.asarray(idx))
