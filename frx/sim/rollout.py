"""Jitted batched rollouts of any policy `act(state) -> action` in the task."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jp

from frx.sim.wrench_task import EnvState, WrenchTask


class StepRecord(NamedTuple):
    """What a demonstration keeps per step: enough to re-render and to re-simulate."""

    qpos: jax.Array
    qvel: jax.Array
    phase: jax.Array
    gripper: jax.Array
    action: jax.Array
    done: jax.Array


def make_rollout(task: WrenchTask, act: Callable[[EnvState], jax.Array], steps: int,
                 record: bool = True) -> Callable[[EnvState], tuple[EnvState, StepRecord | None]]:
    """One jitted program: `steps` control steps of a batch, optionally recording each step."""
    batched = task.batched

    def body(state, _):
        action = jax.vmap(act)(state)
        rec = StepRecord(state.data.qpos, state.data.qvel, state.phase, state.gripper, action,
                         state.done) if record else None
        return batched.step_batch(state, action), rec

    @jax.jit
    def run(state):
        return jax.lax.scan(body, state, None, length=steps)

    return run


def success_rate(state: EnvState) -> jax.Array:
    return jp.mean(state.success.astype(jp.float32))
