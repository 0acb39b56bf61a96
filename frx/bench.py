"""Env throughput: control steps/s vs batch size, physics only, with both cameras, and with the
base policy in the loop (the residual env as PPO and evaluation see it)."""

from __future__ import annotations

import copy
import dataclasses
import time

import jax
import jax.numpy as jp
import numpy as np

from frx import control_flow
from frx.sim.wrench_task import WrenchTask

# Zero deltas; the gripper command: 0 (fingers slack; the wrench rests in the holder, as after a
# reset) or 1 (closed: a held wrench stays in the hand, as in INSERT and ROTATE).
REST, HOLD = jp.zeros(7), jp.zeros(7).at[6].set(1.0)


def _program(task: WrenchTask, steps: int, render: bool, action: jax.Array = REST):
    b = task.batched

    def body(carry, _):
        state, acc = carry
        state = b.step_batch(state, jp.broadcast_to(action, (state.phase.shape[0], 7)))
        if render:
            imgs = jax.vmap(task.images)(state)
            # Consume the pixels so XLA cannot drop the render.
            acc = acc + jp.sum(imgs["third"][..., 0], dtype=jp.float32) + jp.sum(
                imgs["wrist"][..., 0], dtype=jp.float32)
        return (state, acc), None

    @jax.jit
    def run(state):
        (state, acc), _ = jax.lax.scan(body, (state, jp.zeros(())), None, length=steps)
        return state.data.qpos.sum() + acc

    return run


def measure(task: WrenchTask, batch: int, steps: int, render: bool, devices: list | None = None,
            state=None, action: jax.Array = REST) -> dict:
    """Control steps/s of `batch` envs (split over `devices` when given: one SPMD program), from
    resets or from `state` (any phase model's layout), every env taking `action`."""
    from frx import parallel

    if state is None:
        state = task.batched.reset(jax.random.split(jax.random.PRNGKey(0), batch))
    state = jax.jit(task.adopt)(state)
    if devices is not None:
        state = parallel.shard_envs(state, batch, devices=devices)
    run = _program(task, steps, render, action)
    t0 = time.perf_counter()
    compiled = run.lower(state).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(state))  # warm-up
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(state))
    dt = time.perf_counter() - t0
    return {"batch": batch, "render": render, "steps": steps, "compile_s": compile_s,
            "seconds": dt, "steps_per_s": batch * steps / dt, "device": str(jax.devices()[0]),
            "devices": len(devices) if devices is not None else 1}


def phase_starts(task: WrenchTask, batch: int, last: int) -> dict[int, tuple]:
    """{k: (states, share)} for k = 1..last: the full model's expert states at the moment each
    env entered phase k from reset, for benches of that phase's model (from a reset, a model
    without the holder and the table would drop the wrench through them and its solver would
    idle). Envs that did not get there keep their reset; `share` is the fraction that did."""
    from frx.sim.expert import Expert

    expert = Expert(task)
    phases = range(1, last + 1)

    def body(carry, _):
        s, kept = carry
        nxt = task.batched.step_batch(s, jax.vmap(expert.act)(s))
        out = []
        for k, kk in zip(phases, kept, strict=True):
            entered = (nxt.phase == k) & (s.phase < k)
            out.append(jax.tree.map(
                lambda a, b, e=entered: jp.where(e.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), nxt, kk))
        return (nxt, tuple(out)), None

    @jax.jit
    def run(s):
        (_, kept), _ = jax.lax.scan(body, (s, (s,) * last), None, length=sum(task.config.horizons[:last]))
        return kept

    kept = run(task.batched.reset(jax.random.split(jax.random.PRNGKey(0), batch)))
    return {k: (st, float(np.mean(np.asarray(st.phase) == k))) for k, st in zip(phases, kept, strict=True)}


def phase_banks(task: WrenchTask, n: int, last: int) -> tuple:
    """(n resets, {k: state_io arrays of n states where phase k begins} for k = 0..last): start
    banks to time each phase's env on states that phase sees (INSERT, ROTATE: the expert's,
    `phase_starts`)."""
    from frx.sim import state_io

    resets = jax.jit(task.batched.reset)(jax.random.split(jax.random.PRNGKey(0), n))
    states = {0: resets, **({k: st for k, (st, _) in phase_starts(task, n, last).items()} if last else {})}
    return resets, {k: state_io.to_arrays(st) for k, st in states.items()}


