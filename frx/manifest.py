"""Artifact manifests: what a stage made, from which config and inputs, with which code.

A stage writes `manifest.json` into its output directory last, after every artifact is in place,
so a directory without one is unfinished. An output is *fresh* when its manifest exists and its
config and its inputs' fingerprints equal the current ones; stages skip fresh outputs, which is
what makes `frx backward` and `make reproduce` re-runnable.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import time
from pathlib import Path

NAME = "manifest.json"


def fingerprint(path: Path) -> str:
    """sha256 of a file, or of a directory's files (names and bytes, in sorted order)."""
    path = Path(path)
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for f in files:
        h.update(str(f.relative_to(path) if f != path else f.name).encode())
        with f.open("rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()[:20]


def config_hash(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:20]


def code_version() -> str:
    try:
        root = Path(__file__).resolve().parents[1]
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def device() -> str:
    """The accelerator the stage ran on (e.g. "NVIDIA H100 80GB HBM3" or "cpu")."""
    import jax

    d = jax.devices()[0]
    return getattr(d, "device_kind", d.platform) if d.platform != "cpu" else "cpu"


def read(out_dir: Path) -> dict | None:
    f = Path(out_dir) / NAME
    try:
        return json.loads(f.read_text()) if f.exists() else None
    except json.JSONDecodeError:
        return None  # a corrupt manifest makes the output stale, never trusted


def _key(path: Path, out_dir: Path) -> str:
    """An input's path relative to the output directory, so a run directory can be moved or
    copied whole without its manifests pointing back at the old place."""
    return os.path.relpath(Path(path).absolute(), Path(out_dir).absolute())


def input_path(out_dir: Path, key: str) -> Path:
    """The input a manifest key names (absolute keys, from older manifests, stay as they are)."""
    return Path(os.path.normpath(Path(out_dir).absolute() / key))


def is_fresh(out_dir: Path, stage: str, config: dict, inputs: list[Path]) -> bool:
    m = read(out_dir)
    if m is None or m.get("stage") != stage or m.get("config_hash") != config_hash(config):
        return False
    try:
        return m.get("inputs") == {_key(p, out_dir): fingerprint(p) for p in inputs}
    except FileNotFoundError:
        return False


def write(out_dir: Path, stage: str, config: dict, inputs: list[Path], metrics: dict | None = None,
          wall_time_s: float | None = None) -> None:
    out_dir = Path(out_dir)
    doc = {"stage": stage, "config_hash": config_hash(config), "config": config,
           "inputs": {_key(p, out_dir): fingerprint(p) for p in inputs}, "code": code_version(),
           "device": device(),
           "created": time.strftime("%Y-%m-%dT%H:%M:%S"), "wall_time_s": wall_time_s,
           "metrics": metrics or {}}
    write_text_atomic(out_dir / NAME, json.dumps(doc, indent=2, default=str))


def write_text_atomic(path: Path, text: str) -> None:
    """Write beside `path`, then rename: a reader never sees half a file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


RUN_MARKER = "frx_run.json"


def mark_run(run_dir: Path, task: str, scale: str) -> None:
    """Record which task (and scale) a run directory's artifacts belong to, once."""
    f = Path(run_dir) / RUN_MARKER
    if not f.exists():
        write_text_atomic(f, json.dumps({"task": task, "scale": scale}))


def _marker(run_dir: Path) -> dict:
    try:
        return json.loads((Path(run_dir) / RUN_MARKER).read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def run_task(run_dir: Path) -> str | None:
    return _marker(run_dir).get("task")


def run_scale(run_dir: Path) -> str | None:
    return _marker(run_dir).get("scale")
