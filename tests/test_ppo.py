"""PPO pieces against references: GAE vs NumPy, LSTM resets, warm-up freezing, and learning."""

import functools

import jax
import jax.numpy as jp
import numpy as np
import pytest

from frx.rl import ppo
from frx.rl.gae import gae
from frx.rl.networks import ActorCritic, MLPTorso, RecurrentNet


def _gae_numpy(r, v, d, last, gamma, lam):
    T, B = r.shape
    adv = np.zeros((T, B))
    nxt_adv = np.zeros(B)
    for t in reversed(range(T)):
        nxt_v = last if t == T - 1 else v[t + 1]
        live = 1.0 - d[t]
        delta = r[t] + gamma * nxt_v * live - v[t]
        nxt_adv = delta + gamma * lam * live * nxt_adv
        adv[t] = nxt_adv
    return adv, adv + v


def test_gae_matches_numpy_reference():
    rng = np.random.default_rng(0)
    T, B = 37, 5
    r, v, last = rng.normal(size=(T, B)), rng.normal(size=(T, B)), rng.normal(size=B)
    d = rng.random((T, B)) < 0.15
    adv, ret = gae(jp.asarray(r), jp.asarray(v), jp.asarray(d), jp.asarray(last), 0.97, 0.9)
    ref_adv, ref_ret = _gae_numpy(r, v, d.astype(float), last, 0.97, 0.9)
    np.testing.assert_allclose(np.asarray(adv), ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ret), ref_ret, rtol=1e-5, atol=1e-5)


def test_lstm_state_resets_at_episode_start():
    net = RecurrentNet(3, torso=functools.partial(MLPTorso, (8,)), lstm_sizes=(16, 16), mlp_sizes=(16,))
    T, B, k = 10, 2, 6
    xs = jax.random.normal(jax.random.PRNGKey(0), (T, B, 4))
    carry = tuple((jp.ones((B, 16)), jp.ones((B, 16))) for _ in range(2))
    starts = jp.zeros((T, B), bool).at[k].set(True)
    params = net.init(jax.random.PRNGKey(1), carry, xs, starts)
    out, _ = net.apply(params, carry, xs, starts)
    # A fresh run of the tail from a zero carry must give the same outputs after the boundary.
    fresh, _ = net.apply(params, carry, xs[k:], jp.ones((T - k, B), bool).at[1:].set(False))
    np.testing.assert_allclose(np.asarray(out[k:]), np.asarray(fresh), atol=1e-6)
    # ...and the boundary really matters: without it the tail differs.
    no_reset, _ = net.apply(params, carry, xs, jp.zeros((T, B), bool))
    assert np.abs(np.asarray(no_reset[k:] - out[k:])).max() > 1e-3


# A small continuous-control problem: a 2-D point must reach a random goal in 16 steps.
# Reward -|x - g| per step; return of doing nothing is about -16 * E|g| ~ -9.
HORIZON = 16


def _reach_env(num_envs: int) -> ppo.Env:
    def new(key):
        kg, kx = jax.random.split(key)
        return {"x": jax.random.uniform(kx, (num_envs, 2), minval=-0.2, maxval=0.2),
                "g": jax.random.uniform(kg, (num_envs, 2), minval=-1.0, maxval=1.0),
                "t": jp.zeros(num_envs, jp.int32)}

    obs = lambda s: jp.concatenate([s["x"], s["g"]], -1)  # noqa: E731

    def reset(key, ctx):
        s = new(key)
        return s, obs(s)

    def step(s, a, key):
        x = s["x"] + 0.15 * jp.clip(a, -1.0, 1.0)
        r = -jp.linalg.norm(x - s["g"], axis=-1)
        t = s["t"] + 1
        done = t >= HORIZON
        fresh = new(key)
        nxt = {"x": jp.where(done[:, None], fresh["x"], x), "g": jp.where(done[:, None], fresh["g"], s["g"]),
               "t": jp.where(done, 0, t)}
        return nxt, obs(nxt), r, done

    return ppo.Env(reset, step)


def _small_net():
    return ActorCritic(2, torso=functools.partial(MLPTorso, (64,)), lstm_sizes=(64, 64),
                       mlp_sizes=(64, 64), init_log_std=-0.7)


