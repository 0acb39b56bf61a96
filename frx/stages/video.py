"""video: an mp4 of expert episodes, third-person and wrist cameras side by side."""

from __future__ import annotations

from pathlib import Path


def stage(job) -> dict:
    """`frx video` (frx.pipeline); `--out` names the mp4 (default RUN_DIR/videos/expert.mp4)."""
    from frx.sim import video

    path = Path(job.options.get("out") or job.out / "expert.mp4")
    frames = video.expert_video(job.task, path, int(job.cfg.video.episodes), int(job.cfg.seed),
                                fps=int(job.cfg.video.fps))
    print(f"video -> {path} ({frames} frames)")
    return {}
