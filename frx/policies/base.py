"""The base-policy protocol, and action chunking on top of any chunk sampler.

A base policy (our flow-matching BC stand-in for pi0, or later an external VLA behind an
adapter) only has to sample action chunks; chunk bookkeeping - execute one action per step,
re-plan when the chunk runs out or the phase changes - lives here, once.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jp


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


def act(policy: BasePolicy, params: Any, obs: Any, phase: jax.Array, state: ChunkState,
        key: jax.Array, sample=None) -> tuple[jax.Array, ChunkState]:
    """One action per env; envs whose chunk ran out or whose phase changed get a fresh chunk.

    Sampling runs for the whole batch only when at least one env needs it. `sample` (default
    `policy.sample_chunk`) may be a vmapped sampler over leading group axes ([G, B] envs with
    per-group params and keys): the bookkeeping is elementwise over any leading axes."""
    sample = sample or policy.sample_chunk
    need = (state.index >= policy.horizon) | (phase != state.phase)
    chunk = jax.lax.cond(jp.any(need), lambda: sample(params, obs, key), lambda: state.chunk)
    chunk = jp.where(need[..., None, None], chunk, state.chunk)
    index = jp.where(need, 0, state.index)
    action = jp.take_along_axis(chunk, index[..., None, None], axis=-2)[..., 0, :]
    return action, ChunkState(chunk, index + 1, phase)
