"""`frx` command line: one subcommand per pipeline stage. Extra arguments are Hydra overrides."""

from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Foresight Residual RL on batched MuJoCo-MJX.")
_EXTRA = {"allow_extra_args": True, "ignore_unknown_options": True}
CONFIG = typer.Option("wrench", "--config", help="experiment config under conf/")
DEBUG = typer.Option(False, "--debug", help="show full tracebacks")
FORCE = typer.Option(False, "--force", help="redo the stage even if its outputs are up to date")


def _conf(cfg, keys: list[str]) -> dict:
    from frx.config import select

    return select(cfg, keys)


def _fresh(cfg, stage: str, out: Path, keys: list[str], inputs: list[Path], force: bool) -> bool:
    """True (and say so) when `out` was made by this stage from the same config and inputs."""
    from frx import manifest

    if not force and manifest.is_fresh(out, stage, _conf(cfg, keys), inputs):
        typer.echo(f"{stage}: {out} is up to date (same config and inputs); skipped (--force redoes it)")
        return True
    # The outputs are about to be replaced: until the new manifest is written they are not whole,
    # so a kill from here on leaves the stage "partial", never "done" with mixed outputs.
    (Path(out) / manifest.NAME).unlink(missing_ok=True)
    return False


def _done(cfg, stage: str, out: Path, keys: list[str], inputs: list[Path], metrics: dict, t0: float) -> None:
    import time

    from frx import manifest

    manifest.write(out, stage, _conf(cfg, keys), inputs, metrics, time.time() - t0)
    manifest.mark_run(Path(cfg.run_dir), str(cfg.task_name), str(cfg.scale_name))


def _setup(config: str, overrides: list[str], debug: bool):
    from frx import config as frx_config

    try:
        flags = [o for o in overrides if o.startswith("-")]
        if flags:
            raise frx_config.ConfigError(f"unknown option {flags[0]} (see `frx COMMAND --help`); "
                                         "config overrides are written key=value")
        cfg = frx_config.load(config, overrides)
        from frx import manifest

        made = manifest.run_task(Path(cfg.run_dir))
        if made is not None and made != cfg.task_name:
            raise frx_config.ConfigError(
                f"run directory {cfg.run_dir} holds artifacts of task '{made}', not '{cfg.task_name}'"
                f" (--config {config}); use another run_dir=")
    except frx_config.ConfigError as e:
        if debug:
            raise
        typer.echo(f"frx: error: {e}", err=True)
        raise typer.Exit(2) from None
    return cfg


def make_task(cfg):
    """The task of a config; one object per distinct config in a process, so that stages run
    in one process (`backward`) share its traced and compiled programs."""
    from frx.sim.render import CameraConfig
    from frx.sim.wrench_task import TaskConfig

    t = cfg.task
    return _task(TaskConfig(substeps=int(t.substeps), horizons=tuple(int(h) for h in t.horizons),
                            across_flats=tuple(float(a) for a in t.across_flats),
                            clearance=float(t.clearance)),
                 CameraConfig(height=int(cfg.camera.height), width=int(cfg.camera.width),
                              cast=str(cfg.camera.get("cast", "auto"))))


def model_name(task) -> str:
    """'full', or the phases whose model `task` is (e.g. 'insert+rotate')."""
    from frx.sim.wrench_task import PHASE_NAMES, PHASE_PAIRS

    if task.contact_phase is None:
        return "full"
    return "+".join(PHASE_NAMES[k] for k, v in PHASE_PAIRS.items() if v == task.pairs)


def contact_task(cfg, phase: int):
    """The task whose model steps collect-terminals' / label-rollouts' rollouts of phase `phase`
    (0-based) alone: that phase's contact pairs only with `foresight.contacts=phase`, all pairs
    with `full` (the default: see conf/wrench.yaml)."""
    task = make_task(cfg)
    return task.for_phase(phase) if cfg.foresight.contacts == "phase" else task


@functools.cache
def _task(task_config, camera_config):
    from frx.sim.wrench_task import WrenchTask

    return WrenchTask(task_config, camera_config)


@app.command("collect-demos", context_settings=_EXTRA)
def collect_demos(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG, force: bool = FORCE) -> None:
    """Scripted expert from reset: demonstrations, phase start banks, per-phase success."""
    import time

    cfg = _setup(config, ctx.args, debug)
    from frx import config as frx_config
    from frx.stages import collect_demos as stage

    out, t0, keys = Path(cfg.run_dir) / "demos", time.time(), ["task", "demos", "seed"]
    if _fresh(cfg, "collect-demos", out, keys, [], force):
        return
    metrics = stage.run(make_task(cfg), out, int(cfg.demos.episodes), int(cfg.demos.batch),
                        int(cfg.seed))
    (out / "config.yaml").write_text(frx_config.to_yaml(cfg))
    typer.echo(f"collect-demos -> {out}")
    typer.echo("  expert success: " + ", ".join(
        f"{k} {metrics[k]:.3f}" for k in ("grasp", "insert", "rotate", "full")))
    for v, m in metrics["per_variant"].items():
        rates = ", ".join(f"{k} {m[k]:.3f}" for k in ("grasp", "insert", "rotate", "full"))
        typer.echo(f"  variant {v}: {rates} ({m['episodes']} episodes)")
    typer.echo(f"  episodes: {metrics['episodes']}  nan resets: {metrics['nan_resets']}"
               f"  wall: {metrics['wall_time_s']:.1f}s")
    _done(cfg, "collect-demos", out, keys, [], {k: metrics[k] for k in ("grasp", "insert", "rotate", "full")},
          t0)


