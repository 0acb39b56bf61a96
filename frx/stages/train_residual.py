"""train-residual: PPO on a residual over the frozen base policy of one phase (or of several
phases at once, as independent runs in one program).

Critic-only warm-up (actor frozen, base actions only), then joint training. Reward is
beta_k(s') (constant) or beta_k(s') * p_phi(o') (foresight: `use_shaping`). Both rewards run the
same program (the predictor sits behind a traced flag), so they compile once.

Every `checkpoint_every` iterations the whole training state (params, optimiser, env batch,
LSTM carries, RNG; not the frozen context, rebuilt from the inputs) is written atomically to
`ckpt/`; re-running the same command resumes from it. A SIGTERM (a time limit) stops the run
after the iteration it arrived in, with that iteration's checkpoint saved (frx.stopping).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jp
import numpy as np
from tensorboardX import SummaryWriter
from tqdm import tqdm

from frx import checkpoints, parallel, stopping
from frx.errors import Stopped, TrainingDiverged
from frx.policies.encoder import wrist_trunk_params
from frx.program_time import ProgramTime, describe
from frx.rl import ppo
from frx.rl.residual_env import ResidualContext, fixed_size_bank, make_env, stack_contexts
from frx.sim.wrench_task import WrenchTask
from frx.stages.evaluate import residual_net
from frx.stages.train_base import load_policy


class PhaseRun(NamedTuple):
    """One phase's residual run: its frozen base, start bank, output folder and reward."""

    phase: int  # 0-based
    base_dir: Path
    bank: dict  # the phase's start states (state_io arrays), resampled to `bank_size`
    out_dir: Path
    shaping_params: Any = None  # the next boundary's predictor (foresight) or zeros of its shape
    use_shaping: bool = False


