"""`frx` command line: one subcommand per pipeline stage. Extra arguments are Hydra overrides."""

from __future__ import annotations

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


def _setup(config: str, overrides: list[str], debug: bool):
    from frx import config as frx_config

    try:
        cfg = frx_config.load(config, overrides)
    except frx_config.ConfigError as e:
        if debug:
            raise
        typer.echo(f"frx: error: {e}", err=True)
        raise typer.Exit(2) from None
    return cfg


def make_task(cfg):
    from frx.sim.render import CameraConfig
    from frx.sim.wrench_task import TaskConfig, WrenchTask

    t = cfg.task
    return WrenchTask(
        TaskConfig(substeps=int(t.substeps), horizons=tuple(int(h) for h in t.horizons),
                   across_flats=tuple(float(a) for a in t.across_flats), clearance=float(t.clearance)),
        CameraConfig(height=int(cfg.camera.height), width=int(cfg.camera.width),
                     cast=str(cfg.camera.get("cast", "auto"))))


@app.command("collect-demos", context_settings=_EXTRA)
def collect_demos(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG) -> None:
    """Scripted expert from reset: demonstrations, phase start banks, per-phase success."""
    cfg = _setup(config, ctx.args, debug)
    from frx import config as frx_config
    from frx.stages import collect_demos as stage

    out = Path(cfg.run_dir) / "demos"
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
    from frx.bench import bounds, contacts_per_env, measure

    task = make_task(cfg)
    rows = []
    typer.echo(f"{'batch':>6} {'render':>6} {'steps/s':>12} {'compile s':>10}")
    for render in [False, True][int(bool(cfg.bench.get("render_only", False))):]:
        for b in cfg.bench.batch_sizes:
            r = measure(task, int(b), int(cfg.bench.steps), render)
            rows.append(r)
            typer.echo(f"{r['batch']:>6} {str(r['render']):>6} {r['steps_per_s']:>12.0f} "
                       f"{r['compile_s']:>10.1f}")
    typer.echo(f"device: {rows[0]['device']}; camera ray cast: {task.camera_config.cast}")
    result = {"throughput": rows, "contacts_per_env": contacts_per_env(task),
              "substeps": task.config.substeps, "solver_iterations": int(task.mjx_model.opt.iterations)}
    if cfg.bench.get("bounds_batch"):
        typer.echo(f"what bounds physics at {cfg.bench.bounds_batch} envs "
                   f"({result['contacts_per_env']} contact slots per env, {task.config.substeps} substeps):")
        result["bounds"] = bounds(task, int(cfg.bench.bounds_batch), int(cfg.bench.steps))
        for r in result["bounds"]:
            typer.echo(f"  {r['case']:<40} {r['steps_per_s']:>12.0f} steps/s")
    if json_out:
        json_out.write_text(json.dumps(result, indent=2))


def _flow(cfg):
    from frx.policies.flow import FlowConfig

    b = cfg.base
    return FlowConfig(horizon=int(b.horizon), hidden=int(b.hidden), depth=int(b.depth),
                      steps=int(b.flow_steps))


def _need(path: Path, stage: str, run_dir) -> None:
    if not path.exists():
        typer.echo(f"frx: error: {path} is missing; run `frx {stage} run_dir={run_dir}` first", err=True)
        raise typer.Exit(2)