@app.command("coupling", context_settings=_EXTRA)
def coupling(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG) -> None:
    """Coupling study: grasp offset -> insertion, engagement depth -> rotation (needs collect-demos)."""
    cfg = _setup(config, ctx.args, debug)
    from frx.stages import coupling as stage

    bank = Path(cfg.run_dir) / "demos" / "start_rotate.npz"
    _need(bank, "collect-demos", cfg.run_dir)
    c = cfg.coupling
    out = Path(cfg.run_dir) / "coupling"
    res = stage.run(make_task(cfg), bank, out, [float(x) / 1000 for x in c.offsets_mm],
                    [float(x) for x in c.depths], int(c.per_point), int(cfg.seed))
    typer.echo(f"coupling -> {out}")
    g, d = res["grasp_offset"], res["depth"]
    typer.echo("  offset mm   nominal  privileged")
    for o, a, b in zip(c.offsets_mm, g["nominal_insert"], g["privileged_insert"], strict=True):
        typer.echo(f"  {float(o):9.1f}   {a:7.3f}  {b:10.3f}")
    typer.echo("  depth   turned>=60  predicate")
    for x, a, b in zip(d["depth"], d["turned_60"], d["rotated_predicate"], strict=True):
        typer.echo(f"  {x:5.2f}   {a:10.3f}  {b:9.3f}")


@app.command("video", context_settings=_EXTRA)
def video(ctx: typer.Context, config: str = CONFIG, out: Path = typer.Option(None, help="mp4 path"),
          debug: bool = DEBUG) -> None:
    """Write an mp4 of expert episodes from both cameras, side by side."""
    cfg = _setup(config, ctx.args, debug)
    from frx.sim import video as video_mod

    path = out or Path(cfg.run_dir) / "videos" / "expert.mp4"
    frames = video_mod.expert_video(make_task(cfg), path, int(cfg.video.episodes), int(cfg.seed),
                                    fps=int(cfg.video.fps))
    typer.echo(f"video -> {path} ({frames} frames)")


@app.command("bench", context_settings=_EXTRA)
def bench(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG,
          json_out: Path = typer.Option(None, "--json", help="also write results here")) -> None:
    """Env control-steps/s vs batch size, physics only and with both cameras, plus compile time."""
    cfg = _setup(config, ctx.args, debug)
    from frx.bench import HOLD, REST, bounds, contacts_per_env, measure, phase_starts
    from frx.sim.wrench_task import PHASE_NAMES

    task = make_task(cfg)
    rows = []
    # bench.phases: each phase's training env (its own contact pairs) beside the full task's.
    # GRASP's model runs from resets like the full one; INSERT+ROTATE's from the expert's
    # INSERT starts with the gripper closed (held wrench): see bench.phase_starts.
    models = [("full", task, 0)]
    for k in range(3) if cfg.bench.get("phases", False) else ():
        t = task.for_phase(k)
        if all(t is not u for _, u, _ in models):
            models.append((model_name(t), t, k))
            if k and cfg.bench.get("phase_baselines", False):  # the full model from the same starts
                models.append(("full", task, k))
    typer.echo(f"{'model':>14} {'contacts':>8} {'starts':>7} {'batch':>6} {'render':>6} {'steps/s':>12} "
               f"{'compile s':>10}")
    starts = {}  # batch -> the expert's phase starts (one prelude program per batch size)
    for name, t, k in models:
        for b in cfg.bench.batch_sizes:
            state, share, action = None, 1.0, REST
            if k > 0:
                if int(b) not in starts:
                    starts[int(b)] = phase_starts(task, int(b), max(m[2] for m in models))
                state, share = starts[int(b)][k]
                action = HOLD
            for render in [False, True][int(bool(cfg.bench.get("render_only", False))):]:
                r = measure(t, int(b), int(cfg.bench.steps), render, state=state, action=action)
                r.update(model=name, contacts_per_env=t.contact_slots,
                         starts=PHASE_NAMES[k], starts_in_phase=share)
                rows.append(r)
                typer.echo(f"{name:>14} {t.contact_slots:>8} {PHASE_NAMES[k]:>7} {r['batch']:>6} "
                           f"{str(r['render']):>6} {r['steps_per_s']:>12.0f} {r['compile_s']:>10.1f}")
    import jax

    typer.echo(f"device: {jax.devices()[0]}; camera ray cast: {task.camera_config.cast}")
    result = {"throughput": rows, "contacts_per_env": contacts_per_env(task),
              "substeps": task.config.substeps, "solver_iterations": int(task.mjx_model.opt.iterations)}
    if cfg.bench.get("bounds_batch"):
        typer.echo(f"what bounds physics at {cfg.bench.bounds_batch} envs "
                   f"({result['contacts_per_env']} contact slots per env, {task.config.substeps} substeps):")
        result["bounds"] = bounds(task, int(cfg.bench.bounds_batch), int(cfg.bench.steps))
        for r in result["bounds"]:
            typer.echo(f"  {r['case']:<40} {r['steps_per_s']:>12.0f} steps/s")
    if cfg.bench.get("policy_batch"):
        from frx.bench import measure_policy_loop
        from frx.stages.train_base import make_policy

        r = measure_policy_loop(task, make_policy(_flow(cfg)), int(cfg.bench.policy_batch),
                                int(cfg.bench.steps), int(cfg.bench.get("policy_groups", 1)),
                                contacts=str(cfg.contacts))
        result["policy_loop"] = r
        typer.echo(f"with the base policy in the loop (residual env, zero residual), {r['groups']} "
                   f"group(s) x {r['batch']} envs, contacts={r['contacts']}: {r['steps_per_s']:.0f} "
                   f"steps/s (compile {r['compile_s']:.1f} s)")
    if cfg.bench.get("scaling_per_device"):
        from frx.bench import scaling

        per = int(cfg.bench.scaling_per_device)
        typer.echo(f"weak scaling, {per} envs per device, both cameras:")
        result["scaling"] = scaling(task, per, int(cfg.bench.steps), render=True)
        for r in result["scaling"]:
            typer.echo(f"  {r['devices']} device(s) {r['batch']:>7} envs {r['steps_per_s']:>12.0f} steps/s "
                       f"efficiency {100 * r['efficiency']:.1f}%")
    if json_out:
        json_out.write_text(json.dumps(result, indent=2))


