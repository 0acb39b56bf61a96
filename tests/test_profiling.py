"""frx.profiling: a program's device time charged to the named scopes that spent it."""

import jax
import jax.numpy as jp

from frx import profiling


def test_scope_path_reads_scopes_through_transforms_and_structure():
    scopes = profiling.SCOPES
    path = ("jit(collect)/while/body/env_step/physics/vmap()/while/body/closed_call/step/forward/"
            "solve/while/body/mul")
    assert profiling.scope_path(path, scopes) == ("env_step", "physics", "solve")
    assert profiling.scope_path("jit(run)/while/body/closed_call/vmap(render)/reduce_min",
                                scopes) == ("render",)
    assert profiling.scope_path("jit(f)/while/body/learn/transpose(jvp(residual_policy))/dot_general",
                                scopes) == ("learn", "residual_policy")
    assert profiling.scope_path("jit(f)/reduce_sum", scopes) == ()
    # A fused op's op_name may list several ("a;b"): the first is the fusion's root.
    assert profiling.scope_path("jit(f)/render/mul;jit(f)/physics/add", scopes) == ("render",)


def test_metadata_less_instructions_take_their_callers_op_name():
    text = """HloModule jit_f, entry_computation_layout={()->f32[]}

%body (p: (s32[], f32[8])) -> (s32[], f32[8]) {
  %p = (s32[], f32[8]) parameter(0)
  %dot.9 = f32[8] dot(%a, %b), lhs_contracting_dims={0}
  ROOT %t = (s32[], f32[8]) tuple(%i, %dot.9)
}

ENTRY %main () -> f32[] {
  %while.3 = (s32[], f32[8]) while(%init), condition=%cond, body=%body, """ \
        """metadata={op_name="jit(f)/physics/while"}
  ROOT %r = f32[] reduce(%x, %c), to_apply=%add, metadata={op_name="jit(f)/reduce_sum"}
}
"""
    names, flow = profiling._parse(text)
    assert flow == {"while.3"}
    assert names["dot.9"] == "jit(f)/physics/while"  # from the loop that runs it
    assert names["r"] == "jit(f)/reduce_sum" and "while.3" not in names


def test_profile_charges_the_time_to_the_scope_that_spent_it():
    """A scope doing ~100x the arithmetic of another gets most of the measured op time, inside
    a scan and a vmap as the hot loops have them; the loop itself is not counted twice."""
    def body(x, _):
        with jax.named_scope("physics"):
            y = jax.vmap(lambda a: jp.tanh(a @ a.T) @ a)(x)  # [4, 192, 192] matmuls
        with jax.named_scope("render"):
            z = y + 1.0
        return z * 0.5, None

    @jax.jit
    def run(x):
        return jax.lax.scan(body, x, None, length=8)[0].sum()

    x = jp.ones((4, 192, 192)) * 0.01
    compiled = run.lower(x).compile()
    r = profiling.profile(compiled, (x,), reps=3)
    total = sum(r["by_scope"].values())
    assert abs(total - r["device_s"]) < 1e-6 * max(1.0, total)
    assert r["by_scope"].get("physics", 0.0) > 0.6 * total, r["by_scope"]
    assert r["by_scope"].get("render", 0.0) < r["by_scope"]["physics"] / 5, r["by_scope"]
    text = profiling.table(r, "toy", per=8 * 4, unit="env-step")
    assert "physics" in text.splitlines()[2]  # the costliest row comes first
