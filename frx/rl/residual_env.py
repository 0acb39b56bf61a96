"""One phase of the wrench task as a PPO environment for the residual over a frozen base.

From PPO's side this is an ordinary env: it takes the residual action and returns the
residual's observation, the reward and done. Inside, each step
  a = base_action + alpha * residual  ->  task step  ->  reward = beta_k(s') * shaping(s')
and finished envs restart from the phase's start bank. The base policy re-plans its chunk
itself (frx.policies.base.act). `shaping(params, images)` is the foresight hook: absent for the
constant-reward baseline, the next boundary's predictor p_phi for foresight (its params travel
in the context as `shaping_params`).

The frozen parameters and the start bank travel in the env state (`ResidualContext`) rather
than being closed over: closed-over arrays become constants of the compiled program, so each
phase would compile its own; as arguments, all three phases share one program (and the
persistent compilation cache serves the second and third).

The env is grouped (ppo.make_update's `groups`): G phase runs, each with its own context
(base, bank, phase, predictor), B envs each. The simulator and the cameras step all G x B envs
as one batch, which keeps a GPU busier than G runs of B; the base and the residual's frozen
features run per group (vmapped over the context). G = 1 is a single phase.

`phase_tasks` (one WrenchTask per group, static) steps each group's physics on its own phase
model (`WrenchTask.for_phase`: only the contact pairs that phase can touch). Groups with the same
model are stepped as one batch (INSERT and ROTATE share theirs); the env state keeps `task`'s
(the full model's) data layout throughout, so start banks, checkpoints and the grouping of runs
do not depend on which models step them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jp
import numpy as np

from frx.policies import base as base_lib
from frx.policies.encoder import frozen_wrist_features
from frx.rl.ppo import Env
from frx.sim import state_io
from frx.sim.wrench_task import EnvState, WrenchTask, finite_state


class ResidualContext(NamedTuple):
    """One phase run's data; the env takes G of them stacked (`stack_contexts`)."""

    base_params: Any
    trunk_params: Any
    bank: dict  # start states of the phase, leading axis = bank entry
    phase: jax.Array  # int32, 0-based
    shaping_params: Any = None  # the foresight predictor's params
    # bool: multiply beta by the predictor (foresight) or not (constant). A traced flag, so the
    # constant and foresight runs of every phase share one compiled program.
    use_shaping: Any = True


class ResidualEnvState(NamedTuple):
    task: EnvState  # leaves [G, B, ...]
    chunk: base_lib.ChunkState
    base_action: jax.Array  # [G, B, 7] the base's action for the current observation
    ctx: ResidualContext  # leaves [G, ...]


def stack_contexts(ctxs: list):
    """G contexts (same shapes: banks resampled to one size, predictors of one architecture)
    as one with a leading group axis; any G trees of one structure stack the same way (the
    stage stacks its per-run checkpoints with it)."""
    return jax.tree.map(lambda *x: jp.stack([jp.asarray(v) for v in x]), *ctxs)


def base_obs(task: WrenchTask, state: EnvState, imgs: dict) -> dict:
    return {"third": imgs["third"], "wrist": imgs["wrist"], "proprio": jax.vmap(task.proprio)(state)}


def fixed_size_bank(bank: dict[str, np.ndarray], size: int, seed: int) -> dict[str, np.ndarray]:
    """Resample a bank to `size` entries, so banks of every phase have the same shapes."""
    n = bank["variant"].shape[0]
    idx = np.random.default_rng(seed).choice(n, size, replace=n < size)
    return {k: v[idx] for k, v in bank.items()}


