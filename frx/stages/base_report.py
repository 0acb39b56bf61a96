"""The base policies' record (issue 16's `results/base/`), from a run's artifacts only: the
evaluate stage's metrics with where they were measured (device, commit, the command), the
recipe and train-base time of each policy, the ablation table when `frx ablate-base` ran, and a
README with the rows beside the paper's pi0 (Table II)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from frx import errors, manifest
from frx.stages.evaluate import GRANULARITIES
from frx.stages.report import PAPER, _pct

BASE_METHODS = ("base_chained", "base_e2e")
COLUMNS = tuple(GRANULARITIES)
SHOWN_RECIPE = ("lr", "warmup", "ema", "shift", "shift_views", "normalize")  # steps/batch: own column


def _read(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise errors.Refused(f"{path} is missing; run the stage that makes it first") from None


def command_of(run_dir: Path, eval_manifest: dict) -> str:
    """The evaluate command that reproduces these rows (its manifest keeps the config it ran)."""
    scale = manifest.run_scale(run_dir) or "smoke"
    g = eval_manifest.get("config", {}).get("eval", {}).get("granularities", "all")
    grans = g if isinstance(g, str) else "[" + ",".join(g) + "]"
    return f"frx evaluate --config wrench scale={scale} eval.granularities={grans}"


def summarize(run_dir: Path, command: str | None = None) -> dict:
    """eval/metrics.json of the run (base rows and whatever else it holds) plus device, commit,
    command and train_base: {wall_time_s, policies: {name: recipe, final_loss, chunk_error}}."""
    run_dir = Path(run_dir)
    metrics = _read(run_dir / "eval" / "metrics.json")
    if not any(m in metrics.get("success", {}) for m in BASE_METHODS):
        raise errors.Refused(f"{run_dir}/eval/metrics.json has no base rows ({', '.join(BASE_METHODS)})")
    ev_man = manifest.read(run_dir / "eval") or {}
    base_man = manifest.read(run_dir / "base") or {}
    base = _read(run_dir / "base" / "metrics.json")
    policies = {name: {k: p.get(k) for k in ("recipe", "steps", "batch", "final_loss", "chunk_error")}
                for name, p in base.get("policies", {}).items()}
    return {**metrics, "device": ev_man.get("device", "unknown"), "commit": ev_man.get("code", "unknown"),
            "command": command or command_of(run_dir, ev_man),
            "train_base": {"device": base_man.get("device", "unknown"),
                           "commit": base_man.get("code", "unknown"),
                           "wall_time_s": base_man.get("wall_time_s"), "render_s": base.get("render_s"),
                           # across the calls a resumed train-base took (absent before session 31)
                           "wall_time_total_s": base.get("wall_time_total_s"),
                           "resumed_elapsed_s": base.get("resumed_elapsed_s"),
                           "policies": policies}}


def timing(timing_dir: Path) -> dict:
    """train-base's wall time from a timing re-run of the recipe (tools/gpu_session.sh
    `time-base`: demos and train-base in a scratch run dir, its manifest and metrics brought
    home as time_base_manifest.json / time_base_metrics.json)."""
    man = _read(Path(timing_dir) / "time_base_manifest.json")
    met = _read(Path(timing_dir) / "time_base_metrics.json")
    return {"device": man.get("device", "unknown"), "commit": man.get("code", "unknown"),
            "wall_time_s": met.get("wall_time_total_s") or met.get("wall_time_s") or man.get("wall_time_s"),
            "render_s": met.get("render_s"),
            "steps": {n: (q.get("steps"), q.get("batch")) for n, q in met.get("policies", {}).items()}}


def write(run_dir: Path, out_dir: Path, command: str | None = None, timing_dir: Path | None = None,
          ablation_dir: Path | None = None, ablation_where: str | None = None) -> dict:
    """results/base/: metrics.json, README.md, and ablation.{md,json} when the run has them (or
    `ablation_dir` does; `ablation_where`: where that was measured, when not in this run: the
    card, commit and command). `timing_dir`: train-base's time from a timing re-run (`timing`)."""
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    s = summarize(run_dir, command)
    if ablation_where:
        s["ablation_measured"] = ablation_where
    if timing_dir is not None:
        s["train_base_timing"] = timing(timing_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest.write_text_atomic(out_dir / "metrics.json", json.dumps(s, indent=2))
    eps, seeds = s.get("episodes_per_seed"), s.get("seeds")
    lines = ["# Base policies (the pi0 stand-in): measured rows", "",
             f"Device: {s['device']}; commit: {s['commit']}; {eps} episodes x {seeds} seeds; "
             f"measured with `{s['command']}`. Success in %, mean ± std over seeds; the paper's "
             "fine-tuned pi0 (Table II) in brackets.", "",
             "| method | " + " | ".join(COLUMNS) + " |", "|---|" + "---|" * len(COLUMNS)]
    for m in BASE_METHODS:
        ours, paper = s["success"].get(m, {}), PAPER["success"][m]
        if not ours:
            continue
        cells = [f"{_pct(ours.get(c))} [{_pct(paper.get(c))}]" if (c in ours or c in paper) else "-"
                 for c in COLUMNS]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    tb = s["train_base"]
    wall, total = tb["wall_time_s"], tb.get("wall_time_total_s")
    if total is not None and tb.get("resumed_elapsed_s"):
        lines += ["", f"`frx train-base`: {total:.0f} s on {tb['device']} (commit {tb['commit']}) "
                  f"across calls resumed from its checkpoint ({wall:.0f} s in the last), compile and "
                  "frame rendering included; chunks a cut call redid are not counted."]
    elif wall is not None:
        # Before session 31 a resumed run recorded its last call only.
        note = "" if total is not None else " (its last call only, if it was resumed)"
        lines += ["", f"`frx train-base`: {wall:.0f} s on {tb['device']} (commit {tb['commit']}){note}, "
                  "compile and frame rendering included."]
    lines += ["", "| policy | steps x batch | recipe | final loss |", "|---|---|---|---|"]
    for name, p in tb["policies"].items():
        r = p.get("recipe") or {}
        recipe = ", ".join(f"{k}={r[k]}" for k in SHOWN_RECIPE if k in r)
        loss = "-" if p.get("final_loss") is None else f"{p['final_loss']:.3f}"
        lines.append(f"| {name} | {p.get('steps')} x {p.get('batch')} | {recipe} | {loss} |")
    if s.get("train_base_timing"):
        t = s["train_base_timing"]
        lines += ["", f"Timed again from an empty run directory (tools/gpu_session.sh `time-base`: the "
                  f"same recipe on demos collected again): `frx train-base` {t['wall_time_s']:.0f} s on "
                  f"{t['device']} (commit {t['commit']}), compile and frame rendering "
                  f"({t['render_s']:.0f} s) included."]
    ablation = Path(ablation_dir) if ablation_dir is not None else run_dir / "ablate_base"
    if (ablation / "ablation.md").exists():
        for f in ("ablation.md", "ablation.json"):
            if (ablation / f).exists():
                shutil.copyfile(ablation / f, out_dir / f)
        where = f" Measured on {ablation_where}." if ablation_where else ""
        lines += ["", "Recipe ablation (`frx ablate-base`, training side): "
                  "[ablation.md](ablation.md)." + where]
    else:
        lines += ["", "No recipe ablation in this run (`frx ablate-base` did not run)."]
    manifest.write_text_atomic(out_dir / "README.md", "\n".join(lines) + "\n")
    return s