def _flow(cfg):
    from frx.policies.flow import FlowConfig

    b = cfg.base
    return FlowConfig(horizon=int(b.horizon), hidden=int(b.hidden), depth=int(b.depth),
                      steps=int(b.flow_steps))


def _fail(msg: str) -> None:
    typer.echo(f"frx: error: {msg}", err=True)
    raise typer.Exit(2)


def _need(path: Path, stage: str, run_dir) -> None:
    """Refuse, before any work, an upstream artifact that is absent, unfinished or damaged."""
    from frx import manifest
    from frx.stages import status

    path, run_dir = Path(path), Path(run_dir)
    if not run_dir.is_dir():
        _fail(f"run directory {run_dir} does not exist; run `frx collect-demos run_dir={run_dir}` "
              "first, or point run_dir= at an existing run")
    if not path.exists():
        _fail(f"{path} is missing; run `frx {stage} run_dir={run_dir}` first")
    rel = status.owner(path, run_dir)
    if rel is None:
        return
    d, cmd = run_dir / rel, status.command_for(rel)
    if not (d / manifest.NAME).exists():
        _fail(f"{d} is incomplete (`frx {cmd}` did not finish); re-run `frx {cmd} run_dir={run_dir}`")
    if manifest.read(d) is None:
        _fail(f"{d / manifest.NAME} is corrupt; re-run `frx {cmd} --force run_dir={run_dir}` to "
              "re-make that artifact")


@app.command("train-base", context_settings=_EXTRA)
def train_base(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG, force: bool = FORCE) -> None:
    """Behaviour-clone the flow-matching base policies: one per phase and one end-to-end."""
    import time

    cfg = _setup(config, ctx.args, debug)
    from frx.sim import state_io
    from frx.stages import train_base as stage

    run_dir, t0, keys = Path(cfg.run_dir), time.time(), ["task", "camera", "base", "seed"]
    demos_path = run_dir / "demos" / "demos.npz"
    _need(demos_path, "collect-demos", run_dir)
    if _fresh(cfg, "train-base", run_dir / "base", keys, [demos_path], force):
        return
    demos = state_io.load(demos_path)
    task = make_task(cfg)
    b = cfg.base
    for which in (0, 1, 2, stage.E2E):
        name = f"phase_{which + 1}" if which != stage.E2E else stage.E2E
        m = stage.train_one(task, demos, which, _flow(cfg), int(b.steps), int(b.batch), float(b.lr),
                            int(cfg.seed), run_dir / "base" / name)
        typer.echo(f"train-base {name}: {m['samples']} samples, final loss {m['final_loss']:.4f}, "
                   f"{m['wall_time_s']:.1f}s")
    _done(cfg, "train-base", run_dir / "base", keys, [demos_path], {}, t0)


def _ppo(cfg):
    from frx.rl.ppo import PPOConfig

    p = cfg.ppo
    return PPOConfig(num_envs=int(p.num_envs), rollout_len=int(p.rollout_len), epochs=int(p.epochs),
                     minibatches=int(p.minibatches), gamma=float(p.gamma), lam=float(p.lam),
                     clip=float(p.clip), vf_coef=float(p.vf_coef), ent_coef=float(p.ent_coef),
                     lr=float(p.lr), max_grad_norm=float(p.max_grad_norm))


def _net_sizes(cfg) -> dict:
    return {"lstm": tuple(int(x) for x in cfg.residual.lstm), "mlp": tuple(int(x) for x in cfg.residual.mlp)}


