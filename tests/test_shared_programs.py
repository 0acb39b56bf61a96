"""Programs meant to be shared between stages see the same input types: evaluate's rollout from
reset (GRASP) and from the start banks (INSERT, ROTATE; collect-terminals, label-rollouts)
compiles once, not once per kind of start (a weak-typed field alone makes XLA compile again;
on the 2-core CPU each rollout compile costs minutes)."""

import jax
import jax.numpy as jp
import numpy as np

from frx.rl.residual_env import sample_starts
from frx.sim import state_io


def test_reset_and_bank_starts_have_identical_avals(task):
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    reset = jax.eval_shape(task.batched.reset, keys)
    row = jax.tree.map(lambda x: np.zeros((3,) + x.shape[1:], x.dtype), state_io.fields(reset))
    bank = {k: jp.asarray(v) for k, v in row.items()}
    drawn = jax.eval_shape(lambda b, p, k: sample_starts(task, b, p, k, 2), bank, jp.asarray(1),
                           jax.random.PRNGKey(1))
    a, b = (jax.tree_util.tree_flatten_with_path(x)[0] for x in (reset, drawn))
    assert [p for p, _ in a] == [p for p, _ in b]
    for (path, x), (_, y) in zip(a, b, strict=True):
        assert (x.dtype, x.shape, x.weak_type) == (y.dtype, y.shape, y.weak_type), jax.tree_util.keystr(path)