def sample_starts(task: WrenchTask, bank: dict, phase: jax.Array, key: jax.Array, n: int,
                  n_rows: jax.Array | None = None) -> EnvState:
    """n episode starts drawn from a bank, as fresh episodes of `phase` only (jit-able). `n_rows`
    (traced): draw from the bank's first `n_rows` rows only (a bank padded to a fixed size)."""
    k_idx, k_tmpl = jax.random.split(key)
    keys = jax.random.split(k_tmpl, n)
    template = jax.vmap(task.reset)(keys)
    idx = jax.random.randint(k_idx, (n,), 0, bank["variant"].shape[0] if n_rows is None else n_rows)
    rows = jax.tree.map(lambda x: x[idx], bank)
    s = jax.vmap(lambda r, t: state_io.from_arrays(task, r, t))(rows, template)
    # A damaged bank row (NaN state) never reaches a policy: that env starts as the fresh reset
    # it was templated on, already done (a failed episode) and counted as a numerical reset.
    bad = ~finite_state(s)
    s = jax.tree.map(lambda a, b: jp.where(bad.reshape(bad.shape + (1,) * (a.ndim - 1)), a, b), template, s)
    return s.replace(key=keys, done=bad, success=jp.zeros(n, bool),
                     phase_step=jp.zeros(n, jp.int32), nan_resets=bad.astype(jp.int32),
                     diverged=jp.zeros(n, bool), final_phase=jp.full((n,), phase, jp.int32))


Shaping = Callable[[Any, dict], jax.Array]  # (params, {view: [B, H, W, 3]}) -> p in [0, 1], [B]


def terminal_reward(success: jax.Array, shaping: Shaping | None, params: Any,
                    render: Callable[[], dict], use_shaping: Any = True) -> jax.Array:
    """beta_k(s') (constant) or beta_k(s') * p_phi(o') (foresight, paper Eq. 8), [B] float32.

    `render` makes the terminal observation; it and the predictor run only in steps where some
    env succeeded (episodes end in success rarely) and `use_shaping` (traced) is on; the product
    is exactly 0 where beta is 0, and with `use_shaping` off the reward is exactly beta.
    """
    beta = success.astype(jp.float32)
    if shaping is None:
        return beta
    # Grouped: `use_shaping` [G] against success [G, B] (and a vmapped `shaping`).
    use = jp.asarray(use_shaping)
    use = jp.broadcast_to(use.reshape(use.shape + (1,) * (success.ndim - use.ndim)), success.shape)
    p = jax.lax.cond(jp.any(success & use), lambda: shaping(params, render()).astype(jp.float32),
                     lambda: jp.zeros_like(beta))
    return jp.where(use, jp.where(success, beta * p, 0.0), beta)


def grouped_physics(task: WrenchTask, groups: int, num_envs: int,
                    phase_tasks: tuple[WrenchTask, ...] | None = None) -> Callable:
    """(state [G, B, ...], action [G, B, 7]) -> next state, `task`'s data layout in and out:
    one `step_batch` over all G x B envs, or (phase_tasks) one per distinct phase model over the
    groups it steps, each in that model's layout inside (`WrenchTask.adopt`)."""
    G, B = groups, num_envs
    flat = lambda t, n: jax.tree.map(lambda x: x.reshape((n * B,) + x.shape[2:]), t)  # noqa: E731
    grouped = lambda t, n: jax.tree.map(lambda x: x.reshape((n, B) + x.shape[1:]), t)  # noqa: E731
    if phase_tasks is None:
        return lambda es, a: grouped(task.batched.step_batch(flat(es, G), flat(a, G)), G)
    if len(phase_tasks) != G:
        raise ValueError(f"{len(phase_tasks)} phase tasks for {G} groups")
    classes: dict[WrenchTask, list[int]] = {}
    for g, t in enumerate(phase_tasks):
        classes.setdefault(t, []).append(g)

    def step(es: EnvState, action: jax.Array) -> EnvState:
        parts: list = [None] * G
        for t, gs in classes.items():
            n, idx = len(gs), np.asarray(gs)
            sub = flat(jax.tree.map(lambda x: x[idx], es), n)  # noqa: B023
            out = t.batched.step_batch(t.adopt(sub), flat(action[idx], n))
            out = grouped(task.adopt(out, like=sub), n)
            for i, g in enumerate(gs):
                parts[g] = jax.tree.map(lambda x: x[i], out)  # noqa: B023
        return jax.tree.map(lambda *x: jp.stack(x), *parts)

    return step


