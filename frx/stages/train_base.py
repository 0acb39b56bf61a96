"""train-base: behaviour cloning of flow-matching chunk policies on the expert demonstrations.

One policy per phase (trained on that phase's steps of episodes that completed the phase) and
one end-to-end policy (all steps of fully successful episodes).

The recipe is what visual BC (Diffusion Policy, ACT, pi0) relies on: many passes over the data,
random-shift image augmentation (training only: the policy itself never augments), actions and
proprio normalised per dimension, a learning-rate warm-up and cosine decay, and an EMA of the
weights, which is what gets saved and evaluated.

Demos store states, not pixels. Every frame a policy trains on is rendered once into device
memory (`prerender`), so a training step is a gather + the network; the policies train as G
independent runs of one vmapped program (`train_group`): their own params, Adam state, EMA,
keys, samples and normalisation, the GPU busier with G x batch samples per step than with one
policy at a time. The same grouping trains recipe variants side by side (`frx ablate-base`):
augmentation, EMA and normalisation are per-group values, not program constants.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import time
import zlib
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jp
import numpy as np
import optax
from tqdm import tqdm

from frx import checkpoints, stopping
from frx.errors import Stopped
from frx.policies.encoder import VIEWS, BaseEncoder
from frx.policies.flow import FlowConfig, FlowPolicy, identity_norm
from frx.sim.wrench_task import EnvState, WrenchTask

E2E = "e2e"
POLICIES = (0, 1, 2, E2E)  # phase index (0-based) or the end-to-end policy


def policy_name(which: int | str) -> str:
    return E2E if which == E2E else f"phase_{which + 1}"


@functools.cache  # one policy object per config: programs built on it are shared across stages
def make_policy(flow: FlowConfig) -> FlowPolicy:
    return FlowPolicy(BaseEncoder, flow)


@dataclasses.dataclass(frozen=True)
class Recipe:
    """One policy's training recipe. `ema`, `shift(_views)` and `normalize` may differ inside a
    group."""

    steps: int = 3000
    batch: int = 256
    lr: float = 3e-4
    warmup: int = 0  # linear learning-rate warm-up steps, then cosine decay to 0
    ema: float = 0.0  # EMA decay of the saved weights (0: the raw weights)
    shift: int = 0  # random-shift augmentation: +-shift pixels (edge-padded crop), training only
    shift_views: str = "both"  # which views the shift moves: both, wrist or third
    normalize: bool = False  # per-dimension action/proprio normalisation from the data

    def view_shift(self, view: str) -> int:
        return self.shift if self.shift_views in ("both", view) else 0

    @staticmethod
    def from_config(b) -> Recipe:
        return Recipe(steps=int(b.steps), batch=int(b.batch), lr=float(b.lr), warmup=int(b.warmup),
                      ema=float(b.ema), shift=int(b.shift), shift_views=str(b.shift_views),
                      normalize=bool(b.normalize))


def policy_mask(demos: dict[str, np.ndarray], which: int | str) -> np.ndarray:
    """[T, E] bool: the (t, episode) steps policy `which` trains on."""
    phase, done = demos["phase"], demos["done"]
    final_phase = np.where(demos["success"], 3, phase[-1])  # phase reached at the end
    valid = ~done
    if which == E2E:
        return valid & demos["success"][None, :]
    return valid & (phase == which) & (final_phase[None, :] > which)


def demo_arrays(demos: dict[str, np.ndarray]) -> dict:
    """Device arrays of the demos that rendering and chunk targets read."""
    grip = np.concatenate([-np.ones_like(demos["action"][:1, :, 6]), demos["action"][:-1, :, 6]], 0)
    arrays = {k: jp.asarray(demos[k]) for k in ("qpos", "phase", "action", "variant", "mocap_pos",
                                                 "mocap_quat", "bolt_pos")}
    arrays["gripper"] = jp.asarray(grip)
    arrays["valid"] = jp.asarray(~demos["done"])
    return arrays


def render_batch(task: WrenchTask, template: EnvState, arrays: dict, t: jax.Array, ep: jax.Array):
    """Observations (both cameras + proprio) of stored demo states, one per (t, ep)."""

    def one(tmpl, t, ep):
        s = tmpl.replace(variant=arrays["variant"][ep], bolt_pos=arrays["bolt_pos"][ep],
                         gripper=arrays["gripper"][t, ep])
        d = s.data.replace(qpos=arrays["qpos"][t, ep], mocap_pos=arrays["mocap_pos"][ep],
                           mocap_quat=arrays["mocap_quat"][ep])
        s = task.derived(s.replace(data=d))
        imgs = task.images(s)
        return {"third": imgs["third"], "wrist": imgs["wrist"], "proprio": task.proprio(s)}

    return jax.vmap(one)(template, t, ep)


# The ray-cast renderer's temporaries per rendered frame pair and pixel (XLA:CPU, measured with
# `memory_analysis()`: 11.88 MB a pair at 64 x 64, linear in the frames and the pixels).
RENDER_BYTES_PER_PIXEL = 1_450


def device_memory() -> int:
    """Bytes the first device may allocate (a GPU's allocator limit; on the CPU, the RAM)."""
    stats = jax.devices()[0].memory_stats() or {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"])
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def render_chunk(height: int, width: int, memory: int, most: int = 4096, least: int = 64) -> int:
    """Frames per compiled render call: the largest power of two whose temporaries take at most
    a quarter of `memory` (4,096 at 64 x 64 wanted 48.7 GB, more than a 24 GB CPU has), in
    [least, most]."""
    fit = memory // 4 // (RENDER_BYTES_PER_PIXEL * 2 * height * width)
    return int(np.clip(2 ** int(np.log2(max(fit, 1))), least, most))


def prerender(task: WrenchTask, arrays: dict, t_idx: np.ndarray, ep_idx: np.ndarray,
              chunk: int | None = None) -> dict:
    """Every listed demo frame rendered once: {third, wrist: [N, H, W, 3] uint8, proprio [N, 8]}
    on the device. One compiled program (fixed chunk, the last one padded; by default as many
    frames as `render_chunk` lets the device hold)."""
    n = len(t_idx)
    if chunk is None:
        chunk = render_chunk(task.camera_config.height, task.camera_config.width, device_memory())
    chunk = max(1, min(chunk, n))
    template = jax.jit(jax.vmap(task.fresh))(jax.random.split(jax.random.PRNGKey(0), chunk))
    render = jax.jit(render_batch, static_argnums=0)
    parts = []
    for i in tqdm(range(0, n, chunk), desc="render demo frames", unit="chunk"):
        t = np.zeros(chunk, np.int32)
        ep = np.zeros(chunk, np.int32)
        m = min(chunk, n - i)
        t[:m], ep[:m] = t_idx[i:i + m], ep_idx[i:i + m]
        out = render(task, template, arrays, jp.asarray(t), jp.asarray(ep))
        parts.append(jax.tree.map(lambda x, m=m: x[:m], out))
    return jax.tree.map(lambda *xs: jp.concatenate(xs), *parts)


def chunk_targets(arrays: dict, t: jax.Array, ep: jax.Array, horizon: int, phase: jax.Array):
    """Action chunks from (t, ep) on, masked past the episode's end and, for a per-phase policy
    (phase >= 0; the end-to-end one passes -1), past the end of the phase."""
    T = arrays["phase"].shape[0]
    ts = jp.clip(t[:, None] + jp.arange(horizon)[None, :], 0, T - 1)
    acts = arrays["action"][ts, ep[:, None]]
    ok = arrays["valid"][ts, ep[:, None]] & (t[:, None] + jp.arange(horizon)[None, :] < T)
    ok = ok & ((phase < 0) | (arrays["phase"][ts, ep[:, None]] == phase))
    return jp.clip(acts, -1.0, 1.0), ok.astype(jp.float32)


def norm_stats(actions: np.ndarray, proprio: np.ndarray) -> dict:
    """Per-dimension mean/std (std floored: the binary gripper flag and near-constant dims)."""
    def ms(x):
        return jp.asarray(x.mean(0), jp.float32), jp.asarray(np.maximum(x.std(0), 1e-2), jp.float32)

    am, asd = ms(actions)
    pm, psd = ms(proprio)
    return {"action_mean": am, "action_std": asd, "proprio_mean": pm, "proprio_std": psd}


def random_shift(img: jax.Array, key: jax.Array, shift: jax.Array, pad: int) -> jax.Array:
    """DrQ-style augmentation: edge-pad by `pad` and crop back at an offset in [-shift, shift]
    (per image; shift = 0 is the identity). img [B, H, W, C]."""
    if pad == 0:
        return img
    b, h, w, c = img.shape
    padded = jp.pad(img, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    off = jax.random.randint(key, (b, 2), pad - shift, pad + shift + 1)

    def crop(x, o):
        return jax.lax.dynamic_slice(x, (o[0], o[1], 0), (h, w, c))

    return jax.vmap(crop)(padded, off)


def _schedule(recipe: Recipe, steps: int):
    if recipe.warmup > 0:
        return optax.warmup_cosine_decay_schedule(0.0, recipe.lr, min(recipe.warmup, steps - 1) or 1,
                                                  max(steps, 2))
    return optax.cosine_decay_schedule(recipe.lr, steps)


@dataclasses.dataclass
class Group:
    """G policies trained side by side: per-group phase id, sample indices into the frame
    table, and recipe values that may differ per group (ema, shift, shift_views, normalize)."""

    names: list[str]
    phase_ids: np.ndarray  # [G] int: 0..2, or -1 for end-to-end
    rows: list[np.ndarray]  # per group: frame-table rows it samples from
    recipes: list[Recipe]


def train_group(flow: FlowConfig, arrays: dict, table: dict, frames: dict, group: Group, seed: int,
                chunk: int = 250, on_chunk=None, ckpt: Path | None = None,
                ckpt_every: int = 8, clock: float | None = None) -> tuple[list[Any], list[dict], Any]:
    """Train the group's policies; returns each policy's saved variables (EMA weights + its
    normalisation), its metrics, and the raw final weights ([G, ...]). `table` = {"t", "ep"}:
    [N] of the frame rows; `frames` = prerender's output for them (or any images + proprio).

    With `ckpt`, the whole training state is saved there every `ckpt_every` chunks, and a run
    with the same group, recipes and seed resumes from it (a call killed at a device time limit
    loses at most `ckpt_every` chunks). `clock`: when the caller's run began (default: now); a
    checkpoint records the time spent since then plus what the run it resumed had recorded, and
    each policy's metrics carry that as `resumed_elapsed_s` (`run` adds it to its own time for
    `wall_time_total_s`; the chunks a cut call did after its last checkpoint are not in it: they
    are done again)."""
    policy = make_policy(flow)
    G = len(group.names)
    base = group.recipes[0]
    for r in group.recipes:
        if (r.steps, r.batch, r.lr, r.warmup) != (base.steps, base.batch, base.lr, base.warmup):
            raise ValueError("a group shares steps, batch, lr and warm-up; ema/shift/normalize "
                             "may differ")
    batch, chunk = base.batch, max(1, min(chunk, base.steps))
    n_chunks = -(-base.steps // chunk)
    steps = n_chunks * chunk  # rounded up to whole compiled chunks
    pad = max(r.shift for r in group.recipes)

    n_rows = np.array([len(r) for r in group.rows], np.int32)
    if (n_rows == 0).any():
        raise ValueError(f"no demonstration steps for base policy {group.names[int(np.argmin(n_rows))]!r}")
    rows = np.zeros((G, int(n_rows.max())), np.int32)
    for g, r in enumerate(group.rows):
        rows[g, :len(r)] = r
    t_tab, ep_tab = np.asarray(table["t"]), np.asarray(table["ep"])
    norms = []
    for g, r in enumerate(group.rows):
        if group.recipes[g].normalize:
            acts = np.asarray(arrays["action"])[t_tab[r], ep_tab[r]].clip(-1, 1)
            norms.append(norm_stats(acts, np.asarray(frames["proprio"])[r]))
        else:
            norms.append(identity_norm(flow.action_dim))
    stack = lambda xs: jax.tree.map(lambda *a: jp.stack(a), *xs)  # noqa: E731
    norm = stack(norms)

    keys = jax.random.split(jax.random.PRNGKey(seed), G)
    obs0 = {"third": frames["third"][:1], "wrist": frames["wrist"][:1], "proprio": frames["proprio"][:1]}
    params = jax.vmap(lambda k: policy.init(k, obs0)["params"])(keys)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(_schedule(base, steps)))
    opt_state = jax.vmap(opt.init)(params)
    ema_decay = jp.asarray([r.ema for r in group.recipes], jp.float32)
    shifts = {v: jp.asarray([r.view_shift(v) for r in group.recipes], jp.int32) for v in VIEWS}
    state = (params, opt_state, params, jp.zeros((), jp.int32), keys)
    consts = (jp.asarray(rows), jp.asarray(n_rows), jp.asarray(group.phase_ids, jp.int32), norm,
              ema_decay, shifts)
    tab = {"t": jp.asarray(t_tab), "ep": jp.asarray(ep_tab)}

    def loss_one(p, nrm, key, rows_g, n_g, phase_g, shift_g, frames, arrays, tab):
        k_i, k_a, k_b, k_l = jax.random.split(key, 4)
        sel = rows_g[jax.random.randint(k_i, (batch,), 0, n_g)]
        obs = {v: random_shift(frames[v][sel], k, shift_g[v], pad)
               for v, k in zip(VIEWS, (k_a, k_b), strict=True)}
        obs["proprio"] = frames["proprio"][sel]
        acts, mask = chunk_targets(arrays, tab["t"][sel], tab["ep"][sel], flow.horizon, phase_g)
        return policy.loss({"params": p, "norm": nrm}, obs, acts, mask, k_l)

    # Frames, demo arrays and the table are arguments (not closure constants): one program for
    # any demo set of the same shapes.
    @jax.jit
    def run_chunk(state, consts, frames, arrays, tab):
        rows_d, n_d, ph_d, nrm, decay, sh = consts

        def body(state, _):
            params, opt_state, ema, i, keys = state
            split = jax.vmap(lambda k: jax.random.split(k))(keys)
            keys, k_step = split[:, 0], split[:, 1]
            loss, grads = jax.vmap(jax.value_and_grad(loss_one),
                                   in_axes=(0, 0, 0, 0, 0, 0, 0, None, None, None))(
                params, nrm, k_step, rows_d, n_d, ph_d, sh, frames, arrays, tab)
            updates, opt_state = jax.vmap(opt.update)(grads, opt_state, params)
            params = optax.apply_updates(params, updates)
            d = jp.minimum(decay, (1.0 + i) / (10.0 + i))  # EMA warm-up, as in Diffusion Policy
            ema = jax.tree.map(lambda e, p: d.reshape((-1,) + (1,) * (p.ndim - 1)) * e
                               + (1 - d.reshape((-1,) + (1,) * (p.ndim - 1))) * p, ema, params)
            return (params, opt_state, ema, i + 1, keys), loss

        return jax.lax.scan(body, state, None, length=chunk)

    losses, t0, start, prior = [], time.time(), 0, 0.0
    clock = t0 if clock is None else clock
    # What a checkpoint must match to be resumed: the same group trained the same way.
    ident = {"names": group.names, "recipes": [dataclasses.asdict(r) for r in group.recipes],
             "rows": [int(n) for n in n_rows], "seed": seed, "chunk": chunk, "steps": steps,
             "table": zlib.crc32(t_tab.tobytes() + ep_tab.tobytes())}
    meta = checkpoints.load_meta(ckpt) if ckpt is not None else None
    if meta is not None and meta.get("ident") == ident:
        state = checkpoints.load_state(ckpt, state)
        start = int(meta["chunks_done"])
        losses = [(s_, np.asarray(v, np.float32)) for s_, v in meta["losses"]]
        prior = float(meta.get("elapsed_s", 0.0))
        print(f"train-base: resumed from {ckpt} at step {start * chunk} of {steps}", flush=True)
    bar = tqdm(range(start, n_chunks), desc=f"train-base {'+'.join(group.names)}", unit=f"x{chunk} steps")
    def save(c: int, state) -> None:
        checkpoints.save_state(ckpt, state, {"ident": ident, "chunks_done": c + 1,
                                             "losses": [(s_, v.tolist()) for s_, v in losses],
                                             "elapsed_s": prior + time.time() - clock})

    with stopping.on_sigterm(enabled=ckpt is not None) as stop:  # without a checkpoint: die
        for c in bar:
            state, loss = run_chunk(state, consts, frames, arrays, tab)
            lc = np.asarray(loss)  # [chunk, G]
            losses.append(((c + 1) * chunk, lc.mean(0)))
            bar.set_postfix(loss=" ".join(f"{v:.3f}" for v in lc[-1]))
            more = c + 1 < n_chunks
            due = ckpt is not None and more and ((c + 1) % ckpt_every == 0 or stop.requested)
            if due:
                save(c, state)
            if on_chunk is not None:  # after the chunk (and its checkpoint) is done
                on_chunk(c, time.time() - t0)
            if stop.requested and more:  # (a signal during on_chunk has no checkpoint yet)
                if not due:
                    save(c, state)
                raise Stopped(f"train-base {'+'.join(group.names)}: stopped by SIGTERM after step "
                              f"{(c + 1) * chunk} of {steps}, its checkpoint saved; the same command "
                              "resumes there")
    wall = time.time() - t0
    raw, _, ema, _, _ = state
    saved, metrics = [], []
    for g, name in enumerate(group.names):
        take = lambda x, g=g: x[g]  # noqa: E731
        saved.append({"params": jax.tree.map(take, ema), "norm": jax.tree.map(take, norm)})
        metrics.append({"policy": name, "steps": steps, "batch": batch, "samples": int(n_rows[g]),
                        "recipe": dataclasses.asdict(group.recipes[g]),
                        "final_loss": float(losses[-1][1][g]), "wall_time_s": wall, "group_size": G,
                        "resumed_elapsed_s": prior,
                        "loss_curve": [(s, float(v[g])) for s, v in losses]})
    return saved, metrics, raw


@functools.cache
def _draws(policy: FlowPolicy, samples: int):
    """jit(variables, obs, key) -> [samples, B, H, A]: independent chunk draws per observation."""
    return jax.jit(lambda v, obs, key: jax.vmap(lambda k: policy.sample_chunk(v, obs, k))(
        jax.random.split(key, samples)))


def chunk_error(policy: FlowPolicy, variables: Any, frames: dict, arrays: dict, table: dict,
                rows: np.ndarray, phase: int, seed: int = 0, n: int = 256, samples: int = 4) -> dict:
    """How closely the policy's sampled chunks follow the demonstrations on its own training
    frames: per action dimension, the `bias` (the mean of `samples` draws against the demo
    chunk, RMS over frames and chunk steps) and the `spread` (the draws' std, RMS), in action
    units, over `n` frames drawn from `rows` (`phase` as `chunk_targets` takes it). A policy
    that fails in closed loop with small values here drifts off the demonstrations' states; one
    with large values has not fitted them (NOTES.md, session 19: chunk jitter, grip flicker)."""
    # Draws of the learned distribution whatever `sampling.noise` rolls out with (train-base's
    # outputs do not depend on that key).
    policy = make_policy(dataclasses.replace(policy.cfg, noise=1.0))
    rng = np.random.default_rng(seed)
    sel = np.sort(rng.choice(rows, min(n, len(rows)), replace=False))
    obs = {k: frames[k][sel] for k in ("third", "wrist", "proprio")}
    t, ep = np.asarray(table["t"])[sel], np.asarray(table["ep"])[sel]
    acts, mask = chunk_targets(arrays, jp.asarray(t), jp.asarray(ep), policy.horizon, jp.asarray(phase))
    draws = np.asarray(_draws(policy, samples)(variables, obs, jax.random.PRNGKey(seed)))
    acts, w = np.asarray(acts), np.asarray(mask)[..., None]
    rms = lambda x: np.sqrt((x ** 2 * w).sum((0, 1)) / max(w.sum(), 1.0))  # noqa: E731
    return {"bias": rms(draws.mean(0) - acts).tolist(), "spread": rms(draws.std(0)).tolist(),
            "frames": int(len(sel)), "samples": samples}


def error_summary(err: dict) -> str:
    """'pos 0.012 rot 0.034 grip 0.300' (RMS over each action group's dims)."""
    b = np.asarray(err["bias"])
    groups = (("pos", b[:3]), ("rot", b[3:6]), ("grip", b[6:]))
    return " ".join(f"{g} {np.sqrt((x ** 2).mean()):.3f}" for g, x in groups)


def frame_table(demos: dict[str, np.ndarray], policies=POLICIES) -> tuple[dict, list[np.ndarray]]:
    """The (t, episode) steps any of `policies` trains on, once each, and each policy's rows."""
    masks = [policy_mask(demos, w) for w in policies]
    union = np.logical_or.reduce(masks)
    t_idx, ep_idx = np.nonzero(union)
    row_of = np.full(union.shape, -1, np.int64)
    row_of[t_idx, ep_idx] = np.arange(len(t_idx))
    rows = [row_of[m].astype(np.int32) for m in masks]
    return {"t": t_idx.astype(np.int32), "ep": ep_idx.astype(np.int32)}, rows


def run(task: WrenchTask, demos: dict[str, np.ndarray], cfg, out_dir: Path) -> dict:
    """All four base policies (phases 1-3 and end-to-end) as one group; each saved under
    out_dir/<name>/ (params = EMA weights + normalisation, params_raw = the weights without
    EMA, loss.csv, metrics.json)."""
    t0 = time.time()
    out_dir.mkdir(parents=True, exist_ok=True)
    from frx.build import flow_config

    flow, recipe = flow_config(cfg), Recipe.from_config(cfg.base)
    arrays = demo_arrays(demos)
    table, rows = frame_table(demos)
    frames = prerender(task, arrays, table["t"], table["ep"])
    jax.block_until_ready(frames)
    t_render = time.time() - t0
    group = Group(names=[policy_name(w) for w in POLICIES],
                  phase_ids=np.array([-1 if w == E2E else w for w in POLICIES]), rows=rows,
                  recipes=[recipe] * len(POLICIES))
    saved, metrics, raw = train_group(flow, arrays, table, frames, group, int(cfg.seed),
                                      chunk=int(cfg.base.chunk), ckpt=out_dir / "ckpt",
                                      ckpt_every=int(cfg.base.checkpoint_every), clock=t0)
    out = {"frames": int(len(table["t"])), "render_s": t_render, "policies": {}}
    policy = make_policy(flow)
    for g, (name, params, m) in enumerate(zip(group.names, saved, metrics, strict=True)):
        d = out_dir / name
        d.mkdir(parents=True, exist_ok=True)
        checkpoints.save(d / "params", params)
        # The raw (non-EMA) weights too: `ablate-base` measures what the EMA bought from them.
        checkpoints.save(d / "params_raw", {"params": jax.tree.map(lambda x, g=g: x[g], raw),
                                            "norm": params["norm"]})
        # Measured once the weights are on disk: a failure here loses no training.
        m["chunk_error"] = chunk_error(policy, params, frames, arrays, table, rows[g],
                                       int(group.phase_ids[g]), seed=int(cfg.seed))
        curve = m.pop("loss_curve")
        (d / "loss.csv").write_text("step,loss\n" + "".join(f"{s},{v}\n" for s, v in curve))
        (d / "metrics.json").write_text(json.dumps(m, indent=2))
        out["policies"][name] = m
    out["wall_time_s"] = time.time() - t0
    # Across the calls a resumed run took (what each kept; 0 resumed: this call's time).
    out["resumed_elapsed_s"] = metrics[0]["resumed_elapsed_s"]
    out["wall_time_total_s"] = out["wall_time_s"] + out["resumed_elapsed_s"]
    (out_dir / "metrics.json").write_text(json.dumps(out, indent=2))
    shutil.rmtree(out_dir / "ckpt", ignore_errors=True)  # the policies are saved: nothing to resume
    return out


def stage(job) -> dict:
    """The pipeline's entry (frx.pipeline): the demos in, the four policies out."""
    from frx.sim import state_io

    if job.force:  # afresh: no resuming from an earlier run's checkpoint
        shutil.rmtree(job.out / "ckpt", ignore_errors=True)
    m = run(job.task, state_io.load(job.path("demos/demos.npz")), job.cfg, job.out)
    for name, pm in m["policies"].items():
        print(f"train-base {name}: {pm['samples']} samples, {pm['steps']} steps, final loss "
              f"{pm['final_loss']:.4f}, sampled-chunk bias {error_summary(pm['chunk_error'])}")
    print(f"train-base: {m['frames']} demo frames rendered in {m['render_s']:.1f}s, "
          f"{m['wall_time_s']:.1f}s in all")
    return {name: {"final_loss": pm["final_loss"]} for name, pm in m["policies"].items()}


def load_policy(task: WrenchTask, flow: FlowConfig, path: Path, which: str = "params"):
    """(policy, variables) of a trained base, restored onto the structure of a fresh init
    (`which="params_raw"`: its weights without EMA)."""
    policy = make_policy(flow)
    return policy, checkpoints.load(path / which, variables_like(task, flow))


@functools.cache  # a structure, traced once per process: every base restore needs it (~0.4 s a trace)
def variables_like(task: WrenchTask, flow: FlowConfig):
    """The structure (shapes and dtypes, no values) of a base policy's saved variables."""
    hw = (1, task.camera_config.height, task.camera_config.width, 3)
    obs = {"third": jp.zeros(hw, jp.uint8), "wrist": jp.zeros(hw, jp.uint8), "proprio": jp.zeros((1, 8))}
    return jax.eval_shape(make_policy(flow).init, jax.random.PRNGKey(0), obs)
