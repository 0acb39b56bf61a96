"""collect-terminals: successful terminal states of the base policy pi_k^0 (no residual; with
`foresight.terminal_noise` > 0, the base under a zero-mean residual's exploration noise).

From phase-k start states (the expert's bank) the chained bases run until beta_k or the phase
horizon; the successes are kept with both camera images of their terminal state (Algorithm 2,
stage 1). These are the states the foresight predictor of boundary k -> k+1 is trained on.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
from tqdm import tqdm

from frx import config, parallel
from frx.batches import Kept
from frx.sim import state_io
from frx.sim.wrench_task import WrenchTask
from frx.stages.evaluate import padded_bank, renderer, sampler

SEED_OFFSET = 2_000_029  # start/rollout keys of this stage, apart from training and evaluation
STATE = "state."  # a kept batch's terminal-state arrays, beside its images and counts


def run(task: WrenchTask, rollout, method, bank: dict, phase: int, keep: int, batch: int, seed: int,
        out_dir: Path, max_batches: int = 64, top_up: dict | None = None, kept: Kept | None = None) -> dict:
    """phase: 0-based. Rolls batches of `batch` episodes until `keep` successes (or max_batches);
    `kept`: batches a killed run finished, read back instead of rolled out.

    `top_up` (smoke scale only, where the bases are barely trained): fill a shortfall with the
    expert's states at the same boundary, counted apart in the metrics."""
    out_dir.mkdir(parents=True, exist_ok=True)
    sample = lambda b, k: sampler(task, batch)(b, jp.asarray(phase), k)  # noqa: E731
    images = renderer(task)
    bank = padded_bank(bank)
    states, third, wrist = [], [], []
    attempts = successes = nan_resets = resumed = 0
    t0 = time.time()
    bar = tqdm(total=keep, desc=f"collect-terminals phase {phase + 1}", unit="state")
    for i in range(max_batches):
        got = kept.get(i) if kept is not None else None
        resumed += got is not None
        if got is None:
            k_start, k_roll = jax.random.split(jax.random.PRNGKey(SEED_OFFSET + 7919 * seed + i))
            final = rollout(method, parallel.shard_envs(sample(bank, k_start), batch), k_roll).final
            ok = np.asarray(final.success)
            got = {"attempts": np.asarray(ok.size), "nan_resets": np.asarray(final.nan_resets).sum()}
            if ok.any():
                imgs = images(final)
                got |= {STATE + k: v[ok] for k, v in state_io.to_arrays(final).items()}
                got |= {"third": np.asarray(imgs["third"])[ok], "wrist": np.asarray(imgs["wrist"])[ok]}
            if kept is not None:
                kept.put(i, got)
        attempts += int(got["attempts"])
        nan_resets += int(got["nan_resets"])
        won = len(got["third"]) if "third" in got else 0
        successes += won
        if won:
            states.append({k[len(STATE):]: v for k, v in got.items() if k.startswith(STATE)})
            third.append(got["third"])
            wrist.append(got["wrist"])
        bar.update(min(won, keep - bar.n))
        if successes >= keep:
            break
    bar.close()
    from_expert = 0
    if top_up is not None and successes < keep:
        from_expert = keep - successes
        rows = padded_bank(top_up)
        # In draws of `batch` (the program the rollouts' starts already compiled), not one of
        # the shortfall's own size.
        draws = [sampler(task, batch)(rows, jp.asarray(phase + 1), jax.random.PRNGKey(SEED_OFFSET + seed + j))
                 for j in range(-(-from_expert // batch))]
        st = jax.tree.map(lambda *x: jp.concatenate(x)[:from_expert], *draws)
        imgs = images(st)
        states.append(state_io.to_arrays(st))
        third.append(np.asarray(imgs["third"]))
        wrist.append(np.asarray(imgs["wrist"]))
        successes += from_expert
    if not successes:
        raise RuntimeError(f"the base policy of phase {phase + 1} succeeded in none of {attempts} "
                           "episodes: no terminal states to keep (train the base longer)")
    cat = lambda xs: np.concatenate(xs)[:keep]  # noqa: E731
    state_io.save_arrays(out_dir / "terminals.npz", {k: cat([s[k] for s in states]) for k in states[0]})
    state_io.save_arrays(out_dir / "images.npz", {"third": cat(third), "wrist": cat(wrist)})
    metrics = {"phase": phase + 1, "kept": min(successes, keep), "wanted": keep, "attempts": attempts,
               "base_success_rate": (successes - from_expert) / attempts, "from_expert": from_expert,
               "nan_resets": nan_resets, "terminal_noise": round(float(method.residual_noise), 6),
               "wall_time_s": time.time() - t0, "resumed_batches": resumed}
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    if kept is not None:
        kept.clear()
    return metrics


def stage(job) -> dict:
    """`frx collect-terminals` (frx.pipeline), k < K: the chained bases, no residual."""
    from frx import build
    from frx.pipeline import bank
    from frx.stages.methods import chained, rollout_parts, zero_residual

    k, f = job.k, job.cfg.foresight
    task = build.contact_task(job.cfg, k - 1)  # its rollouts end with phase k
    bases, net, make_rollout = rollout_parts(job.cfg, task, job.run_dir)
    top_up = state_io.load(job.path(bank(k + 1))) if f.top_up_with_expert else None
    starts = state_io.load(job.path(bank(k)))
    method = chained(bases, None, task, net)
    noise = config.terminal_noise(job.cfg)
    if noise > 0:  # the base under a zero-mean residual's exploration noise
        method = chained(bases, (zero_residual(task, net),) * 3, task, net)._replace(
            residual_noise=np.float32(noise))
    m = run(task, make_rollout(int(f.batch)), method, starts, k - 1,
            int(f.terminals), int(f.batch), int(job.cfg.seed), job.out,
            max_batches=int(f.max_batches), top_up=top_up, kept=Kept(job.out / "ckpt", job.resume_key))
    print(f"collect-terminals phase {k}: kept {m['kept']} of {m['wanted']} "
          f"(base success {m['base_success_rate']:.3f} over {m['attempts']} episodes"
          + (f", residual noise {m['terminal_noise']}" if m["terminal_noise"] else "")
          + (f", {m['from_expert']} expert states topped up" if m["from_expert"] else "") + ")")
    return m
