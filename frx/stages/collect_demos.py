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


def expert_rollout(task: WrenchTask, expert: Expert, steps: int):
    """The expert from a batch of resets for `steps` control steps, as one compiled program:
    (final state, INSERT and ROTATE boundary states, per-step records)."""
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
        # ctrl: the servo targets this step applied (what a C-engine replay of the episode needs).
        rec = (state.data.qpos, state.data.qvel, state.phase, action, state.done, nxt.data.ctrl)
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


HELDOUT_SEED_OFFSET = 2_000_003  # held-out expert episodes' reset keys: never a training key
SELECTION_SEED_OFFSET = 4_000_037  # selection episodes' reset keys: neither training nor evaluation
# The splits in the order their episodes sit in a batch: (name, bank file prefix, key offset).
SPLITS = (("train", "start", 0), ("heldout", "eval", HELDOUT_SEED_OFFSET),
          ("selection", "select", SELECTION_SEED_OFFSET))


def episode_keys(seed: int, episodes: int, heldout: int, selection: int = 0) -> jax.Array:
    """Reset keys: `episodes` demonstration episodes, then `heldout` episodes from a disjoint
    key stream (the evaluation's oracle starts; no stage trains on them), then `selection`
    from a third (the starts recipes are chosen on: neither trained on nor evaluated)."""
    counts = (episodes, heldout, selection)
    return jp.concatenate([jax.random.split(jax.random.PRNGKey(seed + off), n)
                           for (_, _, off), n in zip(SPLITS, counts, strict=True) if n])


def run(task: WrenchTask, out_dir: Path, episodes: int, batch: int, seed: int,
        save_demos: bool = True, heldout: int = 0, selection: int = 0) -> dict:
    """Expert episodes in batches of `batch` (demonstrations + the phase start banks), and
    `heldout` more from disjoint reset keys in the same batches, whose boundary states become
    the evaluation banks `eval_{grasp,insert,rotate}.npz`, and `selection` more from a third
    key stream: the banks `select_*.npz` that ablate-base ranks recipes on."""
    out_dir.mkdir(parents=True, exist_ok=True)
    expert = Expert(task)
    steps = sum(task.config.horizons)
    rollout = expert_rollout(task, expert, steps)
    counts = {"train": episodes, "heldout": heldout, "selection": selection}
    total = episodes + heldout + selection
    all_keys = episode_keys(seed, episodes, heldout, selection)
    starts, finals, banks1, banks2, recs = [], [], [], [], []
    t0 = time.time()
    n_batches = -(-total // batch)
    for i in tqdm(range(n_batches), desc="collect-demos", unit="batch"):
        idx = np.arange(i * batch, (i + 1) * batch) % total  # the last batch wraps (and is cut)
        initial = task.batched.reset(all_keys[idx])
        starts.append(state_io.to_arrays(initial))
        final, b1, b2, rec = rollout(initial)
        finals.append(state_io.to_arrays(final))
        banks1.append(state_io.to_arrays(b1))
        banks2.append(state_io.to_arrays(b2))
        if save_demos:
            recs.append([np.asarray(r) for r in rec])
    cat = lambda xs: {k: np.concatenate([x[k] for x in xs])[:total] for k in xs[0]}  # noqa: E731
    final_all, b1_all, b2_all, starts_all = cat(finals), cat(banks1), cat(banks2), cat(starts)
    ends = np.cumsum([counts[name] for name, _, _ in SPLITS])
    split = {name: slice(int(e - counts[name]), int(e)) for (name, _, _), e in zip(SPLITS, ends, strict=True)}
    part = lambda d, s: {k: v[split[s]] for k, v in d.items()}  # noqa: E731
    final = part(final_all, "train")
    # GRASP's start bank is the resets the expert started from, so every phase's residual
    # training draws its starts from a stored bank in the same way.
    metrics = per_phase_success(final)
    variants = final["variant"]
    metrics["per_variant"] = {int(v): per_phase_success({k: a[variants == v] for k, a in final.items()})
                              for v in np.unique(variants)}
    metrics["nan_resets"] = int(final["nan_resets"].sum())
    for s, prefix, _ in SPLITS:
        if s != "train" and counts[s] == 0:
            continue
        fin = part(final_all, s)
        state_io.save_arrays(out_dir / f"{prefix}_grasp.npz", part(starts_all, s))
        ok1 = (fin["phase"] >= INSERT) | fin["success"]
        ok2 = (fin["phase"] >= ROTATE) | fin["success"]
        for name, bank, ok in (("insert", part(b1_all, s), ok1), ("rotate", part(b2_all, s), ok2)):
            state_io.save_arrays(out_dir / f"{prefix}_{name}.npz", {k: v[ok] for k, v in bank.items()})
    for s, _, off in SPLITS[1:]:
        if counts[s]:
            metrics[s] = per_phase_success(part(final_all, s))
            metrics[s]["key_stream"] = f"PRNGKey(seed + {off})"
    metrics["wall_time_s"] = time.time() - t0
    if save_demos:
        qpos, qvel, phase, action, done, ctrl = (np.concatenate([r[j] for r in recs], axis=1)[:, :episodes]
                                                 for j in range(6))
        state_io.save_arrays(out_dir / "demos.npz", dict(
            qpos=qpos, qvel=qvel, phase=phase, action=action, done=done, ctrl=ctrl, variant=variants,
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
    metrics = run(job.task, job.out, int(cfg.demos.episodes), int(cfg.demos.batch), int(cfg.seed),
                  heldout=int(cfg.demos.heldout), selection=int(cfg.demos.selection))
    (job.out / "config.yaml").write_text(to_yaml(cfg))
    print(f"collect-demos -> {job.out}")
    phases = ("grasp", "insert", "rotate", "full")
    print("  expert success: " + ", ".join(f"{k} {metrics[k]:.3f}" for k in phases))
    for v, m in metrics["per_variant"].items():
        rates = ", ".join(f"{k} {m[k]:.3f}" for k in phases)
        print(f"  variant {v}: {rates} ({m['episodes']} episodes)")
    for s, what in (("heldout", "evaluation's oracle starts"), ("selection", "ablate-base's starts")):
        if s in metrics:
            print(f"  {s} episodes ({what}): {metrics[s]['episodes']}, expert full {metrics[s]['full']:.3f}")
    print(f"  episodes: {metrics['episodes']}  nan resets: {metrics['nan_resets']}"
          f"  wall: {metrics['wall_time_s']:.1f}s")
    out = {k: metrics[k] for k in phases}
    for s, _, _ in SPLITS[1:]:  # the manifest records where the non-training starts came from
        if s in metrics:
            out[s] = {k: metrics[s][k] for k in ("episodes", "key_stream", "full")}
    return out
