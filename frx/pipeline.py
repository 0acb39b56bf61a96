"""The pipeline's stage graph, declared once.

`STAGES` is the table: each stage names its artifact directory, the artifacts it reads, the
config keys its outputs depend on and the function that runs it (in `frx/stages/`). From it
come the `frx` subcommands (frx.cli), the input checks, freshness and manifests (`execute`),
the rows of `frx status` (`graph`), and the plans of `frx backward` (Algorithm 1) and
`frx reproduce`. This module imports nothing heavy: `frx status` and `--help` stay fast.
"""

from __future__ import annotations

import importlib
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

from frx import errors

PHASES = ("grasp", "insert", "rotate")  # the task's phases, in order; K = len(PHASES)
K = len(PHASES)
BASES = [f"base/phase_{k}/params" for k in range(1, K + 1)] + ["base/e2e/params"]
# A stage key that stands for the scene file's bytes (geometry and cameras), not a config value:
# frx.config.select records its fingerprint, so a scene edit makes what was made from it stale.
SCENE = "scene"


def bank(k: int) -> str:
    """The expert's start states of phase k (1-based)."""
    return f"demos/start_{PHASES[k - 1]}.npz"


@dataclass
class Job:
    """One stage run: the stage, the resolved config, its phase and reward where it has them."""

    stage: Stage
    cfg: Any  # the resolved DictConfig
    force: bool = False
    options: dict = field(default_factory=dict)  # the stage's extra CLI options

    @property
    def run_dir(self) -> Path:
        return Path(self.cfg.run_dir)

    @property
    def k(self) -> int | None:
        return int(self.cfg.phase) if self.stage.phases else None

    @property
    def reward(self) -> str | None:
        return str(self.cfg.reward) if self.stage.rewards else None

    @property
    def rel(self) -> str:
        return self.stage.out.format(k=self.k, reward=self.reward)

    @property
    def out(self) -> Path:
        return self.run_dir / self.rel

    def path(self, rel: str) -> Path:
        return self.run_dir / rel

    def has(self, rel: str) -> bool:
        """`rel` exists and the artifact that holds it is finished (its manifest written): a
        stage running beside this one (`frx reproduce --overlap`) may be writing it right now."""
        from frx import manifest

        own = _owner_rel(rel)
        return self.path(rel).exists() and (own is None or (self.path(own) / manifest.NAME).exists())

    @cached_property
    def inputs(self) -> list[Path]:
        return [self.path(r) for r in self.stage.reads(self)]

    @cached_property
    def resume_key(self) -> str:
        """What a stage's partial work kept on disk (frx.batches) must have been made under:
        its config keys and its inputs' fingerprints, as its manifest will record them."""
        from frx import config, manifest

        return manifest.config_hash({"config": config.select(self.cfg, list(self.stage.keys)),
                                     "inputs": [manifest.fingerprint(p) for p in self.inputs]})

    @property
    def task(self):
        from frx.build import make_task

        return make_task(self.cfg)


@dataclass(frozen=True)
class Stage:
    name: str  # the `frx` subcommand
    out: str  # its artifact directory under run_dir; {k}: the phase (1-based), {reward}
    run: str  # "module:function"; function(job) -> manifest metrics (grouped: jobs -> list)
    keys: tuple[str, ...] = ()  # config keys its outputs depend on (recorded in the manifest)
    reads: Callable[[Job], list[str]] = lambda job: []  # artifacts it reads, checked in order
    phases: str = ""  # "": not per phase; "all": 1..K; "boundaries": 1..K-1 (k -> k+1)
    rewards: tuple[str, ...] = ()  # values of `reward=` that give it separate outputs
    tracked: bool = True  # writes a manifest: freshness, `frx status`, skipped when up to date
    grouped: bool = False  # several phases run as one call (`--phase 1,2,3`)
    options: tuple[tuple[str, str], ...] = ()  # extra CLI options: (name, help), a path each
    # "module:function"(jobs): `--compile-only`, the stage's programs set up and run once on
    # stand-in inputs, its outputs untouched (frx reproduce --overlap runs it beside earlier stages)
    precompile: str = ""
    check: Callable[[Job], None] | None = None  # refusals that come before any input is read
    help: str = ""

    def function(self, which: str = "run") -> Callable:
        module, name = getattr(self, which).split(":")
        return getattr(importlib.import_module(module), name)


def _last_phase_has_no_foresight(job: Job) -> None:
    if job.reward == "foresight" and job.k == K:
        raise errors.Refused(f"{PHASES[-1].upper()} is the last phase: it has no next phase to foresee, "
                             "so its foresight residual is the constant-reward one "
                             f"(`reward=constant --phase {K}`)")


