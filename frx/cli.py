"""`frx` command line: parses, sets up and dispatches. One subcommand per stage of the table in
frx/pipeline.py (which also owns what each stage reads, writes and depends on), plus `status`,
`backward` and `reproduce`, which read the same table. Extra arguments are Hydra overrides."""

from __future__ import annotations

import inspect
import json
import os
import sys
import time
from pathlib import Path

import typer

from frx import pipeline
from frx.build import flow_config as _flow  # noqa: F401  (tests build programs as the stages do)
from frx.build import make_task  # noqa: F401
from frx.pipeline import backward_plan, reproduce_plan  # noqa: F401

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Foresight Residual RL on batched MuJoCo-MJX.")
_EXTRA = {"allow_extra_args": True, "ignore_unknown_options": True}
CONFIG = typer.Option("wrench", "--config", help="experiment config under conf/")
DEBUG = typer.Option(False, "--debug", help="show full tracebacks")
FORCE = typer.Option(False, "--force", help="redo the stage even if its outputs are up to date")
PLAN = typer.Option(False, "--plan", help="print the stages, run nothing")
ISOLATE = typer.Option(False, "--isolate", help="run each stage in its own process")
OVERLAP = typer.Option(None, "--overlap/--no-overlap", show_default="on where a GPU is present",
                       help="run the stages off the critical path (the residual programs' compiles, the "
                            "base's terminal states, every evaluation but the last) in processes of their "
                            "own beside the others")


def _setup(config: str, overrides: list[str], debug: bool):
    """The resolved, validated config, or one line and exit code 2."""
    from frx import config as frx_config
    from frx import manifest

    try:
        flags = [o for o in overrides if o.startswith("-")]
        if flags:
            raise frx_config.ConfigError(f"unknown option {flags[0]} (see `frx COMMAND --help`); "
                                         "config overrides are written key=value")
        cfg = frx_config.load(config, overrides)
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


def _phases(stage: pipeline.Stage, phase: str | None) -> list[int | None]:
    if phase is None:
        return [None]  # the config's phase= (default 1)
    try:
        ks = [int(p) for p in phase.split(",")]
    except ValueError:
        ks = []
    if not ks:
        typer.echo(f"frx: error: --phase takes 1..{pipeline.K} or a comma list such as 1,2,3, not {phase!r}",
                   err=True)
        raise typer.Exit(2)
    if len(set(ks)) != len(ks):
        typer.echo(f"frx: error: --phase {phase} names a phase twice", err=True)
        raise typer.Exit(2)
    return ks


def _command(stage: pipeline.Stage):
    """The Typer command of a stage: its options come from the table."""

    def command(ctx: typer.Context, config: str, debug: bool, force: bool = False, phase: str | None = None,
                **options) -> None:
        cfgs = [_setup(config, list(ctx.args) + ([f"phase={k}"] if k is not None else []), debug)
                for k in _phases(stage, phase)]
        pipeline.execute(stage, cfgs, force=force, options=options)

    P = inspect.Parameter
    params = [P("ctx", P.POSITIONAL_OR_KEYWORD, annotation=typer.Context),
              P("config", P.KEYWORD_ONLY, default=CONFIG, annotation=str),
              P("debug", P.KEYWORD_ONLY, default=DEBUG, annotation=bool)]
    if stage.tracked:
        params.append(P("force", P.KEYWORD_ONLY, default=FORCE, annotation=bool))
    if stage.phases:
        several = " (several, as 1,2,3: " + ("trained together in one program)" if stage.grouped
                                             else "one after another)")
        params.append(P("phase", P.KEYWORD_ONLY, annotation=str | None, default=typer.Option(
            None, "--phase", help=f"1..{pipeline.K if stage.phases == 'all' else pipeline.K - 1} "
                                  f"(same as phase=){several}")))
    for name, help_ in stage.options:
        params.append(P(name, P.KEYWORD_ONLY, annotation=Path | None,
                        default=typer.Option(None, f"--{name}", help=help_)))
    if stage.precompile:
        params.append(P("compile_only", P.KEYWORD_ONLY, annotation=bool, default=typer.Option(
            False, "--compile-only", help="set up this stage's programs on stand-in inputs (nothing of the "
                                          "run dir is read), run them once and stop: they are then in the "
                                          "compilation cache for the stage itself; writes no output")))
    command.__signature__ = inspect.Signature(params)
    command.__annotations__ = {p.name: p.annotation for p in params}
    command.__doc__ = stage.help
    command.__name__ = stage.name.replace("-", "_")
    return command


for _stage in pipeline.STAGES.values():
    app.command(_stage.name, context_settings=_EXTRA)(_command(_stage))


@app.command("status", context_settings=_EXTRA)
def status(ctx: typer.Context, run_dir: Path = typer.Argument(..., help="a run directory"),
           config: str = CONFIG, debug: bool = DEBUG,
           as_json: bool = typer.Option(False, "--json", help="machine-readable rows")) -> None:
    """The stage graph of a run: one line per artifact (done / stale / partial / missing).

    Give the same overrides as for `frx backward` (the run's scale is the default): an artifact
    is stale when its inputs changed, when the config it was made with differs, or when
    something it was made from is stale itself; exactly what `backward` would redo."""
    from frx import manifest
    from frx.config import at_phase, select
    from frx.stages import status as stage

    if not run_dir.is_dir():
        typer.echo(f"frx: error: run directory {run_dir} does not exist", err=True)
        raise typer.Exit(2)
    scale = manifest.run_scale(run_dir)
    overrides = ([f"scale={scale}"] if scale and not any(a.startswith("scale=") for a in ctx.args)
                 else []) + list(ctx.args) + [f"run_dir={run_dir}"]
    cfg = _setup(config, overrides, debug) if scale or ctx.args else None
    rs = stage.rows(run_dir, (lambda keys, k: select(at_phase(cfg, k), keys)) if cfg is not None else None)
    typer.echo(json.dumps(rs, indent=2) if as_json else stage.table(rs))


