"""The base-policy protocol, and action chunking on top of any chunk sampler.

A base policy (our flow-matching BC stand-in for pi0, or later an external VLA behind an
adapter) only has to sample action chunks; chunk bookkeeping - execute one action per step,
re-plan when the chunk runs out or the phase changes - lives here, once.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jp

from frx import compact


class ChunkState(NamedTuple):
    chunk: jax.Array  # [B, H, A]
    index: jax.Array  # [B] next action to execute
    phase: jax.Array  # [B] phase the chunk was planned in


class BasePolicy(Protocol):
    horizon: int
    action_dim: int

    def init(self, key: jax.Array, obs: Any) -> Any: ...

    def sample_chunk(self, params: Any, obs: Any, key: jax.Array) -> jax.Array:
        """[B, H, A] action chunks for a batch of observations (stochastic)."""
        ...


def initial_state(policy: BasePolicy, batch: int) -> ChunkState:
    return ChunkState(jp.zeros((batch, policy.horizon, policy.action_dim)),
                      jp.full((batch,), policy.horizon, jp.int32), jp.full((batch,), -1, jp.int32))


def per_row(sample_chunk):
    """A batch sampler (params, obs [B, ...], key) -> [B, H, A] as one that draws row i from
    keys[i] alone: (params, obs [B, ...], keys [B, 2]) -> [B, H, A]. A row's chunk then does not
    depend on which other rows are sampled with it (frx.compact's gathered rows)."""
    def sample(params, obs, keys):
        one = lambda o, k: sample_chunk(params, jax.tree.map(lambda x: x[None], o), k)[0]  # noqa: E731
        return jax.vmap(one)(obs, keys)
    return sample


def row_keys(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """One raw PRNG key per env of `shape` ([..., B]) from one per leading index (key [..., 2])."""
    b = shape[-1]
    flat = key.reshape(-1, key.shape[-1])
    return jax.vmap(lambda k: jax.random.split(k, b))(flat).reshape(tuple(shape) + key.shape[-1:])


def act(policy: BasePolicy, params: Any, obs: Any, phase: jax.Array, state: ChunkState,
        key: jax.Array, sample=None, capacity: int | None = None,
        live: jax.Array | None = None) -> tuple[jax.Array, ChunkState]:
    """One action per env; envs whose chunk ran out or whose phase changed get a fresh chunk.

    `obs` is the batch's observations, or a function from row indices to those rows'
    observations (frx.compact's idx: [..., n], or None for all), so that inputs only the base
    reads (the third-person view) are made for the re-planning rows alone. Sampling runs for
    `capacity` gathered rows at a time, in as many turns as it takes (default: the whole batch
    at once), never when no env re-plans; each env's chunk is drawn from its own key (split
    from `key`, one per leading index), so it is the same whichever way it was sampled.
    `live` (bool, like `phase`): envs that need actions at all; finished episodes of an
    evaluation do not re-plan. `sample` (default `per_row(policy.sample_chunk)`) takes (params,
    obs rows, keys rows) and may be vmapped over leading group axes ([G, B] envs with per-group
    params and keys): the bookkeeping is elementwise over any leading axes."""
    with jax.named_scope("base_policy"):  # frx.profiling's name for this work
        sample = sample or per_row(policy.sample_chunk)
        need = (state.index >= policy.horizon) | (phase != state.phase)
        if live is not None:
            need = need & live
        observe = obs if callable(obs) else (lambda idx: compact.gather(obs, idx))
        keys = row_keys(key, need.shape)
        cap = need.shape[-1] if capacity is None else capacity
        chunk = compact.update_rows(need, cap, state.chunk,
                                    lambda idx: sample(params, observe(idx), compact.gather(keys, idx)))
        index = jp.where(need, 0, state.index)
        # A finished env that no longer re-plans repeats its chunk's last action.
        at = jp.minimum(index, policy.horizon - 1)
        action = jp.take_along_axis(chunk, at[..., None, None], axis=-2)[..., 0, :]
        return action, ChunkState(chunk, index + 1, phase)