def _evaluate_reads(job: Job) -> list[str]:
    """The bases and the start banks, plus every residual and predictor made so far: the
    methods evaluate measures are those whose policies exist."""
    made = [f"residual/{r}/phase_{k}/params" for r in ("constant", "foresight") for k in range(1, K + 1)]
    made += [f"predictor/phase_{k}/params" for k in range(1, K)]
    return BASES + oracle_banks(job) + [p for p in made if job.has(p)]


def bank_prefix(run_dir: Path, prefix: str, phases: tuple[str, ...] = PHASES) -> str:
    """`prefix` where collect-demos made that split's banks (`demos/{prefix}_{phase}.npz`) for
    every phase in `phases`, else "start" (the training banks)."""
    d = Path(run_dir) / "demos"
    return prefix if all((d / f"{prefix}_{p}.npz").exists() for p in phases) else "start"


def oracle_banks(job: Job) -> list[str]:
    """The INSERT/ROTATE oracle starts evaluate reads: the held-out expert episodes' banks
    (`eval_*.npz`) where collect-demos made them, else the training banks."""
    prefix = bank_prefix(job.run_dir, "eval", PHASES[1:])
    return [f"demos/{prefix}_{p}.npz" for p in PHASES[1:]]


def ablate_prefix(run_dir: Path) -> str:
    """The bank prefix of ablate-base's oracle starts: the selection banks (`select_*.npz`)
    where collect-demos made them (demos.selection > 0), else the training banks (`start_*`)."""
    return bank_prefix(run_dir, "select")


def ablate_banks(job: Job) -> list[str]:
    return [f"demos/{ablate_prefix(job.run_dir)}_{p}.npz" for p in PHASES]


def policy_reward(k: int) -> str:
    """The residual of pi_k in Algorithm 1: foresight where a phase follows k, else constant."""
    return "foresight" if k < K else "constant"


def _label_reads(job: Job) -> list[str]:
    nxt = job.k + 1  # labels come from pi_{k+1}
    return [f"terminals/phase_{job.k}/terminals.npz", f"residual/{policy_reward(nxt)}/phase_{nxt}/params",
            *BASES]


STAGES: dict[str, Stage] = {s.name: s for s in [
    Stage("collect-demos", "demos", "frx.stages.collect_demos:stage", ("task", "demos", "seed", SCENE),
          help="Scripted expert from reset: demonstrations, phase start banks, per-phase success."),
    Stage("train-base", "base", "frx.stages.train_base:stage",
          ("task", "camera", "base", "seed", SCENE),
          lambda job: ["demos/demos.npz"],
          help="Behaviour-clone the flow-matching base policies: one per phase and one end-to-end."),
    Stage("train-residual", "residual/{reward}/phase_{k}", "frx.stages.train_residual:stage",
          ("task", "camera", "base", "residual", "ppo", "reward", "phase", "seed", "foresight.token",
           "foresight.heads", "contacts", "gripper", "sampling"),
          lambda job: [f"base/phase_{job.k}/params", bank(job.k)]
          + ([f"predictor/phase_{job.k}/params"] if job.reward == "foresight" else []),
          phases="all", rewards=("constant", "foresight"), grouped=True, check=_last_phase_has_no_foresight,
          precompile="frx.stages.train_residual:precompile",
          help="PPO on a residual over the frozen base of one phase (reward=constant or foresight). "
               "Several phases train as independent runs in one program (one simulator batch for all)."),
    Stage("collect-terminals", "terminals/phase_{k}", "frx.stages.collect_terminals:stage",
          ("task", "camera", "base", "residual.alpha", "foresight.terminals", "foresight.batch",
           "foresight.max_batches", "foresight.top_up_with_expert", "foresight.terminal_noise", "phase",
           "seed", "foresight.contacts", "gripper", "sampling"),
          lambda job: [bank(job.k), *BASES], phases="boundaries",
          help="Successful terminal states (+ both images) of the base policy of phase k < K."),
    Stage("label-rollouts", "labels/phase_{k}", "frx.stages.label_rollouts:stage",
          ("task", "camera", "base", "residual", "foresight.k_rep", "foresight.stochastic_labels",
           "foresight.label_batch", "phase", "seed",
           "foresight.contacts", "gripper", "sampling"),
          _label_reads, phases="boundaries", precompile="frx.stages.label_rollouts:precompile",
          help="kappa_i: K_rep rollouts of pi_{k+1} (base + residual) from every terminal state of phase k."),
    Stage("fit-predictor", "predictor/phase_{k}", "frx.stages.fit_predictor:stage",
          ("camera", "foresight.epochs", "foresight.fit_batch", "foresight.lr", "foresight.token",
           "foresight.heads", "foresight.init", "phase", "seed"),
          lambda job: [f"terminals/phase_{job.k}/images.npz", f"labels/phase_{job.k}/labels.npz"]
          # the next phase's base encoder: it is the policy that sees these states
          + ([f"base/phase_{job.k + 1}/params"] if job.cfg.foresight.init == "base" else []),
          phases="boundaries", precompile="frx.stages.fit_predictor:precompile",
          help="The foresight predictor of boundary k -> k+1 from terminal images and their labels."),
    Stage("evaluate", "eval", "frx.stages.evaluate:stage",
          ("task", "camera", "eval", "residual.alpha", "gripper", "sampling"),
          _evaluate_reads, precompile="frx.stages.evaluate:precompile",
          help="Success of each method at every granularity (E episodes x S seeds, mean +- std), and the "
               "predictors' mean score on each method's GRASP and INSERT terminal states."),
    Stage("report", "report", "frx.stages.report:stage", reads=lambda job: ["eval/metrics.json"],
          tracked=False, options=(("out", "report directory (default RUN_DIR/report)"),),
          help="report.md (Tables I-III beside the paper's, curves, reliability diagrams, wall times) and "
               "summary.json, from the run directory's artifacts only."),
    Stage("ablate-base", "ablate_base", "frx.stages.ablate_base:stage", tracked=False,
          reads=lambda job: ["demos/demos.npz", *ablate_banks(job)]
          + [f"base/phase_{k}/params" for k in job.cfg.ablate.phases if job.cfg.ablate.include_base],
          help="Base-recipe variants (ablate.variants) trained side by side, plus the trained base and "
               "its no-EMA weights, rolled out from the selection oracle starts (demos.selection; else "
               "the training starts): the table a recipe is chosen on."),
    Stage("coupling", "coupling", "frx.stages.coupling:stage", reads=lambda job: [bank(K)], tracked=False,
          help="Coupling study: grasp offset -> insertion, engagement depth -> rotation "
               "(needs collect-demos)."),
    Stage("video", "videos", "frx.stages.video:stage", tracked=False, options=(("out", "mp4 path"),),
          help="Write an mp4 of expert episodes from both cameras, side by side."),
    Stage("bench", "bench", "frx.stages.bench:stage", tracked=False,
          options=(("json", "also write results here"),),
          help="Env control-steps/s vs batch size, physics only and with both cameras, plus compile time."),
]}


