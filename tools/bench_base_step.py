"""Time one train-base step of the grouped recipe on synthetic 64x64 frames (no demos needed):
G policies x batch samples per step, as `frx train-base` runs them. Prints ms/step."""

import sys
import time

import jax
import jax.numpy as jp
import numpy as np

from frx.policies.flow import FlowConfig
from frx.stages import train_base as tb

G, BATCH, N, T, E, HW = int(sys.argv[1]), int(sys.argv[2]), 200_000, 100, 2000, 64
rng = np.random.default_rng(0)
frames = {"third": jp.asarray(rng.integers(0, 255, (N, HW, HW, 3), np.uint8)),
          "wrist": jp.asarray(rng.integers(0, 255, (N, HW, HW, 3), np.uint8)),
          "proprio": jp.asarray(rng.normal(size=(N, 8)).astype(np.float32))}
arrays = {"action": jp.asarray(rng.uniform(-1, 1, (T, E, 7)).astype(np.float32)),
          "phase": jp.zeros((T, E), jp.int32), "valid": jp.ones((T, E), bool)}
table = {"t": rng.integers(0, T, N).astype(np.int32), "ep": rng.integers(0, E, N).astype(np.int32)}
recipe = tb.Recipe(steps=1000, batch=BATCH, warmup=100, ema=0.999, shift=4, normalize=True)
group = tb.Group([f"g{i}" for i in range(G)], np.zeros(G, int), [np.arange(N, dtype=np.int32)] * G,
                 [recipe] * G)
marks = []
t0 = time.time()
tb.train_group(FlowConfig(), arrays, table, frames, group, 0, chunk=250,
               on_chunk=lambda c, dt: marks.append(dt))
per = np.diff(marks) / 250 * 1000
print(f"device {jax.devices()[0].device_kind}: G={G} batch={BATCH}: first chunk (compile + 250 steps) "
      f"{marks[0]:.1f} s, then {per.mean():.2f} ms/step ({G * BATCH} samples/step)", flush=True)
