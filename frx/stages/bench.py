"""bench: env control-steps/s vs batch size, physics only and with both cameras, compile time;
optionally what bounds physics, the base policy in the loop, and weak scaling over devices."""

from __future__ import annotations

import json
from pathlib import Path


def stage(job) -> dict:
    """`frx bench` (frx.pipeline); `--json PATH` also writes the results there."""
    import jax

    from frx import build
    from frx.bench import HOLD, REST, bounds, contacts_per_env, measure, phase_starts
    from frx.sim.wrench_task import PHASE_NAMES

    b, task, rows = job.cfg.bench, job.task, []
    # bench.phases: each phase's training env (its own contact pairs) beside the full task's.
    # GRASP's model runs from resets like the full one; INSERT+ROTATE's from the expert's
    # INSERT starts with the gripper closed (held wrench): see frx.bench.phase_starts.
    models = [("full", task, 0)]
    for k in range(3) if b.phases else ():
        t = task.for_phase(k)
        if all(t is not u for _, u, _ in models):
            models.append((build.model_name(t), t, k))
            if k and b.phase_baselines:  # the full model from the same starts
                models.append(("full", task, k))
    print(f"{'model':>14} {'contacts':>8} {'starts':>7} {'batch':>6} {'render':>6} {'steps/s':>12} "
          f"{'compile s':>10}")
    starts = {}  # batch -> the expert's phase starts (one prelude program per batch size)
    for name, t, k in models:
        for n in b.batch_sizes:
            state, share, action = None, 1.0, REST
            if k > 0:
                if int(n) not in starts:
                    starts[int(n)] = phase_starts(task, int(n), max(m[2] for m in models))
                state, share = starts[int(n)][k]
                action = HOLD
            for render in [False, True][int(bool(b.render_only)):]:
                r = measure(t, int(n), int(b.steps), render, state=state, action=action)
                r.update(model=name, contacts_per_env=t.contact_slots, starts=PHASE_NAMES[k],
                         starts_in_phase=share)
                rows.append(r)
                print(f"{name:>14} {t.contact_slots:>8} {PHASE_NAMES[k]:>7} {r['batch']:>6} "
                      f"{str(r['render']):>6} {r['steps_per_s']:>12.0f} {r['compile_s']:>10.1f}")
    opt = task.mjx_model.opt
    print(f"device: {jax.devices()[0]}; camera ray cast: {task.camera_config.cast}; solver iterations "
          f"{int(opt.iterations)} (convergence checked every {task.config.solver_chunk}), line-search "
          f"iterations {int(opt.ls_iterations)}")
    result = {"throughput": rows, "contacts_per_env": contacts_per_env(task),
              "substeps": task.config.substeps, "solver_iterations": int(opt.iterations),
              "ls_iterations": int(opt.ls_iterations),
              "solver_chunk": task.config.solver_chunk}
    if b.bounds_batch:
        print(f"what bounds physics at {b.bounds_batch} envs ({result['contacts_per_env']} contact slots "
              f"per env, {task.config.substeps} substeps):")
        result["bounds"] = bounds(task, int(b.bounds_batch), int(b.steps))
        for r in result["bounds"]:
            print(f"  {r['case']:<40} {r['steps_per_s']:>12.0f} steps/s")
    if b.policy_batch:
        from frx.bench import measure_policy_loop
        from frx.stages.train_base import make_policy

        r = measure_policy_loop(task, make_policy(build.flow_config(job.cfg)), int(b.policy_batch),
                                int(b.steps), int(b.policy_groups), contacts=str(job.cfg.contacts),
                                compact_share=float(job.cfg.compact_share), seconds=float(b.policy_seconds),
                                start_at=float(b.policy_start_at))
        result["policy_loop"] = r
        print(f"with the base policy in the loop (residual env, zero residual), {r['groups']} "
              f"group(s) x {r['batch']} envs, contacts={r['contacts']}, compact_share={r['compact_share']}: "
              f"{r['steps_per_s']:.0f} "
              f"steps/s (compile {r['compile_s']:.1f} s)")
        t = r["host_loops_per_step"]
        print(f"  per control step, {t['while']} while-loop runs of unknown trip count and {t['cond']} "
              f"conds (on a GPU each reads back to the host): "
              + ", ".join(f"{x['kind']} x{x['per_call']} in {x['scope'] or '-'}" for x in r["host_loops"]))
    for spec in b.profile:
        from frx import profiling
        from frx.bench import profile_residual, profile_rollout

        if str(spec) in ("eval", "eval_base"):
            r = profile_rollout(job.cfg, task, use_residual=str(spec) == "eval")
            print(f"evaluate's rollout ({spec}): {r['num_envs']} envs, every step of the horizon, "
                  f"{r['env_steps_per_s']:.0f} env-steps/s (compile {r['compile_s']:.1f} s)")
        else:
            r = profile_residual(job.cfg, task, str(spec))
            print(f"train-residual {spec}: {r['groups']} group(s) x {r['num_envs']} envs, contacts="
                  f"{r['contacts']}, {r['env_steps_per_s']:.0f} env-steps/s in the rollout "
                  f"(compile {r['compile_s']:.1f} s)")
        result.setdefault("profile", []).append(r)
        print(profiling.table(r["rollout"], "  rollout", per=r["env_steps"], unit="env-step"))
        if "learn" in r:
            print(profiling.table(r["learn"], "  learning", per=r["env_steps"], unit="env-step"))
    for spec in b.rollouts:
        from frx.bench import time_residual

        r = time_residual(job.cfg, task, str(spec))
        result.setdefault("rollouts", []).append(r)
        padded = f" ({r['program_groups']} in the program)" if r["program_groups"] != r["groups"] else ""
        print(f"train-residual {spec}'s iteration: {r['groups']} group(s){padded} x {r['num_envs']} envs, "
              f"contacts={r['contacts']}: rollout {r['rollout_s']:.3f} s ({r['env_steps_per_s']:.0f} "
              f"env-steps/s), learning {r['learn_s']:.3f} s (compile {r['compile_s']:.1f} s)")
    if b.scaling_per_device:
        from frx.bench import scaling

        per = int(b.scaling_per_device)
        print(f"weak scaling, {per} envs per device, both cameras:")
        result["scaling"] = scaling(task, per, int(b.steps), render=True)
        for r in result["scaling"]:
            print(f"  {r['devices']} device(s) {r['batch']:>7} envs {r['steps_per_s']:>12.0f} steps/s "
                  f"efficiency {100 * r['efficiency']:.1f}%")
    if job.options.get("json"):
        Path(job.options["json"]).write_text(json.dumps(result, indent=2))
    return {}
