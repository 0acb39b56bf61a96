"""The floating parallel-jaw hand: 7-D operational-space deltas -> joint servo targets.

Everything robot-specific lives here, so an arm with differential IK can replace the
floating hand by reimplementing these three functions against its own joints.
The hand's joints are slide x/y/z then hinge yaw(z), pitch(y), roll(x), all about the tool
centre point (TCP), so the TCP pose is R = Rz(yaw) Ry(pitch) Rx(roll) at (x, y, z).
"""

from __future__ import annotations

import jax
import jax.numpy as jp
from brax import math as bmath

POS_SCALE = 0.02  # m per control step at |action| = 1 (0.4 m/s at 20 Hz)
ROT_SCALE = 0.1  # rad per control step at |action| = 1
MAX_LEAD = 0.03  # the target never runs further than this ahead of the TCP (anti-windup)
WORKSPACE_LO = jp.array([-0.35, -0.35, 0.0])
WORKSPACE_HI = jp.array([0.35, 0.35, 0.35])
FINGER_FORCE = 12.0  # N per finger at |gripper| = 1; the fingers are force-controlled


def axis_angle_quat(v: jax.Array) -> jax.Array:
    angle = jp.linalg.norm(v)
    axis = v / jp.maximum(angle, 1e-9)
    return jp.concatenate([jp.cos(angle / 2)[None], jp.sin(angle / 2) * axis])


def apply_action(target_pos: jax.Array, target_quat: jax.Array, tcp_pos: jax.Array,
                 action: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """World-frame deltas update the Cartesian target. Returns (pos, quat, gripper)."""
    action = jp.clip(jp.nan_to_num(action), -1.0, 1.0)
    pos = target_pos + POS_SCALE * action[:3]
    pos = jp.clip(pos, tcp_pos - MAX_LEAD, tcp_pos + MAX_LEAD)
    pos = jp.clip(pos, WORKSPACE_LO, WORKSPACE_HI)
    quat = bmath.quat_mul(axis_angle_quat(ROT_SCALE * action[3:6]), target_quat)
    quat = quat / jp.linalg.norm(quat)
    return pos, quat, action[6]


def quat_to_zyx(quat: jax.Array) -> jax.Array:
    """(yaw, pitch, roll) with R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r = bmath.quat_to_3x3(quat)
    yaw = jp.arctan2(r[1, 0], r[0, 0])
    pitch = jp.arcsin(jp.clip(-r[2, 0], -1.0, 1.0))
    roll = jp.arctan2(r[2, 1], r[2, 2])
    return jp.stack([yaw, pitch, roll])


def hand_quat(q_rot: jax.Array) -> jax.Array:
    """Quaternion of the TCP from the (yaw, pitch, roll) joint angles."""
    qz = axis_angle_quat(jp.array([0.0, 0.0, 1.0]) * q_rot[0])
    qy = axis_angle_quat(jp.array([0.0, 1.0, 0.0]) * q_rot[1])
    qx = axis_angle_quat(jp.array([1.0, 0.0, 0.0]) * q_rot[2])
    return bmath.quat_mul(bmath.quat_mul(qz, qy), qx)


def joint_targets(target_pos: jax.Array, target_quat: jax.Array, q_rot: jax.Array,
                  gripper: jax.Array) -> jax.Array:
    """Controls for the 8 actuators: x, y, z, yaw, pitch, roll servo set-points; finger forces."""
    ypr = quat_to_zyx(target_quat)
    # Unwrap yaw next to the current joint angle so a target across +-pi never spins the hand.
    yaw = q_rot[0] + jp.mod(ypr[0] - q_rot[0] + jp.pi, 2 * jp.pi) - jp.pi
    # Force control: a constant squeeze (no servo overshoot against the handle); open at -1.
    finger = FINGER_FORCE * jp.clip(gripper, -1.0, 1.0)
    return jp.concatenate([target_pos, jp.stack([yaw, ypr[1], ypr[2]]), jp.stack([finger, finger])])
