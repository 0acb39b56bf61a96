"""Base policy: flow matching reproduces a bimodal action distribution; chunks re-plan."""

import dataclasses
import functools

import jax
import jax.numpy as jp
import numpy as np
import optax

from frx.policies import base
from frx.policies.flow import FlowConfig, FlowPolicy
from frx.rl.networks import MLPTorso


def test_flow_matching_reproduces_bimodal_2d_distribution():
    # Two modes at (+-1, 0.5), std 0.05, equal weight; the observation carries no information.
    pol = FlowPolicy(functools.partial(MLPTorso, (16,)),
                     FlowConfig(horizon=1, action_dim=2, hidden=128, depth=3, steps=20))
    obs = jp.zeros((256, 3))
    params = pol.init(jax.random.PRNGKey(0), obs)
    opt = optax.adam(2e-3)
    state = opt.init(params)

    def data(key):
        k1, k2 = jax.random.split(key)
        sign = jp.where(jax.random.bernoulli(k1, 0.5, (256,)), 1.0, -1.0)
        a = jp.stack([sign, jp.full((256,), 0.5)], -1) + 0.05 * jax.random.normal(k2, (256, 2))
        return a[:, None, :]

    @jax.jit
    def step(params, state, key):
        k1, k2 = jax.random.split(key)
        loss, g = jax.value_and_grad(pol.loss)(params, obs, data(k1), jp.ones((256, 1)), k2)
        upd, state = opt.update(g, state, params)
        return optax.apply_updates(params, upd), state, loss

    key = jax.random.PRNGKey(1)
    for _ in range(1500):
        key, k = jax.random.split(key)
        params, state, _ = step(params, state, k)
    s = np.asarray(pol.sample_chunk(params, jp.zeros((4000, 3)), jax.random.PRNGKey(2)))[:, 0]
    right = s[:, 0] > 0
    assert 0.4 < right.mean() < 0.6, right.mean()  # both modes, about equally often
    for m, sel in ((1.0, right), (-1.0, ~right)):
        d = np.linalg.norm(s[sel] - np.array([m, 0.5]), axis=-1)
        assert np.median(d) < 0.1, np.median(d)
    # Almost nothing in between: a unimodal regressor would put its mass at x = 0.
    assert np.mean(np.abs(s[:, 0]) < 0.5) < 0.05
    # sampling.noise = 0: the flow integrated from the centre, the same chunk whatever the key
    # (and for every row of one observation); noise 1 draws differ.
    det = FlowPolicy(functools.partial(MLPTorso, (16,)), dataclasses.replace(pol.cfg, noise=0.0))
    a, b = (np.asarray(det.sample_chunk(params, jp.zeros((8, 3)), jax.random.PRNGKey(k))) for k in (3, 4))
    np.testing.assert_array_equal(a, b)
    assert np.ptp(a, axis=0).max() == 0.0
    drawn = np.asarray(pol.sample_chunk(params, jp.zeros((8, 3)), jax.random.PRNGKey(3)))
    assert np.ptp(drawn, axis=0).max() > 0.1


class _CountingPolicy:
    """Chunks whose entries say when they were planned: chunk[h] = plan_id * 100 + h."""

    horizon, action_dim = 4, 1

    def sample_chunk(self, params, obs, key):
        b = obs.shape[0]
        return (params * 100.0 + jp.arange(4.0))[None, :, None].repeat(b, 0)


def test_chunks_replan_when_exhausted_and_on_phase_switch():
    pol = _CountingPolicy()
    st = base.initial_state(pol, 2)
    obs = jp.zeros((2, 1))
    seen = []
    phases = [0, 0, 0, 0, 0, 0, 1, 1]
    for t, ph in enumerate(phases):
        # Env 0 follows `phases`, env 1 stays in phase 0; plan id = the step it was planned at.
        a, st = base.act(pol, jp.asarray(float(t)), obs, jp.asarray([ph, 0]), st, jax.random.PRNGKey(t))
        seen.append(np.asarray(a[:, 0]))
    seen = np.stack(seen)
    # Env 1: planned at t=0 (0..3), replanned when exhausted at t=4 (400..403).
    np.testing.assert_array_equal(seen[:, 1], [0, 1, 2, 3, 400, 401, 402, 403])
    # Env 0: same until the phase switch at t=6 forces a new chunk mid-way (600, 601).
    np.testing.assert_array_equal(seen[:, 0], [0, 1, 2, 3, 400, 401, 600, 601])
