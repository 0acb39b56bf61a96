"""Each predicate on hand-built true and false states."""

import jax
import jax.numpy as jp
import numpy as np
import pytest
from brax import math as bmath
from mujoco import mjx

from frx.sim.wrench_task import INSERT, ROTATE


@pytest.fixture(scope="module")
def base(task):
    return jax.jit(task.reset)(jax.random.PRNGKey(1), 2)


@pytest.fixture(scope="module")
def check(task):
    def f(state):
        data = mjx.forward(task.model_of(state), state.data)
        s = state.replace(data=data)
        return task.flags(s), task.insertion_geometry(s)
    return jax.jit(f)


def _set(task, state, wrench_pos=None, wrench_yaw=None, tcp=None, fingers=None, nut=None, tilt=0.0):
    q = state.data.qpos
    w, h = task.idx.wrench_qpos, task.idx.hand_qpos
    if wrench_pos is not None:
        q = q.at[w:w + 3].set(jp.asarray(wrench_pos))
    if wrench_yaw is not None:
        quat = bmath.quat_mul(bmath.euler_to_quat(jp.array([0.0, 0.0, np.rad2deg(wrench_yaw)])),
                              bmath.euler_to_quat(jp.array([np.rad2deg(tilt), 0.0, 0.0])))
        q = q.at[w + 3:w + 7].set(quat)
    if tcp is not None:
        q = q.at[h:h + 3].set(jp.asarray(tcp))
        q = q.at[h + 3].set(wrench_yaw if wrench_yaw is not None else 0.0)
    if fingers is not None:
        fl, fr = task.idx.finger_qpos
        q = q.at[fl].set(fingers).at[fr].set(fingers)
    if nut is not None:
        q = q.at[task.idx.nut_qpos].set(nut)
    return state.replace(data=state.data.replace(qpos=q))


def _held(task, state, lift):
    """Wrench level, handle between closed fingers, handle bottom `lift` above the lips."""
    z = task.holder_top + lift + task.handle_half[2] + 0.003
    wpos = np.array([0.05, 0.0, z])
    tcp = wpos + task.handle_pos
    return _set(task, state, wrench_pos=wpos, wrench_yaw=0.0, tcp=tcp, fingers=task.handle_half[1])


def test_grasped_true_and_false(task, base, check):
    held = _held(task, base, lift=0.03)
    assert bool(check(held)[0].grasped)
    # Same pose, fingers open: not grasped.
    assert not bool(check(_set(task, held, fingers=0.02))[0].grasped)
    # Closed on the handle but still resting in the holder: not lifted clear.
    assert not bool(check(_held(task, base, lift=0.002))[0].grasped)
    # Fingers closed on air 3 cm along the handle past its end.
    off = _set(task, held, tcp=np.asarray(held.data.qpos[task.idx.hand_qpos:task.idx.hand_qpos + 3])
               + np.array([-0.09, 0.0, 0.0]))
    assert not bool(check(off)[0].grasped)


def _at_nut(task, state, depth, dx=0.0, dyaw=0.0, tilt=0.0):
    bolt = np.asarray(state.bolt_pos)
    nut_top = bolt[2] + task.nut_base_z + task.config.nut_height
    z = nut_top - depth * task.config.jaw_height + task.config.jaw_height / 2.0
    nut_angle = 0.3
    return _set(task, state, wrench_pos=[bolt[0] + dx, bolt[1], z], wrench_yaw=nut_angle + dyaw,
                nut=nut_angle, tilt=tilt)


def test_inserted_true_and_each_tolerance_false(task, base, check):
    flags, geo = check(_at_nut(task, base, depth=0.9))
    assert bool(flags.inserted)
    np.testing.assert_allclose(float(geo["depth"]), 0.9, atol=1e-4)
    assert float(geo["offset"]) < 1e-5 and float(geo["yaw_error"]) < 1e-4
    # Yaw equal modulo 60 degrees is still aligned with a pair of flats.
    assert bool(check(_at_nut(task, base, depth=0.9, dyaw=np.pi / 3))[0].inserted)
    assert not bool(check(_at_nut(task, base, depth=0.3))[0].inserted)  # too shallow
    assert not bool(check(_at_nut(task, base, depth=0.9, dx=0.004))[0].inserted)  # off axis
    assert not bool(check(_at_nut(task, base, depth=0.9, dyaw=0.25))[0].inserted)  # misaligned
    assert not bool(check(_at_nut(task, base, depth=0.9, tilt=0.3))[0].inserted)  # tilted


def test_rotated_needs_60_degrees_and_insertion(task, base, check):
    s = _at_nut(task, base, depth=0.9).replace(phase=jp.asarray(ROTATE), nut_angle0=jp.asarray(0.3))
    q = s.data.qpos
    turned = s.replace(data=s.data.replace(qpos=q.at[task.idx.nut_qpos].add(np.deg2rad(61))))
    # Wrench turned with the nut so it stays aligned.
    w = task.idx.wrench_qpos
    wq = bmath.quat_mul(bmath.euler_to_quat(jp.array([0.0, 0.0, 61.0])), q[w + 3:w + 7])
    turned = turned.replace(data=turned.data.replace(qpos=turned.data.qpos.at[w + 3:w + 7].set(wq)))
    assert bool(check(turned)[0].rotated)
    short = s.replace(data=s.data.replace(qpos=q.at[task.idx.nut_qpos].add(np.deg2rad(55))))
    assert not bool(check(short)[0].rotated)
    # Clockwise 61 degrees does not count.
    cw = s.replace(data=s.data.replace(qpos=q.at[task.idx.nut_qpos].add(-np.deg2rad(61))))
    assert not bool(check(cw)[0].rotated)
    # Turned far enough but the wrench has been lifted off: not rotated.
    lifted = turned.replace(data=turned.data.replace(qpos=turned.data.qpos.at[w + 2].add(0.02)))
    assert not bool(check(lifted)[0].rotated)
    # Not in ROTATE yet (nut_angle0 not set by the phase machine): not rotated.
    assert not bool(check(turned.replace(phase=jp.asarray(INSERT)))[0].rotated)
