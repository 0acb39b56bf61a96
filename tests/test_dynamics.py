"""MJX step vs MuJoCo's C engine, determinism, NaN recovery, and the per-phase contact models.

The MJX trajectories are the session's smoke demonstrations (conftest.smoke_upstream):
collect-demos' expert rollouts, with the servo targets each step applied. Re-running them uses
collect-demos' own compiled program (read back from the persistent compilation cache), so this
file compiles only the phase models' program (each MJX compile costs a minute or more on a CPU).
"""

import functools

import jax
import jax.numpy as jp
import machine
import mujoco
import numpy as np
import pytest

from frx import build, config
from frx.compiled import fresh_staging_caches
from frx.sim import state_io
from frx.sim.expert import Expert
from frx.stages import collect_demos

STEPS = 100  # control steps compared from each start
HELD = 3e-2  # m: the wrench's place in the hand, C against MJX, carry and insertion (see below)
ENVS = 3  # episodes in the phase-model program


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
    lift = demos.phase_first(1)  # the first step in INSERT: the wrench lifted clear of the holder
    rotate = demos.phase_first(2)
    for e in range(demos.episodes):
        m, d = task.to_mujoco(_rows(demos.grasp, e))
        np.testing.assert_allclose(d.qpos, rec["qpos"][0, e], atol=1e-6)  # the bank is the reset
        hand, wrench, held = [], [], []
        for t in range(STEPS):
            assert not rec["done"][t, e]
            d.ctrl[:] = rec["ctrl"][t, e]
            for _ in range(task.config.substeps):
                mujoco.mj_step(m, d)
            q = rec["qpos"][t + 1, e]
            hand.append(np.abs(d.qpos[h:h + 3] - q[h:h + 3]).max())
            wrench.append(np.abs(d.qpos[w:w + 3] - q[w:w + 3]).max())
            # The wrench's place in the hand: one engine's grip against the other's.
            held.append(np.abs((d.qpos[w:w + 3] - d.qpos[h:h + 3]) - (q[w:w + 3] - q[h:h + 3])).max())
        where = (e, machine.describe())
        # From the reset through the approach, the squeeze (8-9 steps of finger-handle contact)
        # and the lift, float32 MJX tracks float64 C to 0.5 mm: measured <= 0.015 mm (hand and
        # wrench, 40 episodes) on 10 realisations (seeds, and XLA's AVX-512/AVX2/AVX/SSE4.2 code;
        # NOTES.md, session 26). This is the bound that catches the C side drifting from MJX's:
        # the ctrl one step late (10 mm), a 10 % shorter timestep (2.1 mm), the pairs' friction
        # x 0.3 (1.2-4.6 mm before the lift).
        assert 0 < lift[e] < STEPS, (*where, lift[e])
        assert max(hand[:lift[e]] + wrench[:lift[e]]) < 5e-4, (*where, max(hand[:lift[e]] + wrench[:lift[e]]))
        # After the lift the comparison is open loop through chaos: the lifted wrench settles in
        # the fingers' 2 mm tooth-to-cap gap with a stick-slip that float32 and float64 (and one
        # CPU's float32 and another's) resolve differently, 2-6 mm within 5 steps, and a wrench a
        # few mm off then meets the nut where MJX's went in: the jam holds the hand back (7.6 mm)
        # and the turns part (22 mm, and a wrench dropped 18 cm, on episodes whose MJX rotation
        # failed). Left for every CPU: through the carry and the insertion the C engine keeps the
        # wrench in the hand, where MJX's sits in MJX's (a dropped one falls centimetres).
        carry = held[lift[e]:rotate[e] if 0 < rotate[e] < STEPS else STEPS]
        assert max(carry) < HELD, (*where, max(carry))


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
    starts, for ENVS episodes that reach ROTATE, successful ones first. One compile covers both
    phase models and the grouped step. Returns the full model's records (states after step t, as the
    phase-model runs are) beside the phase models' runs, and which episodes the expert completed."""
    from frx.rl.residual_env import grouped_physics

    task = demos.task
    # The expert's own float32 rotation stalls on some episodes (which ones depends on the seed
    # and the CPU's rounding): the ones it completed in the full model come first.
    t_rot, ok = demos.phase_first(2), demos.rec["success"]
    eps = sorted((e for e in range(demos.episodes) if t_rot[e] > 0),
                 key=lambda e: (not ok[e], t_rot[e]))[:ENVS]
    assert len(eps) == ENVS and ok[eps[0]], (t_rot, ok)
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
    return rec["qpos"], rec["phase"], g, q[:, 0], i, q[:, 1], ok[eps]


