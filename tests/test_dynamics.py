"""MJX step vs MuJoCo's C engine, determinism, and NaN recovery."""

import functools

import jax
import jax.numpy as jp
import mujoco
import numpy as np

from frx.sim.expert import Expert

STEPS, ENVS = 100, 2


@functools.cache
def _program(task):
    """One compiled expert rollout shared by the tests (an MJX compile costs ~40 s on a CPU)."""
    expert = Expert(task)
    b = task.batched

    def body(s, _):
        s2 = b.step_batch(s, jax.vmap(expert.act)(s))
        return s2, (s2.data.qpos, s2.data.ctrl)

    return jax.jit(lambda s: jax.lax.scan(body, s, None, length=STEPS))


def _rollout(task, seed):
    s0 = task.batched.reset(jax.random.split(jax.random.PRNGKey(seed), ENVS))
    return s0, _program(task)(s0)


def test_mjx_matches_c_engine_over_100_expert_steps(task):
    s0, (_, (qpos, ctrl)) = _rollout(task, seed=4)
    first = jax.tree.map(lambda x: x[0], s0)
    m, d = task.to_mujoco(first)
    h, w = task.idx.hand_qpos, task.idx.wrench_qpos
    errs_hand, errs_wrench = [], []
    for t in range(STEPS):
        d.ctrl[:] = np.asarray(ctrl[t, 0])
        for _ in range(task.config.substeps):
            mujoco.mj_step(m, d)
        errs_hand.append(np.abs(d.qpos[h:h + 3] - np.asarray(qpos[t, 0, h:h + 3])).max())
        errs_wrench.append(np.abs(d.qpos[w:w + 3] - np.asarray(qpos[t, 0, w:w + 3])).max())
    # Before the fingers touch the handle (first 20 steps, wrench resting on the cradles) float32
    # MJX tracks float64 C to 0.5 mm (0.21 mm measured).
    assert max(errs_hand[:20] + errs_wrench[:20]) < 5e-4
    # Over all 100 steps (approach, squeeze, lift, carry): hand within 1 mm (0.11 mm measured).
    # Once lifted, the wrench sits in the fingers' 2 mm tooth-to-cap gap and may slide along the
    # handle, so float32 and float64 settle it differently: within 6 mm (4.4 mm measured), and
    # the error stays bounded rather than growing (last 30 steps: mean 2.6 mm measured).
    assert max(errs_hand) < 1e-3, max(errs_hand)
    assert max(errs_wrench) < 6e-3, max(errs_wrench)
    assert np.mean(errs_wrench[-30:]) < 3.5e-3, np.mean(errs_wrench[-30:])


def test_same_seed_same_trajectory(task):
    _, (_, (q1, _)) = _rollout(task, seed=7)
    _, (_, (q2, _)) = _rollout(task, seed=7)
    _, (_, (q3, _)) = _rollout(task, seed=8)
    np.testing.assert_array_equal(np.asarray(q1), np.asarray(q2))
    assert np.abs(np.asarray(q1) - np.asarray(q3)).max() > 1e-3


def test_nan_env_is_reset_and_counted_others_untouched(task):
    # Same compiled 2-env expert program as above; env 1 starts with a NaN velocity.
    s0, (clean_final, (q_clean, _)) = _rollout(task, seed=4)
    poisoned = s0.replace(data=s0.data.replace(qvel=s0.data.qvel.at[1, 0].set(jp.nan)))
    final, (q, _) = _program(task)(poisoned)
    assert np.all(np.isfinite(np.asarray(q)))
    assert np.asarray(final.nan_resets).tolist() == [0, 1]
    assert bool(final.done[1]) and not bool(final.success[1])  # counted as a failed episode
    # The healthy env is untouched, bit for bit, over all 100 steps.
    np.testing.assert_array_equal(np.asarray(q[:, 0]), np.asarray(q_clean[:, 0]))
    assert int(clean_final.nan_resets[1]) == 0
