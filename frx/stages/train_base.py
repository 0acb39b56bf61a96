"""train-base: behaviour cloning of flow-matching chunk policies on the expert demonstrations.

One policy per phase (trained on that phase's steps of episodes that completed the phase) and
one end-to-end policy (all steps of fully successful episodes). Demos store states, not
pixels; each training batch is rendered on the device from the stored states.
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
import optax
from mujoco import mjx
from tqdm import tqdm

from frx import checkpoints
from frx.policies.encoder import BaseEncoder
from frx.policies.flow import FlowConfig, FlowPolicy
from frx.sim.wrench_task import EnvState, WrenchTask, full_precision

E2E = "e2e"


@functools.cache  # one policy object per config: programs built on it are shared across stages
def make_policy(flow: FlowConfig) -> FlowPolicy:
    return FlowPolicy(BaseEncoder, flow)


def demo_arrays(demos: dict[str, np.ndarray], which: int | str) -> tuple[dict, np.ndarray]:
    """Device arrays of the demos and the (t, episode) pairs a policy trains on."""
    phase, done = demos["phase"], demos["done"]
    final_phase = np.where(demos["success"], 3, phase[-1])  # phase reached at the end
    valid = ~done
    if which == E2E:
        mask = valid & demos["success"][None, :]
    else:
        mask = valid & (phase == which) & (final_phase[None, :] > which)
    t_idx, ep_idx = np.nonzero(mask)
    grip = np.concatenate([-np.ones_like(demos["action"][:1, :, 6]), demos["action"][:-1, :, 6]], 0)
    arrays = {k: jp.asarray(demos[k]) for k in ("qpos", "phase", "action", "variant", "mocap_pos",
                                                 "mocap_quat", "bolt_pos")}
    arrays["gripper"] = jp.asarray(grip)
    arrays["valid"] = jp.asarray(valid)
    return arrays, np.stack([t_idx, ep_idx], 1).astype(np.int32)


def render_batch(task: WrenchTask, template: EnvState, arrays: dict, t: jax.Array, ep: jax.Array):
    """Observations (both cameras + proprio) of stored demo states, one per (t, ep)."""

    def one(tmpl, t, ep):
        s = tmpl.replace(variant=arrays["variant"][ep], bolt_pos=arrays["bolt_pos"][ep],
                         gripper=arrays["gripper"][t, ep])
        model = task.model_of(s)
        d = s.data.replace(qpos=arrays["qpos"][t, ep], mocap_pos=arrays["mocap_pos"][ep],
                           mocap_quat=arrays["mocap_quat"][ep])
        d = full_precision(lambda: mjx.camlight(model, mjx.kinematics(model, d)))()
        s = s.replace(data=d)
        imgs = task.images(s)
        return {"third": imgs["third"], "wrist": imgs["wrist"], "proprio": task.proprio(s)}

    return jax.vmap(one)(template, t, ep)


def chunk_targets(arrays: dict, t: jax.Array, ep: jax.Array, horizon: int, phase: jax.Array):
    """Action chunks from (t, ep) on, masked past the episode's end and, for a per-phase policy
    (phase >= 0; the end-to-end one passes -1), past the end of the phase."""
    T = arrays["phase"].shape[0]
    ts = jp.clip(t[:, None] + jp.arange(horizon)[None, :], 0, T - 1)
    acts = arrays["action"][ts, ep[:, None]]
    ok = arrays["valid"][ts, ep[:, None]] & (t[:, None] + jp.arange(horizon)[None, :] < T)
    ok = ok & ((phase < 0) | (arrays["phase"][ts, ep[:, None]] == phase))
    return jp.clip(acts, -1.0, 1.0), ok.astype(jp.float32)


def train_one(task: WrenchTask, demos: dict, which: int | str, flow: FlowConfig, steps: int,
              batch: int, lr: float, seed: int, out_dir: Path) -> dict:
    policy = make_policy(flow)
    arrays, pairs = demo_arrays(demos, which)
    if len(pairs) == 0:
        raise ValueError(f"no demonstration steps for base policy {which!r}")
    # Padded to a fixed length (all steps of all demos) so every policy has the same shapes.
    n_pairs = jp.asarray(len(pairs), jp.int32)
    pad = np.zeros((arrays["phase"].size, 2), np.int32)
    pad[:len(pairs)] = pairs
    pairs_dev = jp.asarray(pad)
    phase_id = jp.asarray(-1 if which == E2E else which, jp.int32)
    template = task.batched.reset(jax.random.split(jax.random.PRNGKey(0), batch))
    key = jax.random.PRNGKey(seed)
    first = pairs_dev[jp.arange(batch) % len(pairs)]
    obs0 = jax.jit(render_batch, static_argnums=0)(task, template, arrays, first[:, 0], first[:, 1])
    params = jax.jit(policy.init)(key, obs0)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(optax.cosine_decay_schedule(lr, steps)))
    opt_state = opt.init(params)

    # Demo arrays are arguments, not closed-over constants: the four policies share one program.
    @jax.jit
    def step(params, opt_state, key, arrays, pairs_dev, n_pairs, phase_id, template):
        k_idx, k_loss = jax.random.split(key)
        sel = pairs_dev[jax.random.randint(k_idx, (batch,), 0, n_pairs)]
        obs = render_batch(task, template, arrays, sel[:, 0], sel[:, 1])
        acts, mask = chunk_targets(arrays, sel[:, 0], sel[:, 1], flow.horizon, phase_id)
        loss, grads = jax.value_and_grad(policy.loss)(params, obs, acts, mask, k_loss)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    losses, t0 = [], time.time()
    bar = tqdm(range(steps), desc=f"train-base {which}", unit="step")
    for i in bar:
        key, k = jax.random.split(key)
        params, opt_state, loss = step(params, opt_state, k, arrays, pairs_dev, n_pairs, phase_id, template)
        if i % 50 == 0 or i == steps - 1:
            losses.append((i, float(loss)))
            bar.set_postfix(loss=f"{float(loss):.4f}")
    checkpoints.save(out_dir / "params", params)
    metrics = {"policy": str(which), "steps": steps, "batch": batch, "samples": int(len(pairs)),
               "final_loss": losses[-1][1], "wall_time_s": time.time() - t0}
    (out_dir / "loss.csv").write_text("step,loss\n" + "".join(f"{s},{v}\n" for s, v in losses))
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def run(task: WrenchTask, demos: dict, cfg, out_dir: Path) -> dict:
    """`frx train-base`: every base policy of the config `cfg` (the full resolved config) from
    the demonstrations, each into `out_dir/<name>`: one per phase, then the end-to-end one.
    Returns {name: that policy's metrics}."""
    from frx.build import flow_config

    b, out = cfg.base, {}
    for which in (0, 1, 2, E2E):
        name = f"phase_{which + 1}" if which != E2E else E2E
        m = train_one(task, demos, which, flow_config(cfg), int(b.steps), int(b.batch), float(b.lr),
                      int(cfg.seed), out_dir / name)
        print(f"train-base {name}: {m['samples']} samples, final loss {m['final_loss']:.4f}, "
              f"{m['wall_time_s']:.1f}s")
        out[name] = m
    return out


def stage(job) -> dict:
    """The pipeline's entry (frx.pipeline): the demos in, the four policies out."""
    from frx.sim import state_io

    run(job.task, state_io.load(job.path("demos/demos.npz")), job.cfg, job.out)
    return {}


def load_policy(task: WrenchTask, flow: FlowConfig, path: Path):
    """(policy, params) of a trained base, restored onto the structure of a fresh init."""
    policy = make_policy(flow)
    hw = (1, task.camera_config.height, task.camera_config.width, 3)
    obs = {"third": jp.zeros(hw, jp.uint8), "wrist": jp.zeros(hw, jp.uint8), "proprio": jp.zeros((1, 8))}
    like = jax.eval_shape(policy.init, jax.random.PRNGKey(0), obs)
    return policy, checkpoints.load(path / "params", like)