def run(task: WrenchTask, runs: list[PhaseRun], flow, ppo_cfg: ppo.PPOConfig, warmup_iters: int,
        iters: int, alpha: float, seed: int, net_sizes: dict, bank_size: int, shaping=None,
        checkpoint_every: int = 10, contacts: str = "full", program_groups: int = 0,
        compact_share: float = 1.0) -> list[dict]:
    """Train the residuals of `runs` together: one PPO program over len(runs) groups whose
    envs the simulator steps as one batch (ppo.make_update's `groups`). Each run computes what
    it would alone (same keys, own optimiser and losses) and keeps its own curve, checkpoints,
    params and metrics in its `out_dir`, so a run resumes alone or in any group. Runs whose
    checkpoints stand at different iterations still train together, each from its own (one
    program whatever the checkpoints: the one `precompile` built).
    `contacts`: "phase" steps each run's physics on its phase model (only the contact pairs
    that phase can touch; `WrenchTask.for_phase`), "full" on the full model.
    `program_groups` > 0: the program always has that many groups (more runs train in turns of
    that many; fewer are padded with copies of the first run, whose results are dropped).
    `compact_share`: the env's per-env work for that share of envs at a time (make_env)."""
    if program_groups and len(runs) > program_groups:
        return [m for i in range(0, len(runs), program_groups)
                for m in run(task, runs[i:i + program_groups], flow, ppo_cfg, warmup_iters, iters, alpha,
                             seed, net_sizes, bank_size, shaping, checkpoint_every, contacts, program_groups,
                             compact_share)]
    # Where the first iteration's extra seconds go (trace, lower, cache load, or else running).
    first_it, first_s = ProgramTime().__enter__(), None
    for r in runs:
        r.out_dir.mkdir(parents=True, exist_ok=True)
    fps = [_fingerprint(ppo_cfg, warmup_iters, alpha, seed, net_sizes, bank_size, r.phase,
                        bool(r.use_shaping and shaping is not None), contacts) for r in runs]
    resumed = [_resume(r.out_dir / "ckpt", fp) for r, fp in zip(runs, fps, strict=True)]
    G = len(runs)  # the runs' groups come first; the program's others (P - G) are padding
    padded = _padded(runs, program_groups)
    P = len(padded)
    names = ", ".join(str(r.phase + 1) for r in runs)
    net, env, update, tx, ts, opt = prepare(task, padded, flow, ppo_cfg, alpha, seed, net_sizes, bank_size,
                                             shaping, contacts, compact_share)
    schedule = [("warmup", True)] * warmup_iters + [("joint", False)] * iters
    total = len(schedule)
    rows = [list(rr) for rr, _, _ in resumed]
    prior_s = max(p for _, _, p in resumed)
    # Each run goes on from its own checkpoint, in this one program even where they stand at
    # different iterations (a call cut while saving them; one critic-only flag per group): the
    # program --compile-only built, not one per iteration count (a recompile of minutes on the
    # critical path, NOTES.md session 39). A run that finishes first idles in it, its results dropped.
    at = [d for _, d, _ in resumed]
    at += at[:1] * (P - G)  # the padding goes as run 0
    if any(at):
        fresh = [_group(g, _without_ctx(ts, opt)) for g in range(G)]
        states = [checkpoints.load_state(r.out_dir / "ckpt", fresh[g]) if at[g] else fresh[g]
                  for g, r in enumerate(runs)]
        saved, opt = stack_contexts(states + states[:1] * (P - G))
        ts = saved._replace(env_state=saved.env_state._replace(ctx=ts.env_state.ctx))
        print(f"train-residual phase {names}: resuming at iteration {_per_run(at[:G], runs)} of {total}")
    ts, opt = place(ts, opt, ppo_cfg.num_envs)
    t0 = time.time() - prior_s
    for r, rr in zip(runs, rows, strict=True):
        (r.out_dir / "curve.csv").write_text(_CSV_HEADER + "".join(",".join(map(str, x)) + "\n" for x in rr))
    tbs = [SummaryWriter(str(r.out_dir / "tb"), purge_step=at[g] or None) for g, r in enumerate(runs)]
    nan_total = [float(sum(x[7] for x in rr if len(x) > 7)) for rr in rows]
    split_s = []  # (rollout, learning) seconds of each iteration after this invocation's first
    first = min(at)
    bar = tqdm(range(first, max(first, total)), desc=f"train-residual phase {names}", unit="it",
               initial=first, total=total)
    with stopping.on_sigterm() as stop:
        for j, _ in enumerate(bar):
            it = [a + j for a in at]  # each group's iteration
            active = np.array([i < total for i in it])
            critic_only = np.array([schedule[i][1] if i < total else True for i in it])
            # Each run's joint stage starts with fresh Adam moments.
            fresh_opt = np.array([i == warmup_iters for i in it]) & active
            if fresh_opt.any():
                opt = _where_groups(fresh_opt, jax.vmap(tx.init)(ts.params), opt)
            new_ts, new_opt, m = update(ts, opt, critic_only)
            seconds = getattr(update, "seconds", None)  # ppo.SplitUpdate's (a wrapper may hide it)
            if seconds and j > 0:  # this invocation's first iteration includes the compiles
                split_s.append(seconds)
            m = {key: np.asarray(v, np.float64) for key, v in m.items()}
            if j == 0:
                first_it.stop()
                first_s = {**first_it.summary(), **(
                    {"rollout_s": seconds[0], "learn_s": seconds[1]} if seconds else {})}
                tqdm.write(f"train-residual phase {names}: start to the first iteration's end: "
                           f"{describe(first_s)}")
            bad = [runs[g].phase + 1 for g in range(G) if active[g] and not m["finite"][g]]
            if bad:
                kept = []
                for r in runs:
                    last = checkpoints.load_meta(r.out_dir / "ckpt")
                    kept.append(f"phase {r.phase + 1}: " + (
                        f"the last good checkpoint (iteration {len(last['rows'])}) is intact in "
                        f"{r.out_dir / 'ckpt'}" if last else "no checkpoint had been written yet"))
                for tb in tbs:
                    tb.close()
                raise TrainingDiverged(
                    f"train-residual phase {', '.join(map(str, bad))}: iteration {max(it)} gave a non-finite "
                    f"loss or parameters; stopped before saving anything from it; {'; '.join(kept)}. "
                    f"Lower ppo.lr or residual.alpha and re-run")
            if active.all():
                ts, opt = new_ts, new_opt
            else:  # a finished run keeps its final state
                ts, opt = _where_groups(active, new_ts, ts), _where_groups(active, new_opt, opt)
            for g, r in enumerate(runs):
                if not active[g]:
                    continue
                k, stage = it[g], schedule[it[g]][0]
                mg = {key: float(v[g]) for key, v in m.items()}
                nan_total[g] += mg.get("nan_resets", 0.0)
                # Success rate: the finished episodes that succeeded (under the constant reward
                # the mean return is the same number; under foresight it is success x p_phi).
                rate = mg["successes"] / max(mg["episodes"], 1.0) if "successes" in mg else mg["mean_return"]
                row = [k, stage, rate, mg["episodes"], mg["v_loss"], mg.get("approx_kl", 0.0),
                       round(time.time() - t0, 3), int(mg.get("nan_resets", 0)), mg["mean_return"]]
                rows[g].append(row)
                with (r.out_dir / "curve.csv").open("a") as f:
                    f.write(",".join(map(str, row)) + "\n")
                for name in ("mean_return", "successes", "episodes", "v_loss", "approx_kl", "nan_resets"):
                    if name in mg:
                        tbs[g].add_scalar(f"{stage}/{name}", mg[name], k)
            bar.set_postfix(stage=schedule[min(i for i in it if i < total)][0],
                            success="/".join(f"{r[-1][2]:.3f}" if r else "-" for r in rows[:G]),
                            nan=int(sum(nan_total)),
                            **({"rollout_s": f"{seconds[0]:.2f}", "learn_s": f"{seconds[1]:.2f}"}
                               if seconds else {}))
            last = all(i + 1 >= total for i in it)
            for g, r in enumerate(runs):
                due = (it[g] + 1) % checkpoint_every == 0 or it[g] + 1 == total or stop.requested
                if active[g] and due:
                    checkpoints.save_state(r.out_dir / "ckpt", _group(g, _without_ctx(ts, opt)), meta={
                        "fingerprint": fps[g], "rows": rows[g], "wall_s": time.time() - t0,
                        "format": CKPT_FORMAT})
            if stop.requested and not last:
                for tb in tbs:
                    tb.close()
                now = [min(i + 1, total) for i in it[:G]]
                raise Stopped(f"train-residual phase {names}: stopped by SIGTERM after iteration "
                              f"{_per_run(now, runs)} of {total}, its checkpoint saved; the same command "
                              f"resumes there")
    for tb in tbs:
        tb.close()
    out = []
    for g, r in enumerate(runs):
        checkpoints.save(r.out_dir / "params", _group(g, ts.params))
        joint = [x for x in rows[g] if x[1] == "joint"]
        metrics = {"phase": r.phase + 1, "iterations": iters, "warmup_iterations": warmup_iters,
                   "ppo": dataclasses.asdict(ppo_cfg), "alpha": alpha,
                   "samples": (warmup_iters + iters) * ppo_cfg.num_envs * ppo_cfg.rollout_len,
                   "final_success": float(np.mean([x[2] for x in joint[-5:]])) if joint else None,
                   "final_return": float(np.mean([x[8] for x in joint[-5:] if len(x) > 8]))
                   if any(len(x) > 8 for x in joint[-5:]) else None,
                   "wall_time_s": time.time() - t0, "resumed_at_iteration": at[g] or None,
                   "nan_resets": int(nan_total[g]), "trained_with_phases": [x.phase + 1 for x in runs],
                   # medians over this invocation's iterations after its first (all G runs' time)
                   "rollout_s_per_iteration": float(np.median([a for a, _ in split_s])) if split_s else None,
                   "learn_s_per_iteration": float(np.median([b for _, b in split_s])) if split_s else None,
                   "first_iteration": first_s}
        (r.out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
        out.append(metrics)
    return out


def _per_run(iterations: list[int], runs: list[PhaseRun]) -> str:
    """"7" where every run stands at iteration 7, else "7 (phase 1), 3 (phase 3)"."""
    if len(set(iterations)) == 1:
        return str(iterations[0])
    return ", ".join(f"{i} (phase {r.phase + 1})" for i, r in zip(iterations, runs, strict=True))


@jax.jit
def _where_groups(mask, new, old):
    """Per group (the leading axis of every leaf), `new` where mask[g], else `old`."""
    return jax.tree.map(lambda a, b: jp.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), new, old)


