"""label-rollouts: K_rep rollouts of pi_{k+1} (base + trained residual) from every terminal state
of phase k, all batched on the device; kappa_i = number of successes (Algorithm 2, stage 2)."""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
from tqdm import tqdm

from frx import parallel
from frx.aot import AheadOfTime, compile_ahead
from frx.batches import Kept
from frx.sim import state_io
from frx.sim.wrench_task import WrenchTask

SEED_OFFSET = 3_000_017


@functools.cache
def _starts(task: WrenchTask):
    """jit(rows, phase, key): terminal states continued as fresh episodes of `phase`."""

    @jax.jit
    def starts(rows, phase, key):
        keys = jax.random.split(key, rows["variant"].shape[0])
        s = jax.vmap(lambda r, t: state_io.from_arrays(task, r, t))(rows, jax.vmap(task.fresh)(keys))
        # Independent futures: each copy gets its own RNG key (policy sampling, resets).
        return jax.vmap(lambda st: task.begin_phase(st, phase))(s.replace(key=keys))

    return AheadOfTime(starts)


def run(task: WrenchTask, make_rollout, method, terminals: dict, next_phase: int, k_rep: int,
        batch: int, seed: int, out_dir: Path, extra: dict | None = None, kept: Kept | None = None,
        make_stream=None) -> dict:
    """next_phase: 0-based phase k+1. `make_rollout(n)` gives the rollout for n envs; `extra`
    joins the metrics; `kept`: batches a killed run finished, read back instead of rolled out.
    `make_stream(n)` (evaluate.make_stream; foresight.label_stream): all n x K_rep episodes in
    one stream through `batch` env slots instead, each slot taking the next episode as its own
    ends (one device call: a killed run starts it again)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    n = terminals["variant"].shape[0]
    if make_stream is not None:
        return _streamed(task, make_stream(batch), method, terminals, next_phase, k_rep, seed, out_dir,
                         extra, kept)
    per_batch = max(1, batch // k_rep)  # terminal states per device batch (x k_rep envs)
    # The rollout runs exactly `batch` envs (the k_rep copies padded with repeats of the first
    # rows, whose outcomes are dropped), so with label_batch = evaluate's E x S the two stages
    # (and collect-terminals) share one compiled program.
    size = max(batch, per_batch * k_rep)
    rollout = make_rollout(size)
    starts = lambda rows, key: _starts(task)(rows, jp.asarray(next_phase), key)  # noqa: E731

    kappa = np.zeros(n, np.int32)
    nan_resets = resumed = 0
    t0 = time.time()
    for i in tqdm(range(0, n, per_batch), desc=f"label-rollouts phase {next_phase}", unit="batch"):
        m = min(per_batch, n - i)
        got = kept.get(i) if kept is not None else None
        resumed += got is not None
        if got is None:
            idx = np.arange(i, i + per_batch) % n  # the last batch wraps; extra rows are dropped
            rep = np.repeat(idx, k_rep)
            rep = np.concatenate([rep, rep[:size - rep.size]])
            rows = {k: jp.asarray(v[rep]) for k, v in terminals.items()}
            key = jax.random.PRNGKey(SEED_OFFSET + 7919 * seed + i)  # batch i's keys: i alone
            k_start, k_roll = jax.random.split(key)
            final = rollout(method, parallel.shard_envs(starts(rows, k_start), size), k_roll).final
            ok = np.asarray(final.success)[:per_batch * k_rep].reshape(per_batch, k_rep).sum(1)
            got = {"kappa": ok[:m].astype(np.int32),
                   "nan_resets": np.asarray(np.asarray(final.nan_resets)[:per_batch * k_rep].sum())}
            if kept is not None:
                kept.put(i, got)
        kappa[i:i + m] = got["kappa"]
        nan_resets += int(got["nan_resets"])
    return _finish(kappa, k_rep, nan_resets, t0, resumed, next_phase, out_dir, extra, kept)


def _streamed(task, stream, method, terminals, next_phase, k_rep, seed, out_dir, extra, kept) -> dict:
    """`run` as one stream of every state's K_rep episodes (a kept result: the stream's)."""
    n = terminals["variant"].shape[0]
    t0 = time.time()
    got = kept.get(0) if kept is not None else None
    resumed = int(got is not None)
    if got is None:
        # State i's K_rep copies are rows i * K_rep .. (i + 1) * K_rep - 1.
        rows = {k: jp.asarray(np.repeat(v, k_rep, axis=0)) for k, v in terminals.items()}
        k_start, k_roll = jax.random.split(jax.random.PRNGKey(SEED_OFFSET + 7919 * seed))
        starts = _starts(task)(rows, jp.asarray(next_phase), k_start)
        final = stream(method, starts, k_roll).final
        got = {"kappa": np.asarray(final.success).reshape(n, k_rep).sum(1).astype(np.int32),
               "nan_resets": np.asarray(np.asarray(final.nan_resets).sum())}
        if kept is not None:
            kept.put(0, got)
    return _finish(got["kappa"], k_rep, int(got["nan_resets"]), t0, resumed, next_phase, out_dir,
                   {**(extra or {}), "streamed": True}, kept)


def _finish(kappa, k_rep, nan_resets, t0, resumed, next_phase, out_dir, extra, kept) -> dict:
    hist = np.bincount(kappa, minlength=k_rep + 1)
    state_io.save_arrays(out_dir / "labels.npz", {"kappa": kappa, "k_rep": np.asarray(k_rep)})
    metrics = {"boundary": f"{next_phase}->{next_phase + 1}", "states": int(kappa.size), "k_rep": k_rep,
               "mean_label": float(kappa.mean() / k_rep), "kappa_histogram": hist.tolist(),
               "nan_resets": nan_resets, "wall_time_s": time.time() - t0, "resumed_batches": resumed,
               **(extra or {})}
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    if kept is not None:
        kept.clear()
    return metrics


def precompile(jobs: list) -> None:
    """`frx label-rollouts --compile-only` (frx.pipeline): the rollout program `stage(job)` runs
    (the stream of every state's K_rep episodes, or evaluate's batch program), lowered for
    stand-ins of its inputs' shapes (zero bases and residuals, terminal states of a reset's
    structure: inputs of the program, not part of it) and compiled into the persistent
    compilation cache. Reads nothing of the run dir, so `frx reproduce --overlap` runs it from
    the start, beside collect-demos; boundary 1's labels share boundary 2's program."""
    from frx import build
    from frx.pipeline import K
    from frx.stages.methods import chained, rollout_factory, stream_factory, zero_residual
    from frx.stages.train_base import variables_like
    from frx.stages.train_residual import zeros_like_tree

    for job in jobs:
        k, f, cfg = job.k, job.cfg.foresight, job.cfg
        task = build.contact_task(cfg, k)
        flow, net = build.flow_config(cfg), build.residual_net(cfg)
        base = zeros_like_tree(variables_like(task, flow))
        method = chained([base] * K, tuple([zero_residual(task, net)] * K), task, net)
        if bool(f.stochastic_labels):
            method = method._replace(residual_sample=np.eye(K, dtype=np.float32)[k])
        n, k_rep, batch = int(f.terminals), int(f.k_rep), int(f.label_batch)
        size = n * k_rep if bool(f.label_stream) else max(batch, max(1, batch // k_rep) * k_rep)
        reset = jax.eval_shape(task.batched.reset, jax.random.split(jax.random.PRNGKey(0), 2))
        # As loaded from terminals.npz: numpy arrays, never weak-typed.
        rows = {name: jax.ShapeDtypeStruct((size,) + x.shape[1:], x.dtype)
                for name, x in state_io.fields(reset).items()}
        key = jax.random.PRNGKey(0)
        compile_ahead(_starts(task), rows, jp.asarray(k), key)  # the starts of all N episodes too
        starts = jax.eval_shape(_starts(task), rows, jp.asarray(k), key)
        streamed = bool(f.label_stream)
        program = stream_factory(cfg, task)(batch) if streamed else rollout_factory(cfg, task)(size)
        compile_ahead(program, method, starts, key)


def stage(job) -> dict:
    """`frx label-rollouts` (frx.pipeline): pi_{k+1} = base + its residual (foresight where a
    phase follows it, else constant), from every terminal state of phase k."""
    from frx import build
    from frx.pipeline import K, policy_reward
    from frx.stages.methods import chained, load_residual, rollout_parts, stream_factory, zero_residual

    k, f = job.k, job.cfg.foresight
    task = build.contact_task(job.cfg, k)  # its rollouts are phase k + 1 alone (0-based k)
    reward = policy_reward(k + 1)
    bases, net, make = rollout_parts(job.cfg, task, job.run_dir)
    residuals = [zero_residual(task, net)] * K
    residuals[k] = load_residual(task, net, job.run_dir, reward, k + 1)
    terminals = state_io.load(job.path(f"terminals/phase_{k}/terminals.npz"))
    method = chained(bases, tuple(residuals), task, net)
    if bool(f.stochastic_labels):  # K_rep independent draws of pi_{k+1}'s residual policy
        method = method._replace(residual_sample=np.eye(K, dtype=np.float32)[k])  # 0-based phase k
    m = run(task, make, method, terminals, k, int(f.k_rep), int(f.label_batch), int(job.cfg.seed), job.out,
            extra={"stochastic_labels": bool(f.stochastic_labels)},
            kept=Kept(job.out / "ckpt", job.resume_key),
            make_stream=stream_factory(job.cfg, task) if bool(f.label_stream) else None)
    how = "sampled" if m["stochastic_labels"] else "mean"
    print(f"label-rollouts {k}->{k + 1} (pi_{k + 1} = base + {reward} residual, {how}): "
          f"{m['states']} states, mean label {m['mean_label']:.3f}, kappa histogram {m['kappa_histogram']}")
    return m