@app.command("train-residual", context_settings=_EXTRA)
def train_residual(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG,
                   phase: str = typer.Option(None, "--phase", help="1..3 (same as phase=), or several "
                                             "as 1,2,3: trained together in one program"),
                   force: bool = FORCE) -> None:
    """PPO on a residual over the frozen base of one phase (reward=constant or foresight).
    Several phases train as independent runs in one program (one simulator batch for all)."""
    import time

    t0 = time.time()
    try:
        phases = [int(p) for p in phase.split(",")] if phase is not None else [None]
    except ValueError:
        _fail(f"--phase takes 1..3 or a comma list such as 1,2,3, not {phase!r}")
    if len(set(phases)) != len(phases):
        _fail(f"--phase {phase} names a phase twice")
    cfgs = [_setup(config, list(ctx.args) + ([f"phase={p}"] if p is not None else []), debug) for p in phases]
    from frx.sim import state_io
    from frx.stages import train_residual as stage

    cfg = cfgs[0]
    run_dir = Path(cfg.run_dir)
    import jax

    from frx.stages import fit_predictor

    # Both rewards carry the predictor hook (zeros for constant, behind a traced off-switch), so
    # every residual run compiles the same program.
    net_p = _predictor(cfg)
    like = fit_predictor.params_like(net_p, int(cfg.camera.height), int(cfg.camera.width))
    shaping = fit_predictor.shaping(net_p)
    foresight = cfg.reward == "foresight"
    keys = ["task", "camera", "base", "residual", "ppo", "reward", "phase", "seed", "foresight.token",
            "foresight.heads", "contacts"]
    pending = []  # (cfg, output dir, inputs, PhaseRun) of the phases not up to date
    for c in cfgs:
        k = int(c.phase) - 1
        if foresight and k == 2:
            _fail("ROTATE is the last phase: it has no next phase to foresee, so its foresight residual "
                  "is the constant-reward one (`reward=constant --phase 3`)")
        base_dir = run_dir / "base" / f"phase_{k + 1}"
        _need(base_dir / "params", "train-base", run_dir)
        bank_path = run_dir / "demos" / f"start_{('grasp', 'insert', 'rotate')[k]}.npz"
        _need(bank_path, "collect-demos", run_dir)
        out = run_dir / "residual" / str(c.reward) / f"phase_{k + 1}"
        inputs = [base_dir / "params", bank_path] + ([_predictor_dir(run_dir, k + 1) / "params"]
                                                     if foresight else [])
        if _fresh(c, "train-residual", out, keys, inputs, force):
            continue
        if force:  # redo means from iteration 0, not a resume from a finished checkpoint
            import shutil

            shutil.rmtree(out / "ckpt", ignore_errors=True)
        shaping_params = (_load_predictor(run_dir, k + 1, like) if foresight else
                          jax.tree.map(lambda x: jax.numpy.zeros(x.shape, x.dtype), like))
        pending.append((c, out, inputs, stage.PhaseRun(k, base_dir, state_io.load(bank_path), out,
                                                       shaping_params, foresight)))
    if not pending:
        return
    r = cfg.residual
    ms = stage.run(make_task(cfg), [p[3] for p in pending], _flow(cfg), _ppo(cfg), int(r.warmup_iters),
                   int(r.iters), float(r.alpha), int(cfg.seed), _net_sizes(cfg), int(r.bank_size),
                   shaping=shaping, checkpoint_every=int(r.checkpoint_every), contacts=str(cfg.contacts))
    for (c, out, inputs, job), m in zip(pending, ms, strict=True):
        typer.echo(f"train-residual phase {job.phase + 1} -> {out}: {m['samples']} samples, "
                   f"final success {m['final_success']}, {m['wall_time_s']:.1f}s")
        _done(c, "train-residual", out, keys, inputs, {"final_success": m["final_success"],
                                                        "nan_resets": m["nan_resets"]}, t0)


def _predictor(cfg):
    from frx.foresight.predictor import ForesightPredictor

    f = cfg.foresight
    return ForesightPredictor(token=int(f.token), heads=int(f.heads))


def _predictor_dir(run_dir: Path, k: int) -> Path:
    """The predictor of boundary k -> k+1 (k 1-based)."""
    return run_dir / "predictor" / f"phase_{k}"


def _load_predictor(run_dir: Path, k: int, like):
    """The k -> k+1 predictor's params, refused if absent, damaged or of another boundary."""
    from frx import checkpoints

    pdir = _predictor_dir(run_dir, k)
    _need(pdir / "params", f"fit-predictor --phase {k}", run_dir)
    try:
        made_for = json.loads((pdir / "metrics.json").read_text()).get("boundary")
    except (OSError, json.JSONDecodeError):
        made_for = None
    if made_for != f"{k}->{k + 1}":
        _fail(f"{pdir} holds the predictor of boundary {made_for}, not {k}->{k + 1}; re-make it with "
              f"`frx fit-predictor --phase {k} --force run_dir={run_dir}`")
    return checkpoints.load(pdir / "params", like)


def _phase_below_last(cfg) -> int:
    k = int(cfg.phase)
    if k == 3:
        typer.echo("frx: error: phase=3 is the last phase: the boundaries are 1 -> 2 and 2 -> 3; "
                   "use --phase 1 or --phase 2", err=True)
        raise typer.Exit(2)
    return k


def _base_params(run_dir: Path) -> list[Path]:
    return [run_dir / "base" / n / "params" for n in ("phase_1", "phase_2", "phase_3", "e2e")]


def _need_bases(run_dir: Path) -> None:
    for p in _base_params(run_dir):
        _need(p, "train-base", run_dir)


def _phase_args(ctx, phase):
    return list(ctx.args) + ([f"phase={phase}"] if phase is not None else [])


PHASE = typer.Option(None, "--phase", help="1..3 (same as phase=)")


def _rollout_parts(cfg, task, run_dir: Path):
    """The trained bases, the residual network and a rollout factory (n envs -> rollout), as
    collect-terminals and label-rollouts both need them."""
    from frx.stages import evaluate as ev
    from frx.stages.methods import load_bases

    _need_bases(run_dir)
    policy, bases = load_bases(task, _flow(cfg), run_dir)
    net = ev.residual_net(**_net_sizes(cfg))
    return bases, net, lambda n: ev.make_rollout(task, policy, net, float(cfg.residual.alpha), n)


