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

Per-env work that a step needs for a few envs only (the base re-planning, about 1 env in H per
step, with the third-person view only the base reads; restarts; the predictor's terminal
images) runs for those envs alone, gathered into fixed slots (`compact_share`, frx.compact).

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

from frx import compact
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


def fixed_size_bank(bank: dict[str, np.ndarray], size: int, seed: int) -> dict[str, np.ndarray]:
    """Resample a bank to `size` entries, so banks of every phase have the same shapes."""
    n = bank["variant"].shape[0]
    idx = np.random.default_rng(seed).choice(n, size, replace=n < size)
    return {k: v[idx] for k, v in bank.items()}


def sample_starts(task: WrenchTask, bank: dict, phase: jax.Array, key: jax.Array, n: int,
                  n_rows: jax.Array | None = None) -> EnvState:
    """n episode starts drawn from a bank, as fresh episodes of `phase` only (jit-able). `n_rows`
    (traced): draw from the bank's first `n_rows` rows only (a bank padded to a fixed size)."""
    return start_rows(task, bank, phase, jax.random.split(key, n), n_rows)


def start_rows(task: WrenchTask, bank: dict, phase: jax.Array, keys: jax.Array,
               n_rows: jax.Array | None = None) -> EnvState:
    """sample_starts with one key per start (keys [n, 2]): start i follows from keys[i] alone,
    so restarting a gathered few envs draws what restarting all would have drawn for them."""
    def one(key):
        k_idx, k_tmpl = jax.random.split(key)
        i = jax.random.randint(k_idx, (), 0, bank["variant"].shape[0] if n_rows is None else n_rows)
        return task.fresh(k_tmpl), jax.tree.map(lambda x: x[i], bank), k_tmpl
    template, rows, tmpl_keys = jax.vmap(one)(keys)
    n = keys.shape[0]
    # A damaged bank row (NaN state) never reaches a policy: that env starts as the fresh reset
    # it was templated on, already done (a failed episode) and counted as a numerical reset.
    s = jax.vmap(state_io.assign)(rows, template)
    bad = ~finite_state(s)
    s = jax.tree.map(lambda a, b: jp.where(bad.reshape(bad.shape + (1,) * (a.ndim - 1)), a, b), template, s)
    s = jax.vmap(task.derived)(s)  # one derive for both: the row's or the fresh reset's poses
    return s.replace(key=tmpl_keys, done=bad, success=jp.zeros(n, bool),
                     phase_step=jp.zeros(n, jp.int32), nan_resets=bad.astype(jp.int32),
                     diverged=jp.zeros(n, bool), final_phase=jp.full((n,), phase, jp.int32))


Shaping = Callable[[Any, dict], jax.Array]  # (params, {view: [B, H, W, 3]}) -> p in [0, 1], [B]


