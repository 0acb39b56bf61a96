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


def test_cpu_compile_flags_are_added_once_and_never_override(monkeypatch):
    import os

    from frx import compiled

    monkeypatch.setattr(compiled.os.path, "exists", lambda p: False)  # no GPU device node
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
    compiled.use_cpu_compile_flags()
    compiled.use_cpu_compile_flags()
    assert os.environ["XLA_FLAGS"] == ("--xla_force_host_platform_device_count=4 "
                                       "--xla_cpu_use_fusion_emitters=false")
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")  # the user's choice stays
    compiled.use_cpu_compile_flags()
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"
    monkeypatch.setattr(compiled.os.path, "exists", lambda p: p == "/dev/nvidiactl")  # a GPU machine
    monkeypatch.delenv("XLA_FLAGS")
    compiled.use_cpu_compile_flags()
    assert "XLA_FLAGS" not in os.environ