@app.command("collect-terminals", context_settings=_EXTRA)
def collect_terminals(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG,
        phase: int = PHASE, force: bool = FORCE) -> None:
    """Successful terminal states (+ both images) of the base policy of phase k < K."""
    import time

    cfg = _setup(config, _phase_args(ctx, phase), debug)
    k = _phase_below_last(cfg)
    from frx.sim import state_io
    from frx.stages import collect_terminals as stage
    from frx.stages.methods import chained

    run_dir, f = Path(cfg.run_dir), cfg.foresight
    names = ("start_grasp", "start_insert", "start_rotate")
    bank_path = run_dir / "demos" / f"{names[k - 1]}.npz"
    _need(bank_path, "collect-demos", run_dir)
    out, t0 = run_dir / "terminals" / f"phase_{k}", time.time()
    keys = ["task", "camera", "base", "residual.alpha", "foresight.terminals", "foresight.batch",
            "foresight.max_batches", "foresight.top_up_with_expert", "phase", "seed", "foresight.contacts"]
    inputs = _base_params(run_dir) + [bank_path]
    if _fresh(cfg, "collect-terminals", out, keys, inputs, force):
        return
    task = contact_task(cfg, k - 1)  # its rollouts end with phase k
    bases, net, make_rollout = _rollout_parts(cfg, task, run_dir)
    top_up = state_io.load(run_dir / "demos" / f"{names[k]}.npz") if f.top_up_with_expert else None
    m = stage.run(task, make_rollout(int(f.batch)), chained(bases, None, task, net), state_io.load(bank_path),
                  k - 1,
                  int(f.terminals), int(f.batch), int(cfg.seed), out,
                  max_batches=int(f.max_batches), top_up=top_up)
    _done(cfg, "collect-terminals", out, keys, inputs, m, t0)
    typer.echo(f"collect-terminals phase {k}: kept {m['kept']} of {m['wanted']} "
               f"(base success {m['base_success_rate']:.3f} over {m['attempts']} episodes"
               + (f", {m['from_expert']} expert states topped up" if m["from_expert"] else "") + ")")


@app.command("label-rollouts", context_settings=_EXTRA)
def label_rollouts(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG,
        phase: int = PHASE, force: bool = FORCE) -> None:
    """kappa_i: K_rep rollouts of pi_{k+1} (base + residual) from every terminal state of phase k."""
    import time

    cfg = _setup(config, _phase_args(ctx, phase), debug)
    k = _phase_below_last(cfg)
    from frx.sim import state_io
    from frx.stages import label_rollouts as stage
    from frx.stages.methods import chained, load_residual, residual_dir, zero_residual

    run_dir, f = Path(cfg.run_dir), cfg.foresight
    tdir = run_dir / "terminals" / f"phase_{k}"
    _need(tdir / "terminals.npz", f"collect-terminals --phase {k}", run_dir)
    # pi_{k+1}: its own foresight residual where there is a phase after it, else constant.
    reward = "foresight" if k + 1 < 3 else "constant"
    _need(residual_dir(run_dir, reward, k + 1) / "params", f"train-residual --phase {k + 1} reward={reward}",
          run_dir)
    out, t0 = run_dir / "labels" / f"phase_{k}", time.time()
    keys = ["task", "camera", "base", "residual", "foresight.k_rep", "foresight.label_batch", "phase", "seed",
            "foresight.contacts"]
    inputs = _base_params(run_dir) + [tdir / "terminals.npz",
                                      residual_dir(run_dir, reward, k + 1) / "params"]
    if _fresh(cfg, "label-rollouts", out, keys, inputs, force):
        return
    task = contact_task(cfg, k)  # its rollouts are phase k + 1 alone (0-based k)
    bases, net, make = _rollout_parts(cfg, task, run_dir)
    residuals = [zero_residual(task, net)] * 3
    residuals[k] = load_residual(task, net, run_dir, reward, k + 1)
    m = stage.run(task, make, chained(bases, tuple(residuals), task, net),
                  state_io.load(tdir / "terminals.npz"), k, int(f.k_rep), int(f.label_batch),
                  int(cfg.seed), out)
    _done(cfg, "label-rollouts", out, keys, inputs, m, t0)
    typer.echo(f"label-rollouts {k}->{k + 1} (pi_{k + 1} = base + {reward} residual): {m['states']} states, "
               f"mean label {m['mean_label']:.3f}, kappa histogram {m['kappa_histogram']}")


@app.command("fit-predictor", context_settings=_EXTRA)
def fit_predictor(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG,
        phase: int = PHASE, force: bool = FORCE) -> None:
    """The foresight predictor of boundary k -> k+1 from terminal images and their labels."""
    import time

    cfg = _setup(config, _phase_args(ctx, phase), debug)
    k = _phase_below_last(cfg)
    import numpy as np

    from frx.foresight.predictor import FitConfig
    from frx.stages import fit_predictor as stage
    from frx.stages.train_base import load_policy

    run_dir, f = Path(cfg.run_dir), cfg.foresight
    images_path = run_dir / "terminals" / f"phase_{k}" / "images.npz"
    labels_path = run_dir / "labels" / f"phase_{k}" / "labels.npz"
    _need(images_path, f"collect-terminals --phase {k}", run_dir)
    _need(labels_path, f"label-rollouts --phase {k}", run_dir)
    with np.load(images_path) as z:
        images = {v: z[v] for v in ("third", "wrist")}
    with np.load(labels_path) as z:
        kappa, k_rep = z["kappa"].astype(np.float32), int(z["k_rep"])
    base_params, inputs = None, [images_path, labels_path]
    out, t0 = _predictor_dir(run_dir, k), time.time()
    keys = ["camera", "foresight.epochs", "foresight.fit_batch", "foresight.lr", "foresight.token",
            "foresight.heads", "foresight.init", "phase", "seed"]
    if f.init == "base":  # the next phase's base encoder: it is the policy that sees these states
        _need(run_dir / "base" / f"phase_{k + 1}" / "params", "train-base", run_dir)
        inputs.append(run_dir / "base" / f"phase_{k + 1}" / "params")
    if _fresh(cfg, "fit-predictor", out, keys, inputs, force):
        return
    if f.init == "base":
        _, base_params = load_policy(make_task(cfg), _flow(cfg), run_dir / "base" / f"phase_{k + 1}")
    m = stage.run(_predictor(cfg), images, kappa, k_rep,
                  FitConfig(epochs=int(f.epochs), batch=int(f.fit_batch), lr=float(f.lr)), int(cfg.seed),
                  out, f"{k}->{k + 1}", base_params)
    _done(cfg, "fit-predictor", out, keys, inputs, {k_: m["test"][k_] for k_ in
                                                   ("accuracy", "majority", "brier", "ece", "n_test")}, t0)
    q = m["test"]
    typer.echo(f"fit-predictor {k}->{k + 1}: held-out accuracy {q['accuracy']:.3f} vs majority "
               f"{q['majority']:.3f}, Brier {q['brier']:.4f}, ECE {q['ece']:.4f} (n_test {q['n_test']})")


