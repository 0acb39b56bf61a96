"""Image encoders. The paper's DINOv2 is not available offline; ours is a small CNN trained
with the base policy (behaviour cloning) and then frozen for the residual and the predictor."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jp


class ConvTrunk(nn.Module):
    """uint8 [B, H, W, 3] -> feature map [B, H/8, W/8, C]."""

    channels: Sequence[int] = (32, 64, 64)

    @nn.compact
    def __call__(self, img):
        x = img.astype(jp.float32) / 255.0 - 0.5
        for c in self.channels:
            x = nn.gelu(nn.Conv(c, (3, 3), strides=(2, 2))(x))
        return x


class BaseEncoder(nn.Module):
    """Both cameras + proprio -> embedding. Views have their own trunks (named for reuse)."""

    features: int = 256

    @nn.compact
    def __call__(self, obs):
        parts = []
        for view in ("third", "wrist"):
            fmap = ConvTrunk(name=f"trunk_{view}")(obs[view])
            parts.append(nn.gelu(nn.Dense(self.features)(fmap.reshape(fmap.shape[0], -1))))
        parts.append(nn.gelu(nn.Dense(64)(obs["proprio"])))
        return jp.concatenate(parts, -1)


class ResidualTorso(nn.Module):
    """Frozen wrist features (from the base's wrist trunk) -> small CNN; + proprio + base action."""

    @nn.compact
    def __call__(self, obs):
        x = nn.gelu(nn.Conv(32, (3, 3), strides=(2, 2))(obs["wrist_feat"]))
        x = x.reshape(x.shape[0], -1)
        x = jp.concatenate([nn.gelu(nn.Dense(256)(x)), obs["proprio"], obs["base_action"]], -1)
        return x


def wrist_trunk_params(base_params) -> dict:
    """The base policy's wrist trunk parameters (frozen inside the residual env)."""
    return {"params": base_params["params"]["enc"]["trunk_wrist"]}


def frozen_wrist_features(trunk_params, wrist: jax.Array) -> jax.Array:
    return jax.lax.stop_gradient(ConvTrunk().apply(trunk_params, wrist))
