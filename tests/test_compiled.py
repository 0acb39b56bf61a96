import jax
import jax.numpy as jp

from frx.compiled import memory_maps, release_if_many_maps


def _many_kernels(x):
    for i in range(150):  # unfusable sorts: one JIT-linked kernel (and its mappings) each
        x = jp.sort(jp.tanh(x @ x.T) + i, axis=0)[:, ::-1]
    return x


def test_release_unmaps_compiled_programs_only_past_the_limit():
    before = memory_maps()
    jax.block_until_ready(jax.jit(_many_kernels)(jp.ones((8, 8))))
    held = memory_maps()
    assert held > before + 200, (before, held)  # measured: 434 -> 965
    assert not release_if_many_maps(limit=10**9) and memory_maps() > before + 200
    assert release_if_many_maps(limit=0)
    assert memory_maps() < held - 200, (before, held, memory_maps())  # measured: -> 507
