"""Recurrent actor-critic for the residual policy (paper Sec. V-A), in flax.linen.

Each of actor and critic is  torso -> 2-layer LSTM(256) -> MLP(512, 256, 128) -> head.
They share no parameters: the critic-only warm-up can then train the critic without moving
the actor at all (its output, not just its head). The actor's output layer is
zero-initialised so that a fresh residual adds exactly nothing to the base action.
The torso (e.g. frozen image features -> small CNN) is a module factory given by the caller.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jp

Carry = tuple  # per LSTM layer: (c, h), each [B, size]


class ResetLSTM(nn.Module):
    """One LSTM layer scanned over time; the carry is zeroed where an episode starts."""

    features: int

    @nn.compact
    def __call__(self, carry, xs, starts):
        def body(cell, c, inp):
            x, start = inp
            c = jax.tree.map(lambda h: jp.where(start[:, None], 0.0, h), c)
            return cell(c, x)

        scan = nn.scan(body, variable_broadcast="params", split_rngs={"params": False})
        return scan(nn.OptimizedLSTMCell(self.features), carry, (xs, starts))


class RecurrentNet(nn.Module):
    """Time-major: obs leaves [T, B, ...], starts [T, B] -> (out [T, B, out_dim], carry)."""

    out_dim: int
    torso: Callable[[], nn.Module]
    lstm_sizes: Sequence[int] = (256, 256)
    mlp_sizes: Sequence[int] = (512, 256, 128)
    zero_out: bool = False

    @nn.compact
    def __call__(self, carry: Carry, obs, starts):
        t, b = starts.shape
        flat = jax.tree.map(lambda x: x.reshape((t * b,) + x.shape[2:]), obs)
        x = self.torso()(flat).reshape(t, b, -1)
        new_carry = []
        for i, size in enumerate(self.lstm_sizes):
            c, x = ResetLSTM(size, name=f"lstm_{i}")(carry[i], x, starts)
            new_carry.append(c)
        for j, size in enumerate(self.mlp_sizes):
            x = nn.tanh(nn.Dense(size, name=f"mlp_{j}")(x))
        init = nn.initializers.zeros if self.zero_out else nn.initializers.lecun_normal()
        out = nn.Dense(self.out_dim, kernel_init=init, bias_init=nn.initializers.zeros, name="out")(x)
        return out, tuple(new_carry)


class ActorCritic(nn.Module):
    """Gaussian actor and value critic, separate networks. Returns (mean, log_std, value, carry)."""

    action_dim: int
    torso: Callable[[], nn.Module]
    lstm_sizes: Sequence[int] = (256, 256)
    mlp_sizes: Sequence[int] = (512, 256, 128)
    init_log_std: float = -0.5

    def setup(self):
        kw = dict(torso=self.torso, lstm_sizes=self.lstm_sizes, mlp_sizes=self.mlp_sizes)
        self.actor = RecurrentNet(self.action_dim, zero_out=True, **kw)
        self.critic = RecurrentNet(1, **kw)
        self.log_std = self.param("log_std", nn.initializers.constant(self.init_log_std),
                                  (self.action_dim,))

    def __call__(self, carry: tuple[Carry, Carry], obs, starts):
        mean, ca = self.actor(carry[0], obs, starts)
        value, cc = self.critic(carry[1], obs, starts)
        return mean, jp.broadcast_to(self.log_std, mean.shape), value[..., 0], (ca, cc)

    def initial_carry(self, batch: int) -> tuple[Carry, Carry]:
        one = tuple((jp.zeros((batch, s)), jp.zeros((batch, s))) for s in self.lstm_sizes)
        return (one, one)


def is_actor_param(path: tuple) -> bool:
    """Parameters the critic-only warm-up must leave untouched."""
    names = [getattr(p, "key", str(p)) for p in path]
    return "actor" in names or "log_std" in names


class MLPTorso(nn.Module):
    """Vector observations (tests, proprio-only ablations); dict leaves are concatenated."""

    sizes: Sequence[int] = (64,)

    @nn.compact
    def __call__(self, obs):
        if isinstance(obs, dict):
            obs = jp.concatenate([obs[k].reshape(obs[k].shape[0], -1) for k in sorted(obs)], -1)
        x = obs
        for s in self.sizes:
            x = nn.tanh(nn.Dense(s)(x))
        return x
