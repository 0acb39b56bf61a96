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
    q = held_out_quality(net, params, images, kappa, k_rep, info["split"]["test"])
    reliability_png(q, out_dir / "reliability.png", f"foresight predictor {boundary}")
    checkpoints.save(out_dir / "params", params)
    metrics = {"boundary": boundary, "k_rep": k_rep, "n": int(len(kappa)),
               "init": "base encoder" if base_params is not None else "scratch",
               "test": q, "curve": info["curve"], "wall_time_s": time.time() - t0}
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def held_out_quality(net: ForesightPredictor, params, images: dict, kappa: np.ndarray, k_rep: int,
                     test: np.ndarray) -> dict:
    """calibration.quality of the predictor on the states `test` indexes."""
    return quality(predict(net, params, {v: images[v][test] for v in VIEWS}), kappa[test], k_rep)


def load_data(run_dir: Path, k: int) -> tuple[dict, np.ndarray, int]:
    """Boundary k's data: collect-terminals' images {view: [N, H, W, 3]}, label-rollouts'
    success counts kappa [N] and K_rep."""
    with np.load(run_dir / f"terminals/phase_{k}/images.npz") as z:
        images = {v: z[v] for v in VIEWS}
    with np.load(run_dir / f"labels/phase_{k}/labels.npz") as z:
        return images, z["kappa"].astype(np.float32), int(z["k_rep"])


@functools.cache  # a structure, traced once per process: every predictor restore needs it
def params_like(net: ForesightPredictor, height: int, width: int):
    img = jp.zeros((1, height, width, 3), jp.uint8)
    return jax.eval_shape(net.init, jax.random.PRNGKey(0), {v: img for v in VIEWS})


@functools.cache  # the same function object for the same net: programs using it are shared
def shaping(net: ForesightPredictor):
    """The residual env's foresight hook: (params, images) -> p_phi(o') (paper Eq. 8)."""
    return lambda params, imgs: jax.nn.sigmoid(net.apply(params, {v: imgs[v] for v in VIEWS}))


def load(run_dir: Path, k: int, like):
    """The k -> k+1 predictor's params (k 1-based), refused if made for another boundary."""
    from frx.errors import Refused

    pdir = run_dir / "predictor" / f"phase_{k}"
    try:
        made_for = json.loads((pdir / "metrics.json").read_text()).get("boundary")
    except (OSError, json.JSONDecodeError):
        made_for = None
    if made_for != f"{k}->{k + 1}":
        raise Refused(f"{pdir} holds the predictor of boundary {made_for}, not {k}->{k + 1}; re-make it with "
                      f"`frx fit-predictor --phase {k} --force run_dir={run_dir}`")
    return checkpoints.load(pdir / "params", like)


def precompile(jobs: list) -> None:
    """`frx fit-predictor --compile-only` (frx.pipeline): the training and scoring programs
    `stage(job)` runs, on stand-ins of its inputs' shapes (foresight.terminals states of zero
    images and labels: the data is an argument of the programs, not part of them), one epoch
    run, so they are in the persistent compilation cache when the labels arrive. Reads nothing
    of the run dir."""
    from frx import build

    for job in jobs:
        cfg, f = job.cfg, job.cfg.foresight
        h, w, n = int(cfg.camera.height), int(cfg.camera.width), int(f.terminals)
        images = {v: np.zeros((n, h, w, 3), np.uint8) for v in VIEWS}
        net = build.predictor(cfg)
        params = init_params(net, images, None, int(cfg.seed))
        params, info = fit(net, params, images, np.zeros(n, np.float32), int(f.k_rep),
                           FitConfig(epochs=1, batch=int(f.fit_batch), lr=float(f.lr)), int(cfg.seed))
        held_out_quality(net, params, images, np.zeros(n, np.float32), int(f.k_rep), info["split"]["test"])


def stage(job) -> dict:
    """`frx fit-predictor` (frx.pipeline): the manifest keeps the held-out quality."""
    from frx import build
    from frx.stages.train_base import load_policy

    k, f = job.k, job.cfg.foresight
    images, kappa, k_rep = load_data(job.run_dir, k)
    base_params = None
    if f.init == "base":
        _, base_params = load_policy(job.task, build.flow_config(job.cfg), job.path(f"base/phase_{k + 1}"))
    m = run(build.predictor(job.cfg), images, kappa, k_rep,
            FitConfig(epochs=int(f.epochs), batch=int(f.fit_batch), lr=float(f.lr)), int(job.cfg.seed),
            job.out, f"{k}->{k + 1}", base_params)
    q = m["test"]
    num = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731  (undefined on one class)
    print(f"fit-predictor {k}->{k + 1}: held-out accuracy {q['accuracy']:.3f} vs majority "
          f"{q['majority']:.3f}, AUC {num(q['auc'])}, Brier {q['brier']:.4f} (skill "
          f"{num(q['brier_skill'])}), ECE {q['ece']:.4f} (n_test {q['n_test']})")
    return {x: q[x] for x in ("accuracy", "majority", "auc", "brier", "brier_skill", "ece", "n_test")}