# ---- the graph: artifacts, in pipeline order --------------------------------------------------

@dataclass(frozen=True)
class Node:
    """One artifact directory: a stage at one phase and reward."""

    stage: str
    k: int | None = None
    reward: str | None = None

    @property
    def rel(self) -> str:
        return STAGES[self.stage].out.format(k=self.k, reward=self.reward)

    @property
    def label(self) -> str:
        return f"{self.stage} {self.reward}" if self.reward else self.stage

    def args(self) -> list[str]:
        """The `frx` command (as arguments) that makes this artifact."""
        return ([self.stage] + (["--phase", str(self.k)] if self.k is not None else [])
                + ([f"reward={self.reward}"] if self.reward else []))

    @property
    def command(self) -> str:
        return " ".join(self.args())


UPSTREAM = [Node("collect-demos"), Node("train-base")]


def algorithm1(n: int = K) -> list[Node]:
    """Backward foresight induction (paper Alg. 1): the last phase with its own reward, then for
    k = K-1..1 the base's terminal states, their labels from pi_{k+1}, the predictor, and pi_k
    with the foresight reward."""
    out = [Node("train-residual", n, "constant")]
    for k in range(n - 1, 0, -1):
        out += [Node("collect-terminals", k), Node("label-rollouts", k), Node("fit-predictor", k),
                Node("train-residual", k, "foresight")]
    return out


def graph(n: int = K) -> list[Node]:
    """Every tracked artifact, upstream before downstream (so staleness flows down)."""
    return (UPSTREAM + [Node("train-residual", k, "constant") for k in range(1, n)] + algorithm1(n)
            + [Node("evaluate")])


def backward_plan(n: int = K) -> list[list[str]]:
    """Algorithm 1 as stage commands, after the stages it needs; each stage skips itself when
    its outputs are up to date."""
    return [node.args() for node in UPSTREAM + algorithm1(n)]


