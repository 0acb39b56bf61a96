"""frx.aot: an executable compiled ahead of time runs at the call with arguments of its kind."""

import jax
import jax.numpy as jp
import numpy as np

from frx.aot import AheadOfTime, compile_ahead, signature
from frx.compiled import fresh_staging_caches
from frx.program_time import ProgramTime


def _program():
    def f(x, y):
        for _ in range(30):
            x = jp.sin(x) * y["scale"] + jp.cos(x)
        return x
    return AheadOfTime(jax.jit(f))


def test_a_kept_executable_runs_without_tracing_even_after_the_caches_are_emptied():
    f = _program()
    stand_in = (jax.ShapeDtypeStruct((8,), jp.float32), {"scale": jax.ShapeDtypeStruct((), jp.float32)})
    compile_ahead(f, *stand_in)
    fresh_staging_caches()  # what every stage start does
    x, y = jp.linspace(0, 1, 8), {"scale": jp.asarray(1.5, jp.float32)}
    with ProgramTime() as pt:
        got = f(x, y)
    assert pt.summary()["trace_s"] == 0.0 and pt.summary()["making_s"] < 0.05, pt.summary()
    np.testing.assert_allclose(got, f.jitted(x, y), rtol=1e-6)
    # Another shape: the jitted function, traced for it; same values as ever.
    with ProgramTime() as other:
        got = f(jp.ones(5), y)
    assert other.summary()["trace_s"] > 0.0
    np.testing.assert_allclose(got, f.jitted(jp.ones(5), y), rtol=1e-6)
    # Traced inside another program, it is that program's part (no executable called on tracers).
    assert jax.eval_shape(f, x, y).shape == (8,)
    np.testing.assert_allclose(jax.jit(lambda a: f(a, y).sum())(x), f.jitted(x, y).sum(), rtol=1e-6)


def test_signature_tells_weak_types_and_structures_apart():
    a = signature((jp.ones(3), {"s": jp.float32(2.0)}))
    sds = jax.ShapeDtypeStruct
    assert a == signature((sds((3,), jp.float32), {"s": sds((), jp.float32)}))
    assert a != signature((jp.ones(3), {"s": 2.0}))  # a Python float is weakly typed
    assert a != signature((jp.ones(3), {"t": jp.float32(2.0)}))
    assert a != signature((jp.ones(4), {"s": jp.float32(2.0)}))
    assert signature((object(),)) is None
