"""MJX step vs MuJoCo's C engine, determinism, NaN recovery, and the per-phase contact models.

The MJX trajectories are the session's smoke demonstrations (conftest.smoke_upstream):
collect-demos' expert rollouts, with the servo targets each step applied. Re-running them uses
collect-demos' own compiled program (read back from the persistent compilation cache), so this
file compiles only the phase models' program (each MJX compile costs a minute or more on a CPU).
"""

import functools

import jax
import jax.numpy as jp
import mujoco
import numpy as np
import pytest

from frx import build, config
from frx.compiled import fresh_staging_caches
from frx.sim import state_io
from frx.sim.expert import Expert
from frx.stages import collect_demos

STEPS = 100  # control steps compared from each start
ENVS = 2  # episodes in the phase-model program


class Demos:
    """The smoke demos and what made them: task, reset keys, records [T, E, ...] (qpos and qvel
    *before* step t; ctrl applied *in* step t), start banks."""

    def __init__(self, run_dir):
        cfg = config.load("wrench", ["scale=smoke", f"run_dir={run_dir}"])
        self.task = build.make_task(cfg)
        d = cfg.demos
        self.episodes = int(d.episodes)
        self.keys = collect_demos.episode_keys(int(cfg.seed), self.episodes, int(d.heldout),
                                               int(d.selection))
        assert len(self.keys) == int(d.batch)  # one batch: collect-demos ran one program call
        with np.load(run_dir / "demos" / "demos.npz") as z:
            self.rec = {k: z[k] for k in z.files}
        # The banks restored as MJX states (one restore program: both banks hold every episode).
        self.grasp = state_io.restore(self.task, state_io.load(run_dir / "demos" / "start_grasp.npz"))
        self.insert = state_io.restore(self.task, state_io.load(run_dir / "demos" / "start_insert.npz"))

    def rerun(self, poison=None):
        """collect-demos' expert program on the same resets (`poison`: edits the initial batch)."""
        fresh_staging_caches()  # lower as collect-demos' fresh stage did: same cache key
        task = self.task
        s0 = task.batched.reset(self.keys)
        if poison is not None:
            s0 = poison(s0)
        run = collect_demos.expert_rollout(task, Expert(task), sum(task.config.horizons))
        final, _, _, rec = run(s0)
        return final, np.asarray(rec[0])  # final state, qpos [T, batch, nq]

    def phase_first(self, k):
        """Per episode, the first step whose state (before the step) is in phase >= k."""
        return _first((self.rec["phase"] >= k).astype(np.int32), 1)


@pytest.fixture(scope="module")
def demos(smoke_upstream):
    return Demos(smoke_upstream)


def _rows(states, rows):
    return jax.tree.map(lambda x: x[np.asarray(rows)], states)


def test_mjx_matches_c_engine_over_100_expert_steps(demos):
    """Every demo episode from its reset: the C engine replays MJX's servo targets open loop."""
    task, rec = demos.task, demos.rec
    h, w = task.idx.hand_qpos, task.idx.wrench_qpos
    for e in range(demos.episodes):
        m, d = task.to_mujoco(_rows(demos.grasp, e))
        np.testing.assert_allclose(d.qpos, rec["qpos"][0, e], atol=1e-6)  # the bank is the reset
        errs_hand, errs_wrench = [], []
        for t in range(STEPS):
            assert not rec["done"][t, e]
            d.ctrl[:] = rec["ctrl"][t, e]
            for _ in range(task.config.substeps):
                mujoco.mj_step(m, d)
            errs_hand.append(np.abs(d.qpos[h:h + 3] - rec["qpos"][t + 1, e, h:h + 3]).max())
            errs_wrench.append(np.abs(d.qpos[w:w + 3] - rec["qpos"][t + 1, e, w:w + 3]).max())
        # Before the fingers touch the handle (first 20 steps, wrench resting on the cradles)
        # float32 MJX tracks float64 C to 0.5 mm (~5e-8 m measured).
        assert max(errs_hand[:20] + errs_wrench[:20]) < 5e-4, (e, max(errs_hand[:20] + errs_wrench[:20]))
        # Over all 100 steps (approach, squeeze, lift, carry, insert) the hand within 3 mm. Once
        # lifted, the wrench sits in the fingers' 2 mm tooth-to-cap gap and slips in short
        # stick-slip events that float32 and float64 resolve differently (and float32 on one CPU
        # differently from another): within 15 mm, and the error stays bounded rather than
        # growing (mean of the last 30 steps under 10 mm). Measured (NOTES.md, sessions 13-14):
        # hand <= 2.4 mm, wrench peaks <= 10.1 mm, last-30 mean <= 6.5 mm over seeds, compiles
        # and two CPUs. A dropped or unlifted wrench is off by centimetres and stays off.
        assert max(errs_hand) < 3e-3, (e, max(errs_hand))
        assert max(errs_wrench) < 1.5e-2, (e, max(errs_wrench))
        assert np.mean(errs_wrench[-30:]) < 1e-2, (e, np.mean(errs_wrench[-30:]))