def reproduce_plan(n: int = K, grouped: bool = True, overlap: bool = False) -> list[list[str]]:
    """`make reproduce` as stage commands: demos, bases, the constant-reward baseline of every
    phase (in one program where `grouped`: residual.grouped), a first evaluation (base and
    residual rows, kept in eval/partial.json so the second pass only adds the foresight rows),
    backward foresight induction, the full evaluation and the report. With `overlap` (its side
    lane runs the evaluations beside Algorithm 1) one more evaluation follows each foresight
    residual but the last: the foresight rows from phase k's oracle starts need only the
    residuals of phases k.. (evaluate keys each rate by those), so they are measured while
    the earlier phases train, and the last evaluation rolls out from GRASP alone. And every
    residual run, labelling and predictor fit has a `--compile-only` step after the demos (its
    programs need no input: stand-ins of the same shapes), which the side lane runs from the
    start, while the demos are collected and the bases train: ~1-5 minutes of compiling per run
    that is then off the critical path. Where `grouped`, with `overlap` the last phase's
    constant residual trains alone in the main lane (Algorithm 1 starts from it) and the
    earlier phases' as one program in the side lane (only the evaluations read them): one
    residual at 512 envs leaves most of the GPU idle (session 37, H200: 2.0-2.4 s an iteration
    alone, 4.81 s for three grouped), so the labels of boundary K-1 start after one run's
    training instead of three's."""
    phases = lambda ks: ["train-residual", "--phase", ",".join(map(str, ks)), "reward=constant"]  # noqa: E731
    if not grouped:
        constant = [Node("train-residual", k, "constant").args() for k in range(1, n + 1)]
    elif overlap and n > 1:
        constant = [phases([n]), phases(range(1, n))]
    else:
        constant = [phases(range(1, n + 1))]
    backward = []
    for node in algorithm1(n)[1:]:
        backward.append(node.args())
        if overlap and node.stage == "train-residual" and node.k > 1:
            backward.append(["evaluate"])
    plan = ([node.args() for node in UPSTREAM] + constant + [["evaluate"]]
            + backward + [["evaluate"], ["report"]])
    if overlap:  # every residual run's, labelling's, fit's and evaluation's programs compiled beside, once
        compiles = []
        for a in plan:
            if a[0] in COMPILED_AHEAD and [*a, "--compile-only"] not in compiles:
                compiles.append([*a, "--compile-only"])
        plan[1:1] = compiles
    return plan


# The stages `frx reproduce --overlap` compiles ahead, in the host lane (every evaluation runs
# the same programs: one compile-only serves them all).
COMPILED_AHEAD = ("train-residual", "label-rollouts", "fit-predictor", "evaluate")


def owner(path: Path, run_dir: Path) -> str | None:
    """The artifact directory (relative to run_dir) that `path` lies in, or None."""
    try:
        rel = Path(path).resolve().relative_to(Path(run_dir).resolve()).as_posix()
    except ValueError:
        return None
    return _owner_rel(rel)


def _owner_rel(rel: str) -> str | None:
    hits = [n.rel for n in graph() if rel == n.rel or rel.startswith(n.rel + "/")]
    return max(hits, key=len) if hits else None


# ---- a plan's dependencies: which steps may run beside one another -----------------------------

# Stages that may run in `frx reproduce --overlap`'s side lane, beside the main lane: off
# Algorithm 1's critical path (the base's terminal states; the first evaluation's base and
# constant-reward rows), so the GPU works on them while the main lane compiles or sets up.
# Also the constant residuals of the phases before the last (side_steps): Algorithm 1 reads
# only the last phase's; the evaluations read the others.
SIDE_STAGES = ("collect-terminals", "evaluate")


def step_phases(args: list[str]) -> list[int | None]:
    """The phases one plan step runs (`--phase 1,2,3`: three), [None] for a stage without."""
    if "--phase" not in args:
        return [None]
    return [int(x) for x in args[args.index("--phase") + 1].split(",")]


def step_reward(args: list[str]) -> str | None:
    return next((a.split("=", 1)[1] for a in args if a.startswith("reward=")), None)


def step_outputs(args: list[str]) -> list[str]:
    """The artifact directories (relative to run_dir) one plan step writes (a --compile-only
    step: none)."""
    if "--compile-only" in args:
        return []
    stage = STAGES[args[0]]
    return [stage.out.format(k=k, reward=step_reward(args)) for k in step_phases(args)]


class _PlannedJob(Job):
    """A job as it will run at its place in a plan: the artifacts earlier steps make exist."""

    def __init__(self, stage: Stage, cfg: Any, made: set[str]):
        super().__init__(stage, cfg)
        self.made = made

    def has(self, rel: str) -> bool:
        return _owner_rel(rel) in self.made


def plan_needs(plan: list[list[str]], cfg: Any) -> list[set[int]]:
    """For each step, the earlier steps it must wait for: those that make an artifact it reads
    (its stage's `reads`, evaluated as of its place in the plan) or that write the same
    artifact directory (the two evaluations)."""
    from frx.config import at_phase

    made: dict[str, int] = {}
    needs = []
    compiled: dict[tuple, int] = {}  # (stage, phases, reward) -> its --compile-only step
    for j, args in enumerate(plan):
        stage, reads = STAGES[args[0]], set()
        what = (args[0], tuple(step_phases(args)), step_reward(args))
        if "--compile-only" in args:  # reads nothing: stand-ins for every input
            compiled[what] = j
            needs.append(set())
            continue
        for k in step_phases(args):
            c = at_phase(cfg, k).copy()
            if step_reward(args):
                c.reward = step_reward(args)
            reads |= {_owner_rel(r) for r in stage.reads(_PlannedJob(stage, c, set(made)))}
        mine = step_outputs(args)
        needs.append({made[r] for r in reads | set(mine) if r in made}
                     | ({compiled.pop(what)} if what in compiled else set()))
        made.update({r: j for r in mine})
    return needs


