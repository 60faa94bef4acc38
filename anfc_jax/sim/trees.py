"""Batches of pytrees for ``vmap``: the one way to stack parameter sets, plants and references."""
from __future__ import annotations

from typing import Sequence

import jax
import numpy as np


def stack(trees: Sequence, keep_integers: bool = False):
    """Pytrees of one structure stacked along a new leading (batch) axis, as host float
    arrays; ``keep_integers``: integer leaves (noise seeds) stay integers."""
    def leaf(*xs):
        xs = [np.asarray(x) for x in xs]
        if keep_integers and all(np.issubdtype(x.dtype, np.integer) for x in xs):
            return np.stack(xs)
        return np.stack([x.astype(float) for x in xs])
    return jax.tree_util.tree_map(leaf, *trees)


def batch_size(tree) -> int:
    """The leading (batch) axis of a stacked pytree: its first leaf's."""
    return int(np.shape(jax.tree_util.tree_leaves(tree)[0])[0])


def pad_rows(tree, size: int):
    """A stacked pytree padded along its leading axis to ``size`` rows by repeating the last row."""
    def pad(x):
        x = np.asarray(x)
        if x.shape[0] == size:
            return x
        return np.concatenate([x, np.repeat(x[-1:], size - x.shape[0], axis=0)])
    return jax.tree_util.tree_map(pad, tree)


def tile(tree, n: int):
    """A pytree repeated along a new leading axis of size n (float host arrays)."""
    return jax.tree_util.tree_map(
        lambda x: np.broadcast_to(np.asarray(x, dtype=float), (n,) + np.shape(x)).copy(), tree)
