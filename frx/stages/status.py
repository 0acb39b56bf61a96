"""status: the stage graph of a run directory, one row per artifact.

done: its manifest exists, every input still has the fingerprint it was made from, it was made
  with the config given (when one is) and nothing it was made from is stale;
stale: made, but one of those no longer holds (re-run that stage; `backward` does it);
partial: started, not finished (no manifest yet; train-residual shows its checkpointed progress);
missing: not started.
"""

from __future__ import annotations

from pathlib import Path

from frx import checkpoints, manifest

# (phase, stage, directory) in pipeline order; phase None = not tied to one phase.
GRAPH = [(None, "collect-demos", "demos"), (None, "train-base", "base")]
GRAPH += [(k, "train-residual constant", f"residual/constant/phase_{k}") for k in (1, 2, 3)]
for _k in (2, 1):
    GRAPH += [(_k, "collect-terminals", f"terminals/phase_{_k}"),
              (_k, "label-rollouts", f"labels/phase_{_k}"), (_k, "fit-predictor", f"predictor/phase_{_k}"),
              (_k, "train-residual foresight", f"residual/foresight/phase_{_k}")]
GRAPH += [(None, "evaluate", "eval")]


def command_for(rel: str) -> str:
    """The `frx` command that makes the artifact directory `rel` (a GRAPH path)."""
    stage = next(st for _, st, r in GRAPH if r == rel)
    parts = rel.split("/")
    if stage.startswith("train-residual"):
        return f"train-residual --phase {parts[-1][-1]} reward={parts[1]}"
    if parts[-1].startswith("phase_"):
        return f"{stage} --phase {parts[-1][-1]}"
    return stage


def owner(path: Path, run_dir: Path) -> str | None:
    """The GRAPH directory (relative to run_dir) that `path` lies in, or None."""
    try:
        rel = Path(path).resolve().relative_to(Path(run_dir).resolve()).as_posix()
    except ValueError:
        return None
    hits = [r for _, _, r in GRAPH if rel == r or rel.startswith(r + "/")]
    return max(hits, key=len) if hits else None


def _metric(m: dict) -> str:
    metrics = m.get("metrics") or {}
    for key in ("full", "final_success", "accuracy", "mean_label", "base_success_rate"):
        if metrics.get(key) is not None:
            return f"{key} {metrics[key]:.3f}"
    return ""


def rows(run_dir: Path, conf=None) -> list[dict]:
    """One row per GRAPH artifact. `conf(keys) -> {key: value}` gives the current config; with
    it, an artifact made with other values for its keys is stale too."""
    out, stale_dirs = [], set()
    for phase, stage, rel in GRAPH:  # upstream before downstream, so staleness flows down
        d = run_dir / rel
        m = manifest.read(d)
        row = {"phase": phase, "stage": stage, "path": rel, "state": "missing", "metric": "", "wall_s": None}
        if m is not None:
            why = []
            for key, fp in m.get("inputs", {}).items():
                p = manifest.input_path(d, key)
                up = owner(p, run_dir)
                try:
                    if manifest.fingerprint(p) != fp:
                        why.append(f"input {up or p} changed")
                        continue
                except FileNotFoundError:
                    why.append(f"input {p} missing")
                    continue
                if up in stale_dirs:
                    why.append(f"input {up} is stale")
            if conf is not None:
                now = conf(list(m.get("config", {})))
                # A stage's phase and reward come from its command, not from the shared config.
                if "phase" in now and phase is not None:
                    now["phase"] = phase
                if "reward" in now and rel.startswith("residual/"):
                    now["reward"] = rel.split("/")[1]
                why += [f"config {k}: {m['config'][k]} -> {now[k]}" for k in m.get("config", {})
                        if manifest.config_hash({"v": m["config"][k]}) != manifest.config_hash({"v": now[k]})]
            if why:
                stale_dirs.add(rel)
            row.update(state="stale" if why else "done", metric=_metric(m), wall_s=m.get("wall_time_s"),
                       why=sorted(set(why)))
        elif d.exists() and any(d.iterdir()):
            row["state"] = "partial"
            meta = checkpoints.load_meta(d / "ckpt")
            if meta:
                row["metric"] = f"{len(meta['rows'])} iterations checkpointed"
        out.append(row)
    return out


def table(rs: list[dict]) -> str:
    lines = [f"{'phase':>5}  {'stage':<26} {'state':<8} {'key metric':<28} {'wall':>8}  why"]
    for r in rs:
        wall = f"{r['wall_s']:.0f}s" if r["wall_s"] else ""
        why = "; ".join(r.get("why", []))
        lines.append(f"{r['phase'] or '-':>5}  {r['stage']:<26} {r['state']:<8} {r['metric']:<28} {wall:>8}  "
                     f"{why}".rstrip())
    return "\n".join(lines)