def side_steps(plan: list[list[str]]) -> set[int]:
    """The steps `--overlap` runs in the side lane: those of SIDE_STAGES, but the last
    evaluation (the report reads it, and nothing would run beside it), the --compile-only
    steps (compiling is host work: it runs beside a stage that keeps the GPU busy), and the
    constant residuals of the phases before the last."""
    last_eval = max((i for i, a in enumerate(plan) if a[0] == "evaluate"), default=-1)
    return {i for i, a in enumerate(plan)
            if (a[0] in SIDE_STAGES and i != last_eval) or "--compile-only" in a
            or _off_algorithm1(a)}


def host_steps(plan: list[list[str]], side: set[int]) -> set[int]:
    """The side steps that run in the host lane (frx.lanes): the --compile-only ones, which
    compile programs and run none."""
    return {i for i in side if "--compile-only" in plan[i]}


def optional_steps(plan: list[list[str]], side: set[int]) -> set[int]:
    """Side steps that only save the main lane time, dropped (not run) when the main lane
    needs them before the side lane has started them: the --compile-only steps (the stage
    compiles its own) and the evaluations before the last (the last measures every row not yet
    kept: with eval.stream, a method's rows from all three first phases in one stream, which
    costs it little more than the GRASP-first rows alone, so it does not wait for a side lane
    still busy with the trainings beside)."""
    return {i for i in side if "--compile-only" in plan[i] or plan[i][0] == "evaluate"}


def _off_algorithm1(args: list[str]) -> bool:
    """A constant-reward training that Algorithm 1 never reads: phases before the last only."""
    return (args[0] == "train-residual" and step_reward(args) == "constant"
            and K not in step_phases(args))


def command_for(rel: str) -> str:
    """The `frx` command that makes the artifact directory `rel`."""
    return next(n.command for n in graph() if n.rel == rel)


# ---- running one stage --------------------------------------------------------------------------

def _maker(path: Path, run_dir: Path) -> str:
    """The `frx` command that makes `path` (for refusals that say what to run)."""
    rel = owner(path, run_dir)
    return command_for(rel) if rel else "the stage that makes it"


def need(path: Path, run_dir: Path) -> None:
    """Refuse, before any work, an upstream artifact that is absent, unfinished or damaged,
    naming the command that makes it."""
    from frx import manifest

    if not run_dir.is_dir():
        raise errors.Refused(f"run directory {run_dir} does not exist; run `frx collect-demos "
                             f"run_dir={run_dir}` first, or point run_dir= at an existing run")
    rel = owner(path, run_dir)
    if not path.exists() and not manifest.stand_in(path).is_file():
        raise errors.Refused(f"{path} is missing; run `frx {_maker(path, run_dir)} run_dir={run_dir}` first")
    if rel is None:
        return
    d, cmd = run_dir / rel, command_for(rel)
    if not (d / manifest.NAME).exists():
        raise errors.Refused(f"{d} is incomplete (`frx {cmd}` did not finish); re-run `frx {cmd} "
                             f"run_dir={run_dir}`")
    if manifest.read(d) is None:
        raise errors.Refused(f"{d / manifest.NAME} is corrupt; re-run `frx {cmd} --force run_dir={run_dir}` "
                             "to re-make that artifact")


def _check_phase(job: Job) -> None:
    if job.stage.phases == "boundaries" and job.k == K:
        pairs = " and ".join(f"{k} -> {k + 1}" for k in range(1, K))
        use = " or ".join(f"--phase {k}" for k in range(1, K))
        raise errors.Refused(f"phase={K} is the last phase: the boundaries are {pairs}; use {use}")