def backward_plan(n_phases: int = 3) -> list[list[str]]:
    """Algorithm 1 as stage commands: the last phase with its own reward, then for k = K-1..1
    terminal states of the base, labels from pi_{k+1}, the predictor, and pi_k with foresight.
    The upstream stages come first; each stage skips itself when its outputs are up to date."""
    plan = [["collect-demos"], ["train-base"],
            ["train-residual", "--phase", str(n_phases), "reward=constant"]]
    for k in range(n_phases - 1, 0, -1):
        plan += [["collect-terminals", "--phase", str(k)], ["label-rollouts", "--phase", str(k)],
                 ["fit-predictor", "--phase", str(k)],
                 ["train-residual", "--phase", str(k), "reward=foresight"]]
    return plan


def run_cli(args: list[str]) -> int:
    """Run one `frx` command in this process and return its exit code. Known failures (a missing
    or damaged artifact; a NaN stop) print one line and give exit code 2 (3 for a NaN stop);
    `--debug` re-raises."""
    from frx import errors
    from frx.stages import status

    try:
        r = app(args, standalone_mode=False)
    except typer.Abort:
        return 130
    except (errors.DeviceSplit, errors.TrainingDiverged, FileNotFoundError, errors.CorruptCheckpoint) as e:
        if "--debug" in args:
            raise
        msg = str(e)
        if isinstance(e, errors.CorruptCheckpoint):  # name the stage that re-makes it
            run_dir = next((a.split("=", 1)[1] for a in args if a.startswith("run_dir=")), None)
            rel = status.owner(e.path, Path(run_dir)) if run_dir else None
            if rel:
                msg = msg.replace("the stage that made it",
                                  f"`frx {status.command_for(rel)} --force run_dir={run_dir}`")
        typer.echo(f"frx: error: {msg}", err=True)
        return 3 if isinstance(e, errors.TrainingDiverged) else 2
    except Exception as e:
        if hasattr(e, "show") and hasattr(e, "exit_code"):  # click's usage errors (typer vendors click)
            e.show()
            return e.exit_code
        raise
    return r if isinstance(r, int) else 0


def reproduce_plan(n_phases: int = 3) -> list[list[str]]:
    """`make reproduce` as stage commands: demos, bases, the constant-reward baseline of every
    phase, a first evaluation (base and residual rows; Table II's issue-3 part, kept in
    eval/partial.json so the second pass only adds the foresight rows), backward foresight
    induction, the full evaluation and the report."""
    return [["collect-demos"], ["train-base"],
            ["train-residual", "--phase", ",".join(map(str, range(1, n_phases + 1))), "reward=constant"],
            ["evaluate"], *backward_plan(n_phases)[3:], ["evaluate"], ["report"]]


def _run_plan(name: str, plan: list[list[str]], config: str, overrides: list[str], debug: bool,
              plan_only: bool, isolate: bool, clock=None) -> list[tuple[str, float]]:
    """Run stage commands in order, in this process (compiled programs are shared between
    stages) or each in its own (`isolate`); stop at the first failure with its exit code."""
    import subprocess
    import time

    times = []
    for i, stage_args in enumerate(plan, 1):
        cmd = [*stage_args, "--config", config, *overrides] + (["--debug"] if debug else [])
        typer.echo(f"{name} [{i}/{len(plan)}] frx {' '.join(cmd)}")
        if plan_only:
            continue
        t = time.time()
        if clock is not None:
            clock.begin(" ".join(stage_args))
        rc = (subprocess.run([sys.executable, "-m", "frx.cli", *cmd]).returncode if isolate
              else run_cli(cmd))
        if not isolate:
            from frx.compiled import release_if_many_maps

            release_if_many_maps()  # a CPU process would otherwise run out of memory maps
        times.append((" ".join(stage_args), time.time() - t))
        if clock is not None:
            clock.end()
        if rc != 0:
            typer.echo(f"frx: error: {name} stopped at stage {i} (`frx {' '.join(stage_args)}`, exit "
                       f"{rc}); fix it and re-run {name}: finished stages are skipped", err=True)
            raise typer.Exit(rc)
    return times


def _plan_overrides(args: list[str]) -> list[str]:
    """A plan's overrides for every stage: each stage command sets its own phase and reward."""
    return [a for a in args if not a.startswith("phase=") and not a.startswith("reward=")]


PLAN = typer.Option(False, "--plan", help="print the stages, run nothing")
ISOLATE = typer.Option(False, "--isolate", help="run each stage in its own process")


@app.command("backward", context_settings=_EXTRA)
def backward(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG,
             plan_only: bool = PLAN, isolate: bool = ISOLATE) -> None:
    """Backward foresight induction (Algorithm 1), k = K..1, through the stage artifacts.
    Re-running it after completion does no work; an interrupted stage resumes."""
    import time

    cfg = _setup(config, ctx.args, debug)  # fail on a bad override before any stage starts
    overrides = _plan_overrides(ctx.args)
    t0 = time.time()
    _run_plan("backward", backward_plan(), config, overrides, debug, plan_only, isolate)
    if not plan_only:
        typer.echo(f"backward: done in {time.time() - t0:.0f}s -> {cfg.run_dir}")


