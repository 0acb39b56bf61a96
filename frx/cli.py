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
        CameraConfig(height=int(cfg.camera.height), width=int(cfg.camera.width)))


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
    if not bank.exists():
        typer.echo(f"frx: error: {bank} is missing; run `frx collect-demos run_dir={cfg.run_dir}` first",
                   err=True)
        raise typer.Exit(2)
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
    from frx.bench import measure

    task = make_task(cfg)
    rows = []
    typer.echo(f"{'batch':>6} {'render':>6} {'steps/s':>12} {'compile s':>10}")
    for render in (False, True):
        for b in cfg.bench.batch_sizes:
            r = measure(task, int(b), int(cfg.bench.steps), render)
            rows.append(r)
            typer.echo(f"{r['batch']:>6} {str(r['render']):>6} {r['steps_per_s']:>12.0f} "
                       f"{r['compile_s']:>10.1f}")
    typer.echo(f"device: {rows[0]['device']}")
    if json_out:
        json_out.write_text(json.dumps(rows, indent=2))


def main() -> None:
    # MJX prints a note about optional Warp backends at import; keep stdout for our output.
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