def execute(stage: Stage, cfgs: list, force: bool = False, options: dict | None = None) -> None:
    """Run `stage` once per config (one per phase asked for): refuse bad requests and missing or
    damaged inputs first, skip outputs that are up to date, then run and write each manifest."""
    from frx import config, manifest, prebuild
    from frx.compiled import fresh_staging_caches
    from frx.program_time import ProgramTime, describe

    t0 = time.time()
    options = dict(options or {})
    if options.pop("compile_only", False):
        return _precompile(stage, [Job(stage, c, force, options) for c in cfgs])
    jobs = [Job(stage, c, force, options) for c in cfgs]
    for job in jobs:
        _check_phase(job)
        if stage.check:
            stage.check(job)
        for p in job.inputs:
            need(p, job.run_dir)
    pending = []
    for job in jobs:
        if stage.tracked:
            keys = config.select(job.cfg, list(stage.keys))
            if not force and manifest.is_fresh(job.out, stage.name, keys, job.inputs):
                print(f"{stage.name}: {job.out} is up to date (same config and inputs); skipped "
                      "(--force redoes it)")
                continue
            # The outputs are about to be replaced: until the new manifest is written they are not
            # whole, so a kill from here on leaves the stage "partial", never "done" with mixed outputs.
            (job.out / manifest.NAME).unlink(missing_ok=True)
        pending.append(job)
    if not pending:
        return
    for job in pending:  # a stage about to run reads its inputs: a fingerprint alone will not do
        for p in job.inputs:
            if not p.exists():
                raise errors.Refused(f"{p} was left out of this run directory (only its fingerprint, "
                                     f"{manifest.stand_in(p).name}, is here) and `frx {stage.name}` must "
                                     f"read it: re-make it with `frx {_maker(p, job.run_dir)} --force "
                                     f"run_dir={job.run_dir}`")
    run = stage.function()
    with prebuild.hold():  # a build in flight beside (frx.prebuild) finishes before caches are emptied
        fresh_staging_caches()
    with ProgramTime() as made:
        metrics = run(pending) if stage.grouped else [run(job) for job in pending]
    made = made.summary()
    print(f"{stage.name}: {describe(made)}", flush=True)
    if not stage.tracked:
        return
    for job, m in zip(pending, metrics, strict=True):
        if isinstance(m, dict):  # the whole stage's, where several jobs ran as one
            m = {**m, "program_time": made}
        manifest.write(job.out, stage.name, config.select(job.cfg, list(stage.keys)), job.inputs, m,
                       time.time() - t0)
        manifest.mark_run(job.run_dir, str(job.cfg.task_name), str(job.cfg.scale_name))


def _precompile(stage: Stage, jobs: list[Job]) -> None:
    """`--compile-only`: nothing to do where every output is up to date already; else the
    stage's programs compiled (and run once) on stand-in inputs, into the persistent
    compilation cache, so the stage itself later finds them there."""
    from frx import config, manifest
    from frx.compiled import fresh_staging_caches

    if not stage.precompile:
        raise errors.Refused(f"frx {stage.name} has no --compile-only")
    for job in jobs:
        _check_phase(job)
        if stage.check:
            stage.check(job)
    from frx import prebuild

    fresh = lambda j: all(p.exists() for p in j.inputs) and manifest.is_fresh(  # noqa: E731
        j.out, stage.name, config.select(j.cfg, list(stage.keys)), j.inputs)
    # A prebuild is for a step the main lane runs next, with inputs a stage still running will
    # add (the last evaluation's: phase 1's foresight residual), so what is on disk now may
    # look up to date to it.
    if not prebuild.building() and all(fresh(j) for j in jobs):
        print(f"{stage.name} --compile-only: every output is up to date; nothing to compile")
        return
    if prebuild.building():  # the stamp says the cache has them; this process wants them in memory
        t = time.time()
        # Lowered as a fresh process lowers them (the compile-only's modules: read back, not
        # compiled again). The main thread is making no program now (frx.prebuild waits for
        # that), and its compiled ones stay callable.
        fresh_staging_caches()
        stage.function("precompile")(jobs)
        print(f"{stage.name} --compile-only: its programs built in this process in {time.time() - t:.1f}s, "
              "for the stage to find in memory", flush=True)
        return
    stamp = precompiled_stamp(stage, jobs)
    if stamp is not None and stamp.exists():
        print(f"{stage.name} --compile-only: already compiled into this machine's compilation cache "
              f"({stamp.name}); nothing to do")
        return
    fresh_staging_caches()
    t = time.time()
    stage.function("precompile")(jobs)
    if stamp is not None:
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(f"{stage.name} {' '.join(str(j.k) for j in jobs)} {jobs[0].run_dir}\n")
    print(f"{stage.name} --compile-only: its programs compiled and run once in {time.time() - t:.1f}s")


def _source_hash() -> str:
    """The frx package's source, hashed: a program built from other code is another program."""
    import hashlib

    h = hashlib.sha256()
    for f in sorted(Path(__file__).parent.rglob("*.py")):
        h.update(f.read_bytes())
    return h.hexdigest()


def precompiled_stamp(stage: Stage, jobs: list[Job]) -> Path | None:
    """Where `--compile-only` marks its programs as compiled into the persistent compilation
    cache (None where that cache is off): a folder inside the cache itself, keyed by everything
    that shapes them (each job's whole config, run dir included, this frx's source, the JAX
    version and the device). A resumed `frx reproduce` (every call of a run cut into 10-minute
    calls) then skips the compile-only steps its earlier calls ran (60-70 s each on an H100 beside
    the main lane, session 39). tools/gpu_session.sh ships only the cache's entries (`*-cache`),
    so another machine seeded with them builds its programs again."""
    import hashlib

    import jax

    from frx import config

    cache = getattr(jax.config, "jax_compilation_cache_dir", None)
    if not cache:
        return None
    h = hashlib.sha256()
    for part in [stage.name, _source_hash(), jax.__version__, jax.devices()[0].device_kind,
                 *(f"{j.k}\n{j.run_dir.resolve()}\n{config.to_yaml(j.cfg)}" for j in jobs)]:
        h.update(part.encode() + b"\0")
    return Path(cache) / "frx-precompiled" / h.hexdigest()[:24]


