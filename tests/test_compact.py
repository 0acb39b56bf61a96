"""Per-env work done for the rows that need it (frx.compact) gives what doing it for every row
gives: the gathered, the whole-batch and the nothing-to-do branches, with a leading group axis;
the base's re-planning and the foresight reward on top of it."""

import jax
import jax.numpy as jp
import numpy as np

from frx import compact
from frx.policies import base
from frx.rl.residual_env import terminal_reward


def _reference(mask, current, new):
    return np.where(mask[..., None], new, current)


def test_update_rows_matches_computing_every_row_in_each_branch():
    G, B = 3, 8
    x = jp.arange(G * B * 2, dtype=jp.float32).reshape(G, B, 2)
    current = -jp.ones((G, B, 2))
    seen = []

    def compute(idx):  # the rows' new values, and which rows it was asked for
        seen.append(idx)
        return compact.gather(x, idx) * 10.0

    run = jax.jit(lambda m, cap: compact.update_rows(m, cap, current, compute), static_argnums=1)
    rng = np.random.default_rng(0)
    for most in (0, 1, 2, 3, 5, 8):  # rows per group that need it: none, within capacity, over
        mask = np.zeros((G, B), bool)
        for g in range(G):
            mask[g, rng.choice(B, size=max(0, most - g), replace=False)] = True
        for cap in (1, 2, 4, 8):
            out = np.asarray(run(jp.asarray(mask), cap))
            np.testing.assert_array_equal(out, _reference(mask, np.asarray(current), np.asarray(x) * 10))
    # Traced at `capacity` rows (in turns where more need it), the whole batch (idx None) only
    # when the capacity is the batch.
    assert {None if i is None else i.shape for i in seen} == {None, (G, 1), (G, 2), (G, 4)}
    assert len(seen) == 4  # once per program


def test_rows_where_lists_the_rows_then_fills_out_of_range():
    mask = jp.asarray([[True, False, True, False], [False, False, False, False]])
    np.testing.assert_array_equal(np.asarray(compact.rows_where(mask, 3)), [[0, 2, 4], [4, 4, 4]])
    # A scatter drops the fill rows; a gather reads the last row for them.
    tree = jp.arange(8.0).reshape(2, 4)
    idx = compact.rows_where(mask, 3)
    np.testing.assert_array_equal(np.asarray(compact.gather(tree, idx)), [[0, 2, 3], [7, 7, 7]])
    out = compact.scatter(tree, idx, jp.full((2, 3), -1.0))
    np.testing.assert_array_equal(np.asarray(out), [[-1, 1, -1, 3], [4, 5, 6, 7]])
    assert compact.capacity_for(512, 0.25) == 128 and compact.capacity_for(2, 0.25) == 1
    assert compact.capacity_for(7, 1.0) == 7


class _NoisyPolicy:
    """A chunk = the observation's value + the step plus noise from the key: rows that are
    re-planned from the same observation and key must get the same chunk."""

    horizon, action_dim = 5, 2

    def sample_chunk(self, params, obs, key):
        b = obs["x"].shape[0]
        noise = jax.random.normal(key, (b, self.horizon, self.action_dim))
        return obs["x"][:, None, None] * 100.0 + params + noise


def test_gathered_replanning_gives_each_env_the_chunk_planning_all_would():
    """Env chunks run out at scattered steps (as in training once episodes end at different
    times) and phases switch: act with 2 slots out of 12 (gathered where they suffice, whole
    batch where not) gives bit for bit the actions of act without slots, and asks the lazy
    observation for the re-planning rows only. Finished envs (`live` off) keep their chunk."""
    pol, B, T = _NoisyPolicy(), 12, 30
    rng = np.random.default_rng(1)
    xs = rng.normal(size=(T, B)).astype(np.float32)
    phases = np.cumsum(rng.random((T, B)) < 0.05, axis=0)  # a few switches
    live = np.ones((T, B), bool)
    live[20:, :3] = False

    asked = []

    def lazy(x):
        def rows(idx):
            asked.append(None if idx is None else idx.shape)
            return {"x": compact.gather(x, idx)}
        return rows

    step = {cap: jax.jit(lambda st, x, ph, lv, k, cap=cap: base.act(
        pol, 0.5, lazy(x) if cap else {"x": x}, ph, st, k, capacity=cap, live=lv)) for cap in (None, 2)}
    clock = jp.asarray(rng.integers(0, pol.horizon, B), jp.int32)  # spread, as after restarts
    out = {}
    for cap in (None, 2):
        st = base.initial_state(pol, B)._replace(index=clock, phase=jp.asarray(phases[0], jp.int32))
        acts = []
        for t in range(T):
            a, st = step[cap](st, jp.asarray(xs[t]), jp.asarray(phases[t], jp.int32), jp.asarray(live[t]),
                              jax.random.PRNGKey(t))
            acts.append(np.asarray(a))
        out[cap] = np.stack(acts)
    np.testing.assert_array_equal(out[2], out[None])
    assert (2,) in asked  # the gathered branch ran and read 2 rows only
    # A finished env plays out its chunk, then repeats the chunk's last action.
    h = pol.horizon
    assert np.all(out[2][20 + h:, :3] == out[2][20 + h - 1, :3])
    assert np.abs(np.diff(out[2][:20, 3:], axis=0)).max() > 0  # live ones go on re-planning
    # The noise is per env: the same observation gets different chunks in different envs, and
    # an env's chunk is the same sampled alone or with others.
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    both = base.per_row(pol.sample_chunk)(0.0, {"x": jp.zeros(4)}, keys)
    alone = base.per_row(pol.sample_chunk)(0.0, {"x": jp.zeros(1)}, keys[2:3])
    assert np.abs(np.asarray(both[0] - both[1])).min() > 0
    np.testing.assert_array_equal(np.asarray(alone[0]), np.asarray(both[2]))


def test_foresight_reward_scores_only_the_successful_rows_and_matches_the_whole_batch():
    G, B = 2, 8
    success = jp.zeros((G, B), bool).at[0, 3].set(True).at[1, 0].set(True).at[1, 6].set(True)
    p_of = jp.linspace(0.1, 0.9, G * B).reshape(G, B)

    def render(idx):
        return {"p": compact.gather(p_of, idx)}

    shaping = lambda params, imgs: imgs["p"] * params  # noqa: E731  (row-wise, like the predictor)
    whole = terminal_reward(success, shaping, 1.0, render)
    gathered = jax.jit(lambda s: terminal_reward(s, shaping, 1.0, render, capacity=2))(success)
    np.testing.assert_array_equal(np.asarray(gathered), np.asarray(whole))
    np.testing.assert_allclose(np.asarray(whole), np.where(np.asarray(success), np.asarray(p_of), 0.0),
                               rtol=1e-6)


def test_zero_length_leaves_pass_through():
    """MJX data has leaves with zero-length axes ([G, B, 0]): gather and scatter keep them."""
    tree = {"x": jp.ones((2, 4, 3)), "empty": jp.zeros((2, 4, 0))}
    mask = jp.asarray([[True, False, False, True], [False, True, False, False]])
    double = lambda idx: jax.tree.map(lambda v: v * 2, compact.gather(tree, idx))  # noqa: E731
    out = compact.update_rows(mask, 2, tree, double)
    assert out["empty"].shape == (2, 4, 0)
    np.testing.assert_array_equal(np.asarray(out["x"][..., 0]), np.where(np.asarray(mask), 2.0, 1.0))