def test_phase_models_keep_the_expert_trajectory_of_their_phase(demos):
    """WrenchTask.for_phase, stepped as train-residual's grouped env steps it: the GRASP model
    (11 of 26 pairs) from the same resets, and the INSERT+ROTATE model (23 pairs) from the
    demos' INSERT starts, reach the same phase outcomes as the full model, with the wrench and
    the nut where the full model has them at each phase switch. In float32 the two programs
    round differently (other contact-array sizes) and the pinch grasp's stick-slip amplifies
    it into switches a step or two apart, so poses are compared at each model's own switch,
    not at the same step (the C-engine test below proves the models' physics equal)."""
    task = demos.task
    q_full, ph, g, q_g, i, q_i, ok = _phase_runs(demos)
    t_ins, t_rot = _first(ph, 1), _first(ph, 2)
    assert min(t_ins) > 0 and min(t_rot) > 0, (t_ins, t_rot)
    w, n = task.idx.wrench_qpos, task.idx.nut_qpos
    assert task.for_phase(0).contact_slots == 44 and task.contact_slots == 104
    where = machine.describe()
    # Bounds measured on 10 realisations (seeds, and XLA's AVX-512/AVX2/AVX/SSE4.2 code; NOTES.md,
    # session 26), set where chaos cannot reach them but a model missing a pair its phase needs does.
    # GRASP ends (the wrench lifted clear) on the GRASP model too, within 3 control steps of the
    # full model (measured <= 1) ...
    t_g = _first(_phase_of(g), 1)
    assert all(a > 0 and abs(a - b) <= 3 for a, b in zip(t_g, t_ins, strict=True)), (t_g, t_ins, where)
    # ... with the hand and the wrench where the full model has them until then (measured <= 0.9
    # mm; a GRASP model without the holder's pairs drops the wrench through the cradle).
    err_g = max(np.abs(q_g[:min(t_g[e], t_ins[e]), e] - q_full[:min(t_g[e], t_ins[e]), e]).max()
                for e in range(ENVS))
    assert err_g < 5e-3, (err_g, where)

    ins_task = task.for_phase(1)
    assert ins_task is task.for_phase(2) and ins_task.contact_slots == 92
    # The grouped step hands states back in the full model's layout (banks, checkpoints).
    assert i.data._impl.contact.dist.shape == (STEPS, ENVS, 104)
    ph_i = _phase_of(i)
    engaged = []  # per episode the expert completed in the full model: did ROTATE engage?
    for e in range(ENVS):
        rot_i = _first(ph_i, 2)[e]  # model step j follows full step t_ins + 1 + j
        # INSERT completes on the phase model as on the full one, within 20 steps (1 s) of it:
        # the insertion's stick-slip turns the two programs' float32 rounding into a few steps'
        # difference that depends on the compile and the CPU (-9 to +8 measured), where a model
        # missing a pair INSERT needs never completes ...
        assert rot_i >= 0 and t_rot[e] > 0, (e, rot_i, t_rot[e], where)
        assert abs(rot_i + t_ins[e] + 1 - t_rot[e]) <= 20, (e, rot_i + t_ins[e] + 1, t_rot[e], where)
        # ... with the wrench inserted on both (the insertion predicate holds each slot centre
        # within 2.5 mm of the bolt axis: measured <= 2.34 mm apart) and the nut not yet turned ...
        a, b = q_full[t_rot[e], e], q_i[rot_i, e]
        assert np.abs(a[w:w + 3] - b[w:w + 3]).max() < 5e-3, (e, np.abs(a[w:w + 3] - b[w:w + 3]).max(), where)
        assert abs(a[n] - b[n]) < 1e-2, (e, a[n], b[n], where)
        # ... and ROTATE engages the nut: on the phase model it turns past 0.03 rad within 20
        # steps of the switch (measured 3-10 steps; on stop 35's CI machine 0.010 rad at 10
        # steps, a later onset). Whether a rotation then completes is chaotic, on either model:
        # the expert's own rotation stalls on about one smoke episode in five (the demos'
        # failures), and a phase model's stalled at 0.05-0.13 rad on some episodes whose full
        # model completed, or never engaged (NOTES.md, sessions 13 and 26). So per-phase *success*
        # parity is a many-episode measurement (tools/gpu_session.sh phase-parity); here, of the
        # episodes the full model completed, the phase model engages on at least one (a model
        # without the jaw-nut pairs engages on none).
        if ok[e]:
            engaged.append(0 < _first_turn(q_i[rot_i:, e, n]) <= 20)
    assert any(engaged), (engaged, where)


