"""train-residual: PPO on a residual over the frozen base policy of one phase.

Critic-only warm-up (actor frozen, base actions only), then joint training. Reward is
beta_k(s') (constant) or beta_k(s') * p_phi(o') (foresight: `use_shaping`). Both rewards run the
same program (the predictor sits behind a traced flag), so they compile once.

Every `checkpoint_every` iterations the whole training state (params, optimiser, env batch,
LSTM carries, RNG) is written atomically to `ckpt/`; re-running the same command resumes from it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import time
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
from tensorboardX import SummaryWriter
from tqdm import tqdm

from frx import checkpoints, parallel
from frx.errors import TrainingDiverged
from frx.policies.encoder import wrist_trunk_params
from frx.rl import ppo
from frx.rl.residual_env import ResidualContext, fixed_size_bank, make_env
from frx.sim.wrench_task import WrenchTask
from frx.stages.evaluate import residual_net
from frx.stages.train_base import load_policy


def run(task: WrenchTask, base_dir: Path, bank: dict, phase: int, out_dir: Path, flow,
        ppo_cfg: ppo.PPOConfig, warmup_iters: int, iters: int, alpha: float, seed: int,
        net_sizes: dict, bank_size: int, shaping=None, checkpoint_every: int = 10,
        shaping_params=None, use_shaping: bool = False) -> dict:
    """`bank`: the phase's start states (state_io arrays), resampled to `bank_size`."""
    out_dir.mkdir(parents=True, exist_ok=True)
    policy, base_params = load_policy(task, flow, base_dir)
    bank = {k: jp.asarray(v) for k, v in fixed_size_bank(bank, bank_size, seed).items()}
    ctx = ResidualContext(base_params, wrist_trunk_params(base_params), bank, jp.asarray(phase, jp.int32),
                          shaping_params, jp.asarray(bool(use_shaping and shaping is not None)))
    net = residual_net(**net_sizes)
    env, update, tx = _programs(task, policy, net, ppo_cfg, alpha, shaping)
    ts = ppo.init(jax.random.PRNGKey(seed), env, net, ppo_cfg, ctx)
    opt = tx.init(ts.params)
    schedule = [("warmup", True)] * warmup_iters + [("joint", False)] * iters
    # Everything that shapes the trajectory except the iteration count (extending a run resumes it).
    fingerprint = hashlib.sha256(json.dumps(
        [dataclasses.asdict(ppo_cfg), warmup_iters, alpha, seed, net_sizes, bank_size, phase,
         bool(use_shaping and shaping is not None)], sort_keys=True, default=str).encode()).hexdigest()[:16]
    rows, done, prior_s = _resume(out_dir / "ckpt", fingerprint, (ts, opt))
    if done:
        ts, opt = checkpoints.load_state(out_dir / "ckpt", (ts, opt))
        print(f"train-residual phase {phase + 1}: resuming at iteration {done} of {len(schedule)}")
    parallel.check_batch(ppo_cfg.num_envs, "ppo.num_envs")
    ts, opt = ppo.shard(ts, ppo_cfg.num_envs), parallel.replicate(opt)
    # Frozen params and the start bank are shared by all envs: replicated, whatever their shapes.
    ts = ts._replace(env_state=ts.env_state._replace(ctx=parallel.replicate(ts.env_state.ctx)))
    t0 = time.time() - prior_s
    csv = out_dir / "curve.csv"
    csv.write_text(_CSV_HEADER + "".join(",".join(map(str, r)) + "\n" for r in rows))
    tb = SummaryWriter(str(out_dir / "tb"), purge_step=done or None)
    nan_total = float(sum(r[7] for r in rows if len(r) > 7))
    bar = tqdm(range(done, len(schedule)), desc=f"train-residual phase {phase + 1}", unit="it",
               initial=done, total=len(schedule))
    for k in bar:
        stage, critic_only = schedule[k]
        if k == warmup_iters:
            opt = tx.init(ts.params)  # joint training starts with fresh Adam moments
        new_ts, new_opt, m = update(ts, opt, critic_only)
        m = jax.tree.map(float, m)
        if not m.pop("finite"):
            last = checkpoints.load_meta(out_dir / "ckpt")
            kept = (f"the last good checkpoint (iteration {len(last['rows'])}) is intact in "
                    f"{out_dir / 'ckpt'}" if last else "no checkpoint had been written yet")
            tb.close()
            raise TrainingDiverged(
                f"train-residual phase {phase + 1}: iteration {k} gave a non-finite loss or parameters; "
                f"stopped before saving anything from it; {kept}. Lower ppo.lr or residual.alpha and re-run")
        ts, opt = new_ts, new_opt
        nan_total += m.get("nan_resets", 0.0)
        # Reward is beta in {0, 1} (constant) per episode, so mean return = success rate.
        row = [k, stage, m["mean_return"], m["episodes"], m["v_loss"], m.get("approx_kl", 0.0),
               round(time.time() - t0, 3), int(m.get("nan_resets", 0))]
        rows.append(row)
        with csv.open("a") as f:
            f.write(",".join(map(str, row)) + "\n")
        for name in ("mean_return", "episodes", "v_loss", "approx_kl", "nan_resets"):
            if name in m:
                tb.add_scalar(f"{stage}/{name}", m[name], k)
        bar.set_postfix(stage=stage, success=f"{m['mean_return']:.3f}", eps=int(m["episodes"]),
                        nan=int(nan_total))
        if (k + 1) % checkpoint_every == 0 or k + 1 == len(schedule):
            checkpoints.save_state(out_dir / "ckpt", (ts, opt), meta={
                "fingerprint": fingerprint, "rows": rows, "wall_s": time.time() - t0})
    tb.close()
    checkpoints.save(out_dir / "params", ts.params)
    joint = [r for r in rows if r[1] == "joint"]
    metrics = {"phase": phase + 1, "iterations": iters, "warmup_iterations": warmup_iters,
               "ppo": dataclasses.asdict(ppo_cfg), "alpha": alpha,
               "samples": (warmup_iters + iters) * ppo_cfg.num_envs * ppo_cfg.rollout_len,
               "final_success": float(np.mean([r[2] for r in joint[-5:]])) if joint else None,
               "wall_time_s": time.time() - t0, "resumed_at_iteration": done or None,
               "nan_resets": int(nan_total)}
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


@functools.cache  # phases (and reward kinds) with the same shapes share one traced program
def _programs(task: WrenchTask, policy, net, ppo_cfg: ppo.PPOConfig, alpha: float, shaping):
    env = make_env(task, policy, ppo_cfg.num_envs, alpha, shaping)
    update, tx = ppo.make_update(env, net, ppo_cfg)
    return env, update, tx


_CSV_HEADER = "iteration,stage,success_rate,episodes,v_loss,approx_kl,wall_s,nan_resets\n"

def _resume(ckpt: Path, fingerprint: str, like) -> tuple[list, int, float]:
    """(rows so far, iterations done, wall seconds spent) from a checkpoint of the same run."""
    meta = checkpoints.load_meta(ckpt)
    if meta is None:
        return [], 0, 0.0
    if meta["fingerprint"] != fingerprint:
        print(f"train-residual: {ckpt} is from a different configuration; starting afresh")
        return [], 0, 0.0
    return [list(r) for r in meta["rows"]], len(meta["rows"]), float(meta["wall_s"])
