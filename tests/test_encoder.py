"""The encoders' 3 x 3 stride-2 convolution: the CPU's slices + matmul form is the same
function as XLA's convolution (values, gradients, parameters), and it is what the CPU runs."""

import flax.linen as nn
import jax
import jax.numpy as jp
import numpy as np
import pytest

from frx.policies.encoder import BaseEncoder, ConvTrunk, conv_as_matmul


def _lax_conv(x, kernel):
    return jax.lax.conv_general_dilated(x, kernel, (2, 2), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))


@pytest.mark.parametrize("shape", [(2, 16, 16, 3), (3, 17, 9, 5), (1, 1, 3, 4)])
def test_conv_as_matmul_equals_the_convolution_and_its_gradients(shape):
    kx, kk, kg = jax.random.split(jax.random.PRNGKey(0), 3)
    x = jax.random.normal(kx, shape)
    kernel = jax.random.normal(kk, (3, 3, shape[-1], 7))
    cot = jax.random.normal(kg, (shape[0], -(-shape[1] // 2), -(-shape[2] // 2), 7))

    @jax.jit  # one program per shape (eager, every op compiles on its own: 4x the suite time)
    def both(x, kernel):
        # Gradients w.r.t. both operands, through a nonlinearity (what training differentiates).
        out = []
        for f in (_lax_conv, conv_as_matmul):
            y, vjp = jax.vjp(lambda a, b, f=f: jax.nn.gelu(f(a, b)), x, kernel)
            out.append((f(x, kernel), *vjp(cot)))
        return out

    ref, mine = both(x, kernel)
    assert mine[0].shape == ref[0].shape == cot.shape
    np.testing.assert_allclose(mine[0], ref[0], rtol=1e-5, atol=1e-5)
    for r, m in zip(ref[1:], mine[1:], strict=True):
        np.testing.assert_allclose(m, r, rtol=1e-4, atol=1e-4)


class _NNConvTrunk(nn.Module):
    """The trunk as it was written with nn.Conv (before session 18)."""

    channels: tuple = (32, 64, 64)

    @nn.compact
    def __call__(self, img):
        x = img.astype(jp.float32) / 255.0 - 0.5
        for c in self.channels:
            x = nn.gelu(nn.Conv(c, (3, 3), strides=(2, 2))(x))
        return x


def test_trunk_keeps_nn_conv_parameters_and_outputs():
    img = jax.random.randint(jax.random.PRNGKey(1), (2, 24, 16, 3), 0, 256).astype(jp.uint8)
    key = jax.random.PRNGKey(2)
    ref_vars = _NNConvTrunk().init(key, img)
    for impl in ("matmul", "conv"):
        trunk = ConvTrunk(impl=impl)
        mine = trunk.init(key, img)
        # Same names, shapes and initial draws: old checkpoints load, seeds give the same nets.
        assert jax.tree.structure(mine) == jax.tree.structure(ref_vars)
        for a, b in zip(jax.tree.leaves(mine), jax.tree.leaves(ref_vars), strict=True):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_allclose(trunk.apply(mine, img), _NNConvTrunk().apply(ref_vars, img),
                                   rtol=1e-5, atol=1e-5)
    # The production trunk (impl auto) is the same function too.
    np.testing.assert_allclose(ConvTrunk().apply(ref_vars, img), _NNConvTrunk().apply(ref_vars, img),
                               rtol=1e-5, atol=1e-5)


def test_cpu_training_loop_runs_no_convolution_op():
    """The gradient of a scanned training step (as train-base's chunk and the PPO update run
    it) compiles to matmuls on the CPU, not to XLA:CPU's slow in-loop convolutions."""
    obs = {"third": jp.zeros((4, 16, 16, 3), jp.uint8), "wrist": jp.zeros((4, 16, 16, 3), jp.uint8),
           "proprio": jp.zeros((4, 8))}
    enc = BaseEncoder(features=16)
    params = enc.init(jax.random.PRNGKey(0), obs)

    def step(p, _):
        g = jax.grad(lambda p: jp.sum(enc.apply(p, obs) ** 2))(p)
        return jax.tree.map(lambda a, b: a - 1e-3 * b, p, g), None

    hlo = jax.jit(lambda p: jax.lax.scan(step, p, None, length=2)[0]).lower(params).compile().as_text()
    assert jax.default_backend() == "cpu"
    assert " convolution(" not in hlo and "dot(" in hlo


def test_frx_conv_impl_sets_what_auto_means(monkeypatch):
    """FRX_CONV_IMPL forces the form "auto" compiles to (tools/bench_train_base.py times both on
    one backend); a misspelt value is an error, not a silent default."""
    obs = {"third": jp.zeros((2, 16, 16, 3), jp.uint8), "wrist": jp.zeros((2, 16, 16, 3), jp.uint8),
           "proprio": jp.zeros((2, 8))}
    enc = BaseEncoder(features=8)
    params = enc.init(jax.random.PRNGKey(0), obs)
    hlo = lambda: jax.jit(enc.apply).lower(params, obs).compile().as_text()  # noqa: E731
    monkeypatch.setenv("FRX_CONV_IMPL", "conv")
    assert " convolution(" in hlo()
    monkeypatch.setenv("FRX_CONV_IMPL", "matmul")
    assert " convolution(" not in hlo()
    monkeypatch.setenv("FRX_CONV_IMPL", "cudnn")
    with pytest.raises(ValueError, match="FRX_CONV_IMPL"):
        hlo()
