"""Table III's terminal scores come from terminal states kept on disk: restoring them gives
exactly the states the rollout ended in, so a score computed later equals one computed live."""

import jax
import jax.numpy as jp
import numpy as np
import pytest

from frx.sim import state_io
from frx.stages import evaluate as ev


def test_kept_terminal_states_score_as_the_live_ones(task, tmp_path):
    states = task.batched.reset(jax.random.split(jax.random.PRNGKey(7), 4))
    states = states.replace(success=jp.array([True, False, True, True]))
    images = ev.renderer(task)

    def scorer(s):  # depends on the pixels (forward kinematics) and on the raw state
        img = images(s)
        pixels = {v: x.astype(jp.float32) for v, x in img.items()}
        return pixels["wrist"].mean((1, 2, 3)) + pixels["third"].std((1, 2, 3)) + s.data.qpos[:, 0]

    live = np.asarray(scorer(states))
    state_io.save_arrays(tmp_path / "t.npz", ev.terminal_arrays(states))
    kept = state_io.load(tmp_path / "t.npz")
    assert ev.terminal_score(task, scorer, kept) == pytest.approx(live[[0, 2, 3]].mean(), rel=1e-6)
    # The score is a mean over successes only, and absent where nothing succeeded.
    assert ev.terminal_score(task, scorer, kept) != pytest.approx(live.mean(), rel=1e-6)
    kept["success"] = np.zeros(4, bool)
    assert ev.terminal_score(task, scorer, kept) is None
