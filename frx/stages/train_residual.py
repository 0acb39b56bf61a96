"""train-residual: PPO on a residual over the frozen base policy of one phase.

Critic-only warm-up (actor frozen, base actions only), then joint training. Reward is
beta_k(s') (constant) or beta_k(s') * p_phi(o') (foresight, next issue: pass `shaping`).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
from tqdm import tqdm

from frx import checkpoints
from frx.policies.encoder import wrist_trunk_params
from frx.rl import ppo
from frx.rl.residual_env import ResidualContext, fixed_size_bank, make_env, reset_bank
from frx.sim.wrench_task import WrenchTask
from frx.stages.evaluate import residual_net
from frx.stages.train_base import load_policy


def run(task: WrenchTask, base_dir: Path, bank: dict | None, phase: int, out_dir: Path, flow,
        ppo_cfg: ppo.PPOConfig, warmup_iters: int, iters: int, alpha: float, seed: int,
        net_sizes: dict, bank_size: int, shaping=None) -> dict:
    """`bank` None means GRASP: its start states are a bank of `bank_size` fresh resets."""
    out_dir.mkdir(parents=True, exist_ok=True)
    policy, base_params = load_policy(task, flow, base_dir)
    if bank is None:
        bank = reset_bank(task, jax.random.PRNGKey(seed + 7919), bank_size)
    bank = {k: jp.asarray(v) for k, v in fixed_size_bank(bank, bank_size, seed).items()}
    ctx = ResidualContext(base_params, wrist_trunk_params(base_params), bank, jp.asarray(phase, jp.int32))
    env = make_env(task, policy, ppo_cfg.num_envs, alpha, shaping)
    net = residual_net(**net_sizes)
    ts = ppo.init(jax.random.PRNGKey(seed), env, net, ppo_cfg, ctx)
    rows, t0 = [], time.time()
    csv = out_dir / "curve.csv"
    csv.write_text("iteration,stage,success_rate,episodes,v_loss,approx_kl,wall_s\n")
    update, tx = ppo.make_update(env, net, ppo_cfg)
    for stage, n, critic_only in (("warmup", warmup_iters, True), ("joint", iters, False)):
        opt = tx.init(ts.params)
        bar = tqdm(range(n), desc=f"train-residual phase {phase + 1} {stage}", unit="it")
        for _ in bar:
            ts, opt, m = update(ts, opt, critic_only)
            m = jax.tree.map(float, m)
            # Reward is beta in {0, 1} (constant) per episode, so mean return = success rate.
            row = (len(rows), stage, m["mean_return"], m["episodes"], m["v_loss"],
                   m.get("approx_kl", 0.0), time.time() - t0)
            rows.append(row)
            with csv.open("a") as f:
                f.write(",".join(str(x) for x in row) + "\n")
            bar.set_postfix(success=f"{m['mean_return']:.3f}", eps=int(m["episodes"]))
    checkpoints.save(out_dir / "params", ts.params)
    joint = [r for r in rows if r[1] == "joint"]
    metrics = {"phase": phase + 1, "iterations": iters, "warmup_iterations": warmup_iters,
               "ppo": dataclasses.asdict(ppo_cfg), "alpha": alpha,
               "samples": (warmup_iters + iters) * ppo_cfg.num_envs * ppo_cfg.rollout_len,
               "final_success": float(np.mean([r[2] for r in joint[-5:]])) if joint else None,
               "wall_time_s": time.time() - t0}
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics
