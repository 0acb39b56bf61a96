"""status: the stage graph of a run directory, one row per artifact.

done: its manifest exists, every input still has the fingerprint it was made from, it was made
  with the config given (when one is) and nothing it was made from is stale;
stale: made, but one of those no longer holds (re-run that stage; `backward` does it);
partial: started, not finished (no manifest yet; train-residual shows its checkpointed progress);
missing: not started.
"""

from __future__ import annotations

from pathlib import Path

from frx import checkpoints, manifest, pipeline


def _metric(m: dict) -> str:
    metrics = m.get("metrics") or {}
    for key in ("full", "final_success", "accuracy", "mean_label", "base_success_rate"):
        if metrics.get(key) is not None:
            return f"{key} {metrics[key]:.3f}"
    return ""


def rows(run_dir: Path, conf=None) -> list[dict]:
    """One row per artifact of the pipeline's graph. `conf(keys, phase) -> {key: value}` gives
    the current config as that phase's job gets it (phase None: the shared one); with it, an
    artifact made with other values for its keys is stale too."""
    out, stale_dirs = [], set()
    for node in pipeline.graph():  # upstream before downstream, so staleness flows down
        phase, stage, rel = node.k, node.label, node.rel
        d = run_dir / rel
        m = manifest.read(d)
        row = {"phase": phase, "stage": stage, "path": rel, "state": "missing", "metric": "", "wall_s": None}
        if m is not None:
            why = []
            for key, fp in m.get("inputs", {}).items():
                p = manifest.input_path(d, key)
                up = pipeline.owner(p, run_dir)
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
                made = m.get("config", {})
                # keys the stage records now that this manifest predates (e.g. `scene`); a key
                # added later is not recorded at its old value (config.LATE_DEFAULTS)
                keys = list(pipeline.STAGES[node.stage].keys)
                why += [f"config {k}: not recorded" for k in conf(keys, phase) if k not in made]
                now = conf(list(made), phase)
                # A stage's reward comes from its command, not from the shared config.
                if "reward" in now and node.reward is not None:
                    now["reward"] = node.reward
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
