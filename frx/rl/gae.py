"""Generalised advantage estimation as one reverse scan (time-major, PureJaxRL-style)."""

from __future__ import annotations

import jax
import jax.numpy as jp


def gae(rewards: jax.Array, values: jax.Array, dones: jax.Array, last_value: jax.Array,
        gamma: float, lam: float) -> tuple[jax.Array, jax.Array]:
    """(advantages, returns) for [T, B] rollouts.

    `dones[t]` means the episode ended with the transition at step t, so nothing after it is
    bootstrapped. A phase episode ends at its success (the sparse reward is paid on that
    transition) or at its horizon; the horizon is part of the task, so both end the trace.
    """
    next_values = jp.concatenate([values[1:], last_value[None]], axis=0)

    def back(carry, x):
        r, v, v_next, d = x
        live = 1.0 - d.astype(jp.float32)
        delta = r + gamma * v_next * live - v
        adv = delta + gamma * lam * live * carry
        return adv, adv

    _, adv = jax.lax.scan(back, jp.zeros_like(last_value), (rewards, values, next_values, dones),
                          reverse=True)
    return adv, adv + values
