"""The foresight predictor p_phi(o) in [0, 1] and its binomial training (paper Eq. 7).

Both camera views -> per-view CNN embedding (a token each) -> self-attention fusion -> linear ->
sigmoid. The paper uses DINOv2 CLS tokens with LoRA; offline we have no DINOv2, so each view's
trunk is the base policy's own ConvTrunk for that view, fine-tuned here (or trained from scratch).
Pure and batched: arrays in, params and metrics out; the stage handles files.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jp
import numpy as np
import optax

from frx.policies.encoder import VIEWS, ConvTrunk


class ForesightPredictor(nn.Module):
    """{view: uint8 [B, H, W, 3]} -> logit [B] (p = sigmoid(logit))."""

    token: int = 128
    heads: int = 4
    channels: Sequence[int] = (32, 64, 64)

    @nn.compact
    def __call__(self, images: dict) -> jax.Array:
        tokens = []
        for i, view in enumerate(VIEWS):
            fmap = ConvTrunk(self.channels, name=f"trunk_{view}")(images[view])
            t = nn.Dense(self.token, name=f"embed_{view}")(fmap.reshape(fmap.shape[0], -1))
            # A learned view embedding, so attention can tell the cameras apart.
            t = t + self.param(f"view_{i}", nn.initializers.normal(0.02), (self.token,))
            tokens.append(t)
        x = jp.stack(tokens, 1)  # [B, views, token]
        x = x + nn.MultiHeadDotProductAttention(num_heads=self.heads, name="fusion")(nn.LayerNorm()(x))
        x = nn.LayerNorm()(x).mean(1)
        return nn.Dense(1, name="head")(x)[:, 0]


def binomial_nll(logits: jax.Array, kappa: jax.Array, k_rep: int | jax.Array) -> jax.Array:
    """Eq. 7, summed over states: -[kappa log p + (K - kappa) log(1 - p)], p = sigmoid(logit).

    Written in logits (log p = -softplus(-z), log(1 - p) = -softplus(z)) so that p near 0 or 1
    stays finite; the gradient w.r.t. each logit is K p - kappa."""
    return jp.sum(kappa * jax.nn.softplus(-logits) + (k_rep - kappa) * jax.nn.softplus(logits))


@dataclasses.dataclass(frozen=True)
class FitConfig:
    epochs: int = 20
    batch: int = 128
    lr: float = 3e-4
    weight_decay: float = 1e-4
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)


def split_indices(n: int, split: tuple[float, float, float], seed: int) -> dict[str, np.ndarray]:
    """A fixed random 80/10/10 (by default) train/val/test split of n states."""
    perm = np.random.default_rng(seed).permutation(n)
    n_train, n_val = int(round(split[0] * n)), int(round(split[1] * n))
    return {"train": perm[:n_train], "val": perm[n_train:n_train + n_val], "test": perm[n_train + n_val:]}


def fit(net: ForesightPredictor, params, images: dict, kappa: np.ndarray, k_rep: int, cfg: FitConfig,
        seed: int, on_epoch=None) -> tuple[dict, dict]:
    """Train on the train split, keep the parameters of the epoch with the lowest validation NLL.

    Returns (best params, {"split": indices, "curve": per-epoch train/val NLL per state})."""
    splits = split_indices(len(kappa), cfg.split, seed)
    tx = optax.adamw(cfg.lr, weight_decay=cfg.weight_decay)
    opt = tx.init(params)
    # The data is an argument of the programs, not a constant of them: closed over, the images
    # (63 MB at paper scale) were embedded in both modules, which then took seconds to lower and
    # compile and never matched the persistent cache's entries of another run (new images).
    data = {"images": {v: jp.asarray(images[v]) for v in VIEWS}, "kappa": jp.asarray(kappa, jp.float32)}
    tr = splits["train"]
    n_batches = max(1, len(tr) // cfg.batch)

    def loss_fn(p, data, idx):
        logits = net.apply(p, {v: data["images"][v][idx] for v in VIEWS})
        return binomial_nll(logits, data["kappa"][idx], k_rep) / idx.shape[0]

    @jax.jit
    def epoch(params, opt, key, train_idx, data):
        order = jax.random.permutation(key, train_idx)[: n_batches * cfg.batch].reshape(n_batches, -1)

        def step(carry, idx):
            p, o = carry
            loss, g = jax.value_and_grad(loss_fn)(p, data, idx)
            upd, o = tx.update(g, o, p)
            return (optax.apply_updates(p, upd), o), loss

        (params, opt), losses = jax.lax.scan(step, (params, opt), order)
        return params, opt, losses.mean()

    @jax.jit
    def nll(params, idx, data):
        return loss_fn(params, data, idx)

    key = jax.random.PRNGKey(seed)
    best, best_val, curve = params, np.inf, []
    val_idx = jp.asarray(splits["val"] if len(splits["val"]) else tr)
    for e in range(cfg.epochs):
        key, k = jax.random.split(key)
        params, opt, train_loss = epoch(params, opt, k, jp.asarray(tr), data)
        val = float(nll(params, val_idx, data))
        curve.append({"epoch": e, "train_nll": float(train_loss), "val_nll": val})
        if val < best_val:
            best, best_val = params, val
        if on_epoch:
            on_epoch(curve[-1])
    return best, {"split": splits, "curve": curve}


def predict(net: ForesightPredictor, params, images: dict, batch: int = 512) -> np.ndarray:
    """p_phi for every state, in batches (host loop: this runs once per stage, not per step)."""
    f = jax.jit(lambda p, im: jax.nn.sigmoid(net.apply(p, im)))
    n = len(images[VIEWS[0]])
    return np.concatenate([np.asarray(f(params, {v: jp.asarray(images[v][i:i + batch]) for v in VIEWS}))
                           for i in range(0, n, batch)]) if n else np.zeros(0, np.float32)
