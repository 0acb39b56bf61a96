"""fit-predictor: p_phi of boundary k -> k+1 from the terminal images and their labels
(Algorithm 2, stage 3): binomial NLL, 80/10/10 split, best validation epoch kept; held-out
accuracy vs the majority class, Brier, ECE and a reliability diagram."""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np

from frx import checkpoints
from frx.foresight.calibration import quality, reliability_png
from frx.foresight.predictor import VIEWS, FitConfig, ForesightPredictor, fit, predict


def init_params(net: ForesightPredictor, images: dict, base_params=None, seed: int = 0):
    """Fresh params; with `base_params`, each view's trunk starts from the base policy's trunk
    for that view (the stand-in for the paper's pretrained DINOv2, fine-tuned here)."""
    params = net.init(jax.random.PRNGKey(seed), {v: jp.asarray(images[v][:1]) for v in VIEWS})
    if base_params is not None:
        enc = base_params["params"]["enc"]
        inner = dict(params["params"])
        for v in VIEWS:
            inner[f"trunk_{v}"] = enc[f"trunk_{v}"]
        params = {"params": inner}
    return params


def run(net: ForesightPredictor, images: dict, kappa: np.ndarray, k_rep: int, cfg: FitConfig,
        seed: int, out_dir: Path, boundary: str, base_params=None) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    params = init_params(net, images, base_params, seed)
    params, info = fit(net, params, images, kappa, k_rep, cfg, seed,
                       on_epoch=lambda r: print(f"fit-predictor {boundary}: epoch {r['epoch'] + 1}/"
                                                f"{cfg.epochs} train NLL {r['train_nll']:.4f} "
                                                f"val NLL {r['val_nll']:.4f}", flush=True))
    test = info["split"]["test"]
    p_test = predict(net, params, {v: images[v][test] for v in VIEWS})
    q = quality(p_test, kappa[test], k_rep)
    reliability_png(q, out_dir / "reliability.png", f"foresight predictor {boundary}")
    checkpoints.save(out_dir / "params", params)
    metrics = {"boundary": boundary, "k_rep": k_rep, "n": int(len(kappa)),
               "init": "base encoder" if base_params is not None else "scratch",
               "test": q, "curve": info["curve"], "wall_time_s": time.time() - t0}
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def params_like(net: ForesightPredictor, height: int, width: int):
    img = jp.zeros((1, height, width, 3), jp.uint8)
    return jax.eval_shape(net.init, jax.random.PRNGKey(0), {v: img for v in VIEWS})


@functools.cache  # the same function object for the same net: programs using it are shared
def shaping(net: ForesightPredictor):
    """The residual env's foresight hook: (params, images) -> p_phi(o') (paper Eq. 8)."""
    return lambda params, imgs: jax.nn.sigmoid(net.apply(params, {v: imgs[v] for v in VIEWS}))
