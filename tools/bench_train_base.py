"""Time one train-base step (all four policies as one vmapped group, as `frx train-base` runs
them) on synthetic frames, for each way of computing the encoder's convolutions.

    python tools/bench_train_base.py --impls conv,matmul --groups 4,1 --batch 256

Why: at paper scale train-base ran 7.6 s per 250-step chunk of four policies on an H200
(NOTES.md, session 31), ~30 ms a step for 1,024 64 x 64 samples - about 1 % of the card's
matmul rate. Under `vmap` over the group's parameters a convolution becomes a grouped
(feature/batch_group_count) convolution, which cuDNN may run far below a plain one; the im2col
form (`conv_as_matmul`) becomes a batched matmul instead. G = 1 times one policy alone, to
separate the grouped convolution's cost from the group's arithmetic. Synthetic data only: the
timing depends on shapes, not on what the pixels show. Prints one JSON line per (impl, G)."""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def synthetic(episodes: int, horizon: int, res: int, seed: int = 0):
    """Demo arrays and frames of the shapes train_group reads (phases 0/1/2 in thirds)."""
    import jax.numpy as jp

    rng = np.random.default_rng(seed)
    phase = np.repeat(np.arange(3), -(-horizon // 3))[:horizon]
    phase = np.repeat(phase[:, None], episodes, 1).astype(np.int32)
    arrays = {"action": jp.asarray(rng.uniform(-1, 1, (horizon, episodes, 7)), jp.float32),
              "valid": jp.ones((horizon, episodes), bool), "phase": jp.asarray(phase)}
    t, ep = np.nonzero(np.ones((horizon, episodes), bool))
    n = len(t)
    frames = {v: jp.asarray(rng.integers(0, 256, (n, res, res, 3), np.uint8)) for v in ("third", "wrist")}
    frames["proprio"] = jp.asarray(rng.normal(size=(n, 8)), jp.float32)
    table = {"t": t.astype(np.int32), "ep": ep.astype(np.int32)}
    rows = [np.nonzero(phase[t, ep] == k)[0].astype(np.int32) for k in range(3)]
    rows.append(np.arange(n, dtype=np.int32))
    return arrays, table, frames, rows


def time_one(impl: str, groups: int, batch: int, chunk: int, chunks: int, data) -> dict:
    import jax

    from frx.policies.flow import FlowConfig
    from frx.stages.train_base import Group, Recipe, train_group

    os.environ["FRX_CONV_IMPL"] = impl  # read when train_group's chunk program is traced
    arrays, table, frames, rows = data
    recipe = Recipe(steps=chunk * chunks, batch=batch, lr=3e-4, warmup=10, ema=0.999, normalize=True)
    ids = [0, 1, 2, -1][:groups]
    group = Group(names=[f"p{i}" for i in range(groups)], phase_ids=np.array(ids),
                  rows=[rows[i] for i in range(groups)], recipes=[recipe] * groups)
    stamps = []
    t0 = time.time()
    train_group(FlowConfig(), arrays, table, frames, group, seed=0, chunk=chunk,
                on_chunk=lambda c, s: stamps.append(time.time()))
    first = stamps[0] - t0  # compile + one chunk
    per_chunk = (stamps[-1] - stamps[0]) / max(len(stamps) - 1, 1)
    return {"impl": impl, "groups": groups, "batch": batch, "device": jax.devices()[0].device_kind,
            "first_chunk_s": round(first, 2), "ms_per_step": round(1e3 * per_chunk / chunk, 3),
            "samples_per_s": round(groups * batch * chunk / per_chunk),
            "steps_20000_x_group_s": round(20000 * per_chunk / chunk, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--impls", default="conv,matmul")
    ap.add_argument("--groups", default="4,1")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--chunk", type=int, default=50)
    ap.add_argument("--chunks", type=int, default=4, help="timed chunks = chunks - 1")
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--horizon", type=int, default=150)
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--out", default=None, help="also append the JSON lines to this file")
    a = ap.parse_args()
    data = synthetic(a.episodes, a.horizon, a.res)
    for impl in a.impls.split(","):
        for g in (int(x) for x in a.groups.split(",")):
            row = time_one(impl, g, a.batch, a.chunk, a.chunks, data)
            line = json.dumps(row)
            print(line, flush=True)
            if a.out:
                with open(a.out, "a") as f:
                    f.write(line + "\n")


if __name__ == "__main__":
    main()