@functools.cache
def _poisoned_rerun(demos):
    """collect-demos' program re-run in this process on the demos' reset keys, env 1 started
    with a NaN velocity: one run (220 steps of 6 envs, ~1 min here) for the two tests below."""
    return demos.rerun(lambda s: s.replace(data=s.data.replace(qvel=s.data.qvel.at[1, 0].set(jp.nan))))


def test_same_seed_same_trajectory(demos):
    """The same program from the same reset keys gives the demos, written by another process,
    bit for bit (every env but the poisoned one, which the NaN test below proves isolated);
    other keys give another trajectory."""
    _, q = _poisoned_rerun(demos)
    healthy = [e for e in range(demos.episodes) if e != 1]
    np.testing.assert_array_equal(q[:, healthy], demos.rec["qpos"][:, healthy])
    assert np.abs(q[:, demos.episodes:] - q[:, :q.shape[1] - demos.episodes]).max() > 1e-3


def test_nan_env_is_reset_and_counted_others_untouched(demos):
    final, q = _poisoned_rerun(demos)
    assert np.all(np.isfinite(q))
    n = np.asarray(final.nan_resets)
    assert n[1] == 1 and (np.delete(n, 1) == 0).all(), n
    assert bool(final.done[1]) and not bool(final.success[1])  # counted as a failed episode
    # The healthy envs are untouched, bit for bit, over the whole episode; the poisoned one
    # left its demo's trajectory (reset, then frozen as done).
    healthy = [e for e in range(demos.episodes) if e != 1]
    np.testing.assert_array_equal(q[:, healthy], demos.rec["qpos"][:, healthy])
    assert np.abs(q[:, 1] - demos.rec["qpos"][:, 1]).max() > 1e-3


def _phase_of(states):
    return np.asarray(states.phase)  # [T, ENVS]


def _first(phases, k):
    """Per env, the first control step whose state is in phase k (-1: never)."""
    return [int(np.argmax(phases[:, e] == k)) if (phases[:, e] == k).any() else -1
            for e in range(phases.shape[1])]


@functools.cache
def _phase_runs(demos):
    """In ONE grouped program, as train-residual runs it with contacts=phase
    (residual_env.grouped_physics: each group on its phase model, state in the full model's
    layout): the GRASP model from the demos' resets and the INSERT+ROTATE model from their INSERT
    starts, for the two episodes that reach ROTATE first. One compile covers both phase models
    and the grouped step. Returns the full model's records (states after step t, as the
    phase-model runs are) beside the phase models' runs."""
    from frx.rl.residual_env import grouped_physics

    task = demos.task
    t_rot = demos.phase_first(2)
    eps = [int(e) for e in np.argsort([t if t >= 0 else 10**6 for t in t_rot])[:ENVS]]
    assert all(t_rot[e] > 0 for e in eps), t_rot
    reached = np.flatnonzero(np.asarray(demos.phase_first(1)) > 0)  # start_insert's rows, in order
    s0 = _rows(demos.grasp, eps)
    starts = _rows(demos.insert, [int(np.flatnonzero(reached == e)[0]) for e in eps])
    expert = Expert(task)
    step = grouped_physics(task, 2, ENVS, (task.for_phase(0), task.for_phase(1)))

    def body(s, _):
        s2 = step(s, jax.vmap(jax.vmap(expert.act))(s))
        return s2, (s2.data.qpos, s2)

    both = jax.tree.map(lambda a, b: jp.stack([a, b]), s0, starts)  # [G=2, ENVS]
    _, (q, st) = jax.jit(lambda s: jax.lax.scan(body, s, None, length=STEPS))(both)
    g, i = (jax.tree.map(lambda x, k=k: x[:, k], st) for k in (0, 1))
    q = np.asarray(q)
    rec = {k: v[1:, eps] for k, v in demos.rec.items() if k in ("qpos", "phase")}  # after step t
    ctrl = demos.rec["ctrl"][:, eps]
    return eps, s0, starts, rec["qpos"], rec["phase"], ctrl, g, q[:, 0], i, q[:, 1]