# ---- running a plan of stages -------------------------------------------------------------------

def _say(line: str) -> None:
    """One whole line to stdout: the two lanes print from two threads, and print() writes the
    text and its newline apart."""
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def _stopped(name: str, plan: list[list[str]], i: int, rc: int) -> None:
    print(f"frx: error: {name} stopped at stage {i + 1} (`frx {' '.join(plan[i])}`, exit {rc}); "
          f"fix it and re-run {name}: finished stages are skipped", file=sys.stderr)


def run_plan(name: str, plan: list[list[str]], config: str, overrides: list[str], debug: bool,
             plan_only: bool, isolate: bool, run_one: Callable[[list[str]], int],
             clock=None, needs: list[set[int]] | None = None, side_log: Path | None = None,
             ) -> tuple[int, list[tuple[str, float]]]:
    """Run stage commands in order, in this process (`run_one`: compiled programs are shared
    between stages) or each in its own (`isolate`); stop at the first failure. Returns (exit
    code, [(stage, seconds)]). With `needs` (`plan_needs`: --overlap), the side steps
    (`side_steps`) run beside the main lane, each in its own process: the compiles in the host
    lane (output to side_log's `_compile` sibling), the others in the side lane (output to
    `side_log`) (frx.lanes)."""
    import subprocess

    from frx.compiled import release_if_many_maps

    cmd_of = lambda i: [*plan[i], "--config", config, *overrides] + (["--debug"] if debug else [])  # noqa: E731
    side = side_steps(plan) if needs is not None else set()
    tag = lambda i: f"{name} [{i + 1}/{len(plan)}]"  # noqa: E731
    if plan_only:
        from frx.lanes import Lanes

        host = host_steps(plan, side)
        # The host lane runs its compiles in the order their stages can start, not the plan's.
        order = Lanes(plan, needs, side, lambda i: 0, lambda i: 0, host=host)._host_order if host else []
        for i in range(len(plan)):
            after = ", ".join(str(j + 1) for j in sorted(needs[i])) if needs is not None else ""
            lane = (f"the host lane, {order.index(i) + 1} of {len(order)}" if i in host
                    else "beside the main lane")
            where = "" if i not in side else (f" ({lane}, after {after})" if after
                                               else f" ({lane}, from the start)")
            print(f"{tag(i)}{where} frx {' '.join(cmd_of(i))}", flush=True)
        return 0, []

    def main_step(i: int) -> int:
        _say(f"{tag(i)} frx {' '.join(cmd_of(i))}")
        if clock is not None:
            clock.begin(" ".join(plan[i]))
        try:
            if isolate:
                return subprocess.run([sys.executable, "-m", "frx.cli", *cmd_of(i)]).returncode
            rc = run_one(cmd_of(i))
            release_if_many_maps()  # a CPU process would otherwise run out of memory maps
            return rc
        finally:
            if clock is not None:
                clock.end(" ".join(plan[i]))

    if needs is None:
        times = []
        for i in range(len(plan)):
            t = time.time()
            rc = main_step(i)
            times.append((" ".join(plan[i]), time.time() - t))
            if rc != 0:
                _stopped(name, plan, i, rc)
                return rc, times
        return 0, times
    return _run_lanes(name, plan, needs, side, cmd_of, tag, main_step, clock, side_log,
                      prebuild_with=None if isolate else run_one)


# Both lanes' processes take GPU memory as needed, not 75 % of the card at start (XLA's
# default), so they fit on one card together.
SHARED_GPU_ENV = {"XLA_PYTHON_CLIENT_PREALLOCATE": "false"}


def side_env() -> dict[str, str]:
    """A side-lane process's environment. `FRX_SIDE_GPU_PERCENT` (under NVIDIA's MPS only): the
    share of the GPU's SMs a side process may use (CUDA_MPS_ACTIVE_THREAD_PERCENTAGE), so the
    main lane, Algorithm 1's critical path, keeps the rest (session 44, H200: the main lane's PPO
    iteration 2.65 -> 5.5 s with a terminal collection and compiles beside, 2.4 -> 3.7 s with the
    phases-1-2 training beside). Unset: no cap."""
    import os

    env = {**os.environ, **SHARED_GPU_ENV}
    share = os.environ.get("FRX_SIDE_GPU_PERCENT", "")
    if share:
        env["CUDA_MPS_ACTIVE_THREAD_PERCENTAGE"] = share
    return env