@app.command("reproduce", context_settings=_EXTRA)
def reproduce(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG,
              plan_only: bool = PLAN, isolate: bool = ISOLATE) -> None:
    """From an empty run directory to the report (what `make reproduce` runs): demos, bases,
    constant-reward residuals, evaluate, backward, evaluate, report. Finished stages are
    skipped and an interrupted one resumes, so a run cut by a time limit goes on where it stopped."""
    import time

    from frx.manifest import WallClock

    cfg = _setup(config, ctx.args, debug)
    overrides = _plan_overrides(ctx.args)
    t0 = time.time()
    # Every invocation's wall time goes to RUN_DIR/reproduce_times.json (kept up to date while it
    # runs, so a run killed at a time limit still counts what it spent); the report sums them.
    clock = None if plan_only else WallClock(Path(cfg.run_dir) / "reproduce_times.json")
    try:
        times = _run_plan("reproduce", reproduce_plan(), config, overrides, debug, plan_only, isolate, clock)
    finally:
        if clock is not None:
            clock.stop()
    if not plan_only:
        rows = "\n".join(f"  {t:7.1f} s  {s}" for s, t in times)
        typer.echo(f"reproduce: done in {time.time() - t0:.0f}s -> {cfg.run_dir}/report/report.md\n{rows}")


def _granularities(cfg) -> list[str]:
    """`eval.granularities` (validated by frx.config), in Table II's order."""
    from frx.stages.evaluate import GRANULARITIES

    g = cfg.eval.granularities
    g = list(GRANULARITIES) if g == "all" else ([g] if isinstance(g, str) else list(g))
    return [k for k in GRANULARITIES if k in g]


@app.command("evaluate", context_settings=_EXTRA)
def evaluate(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG) -> None:
    """Success of each method at every granularity (E episodes x S seeds, mean +- std), and the
    predictors' mean score on each method's GRASP and INSERT terminal states."""
    import time

    t0 = time.time()
    cfg = _setup(config, ctx.args, debug)
    import jax

    from frx.stages import evaluate as stage
    from frx.stages import fit_predictor
    from frx.stages import methods as m

    run_dir, task = Path(cfg.run_dir), make_task(cfg)
    _need_bases(run_dir)
    policy, bases = m.load_bases(task, _flow(cfg), run_dir)
    banks = stage.banks_from(run_dir)
    episodes, seeds = int(cfg.eval.episodes), int(cfg.eval.seeds)
    net = stage.residual_net(**_net_sizes(cfg))
    rollout = stage.make_rollout(task, policy, net, float(cfg.residual.alpha), episodes * seeds)
    all_g = _granularities(cfg)
    params = lambda reward, k: m.residual_dir(run_dir, reward, k) / "params"  # noqa: E731

    def covering(phases: set[int]) -> list[str]:  # the granularities whose phases all have a policy
        span = lambda g: set(range(stage.GRANULARITIES[g][0] + 1, stage.GRANULARITIES[g][1] + 2))  # noqa: E731
        return [g for g in all_g if span(g) <= phases]

    base_in = _base_params(run_dir)
    # name -> (Method, granularities, the artifacts its results depend on)
    methods = {"base_e2e": (m.end_to_end(bases, task, net), [g for g in all_g if g == "full"], base_in),
               "base_chained": (m.chained(bases, None, task, net), all_g, base_in)}
    const = {k for k in (1, 2, 3) if params("constant", k).exists()}
    if const:
        zero = m.zero_residual(task, net)
        res = tuple(m.load_residual(task, net, run_dir, "constant", k) if k in const else zero
                    for k in (1, 2, 3))
        methods["residual"] = (m.chained(bases, res, task, net), covering(const),
                               base_in + [params("constant", k) for k in sorted(const)])
        # ROTATE has no next phase: the foresight method's phase 3 is the constant-reward residual.
        fore = {k for k in (1, 2) if params("foresight", k).exists()}
        if fore:
            fs = tuple(m.load_residual(task, net, run_dir, "foresight", k) if k in fore else zero
                       for k in (1, 2)) + (res[2],)
            have_f = fore | ({3} & const)
            methods["foresight"] = (m.chained(bases, fs, task, net), covering(have_f),
                                    base_in + [params("foresight", k) for k in sorted(fore)]
                                    + [params("constant", 3)] * (3 in const))
    if const != {1, 2, 3}:
        typer.echo(f"evaluate: no constant-reward residual for phase(s) {sorted({1, 2, 3} - const)} "
                   "yet (train-residual --phase k); the residual methods skip the granularities "
                   "that need them")
    # Table III: the boundary predictors score each method's terminal states where they exist.
    net_p, scorers = _predictor(cfg), {}
    images = stage.renderer(task)
    for k, gran in zip((1, 2), stage.SCORED_GRANULARITIES, strict=True):
        pdir = _predictor_dir(run_dir, k)
        if (pdir / "params").exists():
            like = fit_predictor.params_like(net_p, int(cfg.camera.height), int(cfg.camera.width))
            pp, f = _load_predictor(run_dir, k, like), jax.jit(fit_predictor.shaping(net_p))
            scorers[gran] = lambda final, pp=pp, f=f: f(pp, images(final))
    predictors = sorted(run_dir.glob("predictor/phase_*/params"))
    # Each (method, granularity) success rate is kept as soon as it is measured, keyed by the
    # config and the artifacts that method depends on, so a re-run after a pre-emption (or after
    # more residuals were trained) measures only what is new. The rates never depend on a
    # predictor: the GRASP and INSERT terminal states are kept beside them and scored again by
    # whatever predictors exist, so `make reproduce`'s second evaluate rolls out only the new
    # (foresight) rows.
    from tqdm import tqdm

    from frx import manifest
    from frx.sim import state_io

    conf = _conf(cfg, ["task", "camera", "eval.episodes", "eval.seeds", "residual.alpha"])
    prints = {p: manifest.fingerprint(p) for p in {*base_in, *predictors,
                                                   *(q for _, _, ins in methods.values() for q in ins)}}
    partial, term_dir = run_dir / "eval" / "partial.json", run_dir / "eval" / "terminals"
    (run_dir / "eval" / manifest.NAME).unlink(missing_ok=True)  # not whole until re-written
    try:
        kept = json.loads(partial.read_text()) if partial.exists() else {}
    except json.JSONDecodeError:
        kept = {}
    results, scores = {}, {}
    bar = tqdm(total=sum(len(g) for _, g, _ in methods.values()), desc="evaluate", unit="granularity")
    for name, (method, grans, inputs) in methods.items():
        scored = name != "base_e2e"
        key = manifest.config_hash({"config": conf, "inputs": [prints[p] for p in inputs], "v": 2})
        entry = kept.get(name) if isinstance(kept.get(name), dict) and kept[name].get("key") == key \
            else {"key": key, "results": {}}
        kept[name] = entry
        term = lambda g, name=name, key=key: term_dir / f"{name}_{g}_{key[:12]}.npz"  # noqa: E731

        def on_result(g, res, terminal, name=name, entry=entry, scored=scored, term=term):
            if scored and g in stage.SCORED_GRANULARITIES:  # before the rate: a kept rate has its states
                state_io.save_arrays(term(g), terminal)
            entry["results"][g] = res
            partial.parent.mkdir(parents=True, exist_ok=True)
            manifest.write_text_atomic(partial, json.dumps(kept))
            bar.set_postfix_str(f"{name}/{g} {100 * res[0]:.1f}%")
            bar.update(1)
        done = {g: r for g, r in entry["results"].items() if g in grans
                and not (scored and g in stage.SCORED_GRANULARITIES and not term(g).exists())}
        bar.update(len(done))
        results[name] = stage.evaluate(task, rollout, method, banks, grans, episodes, seeds,
                                       done=done, on_result=on_result)
        if scored and scorers:
            scores[name] = {g: stage.terminal_score(task, scorers[g], state_io.load(term(g)))
                            for g in scorers if g in grans}
    bar.close()
    used = sorted(prints)
    typer.echo(stage.write(results, run_dir / "eval", episodes, seeds, scores))
    _done(cfg, "evaluate", run_dir / "eval", ["task", "camera", "eval", "residual.alpha"], used, {}, t0)


