"""Small pytree helpers shared by the herd (a stack of learners) and the trainer (a stack of seeds)."""

from typing import Any

import jax
import jax.numpy as jnp


def stack(trees: list) -> Any:
    """Stack equal-structure pytrees on a new leading axis."""
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


def index(tree: Any, i: int) -> Any:
    """Entry i of a stacked pytree."""
    return jax.tree.map(lambda x: x[i], tree)
