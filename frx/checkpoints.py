"""Parameter checkpoints (orbax). Writes go to a temporary name and are renamed into place,
so a killed stage never leaves a half-written checkpoint under the real name: at any instant
either `path` or (between the two renames) `path.old` holds the last complete checkpoint."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from frx.errors import CorruptCheckpoint

SIDECAR = "frx_meta.json"


def _complete(path: Path) -> Path:
    """`path`, or its previous version where a save was killed between its two renames."""
    old = path.with_name(path.name + ".old")
    return old if not path.exists() and old.exists() else path


def save(path: Path, tree: Any, meta: dict | None = None) -> None:
    """Write `tree` (and a JSON `meta` beside it, inside the same directory) atomically."""
    path = Path(path).absolute()
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    # Host copies: a checkpoint written on N devices carries no sharding and restores on any count.
    tree = jax.tree.map(lambda x: np.asarray(x) if isinstance(x, jax.Array) else x, tree)
    ckpt = ocp.StandardCheckpointer()
    ckpt.save(tmp, tree)
    ckpt.wait_until_finished()
    ckpt.close()
    if meta is not None:
        (tmp / SIDECAR).write_text(json.dumps(meta))
    old = path.with_name(path.name + ".old")
    if path.exists():
        shutil.rmtree(old, ignore_errors=True)
        path.rename(old)
    tmp.rename(path)
    shutil.rmtree(old, ignore_errors=True)


def load(path: Path, like: Any) -> Any:
    """Restore onto the structure (and dtypes) of `like`."""
    path = _complete(Path(path).absolute())
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} is missing")
    ckpt = ocp.StandardCheckpointer()
    try:
        tree = ckpt.restore(path, like)
        tree = jax.tree.map(np.asarray, tree)  # reads every byte: a truncated file fails here
    except Exception as e:  # orbax/tensorstore raise many types for damaged files
        raise CorruptCheckpoint(path, str(e).splitlines()[0][:160] if str(e) else type(e).__name__) from e
    finally:
        ckpt.close()  # an unclosed checkpointer leaves async reads that complain at exit
    # Orbax hands back arrays committed to a device; jit outputs are uncommitted, and jit keys
    # its cache on that, so a restored tree would make the first reuse of a program recompile.
    return jax.tree.map(jax.numpy.asarray, tree)


def load_meta(path: Path) -> dict | None:
    """The JSON saved with a checkpoint, or None where there is none."""
    f = _complete(Path(path)) / SIDECAR
    try:
        return json.loads(f.read_text()) if f.exists() else None
    except json.JSONDecodeError:
        return None  # a damaged sidecar: the checkpoint is not trusted for resuming


def save_state(path: Path, tree: Any, meta: dict | None = None) -> None:
    """A whole training state (env batch, optimiser, RNG) as its flat list of leaves.

    Orbax refuses zero-size arrays, which MJX data has (e.g. `act` without actuator state);
    those are rebuilt from the template on load, everything else is stored bit for bit.
    """
    leaves = jax.tree.leaves(tree)
    save(path, {f"{i:05d}": x for i, x in enumerate(leaves) if np.size(x) > 0}, meta)


def load_state(path: Path, like: Any) -> Any:
    leaves, treedef = jax.tree.flatten(like)
    stored = load(path, {f"{i:05d}": x for i, x in enumerate(leaves) if np.size(x) > 0})
    return jax.tree.unflatten(treedef, [stored.get(f"{i:05d}", x) for i, x in enumerate(leaves)])
