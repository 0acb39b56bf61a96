"""MJX step vs MuJoCo's C engine, determinism, NaN recovery, and the per-phase contact models."""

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
        return s2, (s2.data.qpos, s2.data.ctrl, s2)

    return jax.jit(lambda s: jax.lax.scan(body, task.adopt(s), None, length=STEPS))


def _rollout(task, seed):
    s0 = task.batched.reset(jax.random.split(jax.random.PRNGKey(seed), ENVS))
    final, (qpos, ctrl, _) = _program(task)(s0)
    return s0, (final, (qpos, ctrl))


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
    # MJX tracks float64 C to 0.5 mm (5e-8 m measured).
    assert max(errs_hand[:20] + errs_wrench[:20]) < 5e-4
    # Over all 100 steps (approach, squeeze, lift, carry) the hand within 3 mm. Once lifted, the
    # wrench sits in the fingers' 2 mm tooth-to-cap gap and slips in short stick-slip events
    # that float32 and float64 resolve differently: within 12 mm, and the error stays bounded
    # rather than growing (mean of the last 30 steps under 5 mm). Measured on seeds 4, 5, 6,
    # with XLA:CPU's default compile and with frx's CPU compile flags (frx.compiled): hand
    # 0.1-2.4 mm, wrench peaks 5.7-9.4 mm (a slip of 3-5 steps, then back to ~2 mm), last-30
    # mean 0.3-4.0 mm. A dropped or unlifted wrench is off by centimetres and stays off.
    assert max(errs_hand) < 3e-3, max(errs_hand)
    assert max(errs_wrench) < 1.2e-2, max(errs_wrench)
    assert np.mean(errs_wrench[-30:]) < 5e-3, np.mean(errs_wrench[-30:])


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
    final, (q, _, _) = _program(task)(poisoned)
    assert np.all(np.isfinite(np.asarray(q)))
    assert np.asarray(final.nan_resets).tolist() == [0, 1]
    assert bool(final.done[1]) and not bool(final.success[1])  # counted as a failed episode
    # The healthy env is untouched, bit for bit, over all 100 steps.
    np.testing.assert_array_equal(np.asarray(q[:, 0]), np.asarray(q_clean[:, 0]))
    assert int(clean_final.nan_resets[1]) == 0


def _phase_of(states):
    return np.asarray(states.phase)  # [T, ENVS]


def _first(phases, k):
    """Per env, the first control step whose state is in phase k (-1: never)."""
    return [int(np.argmax(phases[:, e] == k)) if (phases[:, e] == k).any() else -1
            for e in range(phases.shape[1])]


@functools.cache
def _phase_runs(task):
    """The full model's 100 expert steps from reset; then, in ONE grouped program as
    train-residual runs it with contacts=phase (residual_env.grouped_physics: each group on its
    phase model, state in the full model's layout), the GRASP model from the same resets and the
    INSERT+ROTATE model from the full run's INSERT starts. One compile covers both phase models
    and the grouped step (each MJX compile costs minutes on a CPU)."""
    from frx.rl.residual_env import grouped_physics

    s0 = task.batched.reset(jax.random.split(jax.random.PRNGKey(4), ENVS))
    _, (q_full, ctrl, full) = _program(task)(s0)
    t_ins = _first(_phase_of(full), 1)
    starts = jax.tree.map(lambda x: jp.stack([x[t_ins[e], e] for e in range(ENVS)]), full)
    expert = Expert(task)
    step = grouped_physics(task, 2, ENVS, (task.for_phase(0), task.for_phase(1)))

    def body(s, _):
        s2 = step(s, jax.vmap(jax.vmap(expert.act))(s))
        return s2, (s2.data.qpos, s2)

    both = jax.tree.map(lambda a, b: jp.stack([a, b]), s0, starts)  # [G=2, ENVS]
    _, (q, st) = jax.jit(lambda s: jax.lax.scan(body, s, None, length=STEPS))(both)
    g, i = (jax.tree.map(lambda x, k=k: x[:, k], st) for k in (0, 1))
    q = np.asarray(q)
    return s0, full, np.asarray(q_full), ctrl, g, q[:, 0], starts, i, q[:, 1]


