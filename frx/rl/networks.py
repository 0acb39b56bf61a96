"""Recurrent actor-critic for the residual policy (paper Sec. V-A), in flax.linen.

features -> 2-layer LSTM(256) -> MLP(512, 256, 128) -> separate actor and critic heads.
The actor's output layer is zero-initialised so that a fresh residual adds exactly nothing
to the base action. The image part (frozen encoder + small trainable CNN) is a `torso`
module given by the caller, so the same network serves images and plain vectors (tests).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jp


class ResetLSTM(nn.Module):
    """One LSTM layer scanned over time; the carry is zeroed where an episode starts."""

    features: int

    @nn.compact
    def __call__(self, carry, xs, starts):
        cell = nn.OptimizedLSTMCell(self.features)

        def body(cell, c, inp):
            x, start = inp
            c = jax.tree.map(lambda h: jp.where(start[:, None], 0.0, h), c)
            c, y = cell(c, x)
            return c, y

        scan = nn.scan(body, variable_broadcast="params", split_rngs={"params": False})
        return scan(cell, carry, (xs, starts))

    @staticmethod
    def zero_carry(batch: int, features: int):
        z = jp.zeros((batch, features))
        return (z, z)


class ActorCritic(nn.Module):
    """Time-major: obs leaves [T, B, ...], starts [T, B] -> (mean, log_std, value, carry)."""

    action_dim: int
    torso: Callable[[], nn.Module]
    lstm_sizes: Sequence[int] = (256, 256)
    mlp_sizes: Sequence[int] = (512, 256, 128)
    init_log_std: float = -0.5

    @nn.compact
    def __call__(self, carry, obs, starts):
        t, b = starts.shape
        flat = jax.tree.map(lambda x: x.reshape((t * b,) + x.shape[2:]), obs)
        x = self.torso()(flat).reshape(t, b, -1)
        new_carry = []
        for i, size in enumerate(self.lstm_sizes):
            c, x = ResetLSTM(size, name=f"lstm_{i}")(carry[i], x, starts)
            new_carry.append(c)

        def mlp(h, prefix):
            for j, size in enumerate(self.mlp_sizes):
                h = nn.tanh(nn.Dense(size, name=f"{prefix}_{j}")(h))
            return h

        mean = nn.Dense(self.action_dim, kernel_init=nn.initializers.zeros,
                        bias_init=nn.initializers.zeros, name="actor_out")(mlp(x, "actor"))
        value = nn.Dense(1, name="critic_out")(mlp(x, "critic"))[..., 0]
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std),
                             (self.action_dim,))
        return mean, jp.broadcast_to(log_std, mean.shape), value, tuple(new_carry)

    def initial_carry(self, batch: int):
        return tuple(ResetLSTM.zero_carry(batch, s) for s in self.lstm_sizes)


class MLPTorso(nn.Module):
    """Vector observations (tests, proprio-only ablations)."""

    sizes: Sequence[int] = (64,)

    @nn.compact
    def __call__(self, obs):
        x = obs if not isinstance(obs, dict) else jp.concatenate(
            [obs[k].reshape(obs[k].shape[0], -1) for k in sorted(obs)], axis=-1)
        for s in self.sizes:
            x = nn.tanh(nn.Dense(s)(x))
        return x