def test_phase_models_keep_the_expert_trajectory_of_their_phase(demos):
    """WrenchTask.for_phase, stepped as train-residual's grouped env steps it: the GRASP model
    (11 of 26 pairs) from the same resets, and the INSERT+ROTATE model (23 pairs) from the
    demos' INSERT starts, reach the same phase outcomes as the full model, with the wrench and
    the nut where the full model has them at each phase switch. In float32 the two programs
    round differently (other contact-array sizes) and the pinch grasp's stick-slip amplifies
    it into switches a step or two apart, so poses are compared at each model's own switch,
    not at the same step (the C-engine test below proves the models' physics equal)."""
    task = demos.task
    _, _, _, q_full, ph, _, g, q_g, i, q_i = _phase_runs(demos)
    t_ins, t_rot = _first(ph, 1), _first(ph, 2)
    assert min(t_ins) > 0 and max(t_rot) > 0 and max(t_rot) < STEPS, (t_ins, t_rot)
    w, n = task.idx.wrench_qpos, task.idx.nut_qpos
    assert task.for_phase(0).contact_slots == 44 and task.contact_slots == 104
    # GRASP ends (the wrench lifted clear) on the GRASP model too, within 2 control steps of the
    # full model ...
    t_g = _first(_phase_of(g), 1)
    assert all(a > 0 and abs(a - b) <= 2 for a, b in zip(t_g, t_ins, strict=True)), (t_g, t_ins)
    # ... with the hand and the wrench where the full model has them until then.
    err_g = max(np.abs(q_g[:min(t_g[e], t_ins[e]), e] - q_full[:min(t_g[e], t_ins[e]), e]).max()
                for e in range(ENVS))
    assert err_g < 2e-3, err_g

    ins_task = task.for_phase(1)
    assert ins_task is task.for_phase(2) and ins_task.contact_slots == 92
    # The grouped step hands states back in the full model's layout (banks, checkpoints).
    assert i.data._impl.contact.dist.shape == (STEPS, ENVS, 104)
    ph_i = _phase_of(i)
    for e in range(ENVS):
        rot_i = _first(ph_i, 2)[e]  # model step j follows full step t_ins + 1 + j
        # INSERT completes on the phase model as on the full one, within 8 steps (0.4 s) of it:
        # the insertion's stick-slip turns the two programs' float32 rounding into a few steps'
        # difference that depends on the compile and the CPU (<= 3 steps on one CPU, 4 and 6 on
        # another: NOTES.md session 14), where a model missing a pair INSERT needs never completes ...
        assert rot_i >= 0 and t_rot[e] > 0, (e, rot_i, t_rot[e])
        assert abs(rot_i + t_ins[e] + 1 - t_rot[e]) <= 8, (e, rot_i + t_ins[e] + 1, t_rot[e])
        # ... with the wrench inserted where the full model inserts it and the nut not yet
        # turned on either ...
        a, b = q_full[t_rot[e], e], q_i[rot_i, e]
        assert np.abs(a[w:w + 3] - b[w:w + 3]).max() < 2e-3, (e, np.abs(a[w:w + 3] - b[w:w + 3]).max())
        assert abs(a[n] - b[n]) < 1e-2, (e, a[n], b[n])
        # ... and ROTATE starts turning the nut alike: as far over the first 10 steps after each
        # switch (0.051 vs 0.052 and 0.087 vs 0.080 rad on one CPU, 0.102 vs 0.110 and 0.043 vs
        # 0.054 on another). Later the float32 runs part:
        # on one of these episodes the phase model's turn stalls at 0.13 rad while the full
        # model's completes (NOTES.md, session 13), so per-phase *success* parity is a
        # many-episode measurement (tools/gpu_session.sh phase-parity), not a two-episode test.
        k = 10
        turn_f, turn_i = q_full[t_rot[e] + k, e, n] - a[n], q_i[rot_i + k, e, n] - b[n]
        assert turn_f > 0.03 and turn_i > 0.03, (e, turn_f, turn_i)
        assert abs(turn_f - turn_i) < 2e-2, (e, turn_f, turn_i)


def test_phase_models_are_the_full_physics_in_the_c_engine(demos):
    """C engine, same controls: a phase model's trajectory is the full model's bit for bit while
    no removed pair touches (the expert never makes them touch: the census in NOTES.md)."""
    task = demos.task
    _, s0, starts, _, ph, ctrl, *_ = _phase_runs(demos)
    t_ins = _first(ph, 1)
    for k, e in ((0, 0), (0, 1), (1, 0), (1, 1)):
        start = jax.tree.map(lambda x, i=e: x[i], starts if k else s0)
        (m_f, d_f), (m_p, d_p) = task.to_mujoco(start), task.for_phase(k).to_mujoco(start)
        assert m_p.npair == (11 if k == 0 else 23) and m_f.npair == 26
        removed = [p for p in range(m_f.npair)
                   if {m_f.pair_geom1[p], m_f.pair_geom2[p]} not in
                   [{m_p.pair_geom1[q], m_p.pair_geom2[q]} for q in range(m_p.npair)]]
        removed_geoms = [{m_f.pair_geom1[p], m_f.pair_geom2[p]} for p in removed]
        # GRASP: from the reset to the lift; INSERT + ROTATE: STEPS steps from the INSERT start.
        steps = range(0, t_ins[e]) if k == 0 else range(t_ins[e] + 1, t_ins[e] + 1 + STEPS)
        touched, err = 0, 0.0
        for t in steps:
            for d in (d_f, d_p):
                d.ctrl[:] = ctrl[t, e]
            for _ in range(task.config.substeps):
                mujoco.mj_step(m_f, d_f)
                mujoco.mj_step(m_p, d_p)
                touched += sum({d_f.contact[c].geom1, d_f.contact[c].geom2} in removed_geoms
                               for c in range(d_f.ncon))
            err = max(err, float(np.abs(d_f.qpos - d_p.qpos).max()))
        assert touched == 0
        assert err == 0.0, (k, err)