def zeros_like_tree(tree):
    """Zeros of a tree of arrays' (or of shape structs') shapes and dtypes."""
    return jax.tree.map(lambda x: jp.zeros(x.shape, x.dtype), tree)


def _padded(runs: list[PhaseRun], program_groups: int) -> list[PhaseRun]:
    """The runs as one program holds them: padded with copies of the first to `program_groups`."""
    return runs + [runs[0]] * max(0, program_groups - len(runs))


def prepare(task: WrenchTask, padded: list[PhaseRun], flow, ppo_cfg: ppo.PPOConfig, alpha: float, seed: int,
             net_sizes: dict, bank_size: int, shaping, contacts: str, compact_share: float):
    """(net, env, update, optimizer, fresh training state, its optimiser state) of one
    program over the `padded` runs, as `run` and `precompile` both build it."""
    P = len(padded)
    policy, ctx = group_context(task, padded, flow, bank_size, seed, shaping)
    net = residual_net(**net_sizes)
    phase_tasks = tuple(task.for_phase(r.phase) for r in padded) if contacts == "phase" else None
    env, update, tx = _programs(task, policy, net, ppo_cfg, alpha, shaping, P, phase_tasks, compact_share)
    ts = ppo.init(jp.stack([jax.random.PRNGKey(seed)] * P), env, net, ppo_cfg, ctx, groups=P)
    return net, env, update, tx, ts, jax.vmap(tx.init)(ts.params)


