"""How much a boundary's labels let a predictor say (NOTES.md, session 37).

  python tools/predictor_probe.py RUN_DIR K images RES   # fit-predictor again, images at RES x RES
  python tools/predictor_probe.py RUN_DIR K geometry     # logistic regression on the exact geometry

Both use the run's own terminal states and labels of boundary K -> K+1, fit-predictor's split
(its seed) and its quality measure (held-out accuracy vs majority, Brier, ECE). `images 64` is
the stage as it ran; another RES re-renders the same states (cached in /tmp). `geometry`:
binomial logistic regression on the insertion geometry (tilt, flat yaw error, axis offset,
depth, and their squares; boundary 2 only), a predictor that sees exactly what the INSERT
predicate measures.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
import optax

from frx import build
from frx.config import load
from frx.foresight.calibration import quality
from frx.foresight.predictor import FitConfig, split_indices
from frx.sim import state_io


def _labels(run: Path, k: int) -> tuple[np.ndarray, int]:
    with np.load(run / f"labels/phase_{k}/labels.npz") as z:
        return z["kappa"].astype(np.float32), int(z["k_rep"])


def images(run: Path, k: int, res: int) -> dict:
    from frx.stages import fit_predictor
    from frx.stages.evaluate import renderer
    from frx.stages.train_base import load_policy

    cfg = load("wrench", ["scale=paper", f"run_dir={run}", f"camera.height={res}", f"camera.width={res}"])
    task = build.make_task(cfg)
    kappa, k_rep = _labels(run, k)
    made = run / f"terminals/phase_{k}/images.npz"
    cache = Path("/tmp") / f"frx_probe_{k}_{res}.npz"
    src = made if res == int(load("wrench", ["scale=paper"]).camera.height) else cache
    if not src.exists():
        st = state_io.restore(task, state_io.load(run / f"terminals/phase_{k}/terminals.npz"))
        draw = renderer(task)
        parts = [{v: np.asarray(x) for v, x in draw(jax.tree.map(lambda a, i=i: a[i:i + 128], st)).items()}
                 for i in range(0, len(kappa), 128)]
        np.savez(cache, **{v: np.concatenate([p[v] for p in parts]) for v in ("third", "wrist")})
    with np.load(src) as z:
        imgs = {v: z[v] for v in ("third", "wrist")}
    _, base_params = load_policy(task, build.flow_config(cfg), run / f"base/phase_{k + 1}")
    f = cfg.foresight
    m = fit_predictor.run(build.predictor(cfg), imgs, kappa, k_rep,
                          FitConfig(epochs=int(f.epochs), batch=int(f.fit_batch), lr=float(f.lr)),
                          int(cfg.seed), Path("/tmp") / f"frx_probe_pred_{k}_{res}", f"{k}->{k + 1}",
                          base_params)
    return m["test"]


def geometry(run: Path, k: int) -> dict:
    if k != 2:
        raise SystemExit("geometry: boundary 2 only (the insertion geometry of INSERT's terminal states)")
    cfg = load("wrench", ["scale=paper", f"run_dir={run}"])
    task = build.make_task(cfg)
    st = state_io.restore(task, state_io.load(run / "terminals/phase_2/terminals.npz"))
    g = {n: np.asarray(v) for n, v in jax.jit(jax.vmap(task.insertion_geometry))(st).items()}
    kappa, k_rep = _labels(run, k)
    x = np.stack([g["tilt"], g["yaw_error"], g["offset"], g["depth"]], 1)
    x = np.concatenate([x, x ** 2], 1)
    sp = split_indices(len(kappa), FitConfig().split, int(cfg.seed))
    x = (x - x[sp["train"]].mean(0)) / (x[sp["train"]].std(0) + 1e-9)

    def nll(w, idx):
        z = x[idx] @ w[:-1] + w[-1]
        return -jp.mean(kappa[idx] * jax.nn.log_sigmoid(z) + (k_rep - kappa[idx]) * jax.nn.log_sigmoid(-z))

    opt = optax.adam(0.05)

    @jax.jit
    def step(w, s):
        grad = jax.grad(nll)(w, sp["train"])
        upd, s = opt.update(grad, s)
        return optax.apply_updates(w, upd), s

    w = jp.zeros(x.shape[1] + 1)
    s = opt.init(w)
    for _ in range(2000):
        w, s = step(w, s)
    return quality(np.asarray(jax.nn.sigmoid(x[sp["test"]] @ w[:-1] + w[-1])), kappa[sp["test"]], k_rep)


if __name__ == "__main__":
    if len(sys.argv) < 4 or sys.argv[3] not in ("images", "geometry"):
        sys.exit(__doc__)
    run, k = Path(sys.argv[1]), int(sys.argv[2])
    q = images(run, k, int(sys.argv[4])) if sys.argv[3] == "images" else geometry(run, k)
    print(f"{' '.join(sys.argv[3:])}: held-out accuracy {q['accuracy']:.3f} vs majority {q['majority']:.3f}, "
          f"Brier {q['brier']:.4f}, ECE {q['ece']:.4f}, n_test {q['n_test']}")
