"""The base-policy recipe (frx.stages.train_base): it fits, it augments only in training, and the
weights it saves and loads are the EMA ones."""

import os
import signal

import jax
import jax.numpy as jp
import numpy as np
import pytest

from frx import checkpoints
from frx.errors import Stopped
from frx.policies.flow import FlowConfig
from frx.stages import train_base as tb

H, W, T, E = 16, 16, 4, 16
FLOW = FlowConfig(horizon=4, hidden=64, depth=2, steps=8)


def _synthetic():
    """Each episode shows a bright square whose position sets every action: a = (x, y, t/T, ...)
    in [-1, 1]. A policy must read the square's position from the image to act."""
    rng = np.random.default_rng(0)
    pos = rng.integers(2, 12, (E, 2))
    img = np.zeros((E, H, W, 3), np.uint8)
    for e, (y, x) in enumerate(pos):
        img[e, y:y + 3, x:x + 3] = 255
    xy = (pos - 7) / 5.0  # in [-1, 1]
    act = np.zeros((T, E, 7), np.float32)
    act[:, :, 0], act[:, :, 1] = xy[None, :, 1], xy[None, :, 0]
    act[:, :, 2] = (np.arange(T) / T)[:, None]
    arrays = {"action": jp.asarray(act), "phase": jp.zeros((T, E), jp.int32), "valid": jp.ones((T, E), bool)}
    t_idx, ep_idx = np.nonzero(np.ones((T, E), bool))
    frames = {"third": jp.asarray(img[ep_idx]), "wrist": jp.asarray(img[ep_idx]),
              "proprio": jp.asarray(np.stack([t_idx / T] * 8, 1).astype(np.float32))}
    table = {"t": t_idx.astype(np.int32), "ep": ep_idx.astype(np.int32)}
    return arrays, table, frames, act


def _group(recipes, n):
    return tb.Group([f"g{i}" for i in range(len(recipes))], np.zeros(len(recipes), int),
                    [np.arange(n, dtype=np.int32)] * len(recipes), list(recipes))


def test_recipe_fits_a_synthetic_image_to_chunk_task():
    arrays, table, frames, act = _synthetic()
    r = tb.Recipe(steps=400, batch=32, lr=3e-3, warmup=50, ema=0.99, shift=1, normalize=True)
    saved, metrics, _ = tb.train_group(FLOW, arrays, table, frames, _group([r], len(table["t"])), seed=0,
                                       chunk=200)
    # Measured (session 9, this CPU): mean loss 5.67 over the first 200 steps, 2.43 over the last.
    curve = metrics[0]["loss_curve"]
    assert curve[-1][1] < 3.0 and curve[-1][1] < 0.6 * curve[0][1], curve
    # Sampled chunks (EMA weights, no augmentation) put the square's position into the action:
    # half the error of a policy that ignores the image (measured 0.098 vs 0.30).
    pol = tb.make_policy(FLOW)
    first = np.arange(0, len(table["t"]), T)  # t = 0 of every episode
    obs = {k: v[first] for k, v in frames.items()}
    truth = act[0, table["ep"][first], :2]
    chunk = np.asarray(pol.sample_chunk(saved[0], obs, jax.random.PRNGKey(1)))
    blind = np.median(np.abs(truth - truth.mean(0)))
    assert np.median(np.abs(chunk[:, 0, :2] - truth)) < 0.5 * blind
    # The sampled-chunk error train-base reports says the same: the trained policy's bias on the
    # square-driven dims is well under a fresh policy's (measured 0.128 / 0.097 vs 0.768 / 0.460).
    rows = np.arange(len(table["t"]), dtype=np.int32)
    fresh = {"params": pol.init(jax.random.PRNGKey(3), {k: v[:1] for k, v in frames.items()})["params"],
             "norm": saved[0]["norm"]}
    trained, untrained = (tb.chunk_error(pol, v, frames, arrays, table, rows, 0, n=32)
                          for v in (saved[0], fresh))
    assert trained["frames"] == 32 and len(trained["bias"]) == len(trained["spread"]) == 7
    assert max(trained["bias"][:2]) < 0.6 * min(untrained["bias"][:2]), (trained, untrained)