def make_env(task: WrenchTask, policy: base_lib.BasePolicy, num_envs: int, alpha: float,
             shaping: Shaping | None = None, groups: int = 1,
             phase_tasks: tuple[WrenchTask, ...] | None = None) -> Env:
    """The grouped env of `groups` phase runs of `num_envs` envs each (see the module doc)."""
    G, B = groups, num_envs
    physics = grouped_physics(task, G, B, phase_tasks)
    images = jax.vmap(task.images)
    flat = lambda t: jax.tree.map(lambda x: x.reshape((G * B,) + x.shape[2:]), t)  # noqa: E731
    grouped = lambda t: jax.tree.map(lambda x: x.reshape((G, B) + x.shape[1:]), t)  # noqa: E731
    starts = jax.vmap(lambda bank, phase, key: sample_starts(task, bank, phase, key, B))
    sample_chunk = jax.vmap(policy.sample_chunk)
    features = jax.vmap(frozen_wrist_features)
    shaping_g = jax.vmap(shaping) if shaping is not None else None

    def split2(keys):
        return tuple(jp.moveaxis(jax.vmap(jax.random.split)(keys), 1, 0))

    def observe(ctx: ResidualContext, es: EnvState, chunk, keys):
        es_flat = flat(es)
        imgs = grouped(images(es_flat))
        obs = {"third": imgs["third"], "wrist": imgs["wrist"],
               "proprio": grouped(jax.vmap(task.proprio)(es_flat))}
        action, chunk = base_lib.act(policy, ctx.base_params, obs, es.phase, chunk, keys, sample=sample_chunk)
        return ({"wrist_feat": features(ctx.trunk_params, imgs["wrist"]), "proprio": obs["proprio"],
                 "base_action": action}, action, chunk)

    def reset(keys, ctx: ResidualContext):
        k_s, k_b = split2(keys)
        es = starts(ctx.bank, ctx.phase, k_s)
        chunk = jax.tree.map(lambda x: jp.broadcast_to(x, (G,) + x.shape), base_lib.initial_state(policy, B))
        obs, action, chunk = observe(ctx, es, chunk, k_b)
        return ResidualEnvState(es, chunk, action, ctx), obs

    def step(s: ResidualEnvState, residual: jax.Array, keys: jax.Array):
        k_s, k_b = split2(keys)
        action = s.base_action + alpha * residual
        nxt = physics(s.task, action)
        beta = terminal_reward(nxt.success & ~s.task.done, shaping_g, s.ctx.shaping_params,
                               lambda: grouped(images(flat(nxt))), s.ctx.use_shaping)
        done = nxt.done

        def restart(nxt):
            fresh = starts(s.ctx.bank, s.ctx.phase, k_s)
            return jax.tree.map(lambda a, b: jp.where(done.reshape(done.shape + (1,) * (a.ndim - 2)), a, b),
                                fresh, nxt)

        # Drawing starts costs a reset and a forward per env: only pay it when an episode ended.
        es = jax.lax.cond(jp.any(done), restart, lambda x: x, nxt)
        # A restarted env gets a fresh chunk (the phase check alone would miss GRASP -> GRASP).
        chunk = s.chunk._replace(index=jp.where(done, policy.horizon, s.chunk.index))
        obs, base_action, chunk = observe(s.ctx, es, chunk, k_b)
        # Envs the simulator reset after a NaN or a runaway this step (counted, never trained on
        # as successes: a recovered env is done with beta = 0).
        counts = {"nan_resets": (nxt.nan_resets - s.task.nan_resets
                                 + jp.where(done, es.nan_resets, 0)).astype(jp.float32)}
        return ResidualEnvState(es, chunk, base_action, s.ctx), obs, beta, done, counts

    return Env(reset, step)