def measure_policy_loop(task: WrenchTask, policy, batch: int, steps: int, groups: int = 1,
                        contacts: str = "full", compact_share: float = 1.0, seconds: float = 0.0,
                        start_at: float = 0.0) -> dict:
    """Control steps/s of the residual env with a zero residual: both cameras every step, the
    base policy re-planning its H-step chunks (flow sampling), the frozen wrist features, and
    finished episodes restarting from a bank. Untrained base params: the cost is the same.
    The envs' chunk clocks start spread over the H steps of a chunk, as they are in training
    once episodes have ended at different steps (about 1 env in H re-plans each step), rather
    than all re-planning together. `compact_share`: as in make_env.
    `groups` > 1: that many phase runs of `batch` envs stepped as one batch (how
    train-residual trains several phases at once); steps/s counts all groups x batch envs.
    Group g is phase g % 3; `contacts="phase"` steps each on its phase model, as train-residual
    does with `contacts=phase`. `seconds` > 0: the timed run of `steps` steps is repeated
    (fresh keys) until that long has passed, so that two processes measured at once overlap;
    `start_at` > 0 (a Unix time): the timed runs wait for it after the compile and warm-up, so
    processes started together time the same window."""
    from frx.policies.encoder import wrist_trunk_params
    from frx.rl.residual_env import ResidualContext, make_env, stack_contexts

    key = jax.random.PRNGKey(0)
    # Group g starts where phase g % 3 begins, so a phase model is timed on states that phase sees.
    starts, banks = phase_banks(task, batch, min(groups - 1, 2))
    banks = {k: {n: jp.asarray(v) for n, v in b.items()} for k, b in banks.items()}
    imgs = jax.jit(jax.vmap(task.images))(starts)
    obs = {"third": imgs["third"][:1], "wrist": imgs["wrist"][:1],
           "proprio": jax.vmap(task.proprio)(starts)[:1]}
    params = jax.jit(policy.init)(key, obs)
    ctx = stack_contexts([ResidualContext(params, wrist_trunk_params(params), banks[g % 3],
                                          jp.asarray(g % 3, jp.int32)) for g in range(groups)])
    phase_tasks = tuple(task.for_phase(g % 3) for g in range(groups)) if contacts == "phase" else None
    env = make_env(task, policy, batch, alpha=0.1, groups=groups, phase_tasks=phase_tasks,
                   compact_share=compact_share)
    zero = jp.zeros((groups, batch, 7))

    @jax.jit
    def run(state, key):
        def body(carry, k):
            s, acc = carry
            s, o, r, _, *_ = env.step(s, zero, jax.random.split(k, groups))
            return (s, acc + r.sum() + o["wrist_feat"].sum()), None

        (state, acc), _ = jax.lax.scan(body, (state, jp.zeros(())), jax.random.split(key, steps))
        return state, acc

    state, _ = jax.jit(env.reset)(jax.random.split(key, groups), ctx)
    clock = jax.random.randint(jax.random.PRNGKey(2), (groups, batch), 0, policy.horizon)
    state = state._replace(chunk=state.chunk._replace(index=clock))
    # The control flow each step leaves to the host on a GPU (frx.control_flow).
    loops = control_flow.census(lambda s, k: env.step(s, zero, jax.random.split(k, groups)), state, key)
    t0 = time.perf_counter()
    compiled = run.lower(state, key).compile()
    compile_s = time.perf_counter() - t0
    state, acc = compiled(state, key)  # warm-up
    jax.block_until_ready(acc)
    time.sleep(max(0.0, start_at - time.time()))
    t0, started, reps = time.perf_counter(), time.time(), 0
    while reps == 0 or time.perf_counter() - t0 < seconds:  # `seconds` > 0: runs back to back
        jax.block_until_ready(compiled(state, jax.random.PRNGKey(1 + reps))[1])
        reps += 1
    dt = time.perf_counter() - t0
    # Wall-clock bounds of the timed runs: whether two processes' runs overlapped on one GPU.
    return {"batch": batch, "groups": groups, "steps": steps * reps, "compile_s": compile_s, "seconds": dt,
            "timed_from": started, "timed_to": started + dt,
            "steps_per_s": groups * batch * steps * reps / dt, "device": str(jax.devices()[0]),
            "contacts": contacts, "compact_share": compact_share,
            "host_loops_per_step": control_flow.totals(loops), "host_loops": loops}


