"""Work for the few rows of a batch that need it, in fixed shapes.

A batched env step often has per-env work that only some envs need this step: a base policy
re-planning its chunk (about 1 env in H per step), an episode restarting from a bank, a
terminal state to render and score. Under `vmap` a `lax.cond` becomes a select, so the plain way
computes it for every env whenever any env needs it. `update_rows` gathers the rows that need
it into `capacity` slots, computes those, and scatters them back, as many times as it takes
(the first step, when every chunk runs out at once, takes B / capacity turns; the usual one,
one; none, when no row needs it). The computation is traced once, at `capacity` rows, and gives
the same rows as computing them all wherever it is row-wise.

Rows are the last batch axis; any leading axes (the grouped env's G) are kept: each leading
index gathers its own rows.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jp


def capacity_for(batch: int, share: float) -> int:
    """Slots for a batch of `batch` rows: `share` of them, at least 1, at most the batch."""
    return max(1, min(batch, int(-(-batch * share // 1))))


def rows_where(mask: jax.Array, capacity: int) -> jax.Array:
    """[..., B] bool -> [..., capacity] int32: the rows where mask holds, in order, then B
    (out of range: gathers clip it, scatters drop it)."""
    b = mask.shape[-1]
    flat = mask.reshape(math.prod(mask.shape[:-1]), b)
    idx = jax.vmap(lambda m: jp.nonzero(m, size=capacity, fill_value=b)[0])(flat)
    return idx.reshape(mask.shape[:-1] + (capacity,)).astype(jp.int32)


def gather(tree: Any, idx: jax.Array | None) -> Any:
    """Rows idx [..., K] of leaves [..., B, *rest] -> [..., K, *rest] (fill rows read row B-1);
    idx None: every row (the tree itself)."""
    if idx is None:
        return tree
    lead = idx.ndim - 1

    def one(x):
        return jp.take_along_axis(x, idx.reshape(idx.shape + (1,) * (x.ndim - lead - 1)), axis=lead,
                                  mode="clip")
    return jax.tree.map(one, tree)


def scatter(tree: Any, idx: jax.Array, rows: Any) -> Any:
    """`tree` with rows idx [..., K] replaced by `rows` (leaves [..., K, *rest]); fill rows dropped."""
    lead = idx.ndim - 1
    m = math.prod(idx.shape[:-1])  # explicit: some leaves (MJX's) have zero-length axes

    def one(x, r):
        flat_x = x.reshape((m,) + x.shape[lead:])
        flat_i = idx.reshape(m, idx.shape[-1])
        flat_r = r.reshape((m,) + r.shape[lead:])
        out = jax.vmap(lambda a, i, v: a.at[i].set(v.astype(a.dtype), mode="drop"))(flat_x, flat_i, flat_r)
        return out.reshape(x.shape)
    return jax.tree.map(one, tree, rows)


def update_rows(mask: jax.Array, capacity: int, current: Any, compute: Callable[[jax.Array], Any]) -> Any:
    """`current` (leaves [..., B, *rest]) with the rows where `mask` [..., B] holds replaced by
    `compute(idx)`'s, where `compute` maps row indices [..., n] to those rows' new values
    ([..., n, *rest]); rows outside `mask` keep `current`. With `capacity` < B it is called with
    `capacity` slots, once per `capacity` rows to do (a `while_loop`: not at all when no row
    needs it, once in the usual step, B / capacity times when every row does), so it is traced
    once; with `capacity` >= B once with idx None (all B rows, in order), only when some row
    needs it. `gather(tree, idx)` reads a batch's rows for either form."""
    b = mask.shape[-1]
    if capacity >= b:
        return jax.lax.cond(jp.any(mask), lambda: _whole(mask, current, compute), lambda: current)

    def chunk(carry):
        todo, out = carry
        idx = rows_where(todo, capacity)
        return scatter(todo, idx, jp.zeros(idx.shape, bool)), scatter(out, idx, compute(idx))

    _, out = jax.lax.while_loop(lambda c: jp.any(c[0]), chunk, (mask, current))
    return out


def _whole(mask, current, compute):
    new = compute(None)
    return jax.tree.map(lambda n, c: jp.where(mask.reshape(mask.shape + (1,) * (c.ndim - mask.ndim)),
                                              n.astype(c.dtype), c), new, current)