def terminal_reward(success: jax.Array, shaping: Shaping | None, params: Any,
                    render: Callable[[jax.Array | None], dict], use_shaping: Any = True,
                    capacity: int | None = None) -> jax.Array:
    """beta_k(s') (constant) or beta_k(s') * p_phi(o') (foresight, paper Eq. 8), [..., B] float32.

    `render(idx)` makes the terminal observations of rows idx (frx.compact: [..., n] indices, or
    None for every row); it and the predictor run only for the rows that succeeded, in
    `capacity` slots where they fit (default: the whole batch), and only where `use_shaping`
    (traced) is on. The product is exactly 0 where beta is 0, and with `use_shaping` off the
    reward is exactly beta.
    """
    beta = success.astype(jp.float32)
    if shaping is None:
        return beta
    # Grouped: `use_shaping` [G] against success [G, B] (and a vmapped `shaping`).
    use = jp.asarray(use_shaping)
    use = jp.broadcast_to(use.reshape(use.shape + (1,) * (success.ndim - use.ndim)), success.shape)
    scored = success & use
    cap = success.shape[-1] if capacity is None else capacity
    p = compact.update_rows(scored, cap, jp.zeros_like(beta),
                            lambda idx: shaping(params, render(idx)).astype(jp.float32))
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
             phase_tasks: tuple[WrenchTask, ...] | None = None, compact_share: float = 1.0) -> Env:
    """The grouped env of `groups` phase runs of `num_envs` envs each (see the module doc).

    `compact_share` < 1: the per-env work only some envs need in a step (the base re-planning,
    with the third-person view it alone reads; restarts from the bank; terminal images for the
    predictor) runs for that share of each group's envs at a time, gathered (frx.compact), in as
    many turns as it takes (one in the usual step). Each env draws its chunk and its restart from its
    own key, so its rows are the same whichever way they were computed (up to float rounding)."""
    G, B = groups, num_envs
    cap = compact.capacity_for(B, compact_share)
    physics = grouped_physics(task, G, B, phase_tasks)
    # [G, n, ...] <-> [G * n, ...] (explicit sizes: some MJX leaves have zero-length axes)
    flat = lambda t, n=B: jax.tree.map(lambda x: x.reshape((G * n,) + x.shape[2:]), t)  # noqa: E731
    grouped = lambda t, n=B: jax.tree.map(lambda x: x.reshape((G, n) + x.shape[1:]), t)  # noqa: E731

    def view(es: EnvState, name: str) -> jax.Array:  # [G, n] states -> [G, n, H, W, 3]
        n = es.phase.shape[1]
        return grouped(jax.vmap(lambda st: task.image(st, name))(flat(es, n)), n)

    def starts(bank, phase, keys):  # keys [G, n, 2]: one per start
        return jax.vmap(lambda b, p, k: start_rows(task, b, p, k))(bank, phase, keys)
    sample_chunk = jax.vmap(base_lib.per_row(policy.sample_chunk))
    features = jax.vmap(frozen_wrist_features)
    shaping_g = jax.vmap(shaping) if shaping is not None else None

    def split2(keys):
        return tuple(jp.moveaxis(jax.vmap(jax.random.split)(keys), 1, 0))

    def observe(ctx: ResidualContext, es: EnvState, chunk, keys):
        wrist = view(es, "wrist")
        proprio = grouped(jax.vmap(task.proprio)(flat(es)))

        def base_obs_rows(idx):  # the third-person view is the base's alone: re-planning rows only
            return {"third": view(compact.gather(es, idx), "third"), "wrist": compact.gather(wrist, idx),
                    "proprio": compact.gather(proprio, idx)}

        action, chunk = base_lib.act(policy, ctx.base_params, base_obs_rows, es.phase, chunk, keys,
                                     sample=sample_chunk, capacity=cap)
        return ({"wrist_feat": features(ctx.trunk_params, wrist), "proprio": proprio,
                 "base_action": action}, action, chunk)

    def reset(keys, ctx: ResidualContext):
        k_s, k_b = split2(keys)
        es = starts(ctx.bank, ctx.phase, base_lib.row_keys(k_s, (G, B)))
        chunk = jax.tree.map(lambda x: jp.broadcast_to(x, (G,) + x.shape), base_lib.initial_state(policy, B))
        obs, action, chunk = observe(ctx, es, chunk, k_b)
        return ResidualEnvState(es, chunk, action, ctx), obs

    def step(s: ResidualEnvState, residual: jax.Array, keys: jax.Array):
        k_s, k_b = split2(keys)
        action = s.base_action + alpha * residual
        nxt = physics(s.task, action)
        with jax.named_scope("reward"):  # frx.profiling's names for this work and the next
            terminal_views = lambda idx: {v: view(compact.gather(nxt, idx), v)  # noqa: E731
                                          for v in ("third", "wrist")}
            beta = terminal_reward(nxt.success & ~s.task.done, shaping_g, s.ctx.shaping_params,
                                   terminal_views, s.ctx.use_shaping, capacity=cap)
        done = nxt.done
        # Drawing starts costs a reset and a forward per env: only for the envs that ended.
        start_keys = base_lib.row_keys(k_s, (G, B))
        with jax.named_scope("restart"):
            es = compact.update_rows(done, cap, nxt, lambda idx: starts(
                s.ctx.bank, s.ctx.phase, compact.gather(start_keys, idx)))
        # A restarted env gets a fresh chunk (the phase check alone would miss GRASP -> GRASP).
        chunk = s.chunk._replace(index=jp.where(done, policy.horizon, s.chunk.index))
        obs, base_action, chunk = observe(s.ctx, es, chunk, k_b)
        # Envs the simulator reset after a NaN or a runaway this step (counted, never trained on
        # as successes: a recovered env is done with beta = 0).
        # And the episodes that succeeded: under foresight the return is beta x p_phi, so the
        # success rate is not the mean return there.
        counts = {"nan_resets": (nxt.nan_resets - s.task.nan_resets
                                 + jp.where(done, es.nan_resets, 0)).astype(jp.float32),
                  "successes": (nxt.success & ~s.task.done).astype(jp.float32)}
        return ResidualEnvState(es, chunk, base_action, s.ctx), obs, beta, done, counts

    return Env(reset, step)