# The side lane fills the GPU's idle gaps; it must not take the host's cores from the main lane,
# whose PPO rollouts wait on the host launching their kernels (session 40's profile: the device
# busy 3.3 s of a 15 s rollout). Session 41 (H100): phase 3's iterations went from 4.3 s to
# 5.4-7.0 s while side processes compiled (XLA uses every core) or collected terminals beside
# it. At nice 10 the OS gives the main lane's threads a core first.
SIDE_NICE = 10


def side_prefix() -> list[str]:
    """What a side-lane command starts with: `nice -n SIDE_NICE` where the system has nice."""
    import shutil

    nice = shutil.which("nice")
    return [nice, "-n", str(SIDE_NICE)] if nice else []


# The main-lane stages whose programs frx.prebuild builds ahead (a fit's programs are small and
# read back in seconds: session 43).
PREBUILT = ("train-residual", "label-rollouts", "evaluate")


def prebuild_targets(plan: list[list[str]], side: set[int]) -> dict[int, int]:
    """{main-lane step: its --compile-only step}: the trainings, labellings and the last
    evaluation, whose programs frx.prebuild builds in the main lane's process before they start."""
    out = {}
    for j, a in enumerate(plan):
        if j in side or a[0] not in PREBUILT or "--compile-only" in a:
            continue
        c = next((c for c, b in enumerate(plan) if b == [*a, "--compile-only"]), None)
        if c is not None:
            out[j] = c
    return out


def _run_lanes(name, plan, needs, side, cmd_of, tag, main_step, clock, side_log, prebuild_with=None):
    import subprocess
    import threading

    from frx.lanes import DONE, Lanes
    from frx.prebuild import Prebuilder

    running: dict[int, subprocess.Popen] = {}
    lock = threading.Lock()
    host = host_steps(plan, side)
    # The host lane's processes run at the same time as the side lane's: a log each.
    host_log = side_log.with_name(f"{side_log.stem}_compile{side_log.suffix}")
    log_of = lambda i: host_log if i in host else side_log  # noqa: E731

    def side_step(i: int) -> int:
        out = log_of(i)
        _say(f"{tag(i)} beside the main lane: frx {' '.join(plan[i])} (output: {out})")
        if clock is not None:
            clock.begin(" ".join(plan[i]))
            clock.beside(" ".join(plan[i]))
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            with open(out, "a") as log:
                log.write(f"\n== {tag(i)} frx {' '.join(cmd_of(i))}\n")
                log.flush()
                with lock:
                    cmd = [*side_prefix(), sys.executable, "-m", "frx.cli", *cmd_of(i)]
                    p = running[i] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                                      env=side_env())
                rc = p.wait()
        finally:
            if clock is not None:
                clock.end(" ".join(plan[i]))
        return rc

    def stop_side() -> None:
        with lock:
            procs = [p for p in running.values() if p.poll() is None]
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()

    def event(what: str, i: int, s: float, rc: int, lane: str) -> None:
        if what == "dropped":
            why = ("the next evaluate measures its rows" if plan[i][0] == "evaluate"
                   else "the stage compiles its own")
            _say(f"{tag(i)} frx {' '.join(plan[i])}: not started beside in time; {why}")
        if what != "end" or lane == "main":
            return
        if rc == 0:
            _say(f"{tag(i)} beside the main lane: frx {' '.join(plan[i])} done in {s:.1f}s")
        else:
            _say(f"{tag(i)} beside the main lane: frx {' '.join(plan[i])} failed (exit {rc}; see "
                 f"{log_of(i)}); the main lane runs it again where it is needed")

    run_main, pre = main_step, None
    targets = prebuild_targets(plan, side) if prebuild_with is not None else {}
    if targets:
        current = [0]  # the main-lane step running now

        def build(j: int) -> None:
            t = time.time()
            rc = prebuild_with(cmd_of(targets[j]))
            _say(f"{tag(j)} frx {' '.join(plan[j])}: its programs built in the main lane's process "
                 f"beside step {current[0] + 1} ({time.time() - t:.1f}s, exit {rc})")

        pre = Prebuilder(build, lambda j: lanes.state[targets[j]] == DONE, say=_say)

        def run_main(i: int) -> int:  # the next training's programs built while step i runs
            pre.claim(i)
            current[0] = i
            nxt = min((j for j in targets if j > i), default=None)
            if nxt is not None:
                pre.offer(nxt)
            return main_step(i)

    lanes = Lanes(plan, needs, side, run_main, side_step, stop_side, optional_steps(plan, side), event,
                  host=host)
    try:
        rc = lanes.run()
    finally:
        if pre is not None:
            pre.close()
    times = [(" ".join(plan[i]), s) for i, s, _ in lanes.times]
    if rc != 0:
        i = next(i for i, _, lane in reversed(lanes.times) if lane == "main")
        _stopped(name, plan, i, rc)
    return rc, times


def plan_overrides(args: list[str]) -> list[str]:
    """A plan's overrides for every stage: each stage command sets its own phase and reward."""
    return [a for a in args if not a.startswith("phase=") and not a.startswith("reward=")]