def group_context(task: WrenchTask, runs: list[PhaseRun], flow, bank_size: int, seed: int,
                  shaping=None) -> tuple[Any, ResidualContext]:
    """(base policy, the runs' contexts stacked into one) for the grouped residual env. A run
    without a `base_dir` (`precompile`) gets zeros of a base's variables: the same shapes, so
    the same programs."""
    from frx.stages.train_base import make_policy, variables_like

    loaded = [load_policy(task, flow, r.base_dir) if r.base_dir is not None
              else (make_policy(flow), zeros_like_tree(variables_like(task, flow))) for r in runs]
    ctx = stack_contexts([ResidualContext(
        params, wrist_trunk_params(params),
        {k: jp.asarray(v) for k, v in fixed_size_bank(r.bank, bank_size, seed).items()},
        jp.asarray(r.phase, jp.int32), r.shaping_params,
        jp.asarray(bool(r.use_shaping and shaping is not None)))
        for r, (_, params) in zip(runs, loaded, strict=True)])
    return loaded[0][0], ctx


def place(ts, opt, num_envs: int):
    """The training state laid out over the devices as `update` is compiled for: envs split
    across devices, optimiser state, frozen params and start banks replicated."""
    parallel.check_batch(num_envs, "ppo.num_envs")
    ts, opt = ppo.shard(ts, num_envs, axis=1), parallel.replicate(opt)
    # Frozen params and the start bank are shared by all envs: replicated, whatever their shapes.
    return ts._replace(env_state=ts.env_state._replace(ctx=parallel.replicate(ts.env_state.ctx))), opt


# What a checkpoint holds, recorded in its meta: 2 = the training state less the env's frozen
# context (bases, start bank, predictor: ~19 MB a run at paper scale, rebuilt from the run's
# inputs on resume); a checkpoint without it (1, with the context) starts the run afresh.
CKPT_FORMAT = 2


def _without_ctx(ts, opt):
    """(ts, opt) as a checkpoint holds them: the frozen context left out."""
    return ts._replace(env_state=ts.env_state._replace(ctx=None)), opt


def _group(g: int, tree):
    return jax.tree.map(lambda x: x[g], tree)


def _fingerprint(ppo_cfg, warmup_iters, alpha, seed, net_sizes, bank_size, phase, use_shaping,
                 contacts: str = "full") -> str:
    """Everything that shapes one run's trajectory except the iteration count (extending a run
    resumes it) and the runs it is grouped with (they do not change it). The contact model
    only enters when it is the phase's own (so full-model fingerprints are those of before)."""
    return hashlib.sha256(json.dumps(
        [dataclasses.asdict(ppo_cfg), warmup_iters, alpha, seed, net_sizes, bank_size, phase,
         use_shaping] + ([contacts] if contacts != "full" else []),
        sort_keys=True, default=str).encode()).hexdigest()[:16]


@functools.cache  # phases (and reward kinds) with the same shapes share one traced program
def _programs(task: WrenchTask, policy, net, ppo_cfg: ppo.PPOConfig, alpha: float, shaping, groups: int = 1,
              phase_tasks: tuple | None = None, compact_share: float = 1.0):
    env = make_env(task, policy, ppo_cfg.num_envs, alpha, shaping, groups, phase_tasks, compact_share)
    # Two programs, timed apart: every run records its rollout vs learning seconds (issue 17).
    update, tx = ppo.make_update(env, net, ppo_cfg, groups, split=True)
    return env, update, tx


_CSV_HEADER = "iteration,stage,success_rate,episodes,v_loss,approx_kl,wall_s,nan_resets,mean_return\n"

def _resume(ckpt: Path, fingerprint: str) -> tuple[list, int, float]:
    """(rows so far, iterations done, wall seconds spent) from a checkpoint of the same run."""
    meta = checkpoints.load_meta(ckpt)
    if meta is None:
        return [], 0, 0.0
    if meta["fingerprint"] != fingerprint:
        print(f"train-residual: {ckpt} is from a different configuration; starting afresh")
        return [], 0, 0.0
    if meta.get("format") != CKPT_FORMAT:
        print(f"train-residual: {ckpt} was written by an older frx (another layout); starting afresh")
        return [], 0, 0.0
    return [list(r) for r in meta["rows"]], len(meta["rows"]), float(meta["wall_s"])