def test_phase_models_keep_the_expert_trajectory_of_their_phase(task):
    """WrenchTask.for_phase, stepped as train-residual's grouped env steps it: the GRASP model
    (11 of 26 pairs) from the same resets, and the INSERT+ROTATE model (23 pairs) from the full
    run's INSERT starts, reach the same phase outcomes as the full model, with the wrench and
    the nut where the full model has them at each phase switch. In float32 the two programs
    round differently (other contact-array sizes) and the pinch grasp's stick-slip amplifies
    it into switches a step or two apart, so poses are compared at each model's own switch,
    not at the same step (the C-engine test below proves the models' physics equal)."""
    s0, full, q_full, _, g, q_g, _, i, q_i = _phase_runs(task)
    ph = _phase_of(full)
    t_ins, t_rot = _first(ph, 1), _first(ph, 2)
    # Seed 4: both envs grasp (steps 40, 37 measured) and reach ROTATE (steps 75, 89).
    assert min(t_ins) > 0 and max(t_rot) > 0, (t_ins, t_rot)
    w, n = task.idx.wrench_qpos, task.idx.nut_qpos
    assert task.for_phase(0).contact_slots == 44 and task.contact_slots == 104
    # GRASP ends (the wrench lifted clear) on the GRASP model too, within 2 control steps of the
    # full model (39 vs 40 and 37 vs 37 measured) ...
    t_g = _first(_phase_of(g), 1)
    assert all(a > 0 and abs(a - b) <= 2 for a, b in zip(t_g, t_ins, strict=True)), (t_g, t_ins)
    # ... with the hand and the wrench where the full model has them until then (0.65 mm measured).
    err_g = max(np.abs(q_g[:min(t_g[e], t_ins[e]), e] - q_full[:min(t_g[e], t_ins[e]), e]).max()
                for e in range(ENVS))
    assert err_g < 2e-3, err_g

    ins_task = task.for_phase(1)
    assert ins_task is task.for_phase(2) and ins_task.contact_slots == 92
    # The grouped step hands states back in the full model's layout (banks, checkpoints).
    assert i.data._impl.contact.dist.shape == (STEPS, ENVS, 104)
    ph_i = _phase_of(i)
    for e in range(ENVS):
        span = STEPS - t_ins[e] - 1  # model step j follows full step t_ins + 1 + j
        rot_i = _first(ph_i[:span], 2)[e]
        # INSERT completes on the phase model where it does on the full one, within 3 steps
        # (2 steps later on both envs measured) ...
        assert rot_i >= 0 and t_rot[e] > 0, (e, rot_i, t_rot[e])
        assert abs(rot_i + t_ins[e] + 1 - t_rot[e]) <= 3, (e, rot_i + t_ins[e] + 1, t_rot[e])
        # ... with the wrench inserted where the full model inserts it (0.60 / 0.71 mm measured)
        # and the nut not yet turned on either ...
        a, b = q_full[t_rot[e], e], q_i[rot_i, e]
        assert np.abs(a[w:w + 3] - b[w:w + 3]).max() < 2e-3, (e, np.abs(a[w:w + 3] - b[w:w + 3]).max())
        assert abs(a[n] - b[n]) < 1e-2, (e, a[n], b[n])
        # ... and ROTATE turns the nut as far over the same number of steps after the switch
        # (0.321 vs 0.321 rad over 22 steps, 0.045 vs 0.052 over 8, measured).
        k = min(STEPS - 1 - t_rot[e], span - 1 - rot_i)
        turn_f, turn_i = q_full[t_rot[e] + k, e, n] - a[n], q_i[rot_i + k, e, n] - b[n]
        assert k >= 5 and turn_f > 0.03 and turn_i > 0.03, (e, k, turn_f, turn_i)
        assert abs(turn_f - turn_i) < 2e-2, (e, turn_f, turn_i)


def test_phase_models_are_the_full_physics_in_the_c_engine(task):
    """C engine, same controls: a phase model's trajectory is the full model's bit for bit while
    no removed pair touches (the expert never makes them touch: the census in NOTES.md)."""
    s0, full, _, ctrl, *_ = _phase_runs(task)
    ph = _phase_of(full)
    for k, t0 in ((0, 0), (1, _first(ph, 1)[1])):
        e = 1 if k else 0  # env 1 reaches ROTATE inside the window
        start = jax.tree.map(lambda x, t=t0, i=e: x[t, i], full) if k else jax.tree.map(lambda x: x[0], s0)
        (m_f, d_f), (m_p, d_p) = task.to_mujoco(start), task.for_phase(k).to_mujoco(start)
        assert m_p.npair == (11 if k == 0 else 23) and m_f.npair == 26
        removed = [p for p in range(m_f.npair)
                   if {m_f.pair_geom1[p], m_f.pair_geom2[p]} not in
                   [{m_p.pair_geom1[q], m_p.pair_geom2[q]} for q in range(m_p.npair)]]
        removed_geoms = [{m_f.pair_geom1[p], m_f.pair_geom2[p]} for p in removed]
        end = _first(ph, 1)[0] if k == 0 else STEPS - 1
        touched, err = 0, 0.0
        for t in range(t0 + (1 if k else 0), end):
            for d in (d_f, d_p):
                d.ctrl[:] = np.asarray(ctrl[t, e])
            for _ in range(task.config.substeps):
                mujoco.mj_step(m_f, d_f)
                mujoco.mj_step(m_p, d_p)
                touched += sum({d_f.contact[c].geom1, d_f.contact[c].geom2} in removed_geoms
                               for c in range(d_f.ncon))
            err = max(err, float(np.abs(d_f.qpos - d_p.qpos).max()))
        assert touched == 0
        assert err == 0.0, (k, err)

