"""Save and restore batches of env states (start banks, terminal banks) as .npz files.

Only the integration state is stored (qpos, qvel, act, ctrl, mocap, time, warm start and the
task fields); `restore` recomputes the poses with one jitted `derive` (the next step recomputes
the rest), so a bank is a few hundred bytes per env instead of a full mjx.Data.
"""

from __future__ import annotations

import functools
import os
import tempfile
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np

from frx.sim.wrench_task import EnvState, WrenchTask

_DATA_FIELDS = ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "time", "qacc_warmstart")


def fields(state: EnvState) -> dict[str, jax.Array]:
    """The stored fields of a (batched) state, as they are (jit-able)."""
    out = {f"data.{k}": getattr(state.data, k) for k in _DATA_FIELDS}
    out.update({f: getattr(state, f) for f in state.__dataclass_fields__ if f != "data"})
    return out


def to_arrays(state: EnvState) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in fields(state).items()}


def save_arrays(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Atomic write: a reader never sees a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp.npz")
    os.close(fd)
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def save(path: str | Path, state: EnvState) -> None:
    save_arrays(path, to_arrays(state))


def load(path: str | Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def restore(task: WrenchTask, arrays: dict[str, np.ndarray]) -> EnvState:
    """Rebuild a batched EnvState from saved arrays (leading axis = env)."""
    return _restorer(task, arrays["variant"].shape[0])({k: jp.asarray(v) for k, v in arrays.items()})


@functools.cache
def _restorer(task: WrenchTask, n: int):
    """One compiled restore per (task, batch size), shared by every caller in a process."""
    def restore_batch(arrays):
        template = jax.vmap(task.fresh)(jax.random.split(jax.random.PRNGKey(0), n))
        return jax.vmap(lambda r, t: from_arrays(task, r, t))(arrays, template)

    return jax.jit(restore_batch)


def from_arrays(task: WrenchTask, arrays: dict[str, jax.Array], template: EnvState) -> EnvState:
    """Pure, jit-able restore of ONE env from one row of bank arrays (vmap it over a batch).
    The template gives only the fields a bank does not store: `task.fresh` suffices."""
    return task.derived(assign(arrays, template))


def assign(arrays: dict[str, jax.Array], template: EnvState) -> EnvState:
    """`template` with the stored fields of one bank row, poses not yet derived (`from_arrays`
    derives them)."""
    data = template.data.replace(**{k: arrays[f"data.{k}"] for k in _DATA_FIELDS})
    fields = {f: arrays[f] for f in template.__dataclass_fields__ if f != "data" and f in arrays}
    return template.replace(data=data, **fields)