def _first_turn(nut, by=0.03):
    """Steps until the nut has turned past `by` rad from its angle at step 0 (-1: never)."""
    turned = np.asarray(nut) - nut[0] > by
    return int(np.argmax(turned)) if turned.any() else -1


def test_phase_models_are_the_full_physics_in_the_c_engine(demos):
    """C engine, same controls (MJX's, replayed open loop from each demo episode's reset and
    INSERT start): a phase model's trajectory is the full model's bit for bit until a removed
    pair first touches. The expert's own trajectories never make them touch (the census in
    NOTES.md at paper scale), but an open-loop C replay leaves MJX's within a few steps of the
    lift (test_mjx_matches_c_engine_...) and can then meet the table, as on stop 35's CI machine
    (78 contacts): from there on the models differ, as they should. So the replays are compared
    up to that touch, and together they must cover the phase's own contact physics."""
    task, rec = demos.task, demos.rec
    lift = demos.phase_first(1)
    reached = [int(e) for e in np.flatnonzero(np.asarray(lift) > 0)]  # start_insert's rows, in order
    for k in (0, 1):
        contact_steps, cut = 0, []
        for row, e in enumerate(reached):
            start = _rows(demos.insert, row) if k else _rows(demos.grasp, e)
            (m_f, d_f), (m_p, d_p) = task.to_mujoco(start), task.for_phase(k).to_mujoco(start)
            assert m_p.npair == (11 if k == 0 else 23) and m_f.npair == 26
            kept = [{m_p.pair_geom1[q], m_p.pair_geom2[q]} for q in range(m_p.npair)]
            removed = [{m_f.pair_geom1[p], m_f.pair_geom2[p]} for p in range(m_f.npair)
                       if {m_f.pair_geom1[p], m_f.pair_geom2[p]} not in kept]
            # The phase's own contact physics: the fingers on the handle in GRASP, the jaws on
            # the nut in INSERT and ROTATE.
            own = [g for g in kept if {mujoco.mj_id2name(m_f, mujoco.mjtObj.mjOBJ_GEOM, x)[:3] for x in g}
                   & ({"fin", "too", "cap"} if k == 0 else {"jaw"})]
            # GRASP: from the reset to the lift; INSERT + ROTATE: STEPS steps from the INSERT start.
            steps = range(0, lift[e]) if k == 0 else range(lift[e], lift[e] + STEPS)
            for t in steps:
                if rec["done"][t, e]:
                    break
                for d in (d_f, d_p):
                    d.ctrl[:] = rec["ctrl"][t, e]
                touched = touching = False
                for _ in range(task.config.substeps):
                    mujoco.mj_step(m_f, d_f)
                    mujoco.mj_step(m_p, d_p)
                    pairs = [{d_f.contact[c].geom1, d_f.contact[c].geom2} for c in range(d_f.ncon)]
                    touched |= any(p in removed for p in pairs)
                    touching |= any(p in own for p in pairs)
                if touched:
                    cut.append((e, t))
                    break
                contact_steps += touching
                assert np.array_equal(d_f.qpos, d_p.qpos) and np.array_equal(d_f.qvel, d_p.qvel), (
                    k, e, t, np.abs(d_f.qpos - d_p.qpos).max(), machine.describe())
        # Measured over the 4 episodes on ten realisations: GRASP 36-38 steps of finger contact,
        # INSERT + ROTATE 137-219 of jaw contact (NOTES.md, session 26).
        assert contact_steps >= (20 if k == 0 else 100), (k, contact_steps, cut, machine.describe())
