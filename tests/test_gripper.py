"""The gripper command: open/close at 0 (binary, the default) or a force proportional to it.

Session 31 found the paper-scale base's failed grasps closing with graded commands (median 0.57
after the close, vs 0.82 in its successes) and the force-controlled fingers stopping short of
the handle; executing the command as open/close took GRASP from 61.7 to 74.2 % (NOTES.md)."""

import dataclasses

import jax
import jax.numpy as jp
import numpy as np
import pytest

from frx.sim.wrench_task import TaskConfig, WrenchTask

GRIPS = (1.0, 0.3, -0.3, -1.0)


def _closing(task: WrenchTask, steps: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Finger opening (m) after `steps` control steps of each command in GRIPS, hand still, from
    the reset pose (fingers open, hand in the air above the holder); and the proprio flags."""
    fl, fr = task.idx.finger_qpos

    def run(grip):
        s = task.reset(jax.random.PRNGKey(0), 0)
        action = jp.zeros(7).at[6].set(grip)
        s = jax.lax.fori_loop(0, steps, lambda _, s: task.step(s, action), s)
        return s.data.qpos[fl] + s.data.qpos[fr], task.proprio(s)[7]

    opening, flag = jax.jit(jax.vmap(run))(jp.asarray(GRIPS))
    return np.asarray(opening), np.asarray(flag)


@pytest.fixture(scope="module")
def both():
    binary = WrenchTask(TaskConfig())
    assert binary.config.binary_gripper  # the default
    continuous = WrenchTask(dataclasses.replace(TaskConfig(), binary_gripper=False))
    return _closing(binary), _closing(continuous)


def test_binary_gripper_closes_fully_on_any_positive_command(both):
    (open_b, flag_b), (open_c, _) = both
    start = open_b[3]  # -1: the fingers stay open
    # Full and partial commands give the same physical closing; negative ones stay open.
    assert open_b[0] == pytest.approx(open_b[1], abs=1e-6)
    assert open_b[2] == pytest.approx(open_b[3], abs=1e-6)
    assert start - open_b[0] > 0.01  # closed by more than a centimetre in 4 steps
    # Force-proportional: 0.3 closes less far than 1.0 in the same time.
    assert open_c[1] - open_c[0] > 0.002
    assert open_c[0] == pytest.approx(open_b[0], abs=1e-6)  # +-1 is the same in both modes
    np.testing.assert_array_equal(flag_b, [1.0, 1.0, 0.0, 0.0])
