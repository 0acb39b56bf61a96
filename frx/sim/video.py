"""mp4 of expert episodes from both cameras (opencv)."""

from __future__ import annotations

from pathlib import Path

import cv2
import jax
import numpy as np

from frx.sim.expert import Expert
from frx.sim.wrench_task import WrenchTask


def expert_video(task: WrenchTask, path: Path, episodes: int, seed: int, fps: int = 20) -> int:
    expert = Expert(task)
    steps = sum(task.config.horizons)
    b = task.batched

    def body(state, _):
        imgs = jax.vmap(task.images)(state)
        return b.step_batch(state, jax.vmap(expert.act)(state)), (imgs["third"], imgs["wrist"])

    run = jax.jit(lambda s: jax.lax.scan(body, s, None, length=steps))
    state = b.reset(jax.random.split(jax.random.PRNGKey(seed), episodes))
    _, (third, wrist) = run(state)
    third, wrist = np.asarray(third), np.asarray(wrist)  # [T, E, H, W, 3]
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = third.shape[2:4]
    scale = max(1, 256 // h)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps,
                             (2 * w * scale, h * scale))
    n = 0
    for e in range(third.shape[1]):
        for t in range(third.shape[0]):
            frame = np.concatenate([third[t, e], wrist[t, e]], axis=1)
            frame = cv2.resize(frame, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            n += 1
    writer.release()
    return n