# One config for every test here: the ungrouped update is one compiled program (same env, net
# and config) for the warm-up, learning and grouped tests.
SMALL = ppo.PPOConfig(num_envs=64, rollout_len=32, epochs=4, minibatches=4, lr=1e-3, gamma=0.9,
                      lam=0.9, ent_coef=0.0)


def test_critic_only_warmup_freezes_actor_and_trains_critic():
    cfg = SMALL
    env, net = _reach_env(cfg.num_envs), _small_net()
    ts = ppo.init(jax.random.PRNGKey(0), env, net, cfg)
    update, tx = ppo.make_update(env, net, cfg)
    before = ts.params
    opt = tx.init(ts.params)
    for _ in range(2):
        ts, opt, _ = update(ts, opt, True)
    actor_b, actor_a = before["params"]["actor"], ts.params["params"]["actor"]
    for a, b in zip(jax.tree.leaves(actor_a), jax.tree.leaves(actor_b), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    assert np.array_equal(np.asarray(before["params"]["log_std"]), np.asarray(ts.params["params"]["log_std"]))
    diff = [np.abs(np.asarray(a) - np.asarray(b)).max() for a, b in zip(
        jax.tree.leaves(ts.params["params"]["critic"]), jax.tree.leaves(before["params"]["critic"]),
        strict=True)]
    assert max(diff) > 1e-4


def test_ppo_learns_point_reaching():
    """Stated target: mean episode return >= -4.5 within 60 updates (zero policy: about -9)."""
    cfg = SMALL
    env, net = _reach_env(cfg.num_envs), _small_net()
    ts = ppo.init(jax.random.PRNGKey(0), env, net, cfg)
    update, tx = ppo.make_update(env, net, cfg)
    opt = tx.init(ts.params)
    ts, opt, m0 = update(ts, opt, True)
    first = float(m0["mean_return"])
    returns = []
    for _ in range(60):
        ts, opt, m = update(ts, opt, False)
        returns.append(float(m["mean_return"]))
    best = max(np.mean(returns[i:i + 3]) for i in range(len(returns) - 2))
    assert first < -7.0, first  # the zero-residual warm-up behaves like the zero policy
    assert best >= -4.5, returns


def test_zero_initialised_residual_leaves_base_action_unchanged():
    net = ActorCritic(7, torso=functools.partial(MLPTorso, (32,)), lstm_sizes=(16, 16), mlp_sizes=(32,))
    obs = jax.random.normal(jax.random.PRNGKey(3), (5, 4, 11)) * 10.0
    starts = jp.zeros((5, 4), bool).at[0].set(True)
    params = net.init(jax.random.PRNGKey(4), net.initial_carry(4), obs, starts)
    mean, _, value, _ = net.apply(params, net.initial_carry(4), obs, starts)
    base = jax.random.uniform(jax.random.PRNGKey(5), (5, 4, 7), minval=-1, maxval=1)
    # The executed action of the residual env, a = base + alpha * residual, at the policy mean.
    np.testing.assert_array_equal(np.asarray(base + 0.1 * mean), np.asarray(base))
    assert np.abs(np.asarray(value)).max() > 0  # the critic is not zeroed, only the actor's output


def _two_groups_and_two_runs():
    """A 2-group update with its state, and the ungrouped update with the two runs from the
    same keys: (update_g, ts_g, opt_g, update, singles, opts)."""
    cfg = SMALL
    env, net = _reach_env(cfg.num_envs), _small_net()
    grouped_env = ppo.Env(jax.vmap(env.reset, in_axes=(0, None)), jax.vmap(env.step))
    keys = jp.stack([jax.random.PRNGKey(3), jax.random.PRNGKey(7)])
    ts_g = ppo.init(keys, grouped_env, net, cfg, groups=2)
    update_g, tx = ppo.make_update(grouped_env, net, cfg, groups=2)
    opt_g = jax.vmap(tx.init)(ts_g.params)
    update, _ = ppo.make_update(env, net, cfg)
    singles = [ppo.init(k, env, net, cfg) for k in keys]
    opts = [tx.init(ts.params) for ts in singles]
    return update_g, ts_g, opt_g, update, singles, opts


def test_grouped_update_equals_independent_runs():
    """G runs in one program (what trains the three phases' residuals at once) compute, group by
    group, what G separate runs from the same keys compute: own optimiser, minibatches, losses."""
    update_g, ts_g, opt_g, update, singles, opts = _two_groups_and_two_runs()
    for critic_only in (True, False, False):
        # One flag per group, as train-residual passes them (the program the next tests reuse).
        ts_g, opt_g, m_g = update_g(ts_g, opt_g, np.full(2, critic_only))
        out = [update(ts, opt, critic_only) for ts, opt in zip(singles, opts, strict=True)]
        singles, opts = [o[0] for o in out], [o[1] for o in out]
        for g, (_, _, m) in enumerate(out):
            np.testing.assert_allclose(float(m_g["mean_return"][g]), float(m["mean_return"]), rtol=1e-5)
    assert m_g["mean_return"].shape == (2,)
    for g, ts in enumerate(singles):
        for a, b in zip(jax.tree.leaves(ts.params), jax.tree.leaves(ts_g.params), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[g], atol=1e-5)
    # The two groups really are different runs (different keys -> different parameters).
    diff = max(float(np.abs(np.asarray(a[0]) - np.asarray(a[1])).max()) for a in jax.tree.leaves(ts_g.params))
    assert diff > 1e-3


def test_grouped_update_takes_a_warmup_flag_per_group():
    """Runs resumed at different iterations train in one program: with one critic-only flag per
    group, group 1 still in its warm-up while group 0 learns, each group computes what its own
    run with its own flag computes."""
    update_g, ts_g, opt_g, update, singles, opts = _two_groups_and_two_runs()
    for flags in ((True, True), (False, True), (False, False)):
        ts_g, opt_g, m_g = update_g(ts_g, opt_g, np.array(flags))
        out = [update(ts, opt, f) for ts, opt, f in zip(singles, opts, flags, strict=True)]
        singles, opts = [o[0] for o in out], [o[1] for o in out]
    for g, ts in enumerate(singles):
        for a, b in zip(jax.tree.leaves(ts.params), jax.tree.leaves(ts_g.params), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[g], atol=1e-5)
    # (Group 1 given group 0's flags would have learned one update more: its actor would differ.)


def test_split_update_is_the_one_program_update_timed_in_two_parts():
    """train-residual's `SplitUpdate` (rollout and learning as two programs, timed apart) gives
    what the one-program update gives: same metrics and parameters over three iterations
    (critic-only warm-up included), and a positive time for each part."""
    cfg = SMALL
    env, net = _reach_env(cfg.num_envs), _small_net()
    grouped_env = ppo.Env(jax.vmap(env.reset, in_axes=(0, None)), jax.vmap(env.step))
    keys = jp.stack([jax.random.PRNGKey(3), jax.random.PRNGKey(7)])
    one, tx = ppo.make_update(grouped_env, net, cfg, groups=2)
    split, _ = ppo.make_update(grouped_env, net, cfg, groups=2, split=True)
    assert isinstance(split, ppo.SplitUpdate)
    ts_a = ts_b = ppo.init(keys, grouped_env, net, cfg, groups=2)
    opt_a = opt_b = jax.vmap(tx.init)(ts_a.params)
    for critic_only in (np.full(2, True), np.full(2, False), np.full(2, False)):
        ts_a, opt_a, m_a = one(ts_a, opt_a, critic_only)
        ts_b, opt_b, m_b = split(ts_b, opt_b, critic_only)
        np.testing.assert_allclose(np.asarray(m_a["mean_return"]), np.asarray(m_b["mean_return"]), rtol=1e-6)
        rollout_s, learn_s = split.seconds
        assert rollout_s > 0 and learn_s > 0
    for a, b in zip(jax.tree.leaves(ts_a.params), jax.tree.leaves(ts_b.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    assert max(float(np.abs(np.asarray(a) - np.asarray(b)).max())
               for a, b in zip(jax.tree.leaves(ts_a.params), jax.tree.leaves(ppo.init(
                   keys, grouped_env, net, cfg, groups=2).params), strict=True)) > 1e-4  # it learned
    with pytest.raises(ValueError, match="grouped"):
        ppo.make_update(env, net, cfg, split=True)
