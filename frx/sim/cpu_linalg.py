"""Batched Cholesky factorisations and triangular solves on XLA:CPU that cannot deadlock.

jaxlib 0.10's CPU LAPACK kernels (`lapack_?potrf_ffi`, `lapack_?trsm_ffi`) split a batch whose
cost reaches 200,000 (n^3 / 3 per Cholesky; read from the kernels' code) into chunks on XLA's
intra-op thread pool and wait for them *on a thread of that pool*. XLA runs a program's
independent ops concurrently, so two such calls at once (MJX's step holds several) can occupy
every thread of a small pool, each waiting for chunks no free thread is left to run: the process
stops for good at 0 % CPU. On this 2-core machine an expert rollout of 224 envs (15 dofs: cost
224 x 1,125) hung that way every time; two independent Cholesky calls over 128 or more 24 x 24
matrices hang within a few calls. A GPU never reaches these kernels.

`install()` lowers exactly the batches that could fan out to XLA's own Cholesky / triangular-solve
ops (expanded into plain loops, no thread pool) and leaves every smaller one on LAPACK, so the
small batches of the test suite compile to the programs they always did."""

from __future__ import annotations

import math

_FAN_OUT_COST = 200_000  # jaxlib's: a batch at or above this cost is split across the pool
_MARGIN = 2  # our cost estimates below may differ from jaxlib's; switch early, never late


def _batch(aval) -> int:
    return math.prod(int(d) for d in aval.shape[:-2])


def install() -> bool:
    """Register the CPU lowerings (idempotent). False where this JAX has no such private hooks
    (a later JAX, whose kernels no longer block inside the pool, needs none)."""
    try:
        from jax._src.interpreters import mlir
        from jax._src.lax import linalg
        lapack_chol, hlo_chol = linalg._cholesky_cpu_lowering, linalg._cholesky_lowering
        lapack_trsm, hlo_trsm = linalg._triangular_solve_cpu_lower, linalg._triangular_solve_lowering
    except (ImportError, AttributeError):
        return False

    def cholesky(ctx, x):
        (aval,) = ctx.avals_in
        n = int(aval.shape[-1])
        fans_out = _batch(aval) * n ** 3 * _MARGIN >= _FAN_OUT_COST
        return (hlo_chol if fans_out else lapack_chol)(ctx, x)

    def triangular_solve(ctx, a, b, **kw):
        a_aval, b_aval = ctx.avals_in
        m, n = (int(d) for d in b_aval.shape[-2:])
        k = max(m, n)  # a is m x m or n x n: k * m * n bounds jaxlib's cost on either side
        fans_out = _batch(b_aval) * k * m * n * _MARGIN >= _FAN_OUT_COST
        return (hlo_trsm if fans_out else lapack_trsm)(ctx, a, b, **kw)

    mlir.register_lowering(linalg.cholesky_p, cholesky, platform="cpu")
    mlir.register_lowering(linalg.triangular_solve_p, triangular_solve, platform="cpu")
    return True