@app.command("report", context_settings=_EXTRA)
def report(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG,
           out: Path = typer.Option(None, "--out", help="report directory (default RUN_DIR/report)")) -> None:
    """report.md (Tables I-III beside the paper's, curves, reliability diagrams, wall times) and
    summary.json, from the run directory's artifacts only."""
    cfg = _setup(config, ctx.args, debug)
    from frx.stages import report as stage

    run_dir = Path(cfg.run_dir)
    _need(run_dir / "eval" / "metrics.json", "evaluate", run_dir)
    out = out or run_dir / "report"
    s = stage.write(run_dir, out, str(cfg.scale_name))
    typer.echo(f"report -> {out / 'report.md'} (+ summary.json); stages took {s['wall_time_s']['total']} s "
               f"on {s['device']}")


@app.command("status", context_settings=_EXTRA)
def status(ctx: typer.Context, run_dir: Path = typer.Argument(..., help="a run directory"),
           config: str = CONFIG, debug: bool = DEBUG,
           as_json: bool = typer.Option(False, "--json", help="machine-readable rows")) -> None:
    """The stage graph of a run: one line per artifact (done / stale / partial / missing).

    Give the same overrides as for `frx backward` (the run's scale is the default): an artifact
    is stale when its inputs changed, when the config it was made with differs, or when
    something it was made from is stale itself; exactly what `backward` would redo."""
    from frx import manifest
    from frx.stages import status as stage

    if not run_dir.is_dir():
        typer.echo(f"frx: error: run directory {run_dir} does not exist", err=True)
        raise typer.Exit(2)
    scale = manifest.run_scale(run_dir)
    overrides = ([f"scale={scale}"] if scale and not any(a.startswith("scale=") for a in ctx.args)
                 else []) + list(ctx.args) + [f"run_dir={run_dir}"]
    cfg = _setup(config, overrides, debug) if scale or ctx.args else None
    rs = stage.rows(run_dir, (lambda keys: _conf(cfg, keys)) if cfg is not None else None)
    typer.echo(json.dumps(rs, indent=2) if as_json else stage.table(rs))


def main() -> None:
    # MJX prints a note about optional Warp backends at import; keep stdout for our output.
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    import jax

    # Persist compilations across stages and runs: each stage re-traces the same MJX programs.
    # FRX_JAX_CACHE=off turns it off.
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR",
                           os.environ.get("FRX_JAX_CACHE", os.path.expanduser("~/.cache/frx-jax")))
    if cache != "off":
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    try:
        code = run_cli(sys.argv[1:])
    except KeyboardInterrupt:
        code = 130
    sys.exit(code)


if __name__ == "__main__":
    main()
