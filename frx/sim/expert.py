"""Scripted privileged expert: a memoryless state machine on ground-truth poses.

Each phase's action is a pure function of the env state (object poses, the actual grasp,
known geometry), so it is batched and jit-able like the env itself. The strategy is fixed,
without recovery behaviours, so its terminal states are narrow, as the paper's expert's are.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jp
from brax import math as bmath

from frx.sim import robot
from frx.sim.wrench_task import EnvState, WrenchTask


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    pos_gain: float = 1.0  # fraction of the remaining error commanded per step
    rot_gain: float = 1.0
    max_speed: float = 0.012  # m per control step
    fine_speed: float = 0.004  # m per step when close to contact
    pregrasp_height: float = 0.05
    lift_height: float = 0.07
    hover: float = 0.02  # jaw bottom above the nut top before descending
    rotate_rate: float = 0.035  # rad of nut rotation commanded per step
    press: float = 0.0  # extra downward target during ROTATE (m); 0 holds the height
    # Perturbations used by the coupling study: the insertion controller can be told to
    # assume the nominal grasp, and the insertion can stop at a chosen engagement depth.
    nominal_grasp: bool = False  # the insertion assumes the wrench sits centred in the hand


class Perturbation(NamedTuple):
    """Per-env knobs of the coupling study (arrays, so one compiled program covers a sweep)."""

    grasp_offset: jax.Array  # grasp this far (m) along the handle from its centre
    insert_depth: jax.Array  # jaw/nut overlap (fraction of the jaw height) to insert and hold


def _pose_action(state: EnvState, goal_pos, goal_quat, grip, speed, cfg: ExpertConfig):
    """Move the controller's target (not the TCP) towards the goal at a bounded rate.

    Deltas relative to the target keep the commanded pose exactly at the goal once reached;
    deltas relative to the TCP would leave a blocked hand's target running ahead (the servo
    then pushes with kp * lead, e.g. 60 N into the nut)."""
    dp = goal_pos - state.target_pos
    n = jp.linalg.norm(dp)
    dp = dp * jp.minimum(1.0, speed / jp.maximum(n, 1e-9)) * cfg.pos_gain
    dq = bmath.quat_mul(goal_quat, bmath.quat_inv(state.target_quat))
    dq = dq * jp.sign(dq[0] + 1e-12)
    angle = 2.0 * jp.arccos(jp.clip(dq[0], -1.0, 1.0))
    axis = dq[1:] / jp.maximum(jp.linalg.norm(dq[1:]), 1e-9)
    rot = axis * jp.minimum(angle, robot.ROT_SCALE) * cfg.rot_gain
    return jp.concatenate([dp / robot.POS_SCALE, rot / robot.ROT_SCALE, jp.atleast_1d(grip)])


def _yaw_quat(yaw):
    return robot.axis_angle_quat(jp.array([0.0, 0.0, 1.0]) * yaw)


def _yaw_of(quat):
    x = bmath.rotate(jp.array([1.0, 0.0, 0.0]), quat)
    return jp.arctan2(x[1], x[0])


def _wrap(a, period):
    return jp.mod(a + period / 2.0, period) - period / 2.0


class Expert:
    def __init__(self, task: WrenchTask, config: ExpertConfig | None = None):
        self.task = task
        self.config = config or ExpertConfig()

    def act(self, state: EnvState, perturb: Perturbation | None = None) -> jax.Array:
        """7-D action for one env in whatever phase it is in."""
        if perturb is None:
            perturb = Perturbation(jp.asarray(0.0), jp.asarray(1.0))
        return jax.lax.switch(jp.clip(state.phase, 0, 2),
                              [self._grasp, self._insert, self._rotate], state, perturb)

    # -------------------------------------------------------------- GRASP
    def _grasp(self, state: EnvState, p: Perturbation) -> jax.Array:
        task, cfg = self.task, self.config
        tcp_pos, tcp_quat = task.tcp_pose(state)
        wpos, wquat = task.wrench_pose(state.data)
        grasp_pos = wpos + bmath.rotate(
            jp.asarray(task.handle_pos) + jp.stack([p.grasp_offset, 0.0, 0.0]), wquat)
        # Fingers close across the handle's width: the hand's y axis along the wrench's y.
        goal_quat = _yaw_quat(_yaw_of(wquat))
        above = grasp_pos + jp.array([0.0, 0.0, cfg.pregrasp_height])
        fl, fr = task.idx.finger_qpos
        opening = state.data.qpos[fl] + state.data.qpos[fr]
        finger_speed = jp.abs(state.data.qvel[task.idx.finger_dof[0]]) + jp.abs(
            state.data.qvel[task.idx.finger_dof[1]])
        width = 2.0 * task.handle_half[1]
        # Soft contacts let the squeezed pads sink up to ~2 mm each into the handle.
        on_handle = (opening > width - 0.005) & (opening < width + 0.002)
        holding = on_handle & (finger_speed < 0.05)
        xy_err = jp.linalg.norm(tcp_pos[:2] - grasp_pos[:2])
        yaw_err = jp.abs(_wrap(_yaw_of(tcp_quat) - _yaw_of(wquat), 2 * jp.pi))
        z_err = jp.abs(tcp_pos[2] - grasp_pos[2])
        aligned = (xy_err < 0.002) & (yaw_err < 0.03)
        # The finger teeth pass under the handle only from the right height.
        at_grasp = aligned & (z_err < 0.0007)
        closing = aligned & (z_err < 0.002) & (opening > width - 0.002) & (opening < 0.055)
        lifted = tcp_pos[2] > grasp_pos[2] + 0.004
        lift = grasp_pos.at[2].set(grasp_pos[2] + cfg.lift_height)
        # Keep lifting once the handle is off the cradles, even while the fingers settle.
        carrying = on_handle & lifted
        goal = jp.where(holding | carrying, lift,
                        jp.where(closing | at_grasp, grasp_pos, jp.where(aligned, grasp_pos, above)))
        speed = jp.where(aligned & ~(holding | carrying), cfg.fine_speed, cfg.max_speed)
        grip = jp.where(holding | carrying | at_grasp | closing, 1.0, -1.0)
        goal_quat = jp.where(holding | carrying, tcp_quat, goal_quat)
        return _pose_action(state, goal, goal_quat, grip, speed, cfg)

    # -------------------------------------------------------------- INSERT
    def nominal_hand_from_wrench(self) -> tuple[jax.Array, jax.Array]:
        """Where the wrench sits in the hand for the expert's own grasp (handle centred, level)."""
        return -jp.asarray(self.task.handle_pos), jp.array([1.0, 0.0, 0.0, 0.0])

    def _seat_z(self, state: EnvState, depth) -> jax.Array:
        """Slot-centre height at which the jaws overlap the nut by `depth` of their height."""
        nut_top = state.bolt_pos[2] + self.task.nut_base_z + self.task.config.nut_height
        jh = self.task.config.jaw_height
        return nut_top - depth * jh + jh / 2.0 + 0.0005

    def _insert(self, state: EnvState, p: Perturbation) -> jax.Array:
        task, cfg = self.task, self.config
        tcp_pos, tcp_quat = task.tcp_pose(state)
        wpos, wquat = task.wrench_pose(state.data)
        # Wrench pose in the hand frame: actual (privileged) or the nominal assumption.
        rel_pos = bmath.inv_rotate(wpos - tcp_pos, tcp_quat)
        rel_quat = bmath.quat_mul(bmath.quat_inv(tcp_quat), wquat)
        if cfg.nominal_grasp:
            rel_pos, rel_quat = self.nominal_hand_from_wrench()
        bolt = state.bolt_pos
        nut_yaw = state.data.qpos[task.idx.nut_qpos]
        wyaw = _yaw_of(bmath.quat_mul(tcp_quat, rel_quat))
        goal_wyaw = wyaw - _wrap(wyaw - nut_yaw, jp.pi / 3.0)
        seat_z = self._seat_z(state, p.insert_depth)
        hover_z = self._seat_z(state, 0.0) + cfg.hover
        # Hand goal such that the (believed) slot pose equals the goal slot pose.
        goal_wquat = _yaw_quat(goal_wyaw)
        goal_hquat = bmath.quat_mul(goal_wquat, bmath.quat_inv(rel_quat))

        def hand_goal(slot_z):
            slot = jp.array([bolt[0], bolt[1], slot_z])
            return slot - bmath.rotate(rel_pos, goal_hquat)

        believed_slot = tcp_pos + bmath.rotate(rel_pos, tcp_quat)
        xy_err = jp.linalg.norm(believed_slot[:2] - bolt[:2])
        yaw_err = jp.abs(_wrap(wyaw - goal_wyaw, 2 * jp.pi))
        aligned = (xy_err < 0.0008) & (yaw_err < 0.02)
        low = believed_slot[2] < hover_z - 0.003
        goal = jp.where(aligned, hand_goal(seat_z), hand_goal(hover_z))
        # Keep hovering height until aligned; never drag sideways while the jaws are low.
        goal = jp.where(~aligned & low, hand_goal(believed_slot[2] + 0.004), goal)
        speed = jp.where(low | aligned, cfg.fine_speed, cfg.max_speed)
        return _pose_action(state, goal, goal_hquat, 1.0, speed, cfg)

    # -------------------------------------------------------------- ROTATE
    def _rotate(self, state: EnvState, p: Perturbation) -> jax.Array:
        task, cfg = self.task, self.config
        tcp_pos, tcp_quat = task.tcp_pose(state)
        wpos, wquat = task.wrench_pose(state.data)
        # Each step: the slot centred on the bolt axis at the engagement depth `insert_depth`
        # (minus an optional press), its yaw `rotate_rate` past the wrench's actual yaw, through
        # the actual grasp. Re-centring every step keeps the jaws from jamming radially, and a
        # goal taken from the actual yaw cannot wind up ahead of a stalled nut.
        rel_pos = bmath.inv_rotate(wpos - tcp_pos, tcp_quat)
        rel_quat = bmath.quat_mul(bmath.quat_inv(tcp_quat), wquat)
        goal_wquat = _yaw_quat(_yaw_of(wquat) + cfg.rotate_rate)
        goal_hquat = bmath.quat_mul(goal_wquat, bmath.quat_inv(rel_quat))
        seat = self._seat_z(state, p.insert_depth) - cfg.press
        slot = jp.array([state.bolt_pos[0], state.bolt_pos[1], seat])
        goal = slot - bmath.rotate(rel_pos, goal_hquat)
        return _pose_action(state, goal, goal_hquat, 1.0, cfg.max_speed, cfg)