def scaling(task: WrenchTask, per_device: int, steps: int, render: bool) -> list[dict]:
    """Weak scaling over 1, 2, 4, ... of the visible devices (per_device envs on each): steps/s
    and the efficiency steps/s(N) / (N * steps/s(1))."""
    n_all, rows, n = jax.device_count(), [], 1
    while n <= n_all:
        r = measure(task, per_device * n, steps, render, devices=jax.devices()[:n])
        r["efficiency"] = r["steps_per_s"] / (n * rows[0]["steps_per_s"]) if rows else 1.0
        rows.append(r)
        n *= 2
    return rows


def _variant(task: WrenchTask, **opt) -> WrenchTask:
    """The same task with some MJX solver options changed (for the bounds study only)."""
    t = copy.copy(task)
    for cached in ("batched", "renderer"):
        t.__dict__.pop(cached, None)
    t.mjx_model = task.mjx_model.replace(opt=task.mjx_model.opt.replace(**opt))
    return t


def _reconfigured(task: WrenchTask, **config) -> WrenchTask:
    """The same task, model and cameras with some TaskConfig fields changed."""
    return WrenchTask(dataclasses.replace(task.config, **config), task.camera_config,
                      task.contact_phase)


def bounds(task: WrenchTask, batch: int, steps: int) -> list[dict]:
    """What limits physics throughput: the same batch with solver work or contacts removed.

    Each row is physics-only control steps/s; the gap to the first row is that item's cost.
    """
    from mujoco.mjx._src.types import DisableBit

    m = task.mjx_model
    cases = [
        ("as built", task),
        (f"solver iterations {m.opt.iterations}->2, ls {m.opt.ls_iterations}->2",
         _variant(task, iterations=2, ls_iterations=2)),
        ("contacts off", _variant(task, disableflags=m.opt.disableflags | DisableBit.CONTACT)),
    ]
    if task.config.solver_chunk < m.opt.iterations:  # the same physics, no host round trips
        cases.append((f"solver loop of known trip count (solver_chunk {m.opt.iterations})",
                      _reconfigured(task, solver_chunk=int(m.opt.iterations))))
    rows = []
    for name, t in cases:
        r = measure(t, batch, steps, render=False)
        rows.append({"case": name, **r})
    return rows


def contacts_per_env(task: WrenchTask) -> int:
    return task.contact_slots


def _residual_iteration(cfg, task: WrenchTask, spec: str) -> dict:
    """train-residual's iteration as `frx train-residual` builds it (train_residual.prepare: the
    same groups, contact models, compact share and predictor hook), from the expert's phase
    starts (as measure_policy_loop) and stand-ins for the frozen parts (zero base variables and
    predictor: inputs of the program, so the cost is the trained one's), compiled: {"collect",
    "improve": compiled programs, "collect_args", "improve_args", "meta": what the results
    record}. `spec`: the reward, "c" (constant) or "f" (foresight), then the phases of the
    groups, e.g. "c123" (reproduce's three constant residuals in one program) or "f2"
    (boundary 2's foresight residual alone)."""
    from frx import build
    from frx.stages import fit_predictor
    from frx.stages import train_residual as tr

    if len(spec) < 2 or spec[0] not in "cf" or any(c not in "123" for c in spec[1:]):
        raise ValueError(f"bench.profile entry {spec!r}: c or f, then phases 1-3 (e.g. c123, f2)")
    phases = [int(c) - 1 for c in spec[1:]]
    ppo_cfg = build.ppo_config(cfg)
    n = ppo_cfg.num_envs
    _, banks = phase_banks(task, n, max(phases))
    net_p = build.predictor(cfg)
    like = fit_predictor.params_like(net_p, int(cfg.camera.height), int(cfg.camera.width))
    runs = [tr.PhaseRun(k, None, banks[k], None, tr.zeros_like_tree(like), spec[0] == "f")
            for k in phases]
    runs = tr._padded(runs, int(cfg.residual.program_groups))  # the program the stage builds
    _, _, update, _, ts, opt = tr.prepare(
        task, runs, build.flow_config(cfg), ppo_cfg, float(cfg.residual.alpha), int(cfg.seed),
        build.net_sizes(cfg), int(cfg.residual.bank_size), fit_predictor.shaping(net_p),
        str(cfg.contacts), float(cfg.compact_share))
    ts, opt = tr.place(ts, opt, n)
    joint = np.zeros(len(runs), bool)  # one warm-up flag per group, as the stage passes them
    t0 = time.perf_counter()
    collect = update.collect.lower(ts, joint).compile()
    rolled = collect(ts, joint)
    improve = update.improve.lower(ts, opt, rolled, joint).compile()
    compile_s = time.perf_counter() - t0
    meta = {"spec": spec, "groups": len(phases), "program_groups": len(runs), "num_envs": n,
            "env_steps": len(runs) * n * ppo_cfg.rollout_len, "contacts": str(cfg.contacts),
            "compact_share": float(cfg.compact_share), "compile_s": compile_s,
            "device": str(jax.devices()[0])}
    return {"collect": collect, "improve": improve, "collect_args": (ts, joint),
            "improve_args": (ts, opt, rolled, joint), "meta": meta}


