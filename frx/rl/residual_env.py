"""One phase of the wrench task as a PPO environment for the residual over a frozen base.

From PPO's side this is an ordinary env: it takes the residual action and returns the
residual's observation, the reward and done. Inside, each step
  a = base_action + alpha * residual  ->  task step  ->  reward = beta_k(s') * shaping(s')
and finished envs restart from the phase's start bank (or from reset for GRASP). The base
policy re-plans its chunk itself (frx.policies.base.act). `shaping` is the foresight hook:
constant 1 for the baseline, the next phase's predictor for foresight (next issue).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jp

from frx.policies import base as base_lib
from frx.policies.encoder import frozen_wrist_features
from frx.rl.ppo import Env
from frx.sim import state_io
from frx.sim.wrench_task import GRASP, EnvState, WrenchTask


class ResidualEnvState(NamedTuple):
    task: EnvState
    chunk: base_lib.ChunkState
    base_action: jax.Array  # [B, 7] the base's action for the current observation
    key: jax.Array


def base_obs(task: WrenchTask, state: EnvState, imgs: dict) -> dict:
    return {"third": imgs["third"], "wrist": imgs["wrist"], "proprio": jax.vmap(task.proprio)(state)}


class PhaseStarts:
    """Where a phase's episodes begin: fresh resets (GRASP) or a bank of saved states."""

    def __init__(self, task: WrenchTask, phase: int, bank: dict | None):
        self.task, self.phase = task, phase
        self.bank = None if bank is None else {k: jp.asarray(v) for k, v in bank.items()}
        if phase != GRASP and self.bank is None:
            raise ValueError("phases after GRASP start from a bank of states")

    def sample(self, key: jax.Array, n: int) -> EnvState:
        k_idx, k_reset = jax.random.split(key)
        keys = jax.random.split(k_reset, n)
        fresh = jax.vmap(self.task.reset)(keys)
        if self.bank is not None:
            m = self.bank["variant"].shape[0]
            idx = jax.random.randint(k_idx, (n,), 0, m)
            rows = jax.tree.map(lambda x: x[idx], self.bank)
            fresh = jax.vmap(lambda r, t: state_io.from_arrays(self.task, r, t))(rows, fresh)
            fresh = fresh.replace(key=keys, done=jp.zeros(n, bool), success=jp.zeros(n, bool),
                                  phase_step=jp.zeros(n, jp.int32), nan_resets=jp.zeros(n, jp.int32))
        return fresh.replace(final_phase=jp.full((n,), self.phase, jp.int32))


def make_env(task: WrenchTask, policy: base_lib.BasePolicy, base_params: Any, trunk_params: Any,
             starts: PhaseStarts, num_envs: int, alpha: float,
             shaping: Callable[[EnvState, dict], jax.Array] | None = None) -> Env:
    images = jax.vmap(task.images)

    def observe(es: EnvState, chunk, key):
        imgs = images(es)
        action, chunk = base_lib.act(policy, base_params, base_obs(task, es, imgs), es.phase, chunk, key)
        obs = {"wrist_feat": frozen_wrist_features(trunk_params, imgs["wrist"]),
               "proprio": jax.vmap(task.proprio)(es), "base_action": action}
        return obs, action, chunk

    def reset(key):
        k_s, k_b, k_next = jax.random.split(key, 3)
        es = starts.sample(k_s, num_envs)
        obs, action, chunk = observe(es, base_lib.initial_state(policy, num_envs), k_b)
        return ResidualEnvState(es, chunk, action, k_next), obs

    def step(s: ResidualEnvState, residual: jax.Array, key: jax.Array):
        k_s, k_b = jax.random.split(key)
        action = s.base_action + alpha * residual
        nxt = task.batched.step_batch(s.task, action)
        beta = (nxt.success & ~s.task.done).astype(jp.float32)
        if shaping is not None:
            beta = beta * shaping(nxt, images(nxt))
        done = nxt.done
        fresh = starts.sample(k_s, num_envs)
        es = jax.tree.map(lambda a, b: jp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b),
                          fresh, nxt)
        # A restarted env gets a fresh chunk (the phase check alone would miss GRASP -> GRASP).
        chunk = s.chunk._replace(index=jp.where(done, policy.horizon, s.chunk.index))
        obs, base_action, chunk = observe(es, chunk, k_b)
        return ResidualEnvState(es, chunk, base_action, s.key), obs, beta, done

    return Env(reset, step)