def stand_in_bank(task: WrenchTask, n: int = 8) -> dict[str, np.ndarray]:
    """Start states with a bank's structure (state_io arrays of `n` resets), for a program
    built before any bank exists."""
    from frx.sim import state_io

    return state_io.to_arrays(task.batched.reset(jax.random.split(jax.random.PRNGKey(0), n)))


def precompile(jobs: list) -> None:
    """`frx train-residual --compile-only` (frx.pipeline): the program `stage(jobs)` would
    train with, built as `run` builds it (the same groups and padding) from the start banks and
    stand-ins for the rest (zero base variables, a zero predictor: both are inputs of the
    program, not part of it), and one warm-up iteration and the joint stage's optimiser reset
    run, so everything the first iteration compiles is in the persistent compilation cache.
    Reads nothing of the run dir (the start banks too are inputs of the program: resets of the
    banks' structure stand in for them), so it runs beside collect-demos already, and writes
    nothing but that cache."""
    from frx import build
    from frx.stages import fit_predictor

    cfg, r = jobs[0].cfg, jobs[0].cfg.residual
    net_p = build.predictor(cfg)
    like = fit_predictor.params_like(net_p, int(cfg.camera.height), int(cfg.camera.width))
    starts = stand_in_bank(jobs[0].task)
    runs = [PhaseRun(job.k - 1, None, starts, None, zeros_like_tree(like), False) for job in jobs]
    groups = int(r.program_groups)
    padded = _padded(runs[:groups] if groups else runs, groups)  # more runs train in turns of it
    ppo_cfg = build.ppo_config(cfg)
    _, _, update, tx, ts, opt = prepare(
        jobs[0].task, padded, build.flow_config(cfg), ppo_cfg, float(r.alpha), int(cfg.seed),
        build.net_sizes(cfg), int(r.bank_size), fit_predictor.shaping(net_p), str(cfg.contacts),
        float(cfg.compact_share))
    ts, opt = place(ts, opt, ppo_cfg.num_envs)
    # One critic-only flag per group, as `run` passes them (a scalar would be another program).
    ts, opt, _ = update(ts, opt, np.ones(len(padded), bool))
    fresh = jax.vmap(tx.init)(ts.params)
    jax.block_until_ready(_where_groups(np.ones(len(padded), bool), fresh, opt))


def stage(jobs: list) -> list[dict]:
    """`frx train-residual` (frx.pipeline): the phases not up to date, trained together; the
    manifest of each keeps its final success and NaN resets."""
    from frx import build
    from frx.pipeline import bank
    from frx.sim import state_io
    from frx.stages import fit_predictor

    cfg = jobs[0].cfg
    # Both rewards carry the predictor hook (zeros for constant, behind a traced off-switch), so
    # every residual run compiles the same program.
    net_p = build.predictor(cfg)
    like = fit_predictor.params_like(net_p, int(cfg.camera.height), int(cfg.camera.width))
    runs = []
    for job in jobs:
        foresight = job.reward == "foresight"
        if job.force:  # redo means from iteration 0, not a resume from a finished checkpoint
            import shutil

            shutil.rmtree(job.out / "ckpt", ignore_errors=True)
        shaping_params = (fit_predictor.load(job.run_dir, job.k, like) if foresight else
                          zeros_like_tree(like))
        runs.append(PhaseRun(job.k - 1, job.path(f"base/phase_{job.k}"), state_io.load(job.path(bank(job.k))),
                             job.out, shaping_params, foresight))
    r = cfg.residual
    ms = run(jobs[0].task, runs, build.flow_config(cfg), build.ppo_config(cfg), int(r.warmup_iters),
             int(r.iters), float(r.alpha), int(cfg.seed), build.net_sizes(cfg), int(r.bank_size),
             shaping=fit_predictor.shaping(net_p), checkpoint_every=int(r.checkpoint_every),
             contacts=str(cfg.contacts), program_groups=int(r.program_groups),
             compact_share=float(cfg.compact_share))
    for job, m in zip(jobs, ms, strict=True):
        print(f"train-residual phase {job.k} -> {job.out}: {m['samples']} samples, "
              f"final success {m['final_success']}, {m['wall_time_s']:.1f}s")
    return [{"final_success": m["final_success"], "nan_resets": m["nan_resets"]} for m in ms]