def profile_residual(cfg, task: WrenchTask, spec: str, reps: int = 2) -> dict:
    """Where train-residual's iteration (`_residual_iteration`) spends its device time, by named
    scope (frx.profiling)."""
    from frx import profiling

    it = _residual_iteration(cfg, task, spec)
    rollout = profiling.profile(it["collect"], it["collect_args"], reps)
    learn = profiling.profile(it["improve"], it["improve_args"], reps)
    return {**it["meta"], "rollout": rollout, "learn": learn,
            "env_steps_per_s": it["meta"]["env_steps"] / rollout["wall_s"]}


def time_residual(cfg, task: WrenchTask, spec: str, reps: int = 3) -> dict:
    """train-residual's iteration (`_residual_iteration`) timed as the stage runs it, without a
    profiler: seconds of the rollout and of the learning per iteration (the mean of `reps` after
    one untimed run of each), so XLA flag variants are compared on the program the critical
    path runs (`gpu_session.sh xla-ab`), not the env's loop alone."""
    it = _residual_iteration(cfg, task, spec)
    out = {}
    for part in ("collect", "improve"):
        fn, args = it[part], it[f"{part}_args"]
        jax.block_until_ready(fn(*args))
        t0 = time.perf_counter()
        for _ in range(reps):
            jax.block_until_ready(fn(*args))
        out[part] = (time.perf_counter() - t0) / reps
    return {**it["meta"], "rollout_s": out["collect"], "learn_s": out["improve"], "reps": reps,
            "env_steps_per_s": it["meta"]["env_steps"] / out["collect"]}


def profile_rollout(cfg, task: WrenchTask, use_residual: bool = True, reps: int = 2) -> dict:
    """Where the rollout program of evaluate, collect-terminals and label-rollouts spends its
    device time, by named scope: `frx evaluate`'s program (evaluate.make_rollout, the same
    compact share) at E x S envs over the full task from resets, chained bases (stand-ins of
    zeros: the cost is the trained ones') with residuals (`use_residual`) or without. The
    stand-ins never finish an episode, so the rollout runs every step of the horizon."""
    from frx import build, profiling
    from frx.stages import methods
    from frx.stages.evaluate import make_rollout
    from frx.stages.train_base import make_policy, variables_like
    from frx.stages.train_residual import zeros_like_tree

    flow = build.flow_config(cfg)
    policy, net = make_policy(flow), build.residual_net(cfg)
    base = zeros_like_tree(variables_like(task, flow))
    method = methods.chained([base] * 3, (methods.zero_residual(task, net),) * 3 if use_residual else None,
                             task, net)
    n = int(cfg.eval.episodes) * int(cfg.eval.seeds)
    rollout = make_rollout(task, policy, net, float(cfg.residual.alpha), n, float(cfg.compact_share))
    start = task.batched.reset(jax.random.split(jax.random.PRNGKey(0), n))
    key = jax.random.PRNGKey(1)
    t0 = time.perf_counter()
    compiled = rollout.lower(method, start, key).compile()
    compile_s = time.perf_counter() - t0
    steps = n * sum(task.config.horizons)
    r = profiling.profile(compiled, (method, start, key), reps)
    return {"spec": "eval" if use_residual else "eval_base", "num_envs": n, "env_steps": steps,
            "compact_share": float(cfg.compact_share), "compile_s": compile_s, "rollout": r,
            "env_steps_per_s": steps / r["wall_s"], "device": str(jax.devices()[0])}