def test_random_shift_is_training_only_and_identity_at_zero():
    img = jp.asarray(np.random.default_rng(1).integers(0, 255, (6, H, W, 3), np.uint8))
    key = jax.random.PRNGKey(0)
    np.testing.assert_array_equal(tb.random_shift(img, key, jp.asarray(0), 2), img)
    moved = np.asarray(tb.random_shift(img, key, jp.asarray(2), 2))
    assert (moved != np.asarray(img)).any(axis=(1, 2, 3)).mean() > 0.5
    # Sampling never augments: the same observation and key give the same chunk every time,
    # and it is the chunk of the un-shifted image.
    arrays, table, frames, _ = _synthetic()
    pol = tb.make_policy(FLOW)
    params = pol.init(jax.random.PRNGKey(0), {k: v[:1] for k, v in frames.items()})
    obs = {k: v[:4] for k, v in frames.items()}
    a = np.asarray(pol.sample_chunk(params, obs, key))
    b = np.asarray(pol.sample_chunk(params, obs, key))
    np.testing.assert_array_equal(a, b)
    shifted = dict(obs, third=tb.random_shift(obs["third"], key, jp.asarray(2), 2))
    assert not np.allclose(np.asarray(pol.sample_chunk(params, shifted, key)), a)
    # shift_views picks the views the shift moves: a wrist-only recipe leaves the fixed
    # third-person camera's pixels where they are.
    wrist_only = tb.Recipe(shift=2, shift_views="wrist")
    assert [wrist_only.view_shift(v) for v in ("third", "wrist")] == [0, 2]
    assert [tb.Recipe(shift=2).view_shift(v) for v in ("third", "wrist")] == [2, 2]
    third = jp.asarray(wrist_only.view_shift("third"))
    np.testing.assert_array_equal(tb.random_shift(img, key, third, 2), img)


# The EMA, normalisation and resume tests train one group shape (G = 2, same steps, batch,
# schedule and chunk): one compiled training program for the three (each is ~15 s on a CPU).
STEPS, BATCH, CHUNK = 40, 8, 10
RAW = tb.Recipe(steps=STEPS, batch=BATCH, lr=1e-3, ema=0.0)
EMA_NORM = tb.Recipe(steps=STEPS, batch=BATCH, lr=1e-3, ema=0.9, normalize=True)


def _train(arrays, table, frames, **kw):
    return tb.train_group(FLOW, arrays, table, frames, _group([RAW, EMA_NORM], len(table["t"])), seed=0,
                          chunk=CHUNK, **kw)


def test_ema_weights_are_saved_and_loaded(tmp_path):
    arrays, table, frames, _ = _synthetic()
    saved, _, raw = _train(arrays, table, frames)
    leaves = lambda t: jax.tree.leaves(t)  # noqa: E731
    # ema = 0 saves the raw weights; ema > 0 saves something else (the average).
    for s, r in zip(leaves(saved[0]["params"]), leaves(jax.tree.map(lambda x: x[0], raw)), strict=True):
        np.testing.assert_array_equal(s, r)
    diff = [float(jp.abs(s - r).max()) for s, r in
            zip(leaves(saved[1]["params"]), leaves(jax.tree.map(lambda x: x[1], raw)), strict=True)]
    assert max(diff) > 1e-4, max(diff)
    # What is loaded is exactly what was saved (EMA weights and the normalisation statistics).
    checkpoints.save(tmp_path / "params", saved[1])
    one = {k: v[:1] for k, v in frames.items()}
    like = jax.eval_shape(tb.make_policy(FLOW).init, jax.random.PRNGKey(0), one)
    back = checkpoints.load(tmp_path / "params", like)
    for s, r in zip(leaves(saved[1]), leaves(back), strict=True):
        np.testing.assert_array_equal(np.asarray(s), np.asarray(r))


def test_normalisation_statistics_come_from_the_data():
    arrays, table, frames, act = _synthetic()
    saved, _, _ = _train(arrays, table, frames)
    flat = act[table["t"], table["ep"]]
    np.testing.assert_allclose(np.asarray(saved[1]["norm"]["action_mean"]), flat.mean(0), atol=1e-5)
    np.testing.assert_allclose(np.asarray(saved[1]["norm"]["action_std"]), np.maximum(flat.std(0), 1e-2),
                               atol=1e-5)
    # A recipe without normalisation keeps the identity statistics.
    np.testing.assert_array_equal(np.asarray(saved[0]["norm"]["action_mean"]), np.zeros(7))
    np.testing.assert_array_equal(np.asarray(saved[0]["norm"]["action_std"]), np.ones(7))


