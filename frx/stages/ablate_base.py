"""ablate-base: which parts of the base recipe buy success, measured side by side.

The configured recipe's row is the trained base itself (`train-base`), and its `no_ema` row the
same run's weights without the EMA (saved beside them), so neither costs a training run. Every
other variant (the recipe with some base.* fields overridden) trains its three per-phase
policies; variants that share steps, batch, lr and warm-up train as one group (one program, one
pass of the GPU over V x 3 x batch samples per step). Each row is rolled out with training-side
keys from the *selection* oracle starts (`select_*.npz`: expert episodes from a key stream that
neither the demonstrations nor evaluation use) where collect-demos made them (`demos.selection`),
else from the training starts (`start_*.npz`). Recipes are chosen there, never on the evaluation
seeds or banks. Starts no policy trained on are what tell a recipe that generalises from one that
fits its demonstrations: on 256 CPU demos, a +-4 px random shift looked 6 points worse from the
training starts and was 21 points worse from fresh ones (NOTES.md, session 20).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
import zlib
from pathlib import Path

import numpy as np

from frx import build, checkpoints, manifest
from frx.pipeline import PHASES, ablate_prefix
from frx.sim import state_io
from frx.sim.wrench_task import GRASP, INSERT, ROTATE, WrenchTask
from frx.stages import evaluate as ev
from frx.stages import train_base as tb
from frx.stages.methods import chained

SELECTION_KEY_OFFSET = 3_000_017  # training-side rollout keys (evaluate uses EVAL_SEED_OFFSET)


def variant_recipes(base: tb.Recipe, variants: dict) -> dict[str, tb.Recipe]:
    return {name: dataclasses.replace(base, **dict(over or {})) for name, over in variants.items()}


def _train_variants(flow, demos: dict, task: WrenchTask, recipes: dict[str, tb.Recipe], seed: int,
                    phases: tuple[int, ...], ckpt_dir: Path | None = None, chunk: int = 250,
                    ckpt_every: int = 8):
    """{variant: {phase: variables}}, {variant: {phase: final loss}}, {variant: {phase:
    sampled-chunk error on its training frames}}, training seconds. With `ckpt_dir` each group's
    training state is checkpointed there (train_group's), so an ablation cut at a device call's
    limit resumes in the next call instead of starting over. A finished group's policies are
    saved there too (`group_<i>_trained`, with what they were trained on), so a call cut later,
    in the chunk errors or the rollouts, does not train them again; `run` removes `ckpt_dir`
    once the ablation is written."""
    arrays = tb.demo_arrays(demos)
    table, rows = tb.frame_table(demos, policies=phases)
    frames = tb.prerender(task, arrays, table["t"], table["ep"])
    shared = lambda r: (r.steps, r.batch, r.lr, r.warmup)  # noqa: E731
    params, losses, errors, t0 = {}, {}, {}, time.time()
    P = len(phases)
    for gi, key in enumerate(dict.fromkeys(shared(r) for r in recipes.values())):
        names = [v for v, r in recipes.items() if shared(r) == key]
        group = tb.Group([f"{v}/phase_{k + 1}" for v in names for k in phases],
                         np.array([k for _ in names for k in phases]),
                         [rows[i] for _ in names for i in range(P)],
                         [recipes[v] for v in names for _ in phases])
        ckpt = None if ckpt_dir is None else ckpt_dir / f"group_{gi}"
        trained = None if ckpt_dir is None else ckpt_dir / f"group_{gi}_trained"
        # What the saved policies must have been trained on to be reused: the same policies,
        # recipes and seed, on the same demonstration steps and actions.
        ident = {"names": group.names, "recipes": [dataclasses.asdict(r) for r in group.recipes],
                 "seed": seed, "chunk": chunk,
                 "demos": zlib.crc32(np.asarray(table["t"]).tobytes() + np.asarray(table["ep"]).tobytes()
                                     + np.ascontiguousarray(demos["action"]).tobytes())}
        meta = checkpoints.load_meta(trained) if trained is not None else None
        if meta is not None and meta.get("ident") == ident:
            saved = checkpoints.load(trained, [tb.variables_like(task, flow)] * len(group.names))
            final = meta["final_loss"]
            print(f"ablate-base: {'+'.join(group.names)} trained earlier, loaded from {trained}", flush=True)
        else:
            saved, metrics, _ = tb.train_group(flow, arrays, table, frames, group, seed, chunk=chunk,
                                               ckpt=ckpt, ckpt_every=ckpt_every)
            final = [m["final_loss"] for m in metrics]
            if trained is not None:
                checkpoints.save(trained, saved, {"ident": ident, "final_loss": final})
                shutil.rmtree(ckpt, ignore_errors=True)
        for i, v in enumerate(names):
            params[v] = {k: saved[P * i + j] for j, k in enumerate(phases)}
            losses[v] = {k: final[P * i + j] for j, k in enumerate(phases)}
    t_train = time.time() - t0
    policy = tb.make_policy(flow)
    for v in recipes:
        errors[v] = {k: tb.chunk_error(policy, params[v][k], frames, arrays, table, rows[j], k, seed)
                     for j, k in enumerate(phases)}
    return params, losses, errors, t_train


def granularities(phases: tuple[int, ...], chained_rows: bool = False) -> list[str]:
    """The rows a set of ablated phases (0-based) measures: each phase from its own oracle
    starts, plus, with `chained_rows`, every consecutive row (and `full`) whose phases all have a
    policy: whether a variant's successes are ones the next phase can finish from."""
    singles = [PHASES[k] for k in phases]
    if not chained_rows:
        return singles
    spans = [g for g, (a, b) in ev.GRANULARITIES.items() if a < b and set(range(a, b + 1)) <= set(phases)]
    return singles + spans


def params_crc(by_phase: dict) -> int:
    """A checksum of a row's policies ({phase: params}): what its measured rates belong to."""
    import jax

    crc = 0
    for k in sorted(by_phase):
        for leaf in jax.tree.leaves(by_phase[k]):
            crc = zlib.crc32(np.ascontiguousarray(np.asarray(leaf)).tobytes(), crc)
    return crc


def measured_rows(row_ids: dict[str, int], measure, path: Path | None, ident: dict) -> dict[str, dict]:
    """{row: measure(row)} for the rows of `row_ids` ({row: its policies' checksum}), each result
    written to `path` (JSON) as soon as it is measured, so a run cut in the rollouts (a device
    call's limit) measures only the rows left. A saved result is reused only under the same
    `ident` (starts, keys, episodes, granularities) and the same policy checksum."""
    saved: dict[str, dict] = {}
    if path is not None and path.exists():
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError:  # cut while writing it
            doc = {}
        if doc.get("ident") == ident:
            saved = doc["rows"]
    out = {}
    for v, rid in row_ids.items():
        if saved.get(v, {}).get("id") == rid:
            print(f"ablate-base {v}: measured earlier, read from {path}", flush=True)
            out[v] = saved[v]["rates"]
            continue
        out[v] = measure(v)
        saved[v] = {"id": rid, "rates": out[v]}
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            manifest.write_text_atomic(path, json.dumps({"ident": ident, "rows": saved}))
    return out


def rollout_rows(task: WrenchTask, policy, cfg, run_dir: Path, params: dict[str, dict], grans: list[str],
                 episodes: int, done_path: Path | None = None) -> dict[str, dict[str, float]]:
    """{row: {granularity: success}} for rows of per-phase policy params ({phase (0-based):
    params}), rolled out with training-side keys from ablate-base's oracle starts (the
    selection banks where collect-demos made them). Every row sees the same starts and keys.
    `done_path`: rows measured there before are not rolled out again (`measured_rows`)."""
    run_phases = {k for g in grans for k in range(ev.GRANULARITIES[g][0], ev.GRANULARITIES[g][1] + 1)}
    for v, by_phase in params.items():
        if run_phases - set(by_phase):
            raise ValueError(f"row {v}: no policy for phase(s) {sorted(run_phases - set(by_phase))} "
                             f"(0-based) that {grans} run")
    net = build.residual_net(cfg)
    rollout = ev.make_rollout(task, policy, net, float(cfg.residual.alpha), episodes,
                              float(cfg.compact_share))
    prefix = ablate_prefix(run_dir)
    d = run_dir / "demos"
    banks = {phase: state_io.load(d / f"{prefix}_{PHASES[phase]}.npz") for phase in (GRASP, INSERT, ROTATE)}

    def measure(v: str) -> dict[str, float]:
        by_phase = params[v]
        # Phases no granularity runs get any policy of the right structure: never rolled out.
        some = next(iter(by_phase.values()))
        bases = [by_phase.get(k, some) for k in range(3)]
        method = chained(bases + [bases[0]], None, task, net)
        r = ev.evaluate(task, rollout, method, banks, grans, episodes, 1, key_offset=SELECTION_KEY_OFFSET)
        return {g: r[g][0] for g in grans}

    ident = {"prefix": prefix, "episodes": episodes, "granularities": grans, "key": SELECTION_KEY_OFFSET}
    return measured_rows({v: params_crc(p) for v, p in params.items()}, measure, done_path, ident)


def run(task: WrenchTask, demos: dict, run_dir: Path, cfg, variants: dict, episodes: int,
        out_dir: Path, phases: tuple[int, ...] = (0, 1, 2), include_base: bool = True,
        chained_rows: bool = False) -> dict:
    """`phases` (0-based) narrows the ablation (a CPU ranking run trains GRASP only);
    `include_base` adds the trained base's rows (recipe and no_ema) from run_dir/base;
    `chained_rows` adds the consecutive rows its phases cover (`granularities`)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    flow = build.flow_config(cfg)
    recipe = tb.Recipe.from_config(cfg.base)
    policy = tb.make_policy(flow)
    rows: dict[str, dict] = {}
    if include_base:
        dirs = {k: run_dir / "base" / f"phase_{k + 1}" for k in phases}
        base_m = {k: json.loads((d / "metrics.json").read_text()) for k, d in dirs.items()}
        base_losses = {k: m["final_loss"] for k, m in base_m.items()}
        for which, name in (("params", "recipe"), ("params_raw", "no_ema")):
            # train-base measured the saved (EMA) weights' chunk error; the raw ones have none.
            err = ({k: m["chunk_error"] for k, m in base_m.items() if "chunk_error" in m}
                   if name == "recipe" else {})
            rows[name] = {"params": {k: tb.load_policy(task, flow, d, which)[1] for k, d in dirs.items()},
                          "overrides": {} if name == "recipe" else {"ema": 0.0}, "losses": base_losses,
                          "errors": err}
    recipes = variant_recipes(recipe, variants)
    if recipes:
        trained, losses, errors, t_train = _train_variants(
            flow, demos, task, recipes, int(cfg.seed), phases, ckpt_dir=out_dir / "ckpt",
            chunk=int(cfg.base.chunk), ckpt_every=int(cfg.base.checkpoint_every))
        for v in recipes:
            rows[v] = {"params": trained[v], "overrides": dict(variants[v] or {}), "losses": losses[v],
                       "errors": errors[v]}
            # Kept, so a variant's failures can be looked at without training it again
            # (`train_base.load_policy(task, flow, out_dir / "variants" / v / "phase_k")`).
            for k, p in trained[v].items():
                checkpoints.save(out_dir / "variants" / v / f"phase_{k + 1}" / "params", p)
    else:
        t_train = 0.0

    prefix = ablate_prefix(run_dir)
    split = {"select": "selection starts", "start": "training starts"}[prefix]
    grans = granularities(phases, chained_rows)
    measured = rollout_rows(task, policy, cfg, run_dir, {v: row["params"] for v, row in rows.items()},
                            grans, episodes, done_path=out_dir / "ckpt" / "rows.json")
    results = {}
    for v, row in rows.items():
        results[v] = dict(measured[v])
        results[v]["final_loss"] = [row["losses"][k] for k in phases]
        results[v]["chunk_error"] = {PHASES[k]: row["errors"].get(k) for k in phases}
        print(f"ablate-base {v}: " + ", ".join(f"{g} {100 * results[v][g]:.1f}%" for g in grans), flush=True)
    out = {"episodes": episodes, "split": f"{split} ({prefix}_*.npz), training-side keys",
           "recipe": dataclasses.asdict(recipe), "phases": [PHASES[k] for k in phases],
           "granularities": grans,
           "overrides": {v: row["overrides"] for v, row in rows.items()}, "success": results,
           "train_s": t_train, "wall_time_s": time.time() - t0}
    (out_dir / "ablation.json").write_text(json.dumps(out, indent=2))
    cols = " | ".join(g.upper() for g in grans)
    lines = [f"| variant | overrides of the recipe | {cols} | final losses | sampled-chunk bias |",
             "|---|---|" + "---|" * len(grans) + "---|---|"]
    for v, r in results.items():
        over = (", ".join(f"{k}={val}" for k, val in rows[v]["overrides"].items())
                or ("(the trained base)" if v == "recipe" else "(none: the configured recipe)"))
        rates = " | ".join(f"{100 * r[g]:.1f}%" for g in grans)
        bias = " / ".join(tb.error_summary(e) if e else "-" for e in r["chunk_error"].values())
        loss = " / ".join(f"{x:.3f}" for x in r["final_loss"])
        lines.append(f"| {v} | {over} | {rates} | {loss} | {bias} |")
    (out_dir / "ablation.md").write_text("\n".join(lines) + f"\n\n{episodes} episodes per cell, {split} "
                                         f"(`{prefix}_*.npz`), training-side keys. Sampled-chunk bias: "
                                         "RMS error of the "
                                         "mean of 4 draws against the demo chunk on the policy's own "
                                         "training frames, per phase, in action units "
                                         "(`train_base.chunk_error`).\n")
    shutil.rmtree(out_dir / "ckpt", ignore_errors=True)  # written: nothing left to resume
    return out


def stage(job) -> dict:
    """`frx ablate-base` (frx.pipeline; untracked: an analysis, like bench and coupling)."""
    from omegaconf import OmegaConf

    cfg = job.cfg
    variants = {v["name"]: {k: x for k, x in v.items() if k != "name"}
                for v in OmegaConf.to_container(cfg.ablate.variants, resolve=True)}
    out = run(job.task, state_io.load(job.path("demos/demos.npz")), job.run_dir, cfg, variants,
              int(cfg.ablate.episodes), job.out, tuple(int(p) - 1 for p in cfg.ablate.phases),
              bool(cfg.ablate.include_base), bool(cfg.ablate.chained))
    print((job.out / "ablation.md").read_text())
    print(f"ablate-base: trained in {out['train_s']:.1f}s, {out['wall_time_s']:.1f}s in all")
    return {}
