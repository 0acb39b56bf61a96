"""evaluate: success rates of base and base + residual at every granularity (paper Table II).

One episode per env from oracle start states (the expert's phase start banks) or from reset,
run until every env is done (a while_loop, so one compiled program serves all granularities);
the per-phase policies are chained by the env's current phase. E episodes x S seeds.
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jp
import numpy as np

from frx import compact, parallel
from frx.aot import AheadOfTime, compile_ahead
from frx.policies import base as base_lib
from frx.policies.encoder import frozen_wrist_features
from frx.rl.networks import ActorCritic
from frx.rl.residual_env import sample_starts
from frx.sim import state_io
from frx.sim.wrench_task import GRASP, INSERT, ROTATE, WrenchTask

GRANULARITIES = {"grasp": (GRASP, GRASP), "insert": (INSERT, INSERT), "rotate": (ROTATE, ROTATE),
                 "grasp_insert": (GRASP, INSERT), "insert_rotate": (INSERT, ROTATE),
                 "full": (GRASP, ROTATE)}
# Paper Table III: predictor k scores the terminal states of phase k (GRASP, INSERT) by method.
SCORED_GRANULARITIES = ("grasp", "insert")
EVAL_SEED_OFFSET = 1_000_003  # evaluation keys never coincide with training seeds


class Method(NamedTuple):
    """Per-phase base params (3), per-phase residual params (3) and whether to add the residual.

    Base-only methods still carry residual params of the right structure (unused: the action
    is exactly the base's), so every method runs in the same compiled program."""

    base_params: tuple
    residual_params: tuple
    trunk_params: tuple
    use_residual: jax.Array  # bool
    # Std of Gaussian noise added to the residual's mean (its own key stream; 0: exactly the
    # mean). collect-terminals' `foresight.terminal_noise`: the base under a zero-mean residual
    # explores as a residual does before it has learned (NOTES.md, session 33).
    residual_noise: Any = np.float32(0.0)
    # Per phase, a scale on the residual policy's own std (its learned log_std): 1 samples that
    # phase's residual from its Gaussian policy as PPO trained it, 0 takes its mean (a zero
    # residual's log_std is 0, so it must stay 0 there). label-rollouts'
    # `foresight.stochastic_labels`: with a deterministic base and simulator, K_rep rollouts of
    # the mean from one state are one outcome repeated (NOTES.md, session 34).
    residual_sample: Any = np.zeros(3, np.float32)


class Outcome(NamedTuple):
    """What one batched rollout ends with."""

    final: Any  # EnvState: every env's terminal state (done, or cut at the step limit)
    reached: jax.Array  # [n] int32: the furthest phase each env entered
    boundary: dict  # state_io fields where the first phase ended in success (else the start)


class _Switched:
    """A chunk sampler that uses the current phase's base policy (BasePolicy protocol)."""

    def __init__(self, policy):
        self.policy, self.horizon, self.action_dim = policy, policy.horizon, policy.action_dim

    def sample_chunk(self, params_per_phase, obs, key):
        chunks = jp.stack([self.policy.sample_chunk(p, obs, key) for p in params_per_phase])
        return jp.take_along_axis(chunks, obs["phase"][None, :, None, None], 0)[0]


def _controller(task: WrenchTask, policy, net: ActorCritic, alpha: float, n: int, compact_share: float):
    """control(method, es, chunk, carries, prev_phase, key) -> (action, chunk, carries) for n
    envs: the chained bases (and residuals, where the method adds them), each env's phase's."""
    switched = _Switched(policy)
    view = {v: jax.vmap(lambda st, v=v: task.image(st, v)) for v in ("third", "wrist")}
    cap = compact.capacity_for(n, compact_share)
    side = (task.camera_config.height, task.camera_config.width, 3)

    def control(method: Method, es, chunk, carries, prev_phase, key):
        proprio = jax.vmap(task.proprio)(es)
        wrist = jax.lax.cond(method.use_residual, lambda: view["wrist"](es),
                             lambda: jp.zeros((n,) + side, jp.uint8))

        def obs_rows(idx):
            sub = compact.gather(es, idx)
            w = jax.lax.cond(method.use_residual, lambda: compact.gather(wrist, idx),
                             lambda: view["wrist"](sub))
            return {"third": view["third"](sub), "wrist": w, "proprio": compact.gather(proprio, idx),
                    "phase": compact.gather(es.phase, idx)}

        action, chunk = base_lib.act(switched, method.base_params, obs_rows, es.phase, chunk, key,
                                     capacity=cap, live=~es.done)

        def with_residual(carries):
            res, stds, new_carries = [], [], []
            for k in range(3):
                o = {"wrist_feat": frozen_wrist_features(method.trunk_params[k], wrist),
                     "proprio": proprio, "base_action": action}
                start = (es.phase == k) & (prev_phase != k)
                mean, log_std, _, c = net.apply(method.residual_params[k], carries[k],
                                                jax.tree.map(lambda x: x[None], o), start[None])
                res.append(mean[0])
                stds.append(jp.exp(log_std[0]))
                new_carries.append(c)
            pick = lambda xs: jp.take_along_axis(jp.stack(xs), es.phase[None, :, None], 0)[0]  # noqa: E731
            res, std = pick(res), pick(stds)
            res = res + method.residual_noise * jax.random.normal(jax.random.fold_in(key, 0x5EED), res.shape)
            scale = jp.asarray(method.residual_sample)[es.phase][:, None]
            res = res + scale * std * jax.random.normal(jax.random.fold_in(key, 0x5A3D), res.shape)
            return action + alpha * res, tuple(new_carries)

        out, carries = jax.lax.cond(method.use_residual, with_residual, lambda c: (action, c), carries)
        return out, chunk, carries

    return switched, control


@functools.cache  # one traced program per (task, policy, net, alpha, n, share) in a process: stages share it
def make_rollout(task: WrenchTask, policy, net: ActorCritic, alpha: float, n: int,
                 compact_share: float = 1.0):
    """`compact_share` < 1: the base re-plans, with the views only it reads, for that share of
    the envs at a time, gathered (frx.compact), in as many turns as it takes; finished envs never
    re-plan. Base-only methods render no view every step: the base reads both only when it
    re-plans, and the residual branch (wrist view, frozen features, the residual nets) runs
    only for methods that use it."""
    switched, control = _controller(task, policy, net, alpha, n, compact_share)
    max_steps = sum(task.config.horizons)

    @jax.jit
    def rollout(method: Method, start_state, key) -> Outcome:
        carries = tuple(net.initial_carry(n) for _ in range(3))
        chunk = base_lib.initial_state(switched, n)
        first = start_state.phase

        def cond(c):
            es, *_, t = c
            return jp.any(~es.done) & (t < max_steps)

        def body(c):
            es, chunk, carries, prev, reached, boundary, key, t = c
            key, k = jax.random.split(key)
            action, chunk, carries = control(method, es, chunk, carries, prev, k)
            nxt = task.batched.step_batch(es, action)
            # Where the first phase ended in success, the state is that phase's terminal state
            # (what a rollout of the first phase alone would have ended in).
            left = (es.phase == first) & (nxt.phase > es.phase)
            keep = lambda new, old: jp.where(left.reshape((n,) + (1,) * (new.ndim - 1)), new, old)  # noqa: E731
            boundary = jax.tree.map(keep, state_io.fields(nxt), boundary)
            return nxt, chunk, carries, es.phase, jp.maximum(reached, nxt.phase), boundary, key, t + 1

        init = (start_state, chunk, carries, jp.full((n,), -1, jp.int32), first,
                state_io.fields(start_state), key, 0)
        final, *_, reached, boundary, _, _ = jax.lax.while_loop(cond, body, init)
        return Outcome(final, reached, boundary)

    return AheadOfTime(rollout)  # frx.aot: what --compile-only builds, kept for this process


def _rows(mask: jax.Array):
    """(new, old) -> new where mask [n] holds, else old, along the leading env axis."""
    return lambda new, old: jp.where(mask.reshape(mask.shape + (1,) * (new.ndim - 1)), new, old)


@functools.cache  # one traced program per (task, policy, net, alpha, n, share) in a process
def make_stream(task: WrenchTask, policy, net: ActorCritic, alpha: float, n: int,
                compact_share: float = 1.0):
    """stream(method, starts, key) -> Outcome of every one of the N >= 1 episodes in `starts`
    (an EnvState [N]), rolled out in n env slots: a slot whose episode ends takes the next
    episode not yet started, so the batch stays full until the pool runs dry. `make_rollout`
    runs each batch until its last env is done (its horizon wherever one fails), which leaves
    most of the batch stepping finished envs: label-rollouts' ROTATE episodes that succeed end
    in a fraction of the 200 steps. Each episode's outcome (state, furthest phase, first-phase
    terminal state) is that of the same start in make_rollout, up to its noise draws (the
    step keys are the batch's) and float rounding. One program per (n, N)."""
    switched, control = _controller(task, policy, net, alpha, n, compact_share)
    max_steps = sum(task.config.horizons)

    @jax.jit
    def stream(method: Method, starts, key) -> Outcome:
        total = starts.phase.shape[0]
        take = lambda idx: jax.tree.map(lambda x: x[jp.minimum(idx, total - 1)], starts)  # noqa: E731
        slot_ep = jp.arange(n, dtype=jp.int32)  # the episode in each slot (total: none)
        es = take(slot_ep)
        es = es.replace(done=es.done | (slot_ep >= total))  # more slots than episodes: idle
        slot_ep = jp.where(slot_ep < total, slot_ep, total)
        out = Outcome(jax.tree.map(jp.zeros_like, starts), jp.zeros((total,), jp.int32),
                      jax.tree.map(jp.zeros_like, state_io.fields(starts)))
        chunk = base_lib.initial_state(switched, n)
        carries = tuple(net.initial_carry(n) for _ in range(3))
        init = (es, chunk, carries, jp.full((n,), -1, jp.int32), es.phase, state_io.fields(es), es.phase,
                slot_ep, jp.minimum(n, total), jp.zeros((n,), jp.int32), out, key, 0)
        limit = (-(-total // n) + 1) * max_steps  # every slot's episodes end within their horizons

        def cond(c):
            *_, slot_ep, _, _, _, _, t = c
            return jp.any(slot_ep < total) & (t < limit)

        def body(c):
            es, chunk, carries, prev, reached, boundary, first, slot_ep, nxt_ep, steps, out, key, t = c
            key, k = jax.random.split(key)
            action, chunk, carries = control(method, es, chunk, carries, prev, k)
            nxt = task.batched.step_batch(es, action)
            left = (es.phase == first) & (nxt.phase > es.phase)
            boundary = jax.tree.map(_rows(left), state_io.fields(nxt), boundary)
            reached, prev, steps = jp.maximum(reached, nxt.phase), es.phase, steps + 1
            ended = (nxt.done | (steps >= max_steps)) & (slot_ep < total)

            def record(out):  # the ended episodes' outcomes, at their own rows
                at = jp.where(ended, slot_ep, total)  # out of range: dropped
                put = lambda o, v: o.at[at].set(v, mode="drop")  # noqa: E731
                return Outcome(jax.tree.map(put, out.final, nxt), put(out.reached, reached),
                               jax.tree.map(put, out.boundary, boundary))

            out = jax.lax.cond(jp.any(ended), record, lambda o: o, out)
            # Ended slots take the next episodes, in slot order; none left: the slot idles (done).
            ep = nxt_ep + jp.cumsum(ended.astype(jp.int32)) - 1
            fill = ended & (ep < total)
            slot_ep = jp.where(ended, jp.where(fill, ep, total), slot_ep)
            nxt_ep = jp.minimum(nxt_ep + jp.sum(ended.astype(jp.int32)), total)

            def refill(c):
                es, chunk, prev, reached, boundary, first, steps = c
                new = take(ep)
                w = _rows(fill)
                es = jax.tree.map(w, new, es)
                # A fresh episode re-plans at once and starts its residual's memory afresh.
                chunk = chunk._replace(index=jp.where(fill, switched.horizon, chunk.index))
                return (es, chunk, jp.where(fill, -1, prev), jp.where(fill, new.phase, reached),
                        jax.tree.map(w, state_io.fields(new), boundary), jp.where(fill, new.phase, first),
                        jp.where(fill, 0, steps))

            es, chunk, prev, reached, boundary, first, steps = jax.lax.cond(
                jp.any(fill), refill, lambda c: c, (nxt, chunk, prev, reached, boundary, first, steps))
            return es, chunk, carries, prev, reached, boundary, first, slot_ep, nxt_ep, steps, out, key, t + 1

        return jax.lax.while_loop(cond, body, init)[10]

    return AheadOfTime(stream)


def padded_bank(bank: dict) -> tuple[dict, jax.Array]:
    """A start bank as `sampler` takes it, made once per bank: on the device, padded with zero
    rows to a power of two (at least 64), and its real row count, the only rows drawn."""
    rows = int(np.shape(bank["variant"])[0])
    size = max(64, 1 << (rows - 1).bit_length())
    pad = lambda v: np.concatenate([v, np.zeros((size - rows,) + v.shape[1:], v.dtype)])  # noqa: E731
    return {k: jp.asarray(pad(np.asarray(v))) for k, v in bank.items()}, jp.asarray(rows, jp.int32)


@functools.cache
def sampler(task: WrenchTask, n: int):
    """jit(padded_bank(bank), phase, key) -> n fresh episodes of `phase` drawn from the bank
    (phase is traced). The same draws as from the bank itself, and one compiled program for the
    banks of every stage (start, held-out, terminal and top-up banks all differ in size)."""
    draw = jax.jit(lambda bank, rows, phase, key: sample_starts(task, bank, phase, key, n, rows))
    return lambda padded, phase, key: draw(*padded, phase, key)


@functools.cache
def renderer(task: WrenchTask):
    """jit(states) -> {view: [B, H, W, 3]} for a batch of env states."""
    return jax.jit(jax.vmap(task.images))


@functools.cache  # one jitted function per predictor net: a prebuilt call (precompile) is found again
def scorer(net_p):
    """jit(predictor params, images) -> p_phi of each image pair (Table III's scores)."""
    from frx.stages import fit_predictor

    return jax.jit(fit_predictor.shaping(net_p))


def _starts(task: WrenchTask, banks: dict, first: int, last: int, episodes: int, seeds: int,
            key_offset: int = EVAL_SEED_OFFSET):
    """E x S start states, seed-major: seed s's episodes come from its own evaluation key.
    GRASP starts from reset (evaluation-only keys) unless `banks` has a GRASP bank."""
    parts = []
    from_reset = first == GRASP and GRASP not in banks  # from reset, with evaluation-only keys
    bank = None if from_reset else padded_bank(banks[first])  # else the expert's boundary states
    for s in range(seeds):
        k_start = jax.random.PRNGKey(key_offset + s)
        if from_reset:
            parts.append(task.batched.reset(jax.random.split(k_start, episodes)))
        else:
            parts.append(sampler(task, episodes)(bank, jp.asarray(first), k_start))
    st = jax.tree.map(lambda *x: jp.concatenate(x), *parts)
    return st.replace(final_phase=jp.full((episodes * seeds,), last, jp.int32))


def phases_of(granularity: str) -> range:
    """The phases (1-based) a granularity's rollout runs through."""
    first, last = GRANULARITIES[granularity]
    return range(first + 1, last + 2)


def rollout_plan(granularities: list[str]) -> dict[int, int]:
    """first phase -> the last phase one rollout from its oracle starts must run to.

    A rollout from phase a's starts through phase b measures every granularity (a, c) with
    c <= b on the same episodes: an env completed a..c iff it entered phase c + 1 (or succeeded,
    c = b). The start states and the rollout key depend on `a` alone and no env's trajectory
    depends on the others', so the rates are those separate rollouts would give; `full` then
    also gives `grasp` and `grasp_insert`, and `insert_rotate` gives `insert`: 3 rollouts per
    method instead of 6."""
    plan: dict[int, int] = {}
    for g in granularities:
        first, last = GRANULARITIES[g]
        plan[first] = max(plan.get(first, first), last)
    return plan


def _pooled(starts: list, pool: int):
    """The plan rows' episodes (one EnvState [E x S] per row) in order, then finished stand-ins
    (done from the start: each takes a slot for one step) up to `pool` episodes, so every
    stream runs one program whatever the rows."""
    n = sum(int(st.phase.shape[0]) for st in starts)
    pad = pool - n
    if pad < 0:
        raise ValueError(f"{n} episodes do not fit a stream of {pool}")
    filler = jax.tree.map(lambda x: jp.repeat(x[:1], pad, axis=0), starts[0])
    filler = filler.replace(done=jp.ones(pad, bool))
    return jax.tree.map(lambda *x: jp.concatenate(x), *starts, filler)


def _streamed_outcomes(stream, method: Method, starts: list, pool: int, key) -> list:
    """Every plan row's episodes (starts: one EnvState [E x S] per row) through one stream of
    `pool` episodes (`_pooled`); one Outcome per row back."""
    n = [int(st.phase.shape[0]) for st in starts]
    res = stream(method, _pooled(starts, pool), key)
    cut = np.cumsum([0, *n])
    return [jax.tree.map(lambda x, a=a, b=b: x[a:b], res) for a, b in zip(cut[:-1], cut[1:], strict=True)]


def evaluate(task: WrenchTask, rollout, method: Method, banks: dict, granularities: list[str],
             episodes: int, seeds: int, done: dict | None = None, on_result=None,
             key_offset: int = EVAL_SEED_OFFSET, stream=None, pool: int = 0) -> dict:
    """Success [mean, std, per-seed] per granularity (starts and rollout keys from
    `key_offset`: the evaluation seeds by default; recipe selection passes training ones).

    All S seeds run as one batch of E x S envs (`rollout` is built for that size): one device
    program per rollout instead of S, and wider batches use the GPU far better. `done` holds
    granularities measured earlier ({name: rates}, skipped); `on_result(name, rates, terminal)`
    gets each new one, with (single-phase granularities) its terminal states as state_io arrays
    whose "success" marks the successes, so an interrupted evaluation loses at most one rollout
    and the caller can keep the terminal states for scoring (`terminal_score`).

    `stream` (evaluate.make_stream at E x S slots; eval.stream): the rollouts' episodes all in
    one stream of `pool` episodes instead, GRASP-first ones (the longest) first, so a slot whose
    episode ended takes the next rather than stepping a finished env until its batch's last
    one is done; the rates are those of separate rollouts (each episode runs as it would)."""
    done = done or {}
    out = {g: done[g] for g in granularities if g in done}
    plan = sorted(rollout_plan([g for g in granularities if g not in done]).items())
    if stream is not None and plan:
        starts = [_starts(task, banks, first, last, episodes, seeds, key_offset) for first, last in plan]
        outcomes = _streamed_outcomes(stream, method, starts, pool, jax.random.PRNGKey(key_offset - 4))
    for j, (first, last) in enumerate(plan):
        if stream is not None:
            res = outcomes[j]
        else:
            st = parallel.shard_envs(_starts(task, banks, first, last, episodes, seeds, key_offset),
                                     episodes * seeds)
            res = rollout(method, st, jax.random.PRNGKey(key_offset - 1 - first))
        success, reached = np.asarray(res.final.success), np.asarray(res.reached)
        for name in granularities:
            a, b = GRANULARITIES[name]
            if name in out or a != first:
                continue
            ok = success if b == last else reached > b
            rates = [float(r) for r in ok.reshape(seeds, episodes).mean(axis=1)]
            out[name] = [float(np.mean(rates)), float(np.std(rates)), rates]
            if on_result:
                on_result(name, out[name], terminal_arrays(res, first, ok) if a == b else None)
    return {g: out[g] for g in granularities}


def terminal_arrays(res: Outcome, first: int, ok: np.ndarray) -> dict[str, np.ndarray]:
    """Every env's terminal state of phase `first` (all envs, so every file has one shape):
    where it went on to the next phase, the state it left in; else where it ended. "success"
    is `ok`, the episodes whose phase `first` succeeded."""
    left = np.asarray(res.reached) > first
    final = state_io.to_arrays(res.final)
    out = {k: np.where(left.reshape((-1,) + (1,) * (v.ndim - 1)), np.asarray(res.boundary[k]), v)
           for k, v in final.items()}
    out["success"] = np.asarray(ok, bool)
    return out


def terminal_score(task: WrenchTask, scorer, arrays: dict[str, np.ndarray]) -> float | None:
    """Mean predictor score over the successful terminal states (paper Table III), or None
    where no episode succeeded. The success rates never depend on a predictor, so they are
    measured once and the saved terminal states are scored again whenever predictors change."""
    ok = np.asarray(arrays["success"], bool)
    if not ok.any():
        return None
    return float(np.asarray(scorer(state_io.restore(task, arrays)))[ok].mean())


def write(results: dict[str, dict], out_dir: Path, episodes: int, seeds: int,
          scores: dict[str, dict] | None = None, wall_time_total_s: float | None = None) -> str:
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {"episodes_per_seed": episodes, "seeds": seeds, "success": results, "terminal_score": scores or {}}
    if wall_time_total_s is not None:
        doc["wall_time_total_s"] = wall_time_total_s
    (out_dir / "metrics.json").write_text(json.dumps(doc, indent=2))
    cols = list(GRANULARITIES)
    lines = ["| method | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for m, r in results.items():
        cells = [f"{100 * r[c][0]:.1f} ± {100 * r[c][1]:.1f}" if c in r else "-" for c in cols]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    table = "\n".join(lines) + f"\n\n{episodes} episodes x {seeds} seeds; success in %.\n"
    if scores:
        fmt = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
        table += ("\nMean foresight-predictor score of successful terminal states (paper Table III):\n\n"
                  "| method | GRASP terminals | INSERT terminals |\n|---|---|---|\n"
                  + "".join(f"| {m} | {fmt(v.get('grasp'))} | {fmt(v.get('insert'))} |\n"
                            for m, v in scores.items()))
    (out_dir / "table.md").write_text(table)
    return table


ELAPSED = "_elapsed_s"  # partial.json's record of the time earlier invocations spent


def residual_net(lstm=(256, 256), mlp=(512, 256, 128), init_log_std: float = -0.5) -> ActorCritic:
    from frx.policies.encoder import ResidualTorso

    return ActorCritic(7, torso=ResidualTorso, lstm_sizes=tuple(lstm), mlp_sizes=tuple(mlp),
                       init_log_std=float(init_log_std))


@functools.cache  # a structure, traced once per process: every residual restore needs it
def residual_params_like(task: WrenchTask, net: ActorCritic):
    """A parameter tree of the residual's structure, to restore checkpoints onto."""
    h, w = task.camera_config.height // 8, task.camera_config.width // 8
    obs = {"wrist_feat": jp.zeros((1, 1, h, w, 64)), "proprio": jp.zeros((1, 1, 8)),
           "base_action": jp.zeros((1, 1, 7))}
    return jax.eval_shape(net.init, jax.random.PRNGKey(0), net.initial_carry(1), obs, jp.ones((1, 1), bool))


def banks_from(run_dir: Path) -> dict[int, Any]:
    """Oracle INSERT/ROTATE starts for evaluation: the held-out expert episodes' boundary states
    (`eval_*.npz`, from reset keys no training stage used) where collect-demos made them, else
    the training banks (`start_*.npz`; older run directories)."""
    from frx.sim import state_io

    d = run_dir / "demos"
    return {ph: state_io.load(d / f"{prefix}_{name}.npz")
            for ph, name in ((INSERT, "insert"), (ROTATE, "rotate"))
            for prefix in [eval_bank_prefix(run_dir)]}


def eval_bank_prefix(run_dir: Path) -> str:
    from frx.pipeline import PHASES, bank_prefix

    return bank_prefix(run_dir, "eval", PHASES[1:])


def programs(cfg, task: WrenchTask, policy, net: ActorCritic) -> tuple:
    """(rollout, stream or None, pool): the programs an evaluation runs for `cfg` (the batch
    rollout of E x S envs; with eval.stream every method's rollouts as one stream through E x S
    slots, in one program whatever rows a method needs: a pool of all three first phases'
    episodes). The stage and its --compile-only build them here alike."""
    n = int(cfg.eval.episodes) * int(cfg.eval.seeds)
    alpha, share = float(cfg.residual.alpha), float(cfg.compact_share)
    stream = make_stream(task, policy, net, alpha, n, share) if bool(cfg.eval.stream) else None
    pool = len(rollout_plan(list(GRANULARITIES))) * n
    return make_rollout(task, policy, net, alpha, n, share), stream, pool


def precompile(jobs: list) -> None:
    """`frx evaluate --compile-only` (frx.pipeline): the programs `stage(job)` runs, built on
    stand-ins of their inputs: the rollout (every method's stream of E x S slots with
    eval.stream, else the batch rollout of E x S envs) compiled ahead of time for a zero method
    (bases and residuals are inputs of the program, not part of it) and start states made as
    the stage makes them from reset-structured banks; the start samplers, and Table III's
    restore, render and predictor score, run once at E x S. Reads nothing of the run dir, so
    `frx reproduce --overlap` runs it in the host lane: the first evaluation waits for the
    earlier phases' training, the longest step beside the main lane, and its rollout program
    (~55 s of compile per evaluation program on the H200, session 37) is then off that lane."""
    from frx import build
    from frx.stages.fit_predictor import params_like
    from frx.stages.methods import chained, zero_residual
    from frx.stages.train_base import make_policy, variables_like
    from frx.stages.train_residual import stand_in_bank, zeros_like_tree

    job = jobs[0]
    cfg, task = job.cfg, job.task
    flow = build.flow_config(cfg)
    policy, net = make_policy(flow), build.residual_net(cfg)
    episodes, seeds = int(cfg.eval.episodes), int(cfg.eval.seeds)
    base = zeros_like_tree(variables_like(task, flow))
    method = chained([base] * 4, (zero_residual(task, net),) * 3, task, net)
    # The held-out banks' size where collect-demos makes them (their padded rows shape the
    # sampler's program), else the training banks'.
    rows = int(cfg.demos.heldout) or int(cfg.demos.episodes)
    banks = {ph: stand_in_bank(task, max(8, rows)) for ph in (INSERT, ROTATE)}
    plan = sorted(rollout_plan(list(GRANULARITIES)).items())
    starts = [_starts(task, banks, first, last, episodes, seeds) for first, last in plan]
    key = jax.random.PRNGKey(0)
    rollout, stream, pool = programs(cfg, task, policy, net)
    if stream is not None:
        compile_ahead(stream, method, _pooled(starts, pool), key)
    else:
        compile_ahead(rollout, method, parallel.shard_envs(starts[0], episodes * seeds), key)
    net_p = build.predictor(cfg)
    pp = zeros_like_tree(params_like(net_p, int(cfg.camera.height), int(cfg.camera.width)))
    arrays = state_io.to_arrays(starts[0])  # as a terminal file is loaded back: numpy arrays
    jax.block_until_ready(scorer(net_p)(pp, renderer(task)(state_io.restore(task, arrays))))


def stage(job) -> dict:
    """`frx evaluate` (frx.pipeline): every method whose policies exist, at the granularities
    asked for, plus Table III's terminal scores by whatever predictors exist."""
    from tqdm import tqdm

    from frx import build, manifest
    from frx.config import select
    from frx.pipeline import BASES
    from frx.stages import fit_predictor
    from frx.stages import methods as m

    t_start = time.time()
    cfg, run_dir, task = job.cfg, job.run_dir, job.task
    policy, bases = m.load_bases(task, build.flow_config(cfg), run_dir)
    banks = banks_from(run_dir)
    episodes, seeds = int(cfg.eval.episodes), int(cfg.eval.seeds)
    net = build.residual_net(cfg)
    rollout, stream, pool = programs(cfg, task, policy, net)
    g = cfg.eval.granularities
    g = list(GRANULARITIES) if g == "all" else ([g] if isinstance(g, str) else list(g))
    all_g = [x for x in GRANULARITIES if x in g]
    params = lambda reward, k: m.residual_dir(run_dir, reward, k) / "params"  # noqa: E731
    # The residuals and predictors it uses are those its job read as it started (finished
    # artifacts only): a stage running beside it (`frx reproduce --overlap`) may finish one
    # meanwhile, which the manifest would then not list.
    have = {Path(p).resolve() for p in job.inputs}
    made = lambda path: Path(path).resolve() in have  # noqa: E731

    def covering(phases: set[int]) -> list[str]:  # the granularities whose phases all have a policy
        return [g for g in all_g if set(phases_of(g)) <= phases]

    base_in = [job.path(p) for p in BASES]
    # name -> (Method, granularities, {phase: the residual params it runs there}). A granularity's
    # rates depend on the bases and on the residuals of the phases it spans alone (each phase's
    # residual acts only in its phase), so that is what each rate is keyed by (below).
    methods = {"base_e2e": (m.end_to_end(bases, task, net), [g for g in all_g if g == "full"], {}),
               "base_chained": (m.chained(bases, None, task, net), all_g, {})}
    const = {k for k in (1, 2, 3) if made(params("constant", k))}
    if const:
        zero = m.zero_residual(task, net)
        res = tuple(m.load_residual(task, net, run_dir, "constant", k) if k in const else zero
                    for k in (1, 2, 3))
        methods["residual"] = (m.chained(bases, res, task, net), covering(const),
                               {k: params("constant", k) for k in sorted(const)})
        # ROTATE has no next phase: the foresight method's phase 3 is the constant-reward residual.
        fore = {k for k in (1, 2) if made(params("foresight", k))}
        if fore:
            fs = tuple(m.load_residual(task, net, run_dir, "foresight", k) if k in fore else zero
                       for k in (1, 2)) + (res[2],)
            have_f = fore | ({3} & const)
            methods["foresight"] = (m.chained(bases, fs, task, net), covering(have_f),
                                    {**{k: params("foresight", k) for k in sorted(fore)},
                                     **({3: params("constant", 3)} if 3 in const else {})})
    if const != {1, 2, 3}:
        print(f"evaluate: no constant-reward residual for phase(s) {sorted({1, 2, 3} - const)} "
              "yet (train-residual --phase k); the residual methods skip the granularities "
              "that need them")
    # Table III: the boundary predictors score each method's terminal states where they exist.
    net_p, scorers = build.predictor(cfg), {}
    images, score = renderer(task), scorer(net_p)
    for k, gran in zip((1, 2), SCORED_GRANULARITIES, strict=True):
        if made(run_dir / "predictor" / f"phase_{k}" / "params"):
            like = fit_predictor.params_like(net_p, int(cfg.camera.height), int(cfg.camera.width))
            pp = fit_predictor.load(run_dir, k, like)
            scorers[gran] = lambda final, pp=pp: score(pp, images(final))
    # Each (method, granularity) success rate is kept as soon as it is measured, keyed by the
    # config and the artifacts that granularity's rollout depends on (the bases, the residuals of
    # the phases it spans), so a re-run after a pre-emption (or after more residuals were
    # trained) measures only what is new. The rates never depend on a
    # predictor: the GRASP and INSERT terminal states are kept beside them and scored again by
    # whatever predictors exist, so `make reproduce`'s second evaluate rolls out only the new
    # (foresight) rows.
    conf = select(cfg, ["task", "camera", "eval.episodes", "eval.seeds", "residual.alpha", "gripper",
                        "sampling"])
    conf["oracle_banks"] = eval_bank_prefix(run_dir)  # held-out (eval_*) or training (start_*)
    used = {q for _, _, ins in methods.values() for q in ins.values()}
    prints = {p: manifest.fingerprint(p) for p in {*base_in, *used}}

    def rate_key(phase_params: dict, g: str) -> str:  # the config and what granularity g runs
        ins = base_in + [phase_params[k] for k in phases_of(g) if k in phase_params]
        return manifest.config_hash({"config": conf, "inputs": [prints[p] for p in ins], "v": 3})
    partial, term_dir = job.out / "partial.json", job.out / "terminals"
    try:  # --force measures everything again
        kept = json.loads(partial.read_text()) if partial.exists() and not job.force else {}
    except json.JSONDecodeError:
        kept = {}
    # Time spent by earlier invocations whose results are kept (a call cut at its limit), so the
    # stage's time across calls is on record (`wall_time_total_s`; the report adds it up).
    prior = kept.pop(ELAPSED, 0.0)
    prior = float(prior) if isinstance(prior, (int, float)) else 0.0
    results, scores = {}, {}
    bar = tqdm(total=sum(len(g) for _, g, _ in methods.values()), desc="evaluate", unit="granularity")
    for name, (method, grans, phase_params) in methods.items():
        scored = name != "base_e2e"
        keys = {g: rate_key(phase_params, g) for g in grans}
        entry = kept.get(name) if isinstance(kept.get(name), dict) and "keys" in kept[name] \
            else {"keys": {}, "results": {}}
        # A rate is kept while its own key holds (adding the phase-1 foresight residual leaves
        # the INSERT- and ROTATE-first rows measured with the phase-2 one as they were); rates of
        # granularities not asked for now stay, to be checked when they are.
        old_keys = entry["keys"]
        entry["results"] = {g: r for g, r in entry["results"].items()
                            if g in old_keys and (g not in keys or old_keys[g] == keys[g])}
        entry["keys"] = {g: old_keys[g] for g in entry["results"]}
        kept[name] = entry
        term = lambda g, name=name, keys=keys: term_dir / f"{name}_{g}_{keys[g][:12]}.npz"  # noqa: E731

        def on_result(g, res, terminal, name=name, entry=entry, scored=scored, term=term, keys=keys):
            if scored and g in SCORED_GRANULARITIES:  # before the rate: a kept rate has its states
                state_io.save_arrays(term(g), terminal)
            entry["results"][g], entry["keys"][g] = res, keys[g]
            partial.parent.mkdir(parents=True, exist_ok=True)
            manifest.write_text_atomic(partial, json.dumps({**kept, ELAPSED: prior + time.time() - t_start}))
            bar.set_postfix_str(f"{name}/{g} {100 * res[0]:.1f}%")
            bar.update(1)
        done = {g: r for g, r in entry["results"].items() if g in grans
                and not (scored and g in SCORED_GRANULARITIES and not term(g).exists())}
        bar.update(len(done))
        results[name] = evaluate(task, rollout, method, banks, grans, episodes, seeds,
                                 done=done, on_result=on_result, stream=stream, pool=pool)
        if scored and scorers:
            scores[name] = {g: terminal_score(task, scorers[g], state_io.load(term(g)))
                            for g in scorers if g in grans}
    bar.close()
    print(write(results, job.out, episodes, seeds, scores, prior + time.time() - t_start))
    return {}
