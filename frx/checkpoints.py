"""Parameter checkpoints (orbax). Writes go to a temporary name and are renamed into place,
so a killed stage never leaves a half-written checkpoint under the real name."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


def save(path: Path, tree: Any) -> None:
    path = Path(path).absolute()
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    ckpt = ocp.StandardCheckpointer()
    ckpt.save(tmp, tree)
    ckpt.wait_until_finished()
    shutil.rmtree(path, ignore_errors=True)
    tmp.rename(path)


def load(path: Path, like: Any) -> Any:
    """Restore onto the structure (and dtypes) of `like`."""
    path = Path(path).absolute()
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} is missing")
    tree = ocp.StandardCheckpointer().restore(path, like)
    # Orbax hands back arrays committed to a device; jit outputs are uncommitted, and jit keys
    # its cache on that, so a restored tree would make the first reuse of a program recompile.
    return jax.tree.map(lambda a: jax.numpy.asarray(np.asarray(a)), tree)
