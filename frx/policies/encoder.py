"""Image encoders. The paper's DINOv2 is not available offline; ours is a small CNN trained
with the base policy (behaviour cloning) and then frozen for the residual and the predictor."""

from __future__ import annotations

import os
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jp


def _same_pads(n: int, k: int = 3, s: int = 2) -> tuple[int, int]:
    """SAME padding (low, high) of one spatial axis, as XLA / nn.Conv define it."""
    total = max((-(-n // s) - 1) * s + k - n, 0)
    return total // 2, total - total // 2


def conv_as_matmul(x: jax.Array, kernel: jax.Array, stride: int = 2) -> jax.Array:
    """SAME convolution, NHWC x HWIO, as strided slices + one matmul (im2col): the same sum
    as `lax.conv_general_dilated`, in ops whose gradients XLA:CPU runs fast inside loops."""
    kh, kw, cin, cout = kernel.shape
    h, w = x.shape[1:3]
    (t, b), (left, r) = _same_pads(h, kh, stride), _same_pads(w, kw, stride)
    xp = jp.pad(x, ((0, 0), (t, b), (left, r), (0, 0)))
    ho, wo = -(-h // stride), -(-w // stride)
    cols = [xp[:, i:i + stride * (ho - 1) + 1:stride, j:j + stride * (wo - 1) + 1:stride, :]
            for i in range(kh) for j in range(kw)]
    return jp.concatenate(cols, -1) @ kernel.reshape(kh * kw * cin, cout)


def default_impl() -> str:
    """What Conv3x3's impl="auto" resolves to: FRX_CONV_IMPL if set, else matmul, on every
    backend. Measured (tools/bench_train_base.py, NOTES.md session 32): on an H200 a train-base
    step of the four-policy group took 30.3 ms with cuDNN convolutions and 3.9 ms as matmuls
    (under vmap a convolution becomes a grouped one), one policy alone 1.51 vs 1.32 ms; on the
    CPU the convolution's in-loop gradients are naive loop nests (jax-ml/jax#12868)."""
    forced = os.environ.get("FRX_CONV_IMPL", "auto")
    if forced not in ("auto", "conv", "matmul"):
        raise ValueError(f"FRX_CONV_IMPL={forced!r}: expected auto, conv or matmul")
    return "matmul" if forced == "auto" else forced


class Conv3x3(nn.Module):
    """3 x 3, stride 2, SAME convolution with nn.Conv's parameters (names, shapes, init).

    On XLA:CPU a convolution's gradients are emitted as naive loop nests when the convolution
    sits inside a loop (jax-ml/jax#12868): a train-base chunk (`lax.scan`) ran 11x slower per
    step than the same step jitted alone, 2.3 s per 32-sample step at 64 x 64 (NOTES.md,
    session 18). On a GPU, `vmap` over a group's parameters turns a convolution into a grouped
    one, which cuDNN ran 7.8x slower than the matmul form (session 32). So every backend
    computes the same sum as slices + a matmul by default. `impl` forces either ("matmul" /
    "conv") for tests; the
    FRX_CONV_IMPL environment variable sets what "auto" means (read when a program is traced),
    so `tools/bench_train_base.py` can time both forms on one backend without a config key
    (the two compute the same sum, so results and run-directory freshness do not depend on it)."""

    features: int
    impl: str = "auto"

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, 3, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        impl = self.impl if self.impl != "auto" else default_impl()
        if impl == "matmul":
            y = conv_as_matmul(x, kernel)
        else:
            y = jax.lax.conv_general_dilated(x, kernel, (2, 2), "SAME",
                                             dimension_numbers=("NHWC", "HWIO", "NHWC"))
        return y + bias


class ConvTrunk(nn.Module):
    """uint8 [B, H, W, 3] -> feature map [B, H/8, W/8, C]."""

    channels: Sequence[int] = (32, 64, 64)
    impl: str = "auto"  # Conv3x3's

    @nn.compact
    def __call__(self, img):
        x = img.astype(jp.float32) / 255.0 - 0.5
        for i, c in enumerate(self.channels):
            # Named as nn.Conv's auto-names were: checkpoints and init draws are unchanged.
            x = nn.gelu(Conv3x3(c, impl=self.impl, name=f"Conv_{i}")(x))
        return x


VIEWS = ("third", "wrist")  # the two cameras every image policy reads, in this order


class BaseEncoder(nn.Module):
    """Both cameras + proprio -> embedding. Views have their own trunks (named for reuse)."""

    features: int = 256

    @nn.compact
    def __call__(self, obs):
        parts = []
        for view in VIEWS:
            fmap = ConvTrunk(name=f"trunk_{view}")(obs[view])
            parts.append(nn.gelu(nn.Dense(self.features)(fmap.reshape(fmap.shape[0], -1))))
        parts.append(nn.gelu(nn.Dense(64)(obs["proprio"])))
        return jp.concatenate(parts, -1)


class ResidualTorso(nn.Module):
    """Frozen wrist features (from the base's wrist trunk) -> small CNN; + proprio + base action."""

    @nn.compact
    def __call__(self, obs):
        x = nn.gelu(Conv3x3(32, name="Conv_0")(obs["wrist_feat"]))
        x = x.reshape(x.shape[0], -1)
        x = jp.concatenate([nn.gelu(nn.Dense(256)(x)), obs["proprio"], obs["base_action"]], -1)
        return x


def wrist_trunk_params(base_params) -> dict:
    """The base policy's wrist trunk parameters (frozen inside the residual env)."""
    return {"params": base_params["params"]["enc"]["trunk_wrist"]}


def frozen_wrist_features(trunk_params, wrist: jax.Array) -> jax.Array:
    with jax.named_scope("wrist_features"):  # frx.profiling's name for this work
        return jax.lax.stop_gradient(ConvTrunk().apply(trunk_params, wrist))
