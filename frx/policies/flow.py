"""Flow-matching action-chunk policy (pi0's training objective), in flax.

Training: x_tau = (1 - tau) * noise + tau * actions, the network predicts the velocity
(actions - noise) given the observation embedding, x_tau and tau; squared error, masked where a
chunk runs past the end of its phase. Sampling: Euler from tau = 0 (noise) to 1 in `steps`.

Actions and proprio are normalised per dimension with statistics of the training data (Diffusion
Policy and pi0 do the same): the flow then works on unit-scale targets whatever the action
units. The statistics travel in the policy's variables as a `norm` collection beside `params`,
so a checkpoint holds everything sampling needs; the optimiser only ever sees `params`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jp


@dataclasses.dataclass(frozen=True)
class FlowConfig:
    horizon: int = 20
    action_dim: int = 7
    hidden: int = 512
    depth: int = 3
    steps: int = 10
    # Scale of the Gaussian noise the Euler integration starts from when sampling: 1 draws from
    # the learned distribution (pi0's sampling); 0 integrates from its centre, one chunk per
    # observation (NOTES.md, session 31). Training never samples, so it does not depend on it.
    noise: float = 1.0


class VelocityNet(nn.Module):
    encoder: Callable[[], nn.Module]
    cfg: FlowConfig

    def setup(self):
        self.enc = self.encoder()
        self.hidden = [nn.Dense(self.cfg.hidden) for _ in range(self.cfg.depth)]
        self.out = nn.Dense(self.cfg.horizon * self.cfg.action_dim)

    def embed(self, obs):
        return self.enc(obs)

    def velocity(self, emb, x, tau):
        freqs = jp.exp(jp.linspace(0.0, 4.0, 8))
        t_emb = jp.concatenate([jp.sin(tau[:, None] * freqs), jp.cos(tau[:, None] * freqs)], -1)
        h = jp.concatenate([emb, x.reshape(x.shape[0], -1), t_emb], -1)
        for layer in self.hidden:
            h = nn.gelu(layer(h))
        return self.out(h).reshape(x.shape)

    def __call__(self, obs, x, tau):
        return self.velocity(self.embed(obs), x, tau)


PROPRIO_DIM = 8


def identity_norm(action_dim: int, proprio_dim: int = PROPRIO_DIM) -> dict:
    """Normalisation statistics that change nothing (a fresh policy's)."""
    return {"action_mean": jp.zeros(action_dim), "action_std": jp.ones(action_dim),
            "proprio_mean": jp.zeros(proprio_dim), "proprio_std": jp.ones(proprio_dim)}


def _normalise_obs(norm: dict, obs: Any) -> Any:
    if isinstance(obs, dict) and "proprio" in obs:
        return dict(obs, proprio=(obs["proprio"] - norm["proprio_mean"]) / norm["proprio_std"])
    return obs


class FlowPolicy:
    """Implements the BasePolicy protocol (frx.policies.base).

    Variables are {"params": network weights, "norm": identity_norm-shaped statistics}."""

    def __init__(self, encoder: Callable[[], nn.Module], cfg: FlowConfig | None = None):
        self.cfg = cfg or FlowConfig()
        self.horizon, self.action_dim = self.cfg.horizon, self.cfg.action_dim
        self.net = VelocityNet(encoder, self.cfg)

    def init(self, key: jax.Array, obs: Any) -> Any:
        b = jax.tree.leaves(obs)[0].shape[0]
        x = jp.zeros((b, self.horizon, self.action_dim))
        net_vars = self.net.init(key, obs, x, jp.zeros(b))
        return {"params": net_vars["params"], "norm": identity_norm(self.action_dim)}

    def loss(self, params: Any, obs: Any, actions: jax.Array, mask: jax.Array,
             key: jax.Array) -> jax.Array:
        """Masked flow-matching loss on normalised actions; actions [B, H, A], mask [B, H]."""
        norm = jax.lax.stop_gradient(params["norm"])  # statistics, never trained
        target = (actions - norm["action_mean"]) / norm["action_std"]
        k_noise, k_tau = jax.random.split(key)
        noise = jax.random.normal(k_noise, target.shape)
        tau = jax.random.uniform(k_tau, (target.shape[0],))
        x = (1 - tau[:, None, None]) * noise + tau[:, None, None] * target
        v = self.net.apply({"params": params["params"]}, _normalise_obs(norm, obs), x, tau)
        err = jp.sum((v - (target - noise)) ** 2, -1)
        return jp.sum(err * mask) / jp.maximum(jp.sum(mask), 1.0)

    def sample_chunk(self, params: Any, obs: Any, key: jax.Array) -> jax.Array:
        norm, net_vars = params["norm"], {"params": params["params"]}
        b = jax.tree.leaves(obs)[0].shape[0]
        x = self.cfg.noise * jax.random.normal(key, (b, self.horizon, self.action_dim))
        dt = 1.0 / self.cfg.steps
        # images encoded once per chunk, not once per Euler step
        emb = self.net.apply(net_vars, _normalise_obs(norm, obs), method=VelocityNet.embed)

        def euler(x, i):
            v = self.net.apply(net_vars, emb, x, jp.full((b,), i * dt), method=VelocityNet.velocity)
            return x + dt * v, None

        x, _ = jax.lax.scan(euler, x, jp.arange(self.cfg.steps))
        return x * norm["action_std"] + norm["action_mean"]