def _plan(name: str, plan, ctx: typer.Context, config: str, debug: bool, plan_only: bool,
          isolate: bool, clock_file: str | None = None, overlap: bool | None = None) -> None:
    """Run `plan(cfg, overlap)`'s stage commands (one process unless `isolate`; with `overlap`, the
    side steps beside the others, frx.lanes)."""
    from frx.compiled import gpu_present

    cfg = _setup(config, ctx.args, debug)  # fail on a bad override before any stage starts
    overlap = gpu_present() if overlap is None else overlap
    plan = plan(cfg, overlap)
    needs = pipeline.plan_needs(plan, cfg) if overlap else None
    if overlap and not plan_only:
        _share_the_gpu()
    t0 = time.time()
    clock = None
    if clock_file and not plan_only:
        from frx.manifest import WallClock

        # Every invocation's wall time goes to this log (kept up to date while it runs, so a run
        # killed at a time limit still counts what it spent); the report sums them.
        clock = WallClock(Path(cfg.run_dir) / clock_file)
    try:
        side_log = Path(cfg.run_dir) / "logs" / f"{name}_side.log"
        rc, times = pipeline.run_plan(name, plan, config, pipeline.plan_overrides(ctx.args), debug, plan_only,
                                      isolate, run_cli, clock, needs, side_log)
    finally:
        if clock is not None:
            clock.stop()
    if rc:
        raise typer.Exit(rc)
    if not plan_only:  # the stage times, then (last, for a script or a reader) where it all went
        typer.echo("".join(f"  {t:7.1f} s  {s}\n" for s, t in times)
                   + f"{name}: done in {time.time() - t0:.0f}s -> "
                   + (f"{cfg.run_dir}/report/report.md" if plan[-1] == ["report"] else str(cfg.run_dir)))


def _share_the_gpu() -> None:
    """This process's GPU memory as the side lane's (`pipeline.SHARED_GPU_ENV`). XLA reads it
    once, when JAX starts its backends: a process that has already computed keeps what it took."""
    from jax._src import xla_bridge

    if not xla_bridge.backends_are_initialized():
        for k, v in pipeline.SHARED_GPU_ENV.items():
            os.environ.setdefault(k, v)


@app.command("backward", context_settings=_EXTRA)
def backward(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG,
             plan_only: bool = PLAN, isolate: bool = ISOLATE, overlap: bool | None = OVERLAP) -> None:
    """Backward foresight induction (Algorithm 1), k = K..1, through the stage artifacts.
    Re-running it after completion does no work; an interrupted stage resumes."""
    _plan("backward", lambda cfg, overlap: pipeline.backward_plan(), ctx, config, debug, plan_only, isolate,
          overlap=overlap)


@app.command("reproduce", context_settings=_EXTRA)
def reproduce(ctx: typer.Context, config: str = CONFIG, debug: bool = DEBUG,
              plan_only: bool = PLAN, isolate: bool = ISOLATE, overlap: bool | None = OVERLAP) -> None:
    """From an empty run directory to the report (what `make reproduce` runs): demos, bases,
    constant-reward residuals, evaluate, backward, evaluate, report. Finished stages are
    skipped and an interrupted one resumes, so a run cut by a time limit goes on where it stopped."""
    _plan("reproduce", lambda cfg, overlap: pipeline.reproduce_plan(grouped=bool(cfg.residual.grouped),
                                                                    overlap=overlap), ctx,
          config, debug, plan_only, isolate, "reproduce_times.json", overlap)


def run_cli(args: list[str]) -> int:
    """Run one `frx` command in this process and return its exit code. Known failures (a bad
    request; a missing or damaged artifact; a NaN stop) print one line and give exit code 2 (3
    for a NaN stop); `--debug` re-raises."""
    from frx import errors

    try:
        r = app(args, standalone_mode=False)
    except typer.Abort:
        return 130
    except errors.Stopped as e:  # a SIGTERM honoured after a checkpoint: not a failure to debug
        typer.echo(f"frx: stopped: {e}", err=True)
        return e.exit_code
    except (errors.Refused, errors.DeviceSplit, errors.TrainingDiverged, FileNotFoundError,
            errors.CorruptCheckpoint) as e:
        if "--debug" in args:
            raise
        msg = str(e)
        if isinstance(e, errors.CorruptCheckpoint):  # name the stage that re-makes it
            run_dir = next((a.split("=", 1)[1] for a in args if a.startswith("run_dir=")), None)
            rel = pipeline.owner(e.path, Path(run_dir)) if run_dir else None
            if rel:
                msg = msg.replace("the stage that made it",
                                  f"`frx {pipeline.command_for(rel)} --force run_dir={run_dir}`")
        typer.echo(f"frx: error: {msg}", err=True)
        return 3 if isinstance(e, errors.TrainingDiverged) else 2
    except Exception as e:
        if hasattr(e, "show") and hasattr(e, "exit_code"):  # click's usage errors (typer vendors click)
            e.show()
            return e.exit_code
        raise
    return r if isinstance(r, int) else 0


def main() -> None:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    from frx.compiled import persist_compilations, use_cpu_compile_flags

    use_cpu_compile_flags()
    persist_compilations()
    try:
        code = run_cli(sys.argv[1:])
    except KeyboardInterrupt:
        code = 130
    sys.exit(code)


if __name__ == "__main__":
    main()