def test_demo_frames_render_in_chunks_that_fit_the_device(task):
    """A render call's temporaries are what render_chunk budgets for (XLA's own count, on this
    backend's cast), and the chunk keeps them to a quarter of the device's memory: the fixed
    4,096 frames of before asked a 24 GB CPU for 48.7 GB at 64 x 64."""
    h, w = task.camera_config.height, task.camera_config.width
    s = task.batched.reset(jax.random.split(jax.random.PRNGKey(0), 8))
    arrays = {"qpos": s.data.qpos[None], "gripper": s.gripper[None], "variant": s.variant,
              "bolt_pos": s.bolt_pos, "mocap_pos": s.data.mocap_pos, "mocap_quat": s.data.mocap_quat}
    idx = jp.arange(8, dtype=jp.int32)
    temp = jax.jit(tb.render_batch, static_argnums=0).lower(task, s, arrays, idx * 0, idx).compile(
    ).memory_analysis().temp_size_in_bytes
    budget = tb.RENDER_BYTES_PER_PIXEL * 2 * h * w * 8
    assert 0.5 * budget < temp <= 1.1 * budget, (temp, budget)
    gib = 2 ** 30
    assert tb.render_chunk(64, 64, 24 * gib) == 512  # 6.1 GB of temporaries on this CI's 24 GB
    assert tb.render_chunk(64, 64, 60 * gib) == 1024  # an H100's JAX allocator limit
    assert tb.render_chunk(16, 16, 24 * gib) == 4096 and tb.render_chunk(64, 64, gib // 10) == 64
    for memory in (4 * gib, 24 * gib, 140 * gib):
        assert tb.render_chunk(64, 64, memory) * tb.RENDER_BYTES_PER_PIXEL * 2 * 64 * 64 <= memory / 4


def test_a_killed_training_resumes_from_its_checkpoint(tmp_path):
    """A run stopped after its checkpoint and started again ends where an uninterrupted run
    ends: same weights (exactly: the same program from the same state)."""
    arrays, table, frames, _ = _synthetic()
    whole, _, _ = _train(arrays, table, frames)

    class Killed(Exception):
        pass

    def kill_after_two(c, _):
        if c == 1:
            raise Killed

    ckpt = tmp_path / "ckpt"
    try:
        _train(arrays, table, frames, ckpt=ckpt, ckpt_every=2, on_chunk=kill_after_two)
    except Killed:
        pass
    meta = checkpoints.load_meta(ckpt)
    assert meta["chunks_done"] == 2 and meta["elapsed_s"] > 0
    resumed, metrics, _ = _train(arrays, table, frames, ckpt=ckpt, ckpt_every=2)
    assert [s for s, _ in metrics[0]["loss_curve"]] == [10, 20, 30, 40]
    # The time the killed call spent up to its checkpoint is carried into the resumed run's.
    assert metrics[0]["resumed_elapsed_s"] == pytest.approx(meta["elapsed_s"])
    for g in range(2):
        for a, b in zip(jax.tree.leaves(whole[g]), jax.tree.leaves(resumed[g]), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)


def test_sigterm_stops_training_after_the_chunk_with_its_checkpoint_saved(tmp_path):
    """A SIGTERM (the GPU driver's time limit) during the second chunk, with no periodic
    checkpoint due before the end: the chunk finishes, its checkpoint is written, the stage
    stops with Stopped, and the run started again ends with the uninterrupted run's weights."""
    arrays, table, frames, _ = _synthetic()
    whole, _, _ = _train(arrays, table, frames)
    before = signal.getsignal(signal.SIGTERM)

    def term_in_second(c, _):
        if c == 0:  # after chunk 1: the signal arrives while chunk 2 is under way
            os.kill(os.getpid(), signal.SIGTERM)

    ckpt = tmp_path / "ckpt"
    with pytest.raises(Stopped, match="after step 10 of 40"):
        _train(arrays, table, frames, ckpt=ckpt, ckpt_every=100, on_chunk=term_in_second)
    assert signal.getsignal(signal.SIGTERM) == before  # the handler lives only inside the loop
    assert checkpoints.load_meta(ckpt)["chunks_done"] == 1  # none was due: the stop wrote it
    resumed, metrics, _ = _train(arrays, table, frames, ckpt=ckpt, ckpt_every=100)
    assert [s for s, _ in metrics[0]["loss_curve"]] == [10, 20, 30, 40]
    for g in range(2):
        for a, b in zip(jax.tree.leaves(whole[g]), jax.tree.leaves(resumed[g]), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
