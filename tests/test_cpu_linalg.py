"""frx.sim.cpu_linalg: batched Cholesky factorisations and triangular solves big enough for
jaxlib's LAPACK kernels to fan out (and, two at once, deadlock a 2-core pool) leave LAPACK for
XLA's own ops and finish with LAPACK's numbers; small batches (the suite's) keep LAPACK."""

import inspect
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jp

import frx.sim  # noqa: F401  (installs the lowerings)


def two_factorisations(a, b):
    """Two independent factorisations and a solve in one program (XLA runs the two at once)."""
    n = a.shape[-1]
    a = a @ a.mT + n * jp.eye(n)
    b = b @ b.mT + n * jp.eye(n)
    la, lb = jp.linalg.cholesky(a), jp.linalg.cholesky(b)
    return la, lb, jax.scipy.linalg.solve_triangular(la, b, lower=True)


def _inputs(batch: int, n: int):
    a = jax.random.normal(jax.random.PRNGKey(0), (batch, n, n))
    return a, a + 1


def test_small_batches_stay_on_lapack_and_big_ones_leave_it():
    small = jax.jit(two_factorisations).lower(*_inputs(6, 15)).as_text()
    assert "lapack_spotrf_ffi" in small and "lapack_strsm_ffi" in small
    big = jax.jit(two_factorisations).lower(*_inputs(512, 24)).as_text()
    assert "lapack" not in big and "stablehlo.cholesky" in big and "stablehlo.triangular_solve" in big


def test_two_big_factorisations_at_once_finish_and_agree_with_numpy():
    # In a child process: without the lowerings this program never returns (jaxlib 0.10, 2
    # threads: every run of 200 calls hung), and a hang here must fail, not stall.
    child = "import jax, jax.numpy as jp, numpy as np\nimport frx.sim\n" + inspect.getsource(
        two_factorisations) + textwrap.dedent("""
        a = jax.random.normal(jax.random.PRNGKey(0), (512, 24, 24)); b = a + 1
        f = jax.jit(two_factorisations)
        for i in range(200):
            la, lb, x = f(a + i * 1e-3, b)
        A = np.asarray(a + 199e-3, np.float64); A = A @ A.transpose(0, 2, 1) + 24 * np.eye(24)
        B = np.asarray(b, np.float64); B = B @ B.transpose(0, 2, 1) + 24 * np.eye(24)
        L = np.linalg.cholesky(A); X = np.linalg.solve(L, B)
        rel = lambda got, want: np.abs(np.asarray(got) - want).max() / np.abs(want).max()
        print(rel(la, L), rel(x, X))
    """)
    out = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    chol_err, solve_err = map(float, out.stdout.split()[-2:])
    assert chol_err < 1e-5 and solve_err < 1e-4, (chol_err, solve_err)
