"""Environments split over every device JAX sees, as one SPMD program.

The env batch axis is laid out over a 1-D mesh ("envs"); parameters and other small leaves are
replicated. Jitted programs given such inputs are partitioned by XLA (GSPMD): each device steps
its own envs, and reductions over the batch (PPO's losses, hence the gradients; `any(done)`
in the rollout loops) become cross-device all-reduces. No per-device Python loops, and on one
device every function here is the identity, so single-GPU runs are unchanged.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def mesh(devices: list | None = None) -> Mesh:
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("envs",))


def count() -> int:
    return jax.device_count()


def shard_envs(tree: Any, batch: int, axis: int = 0, devices: list | None = None) -> Any:
    """Lay out every leaf whose `axis` has length `batch` over the devices along that axis;
    replicate the rest. `batch` must divide evenly (see `check_batch`)."""
    devices = devices if devices is not None else jax.devices()
    if len(devices) == 1:
        return tree
    check_batch(batch, "the env batch", len(devices))
    m = mesh(devices)

    def place(x):
        x = jax.numpy.asarray(x)
        if x.ndim > axis and x.shape[axis] == batch:
            spec = [None] * x.ndim
            spec[axis] = "envs"
            return jax.device_put(x, NamedSharding(m, PartitionSpec(*spec)))
        return jax.device_put(x, NamedSharding(m, PartitionSpec()))

    return jax.tree.map(place, tree)


def replicate(tree: Any, devices: list | None = None) -> Any:
    devices = devices if devices is not None else jax.devices()
    if len(devices) == 1:
        return tree
    return jax.device_put(tree, NamedSharding(mesh(devices), PartitionSpec()))


def check_batch(batch: int, what: str, n: int | None = None) -> None:
    """Each device must hold the same number of envs."""
    from frx.errors import DeviceSplit

    n = n or count()
    if batch % n:
        raise DeviceSplit(f"{what}={batch} does not split evenly over {n} devices; use a multiple of {n}")
