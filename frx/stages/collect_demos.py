"""collect-demos: expert episodes from reset -> demonstrations, phase start banks, success table."""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
from tqdm import tqdm

from frx.sim import state_io
from frx.sim.expert import Expert
from frx.sim.wrench_task import INSERT, ROTATE, WrenchTask


def _expert_chunk(task: WrenchTask, expert: Expert, steps: int):
    batched = task.batched

    def body(carry, _):
        state, bank1, bank2 = carry
        action = jax.vmap(expert.act)(state)
        nxt = batched.step_batch(state, action)
        # Keep the state at the moment each boundary is crossed: the phase start banks.
        to1 = (nxt.phase == INSERT) & (state.phase < INSERT)
        to2 = (nxt.phase == ROTATE) & (state.phase < ROTATE)
        pick = lambda m, a, b: jax.tree.map(lambda x, y: jp.where(  # noqa: E731
            m.reshape(m.shape + (1,) * (x.ndim - 1)), x, y), a, b)
        rec = (state.data.qpos, state.data.qvel, state.phase, action, state.done)
        return (nxt, pick(to1, nxt, bank1), pick(to2, nxt, bank2)), rec

    @jax.jit
    def run(state):
        (final, b1, b2), rec = jax.lax.scan(body, (state, state, state), None, length=steps)
        return final, b1, b2, rec

    return run


def per_phase_success(final: dict[str, np.ndarray]) -> dict[str, float]:
    """Per-phase success from saved final states (each phase conditioned on reaching it)."""
    full = final["success"]
    reached1 = (final["phase"] >= INSERT) | full
    reached2 = (final["phase"] >= ROTATE) | full
    ratio = lambda a, b: float(a.sum() / max(b.sum(), 1))  # noqa: E731
    return {"grasp": float(reached1.mean()), "insert": ratio(reached2, reached1),
            "rotate": ratio(full, reached2), "full": float(full.mean()), "episodes": int(full.size)}


def run(task: WrenchTask, out_dir: Path, episodes: int, batch: int, seed: int,
        save_demos: bool = True) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    expert = Expert(task)
    steps = sum(task.config.horizons)
    rollout = _expert_chunk(task, expert, steps)
    key = jax.random.PRNGKey(seed)
    starts, finals, banks1, banks2, recs = [], [], [], [], []
    t0 = time.time()
    n_batches = -(-episodes // batch)
    for i in tqdm(range(n_batches), desc="collect-demos", unit="batch"):
        keys = jax.random.split(jax.random.fold_in(key, i), batch)
        initial = task.batched.reset(keys)
        starts.append(state_io.to_arrays(initial))
        final, b1, b2, rec = rollout(initial)
        finals.append(state_io.to_arrays(final))
        banks1.append(state_io.to_arrays(b1))
        banks2.append(state_io.to_arrays(b2))
        if save_demos:
            recs.append([np.asarray(r) for r in rec])
    cat = lambda xs: {k: np.concatenate([x[k] for x in xs])[:episodes] for k in xs[0]}  # noqa: E731
    final, b1, b2 = cat(finals), cat(banks1), cat(banks2)
    # GRASP's start bank is the resets the expert started from, so every phase's residual
    # training draws its starts from a stored bank in the same way.
    state_io.save_arrays(out_dir / "start_grasp.npz", cat(starts))
    metrics = per_phase_success(final)
    variants = final["variant"]
    metrics["per_variant"] = {int(v): per_phase_success({k: a[variants == v] for k, a in final.items()})
                              for v in np.unique(variants)}
    metrics["nan_resets"] = int(final["nan_resets"].sum())
    metrics["wall_time_s"] = time.time() - t0
    ok1 = (final["phase"] >= INSERT) | final["success"]
    ok2 = (final["phase"] >= ROTATE) | final["success"]
    for name, bank, ok in (("start_insert", b1, ok1), ("start_rotate", b2, ok2)):
        sel = {k: v[ok] for k, v in bank.items()}
        state_io.save_arrays(out_dir / f"{name}.npz", sel)
    if save_demos:
        qpos, qvel, phase, action, done = (np.concatenate([r[j] for r in recs], axis=1)[:, :episodes]
                                           for j in range(5))
        state_io.save_arrays(out_dir / "demos.npz", dict(
            qpos=qpos, qvel=qvel, phase=phase, action=action, done=done, variant=variants,
            mocap_pos=final["data.mocap_pos"], mocap_quat=final["data.mocap_quat"],
            bolt_pos=final["bolt_pos"],
            success=final["success"]))
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def stage(job) -> dict:
    """`frx collect-demos` (frx.pipeline): run, keep the resolved config beside the outputs,
    print the success table; the manifest keeps the per-phase rates."""
    from frx.config import to_yaml

    cfg = job.cfg
    metrics = run(job.task, job.out, int(cfg.demos.episodes), int(cfg.demos.batch), int(cfg.seed))
    (job.out / "config.yaml").write_text(to_yaml(cfg))
    print(f"collect-demos -> {job.out}")
    phases = ("grasp", "insert", "rotate", "full")
    print("  expert success: " + ", ".join(f"{k} {metrics[k]:.3f}" for k in phases))
    for v, m in metrics["per_variant"].items():
        rates = ", ".join(f"{k} {m[k]:.3f}" for k in phases)
        print(f"  variant {v}: {rates} ({m['episodes']} episodes)")
    print(f"  episodes: {metrics['episodes']}  nan resets: {metrics['nan_resets']}"
          f"  wall: {metrics['wall_time_s']:.1f}s")
    return {k: metrics[k] for k in phases}