@app.command("train-base", context_settings=_EXTRA)
def train_base(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG) -> None:
    """Behaviour-clone the flow-matching base policies: one per phase and one end-to-end."""
    cfg = _setup(config, ctx.args, debug)
    from frx.sim import state_io
    from frx.stages import train_base as stage

    run_dir = Path(cfg.run_dir)
    demos_path = run_dir / "demos" / "demos.npz"
    _need(demos_path, "collect-demos", run_dir)
    demos = state_io.load(demos_path)
    task = make_task(cfg)
    b = cfg.base
    for which in (0, 1, 2, stage.E2E):
        name = f"phase_{which + 1}" if which != stage.E2E else stage.E2E
        m = stage.train_one(task, demos, which, _flow(cfg), int(b.steps), int(b.batch), float(b.lr),
                            int(cfg.seed), run_dir / "base" / name)
        typer.echo(f"train-base {name}: {m['samples']} samples, final loss {m['final_loss']:.4f}, "
                   f"{m['wall_time_s']:.1f}s")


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
                   phase: int = typer.Option(None, "--phase", help="1..3 (same as phase=)")) -> None:
    """PPO on a residual over the frozen base of one phase (reward=constant or foresight)."""
    args = list(ctx.args) + ([f"phase={phase}"] if phase is not None else [])
    cfg = _setup(config, args, debug)
    from frx.sim import state_io
    from frx.stages import train_residual as stage

    run_dir, k = Path(cfg.run_dir), int(cfg.phase) - 1
    base_dir = run_dir / "base" / f"phase_{k + 1}"
    _need(base_dir / "params", "train-base", run_dir)
    if cfg.reward != "constant":
        typer.echo("frx: error: reward=foresight needs the foresight predictor (fit-predictor), "
                   "which is not built yet; use reward=constant", err=True)
        raise typer.Exit(2)
    bank_path = run_dir / "demos" / f"start_{('grasp', 'insert', 'rotate')[k]}.npz"
    _need(bank_path, "collect-demos", run_dir)
    bank = state_io.load(bank_path)
    r = cfg.residual
    out = run_dir / "residual" / str(cfg.reward) / f"phase_{k + 1}"
    m = stage.run(make_task(cfg), base_dir, bank, k, out, _flow(cfg), _ppo(cfg), int(r.warmup_iters),
                  int(r.iters), float(r.alpha), int(cfg.seed), _net_sizes(cfg), int(r.bank_size),
                  checkpoint_every=int(r.checkpoint_every))
    typer.echo(f"train-residual phase {k + 1} -> {out}: {m['samples']} samples, "
               f"final success {m['final_success']}, {m['wall_time_s']:.1f}s")


@app.command("evaluate", context_settings=_EXTRA)
def evaluate(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG) -> None:
    """Success of each method at every granularity: E episodes x S seeds, mean +- std."""
    cfg = _setup(config, ctx.args, debug)
    import jax

    from frx import checkpoints
    from frx.policies.encoder import wrist_trunk_params
    from frx.stages import evaluate as stage
    from frx.stages.train_base import E2E, load_policy

    run_dir = Path(cfg.run_dir)
    task = make_task(cfg)
    flow = _flow(cfg)
    bases = []
    for name in ("phase_1", "phase_2", "phase_3", E2E):
        _need(run_dir / "base" / name / "params", "train-base", run_dir)
        policy, params = load_policy(task, flow, run_dir / "base" / name)
        bases.append(params)
    banks = stage.banks_from(run_dir)
    e = cfg.eval
    episodes, seeds = int(e.episodes), int(e.seeds)
    net = stage.residual_net(**_net_sizes(cfg))
    res_dirs = [run_dir / "residual" / "constant" / f"phase_{k}" / "params" for k in (1, 2, 3)]
    have_residual = all(p.exists() for p in res_dirs)
    like = stage.residual_params_like(task, net)
    if have_residual:
        res = tuple(checkpoints.load(p, like) for p in res_dirs)
    else:
        typer.echo("evaluate: no constant-reward residuals yet (train-residual --phase 1..3); "
                   "evaluating the bases only")
        res = (jax.tree.map(lambda x: jax.numpy.zeros(x.shape, x.dtype), like),) * 3
    trunks = tuple(wrist_trunk_params(b) for b in bases[:3])
    rollout = stage.make_rollout(task, policy, net, float(cfg.residual.alpha), episodes)
    on, off = jax.numpy.asarray(True), jax.numpy.asarray(False)
    methods = {"base_e2e": (stage.Method((bases[3],) * 3, res, (wrist_trunk_params(bases[3]),) * 3, off),
                            ["full"]),
               "base_chained": (stage.Method(tuple(bases[:3]), res, trunks, off), list(stage.GRANULARITIES))}
    if have_residual:
        methods["residual"] = (stage.Method(tuple(bases[:3]), res, trunks, on), list(stage.GRANULARITIES))
    results = {name: stage.evaluate(task, rollout, method, banks, grans, episodes, seeds)
               for name, (method, grans) in methods.items()}
    table = stage.write(results, run_dir / "eval", episodes, seeds)
    typer.echo(table)


def main() -> None:
    # MJX prints a note about optional Warp backends at import; keep stdout for our output.
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    import jax

    # Persist compilations across stages and runs: each stage re-traces the same MJX programs.
    jax.config.update("jax_compilation_cache_dir", os.environ.get(
        "JAX_COMPILATION_CACHE_DIR", os.environ.get("FRX_JAX_CACHE", os.path.expanduser("~/.cache/frx-jax"))))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
