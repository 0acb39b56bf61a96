"""The typed schema of every config key: its type, its default and its allowed range.

This is the one place a key is declared. Hydra composes `conf/<experiment>.yaml` on top of it
(the experiment's defaults list names `frx_schema`), then the scale preset; OmegaConf enforces
the types while composing, and `check_bounds` the ranges declared here right after. Keys whose
value depends on the scale are `MISSING` here and set by every `conf/scale/*.yaml`.

To add a key: one field below, e.g. in `Base`:
    ema: float = num(0.999, ge=0, lt=1, doc="EMA decay of the weights used for rollouts")
(and, only if it differs between scales, its value in `conf/scale/*.yaml`).

Upper bounds keep a typo from starting hours of compute or exhausting memory: env batches stop
at 65,536 (4x the largest batch benchmarked on an H100, 16,384), images at 512 x 512 (8x the
default side), and `frx.config` refuses any batch of images past 2^31 values.
"""

from __future__ import annotations

import dataclasses
import operator
from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING

MAX_ENVS = 65_536  # one simulator batch
MAX_SIDE = 512  # camera height / width in pixels


def num(default: Any = MISSING, *, gt: float | None = None, ge: float | None = None,
        lt: float | None = None, le: float | None = None, allowed: str | None = None,
        noun: str = "", doc: str = "") -> Any:
    """A numeric key (or, with a list default, a list whose every element is bounded).
    `allowed` replaces the generated range text; `noun` prefixes it ("an integer >= 0")."""
    meta = {"gt": gt, "ge": ge, "lt": lt, "le": le, "allowed": allowed, "noun": noun, "doc": doc}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


def choice(default: str, options: tuple[str, ...], doc: str = "") -> Any:
    return field(default=default, metadata={"choices": options, "doc": doc})


@dataclass
class Task:
    substeps: int = num(10, gt=0, le=100, doc="physics substeps of 5 ms per 20 Hz control step")
    horizons: list[int] = num([160, 200, 200], gt=0, le=10_000, doc="GRASP, INSERT, ROTATE steps")
    across_flats: list[float] = num([0.016, 0.018, 0.020, 0.022, 0.024], gt=0, le=0.1,
                                    doc="nut sizes of the 5 variants, m")
    clearance: float = num(0.0012, gt=0, lt=0.002, allowed="(0, 0.002) m",
                           doc="total jaw-to-flat clearance, m")
    # MJX line-search iterations per constraint-solver iteration (TaskConfig.ls_iterations:
    # under vmap each solver iteration pays all of them). 4 since session 36 (H200, 4,096 envs:
    # 1.32x physics, 1.20x with cameras; the expert's paper-scale success 96.3 vs 96.2 %); 8 is
    # the MJCF's, what run dirs before it were made with (a late default: left out of manifests).
    ls_iterations: int = num(4, gt=0, le=50, doc="MJX line-search iterations per solver iteration")
    # Constraint-solver iterations per convergence check: 1 is mjx's while loop (on the GPU a
    # host round trip per iteration), >= the solver's 8 a loop of known trip count (none); each
    # env's outcome is the same (frx/sim/solver_loop.py). A late key: 1 is left out of manifests.
    solver_chunk: int = num(1, gt=0, le=100, doc="constraint-solver iterations per convergence check")


@dataclass
class Camera:
    # height / width: one image-shape rule in frx.config (>= 16, <= MAX_SIDE, multiples of 8).
    height: int = 64
    width: int = 64
    cast: str = choice("auto", ("auto", "dense", "loop"),
                       "ray-cast schedule (dense on CPU, loop on GPU for auto); same pixels")


@dataclass
class Sampling:
    """How the base's flow draws an action chunk when a policy is rolled out (training never
    samples). Its own section, not under `base`: the bases do not depend on it, so changing it
    re-makes only what rolls them out (train-residual, terminals, labels, evaluate)."""

    # 0 by measurement (NOTES.md, session 31): the paper-scale base from 128 selection starts,
    # training-side keys, binary gripper: GRASP 92.2 % at 0, 89.1 % at 0.5, 77.3 % at 1; INSERT
    # 22.7 vs 20.3 %, ROTATE 87.5 vs 89.8 % (0 vs 1). With 0 the rollouts are deterministic given
    # their starts, so label-rollouts' k_rep repeats of a state agree (kappa is 0 or k_rep).
    noise: float = num(0.0, ge=0, le=4, doc="scale of the initial flow noise (1: pi0's sampling; "
                       "0: the deterministic flow from the centre)")


@dataclass
class Bench:
    batch_sizes: list[int] = num(MISSING, gt=0, le=MAX_ENVS)
    steps: int = num(MISSING, gt=0, le=100_000)
    render_only: bool = False  # skip the physics-only rows
    bounds_batch: int = num(0, ge=0, le=MAX_ENVS, doc="> 0: physics with solver work removed")
    scaling_per_device: int = num(0, ge=0, le=MAX_ENVS, doc="> 0: weak scaling, envs per device")
    policy_batch: int = num(0, ge=0, le=MAX_ENVS, doc="> 0: the residual env with the base in it")
    policy_groups: int = num(1, gt=0, le=16, doc="phase runs of policy_batch envs stepped together")
    policy_seconds: float = num(0.0, ge=0, le=3600, doc="> 0: the policy loop's timed run repeated "
                                "for this long (two processes measured at once overlap)")
    policy_start_at: float = num(0.0, ge=0, le=1e11, doc="> 0: a Unix time the policy loop's timed "
                                 "runs wait for (processes started together time one window)")
    phases: bool = False  # also each phase's training env (its own contact pairs: GRASP, INSERT+ROTATE)
    phase_baselines: bool = False  # ... and the full model from those phases' starts (like for like)
    # Each entry, a program profiled by named scope (frx.profiling): train-residual's, "c123" =
    # reproduce's three constant residuals in one program, "f2" = a foresight one alone
    # (frx.bench.profile_residual); "eval" / "eval_base" = evaluate's rollout with residuals /
    # bases alone (also collect-terminals' and label-rollouts'; frx.bench.profile_rollout).
    profile: list[str] = num([], allowed="a list of c|f then phases (c123, f2), eval, eval_base",
                             doc="programs to profile by named scope")
    # Each entry, train-residual's iteration ("c1", "f2", ... as for profile) timed without a
    # profiler: seconds of rollout and learning per iteration (frx.bench.time_residual).
    rollouts: list[str] = num([], allowed="a list of c|f then phases (c1, c123, f2)",
                              doc="train-residual iterations to time")


@dataclass
class Video:
    episodes: int = num(2, gt=0, le=64)
    fps: int = num(20, gt=0, le=240)


@dataclass
class Coupling:
    offsets_mm: list[float] = num([-10, -6, -3, -1.5, 0, 1.5, 3, 6, 10], ge=-50, le=50)
    depths: list[float] = num([1.0, 0.83, 0.67, 0.5, 0.33, 0.17], gt=0, le=1)
    per_point: int = num(MISSING, gt=0, le=MAX_ENVS)


@dataclass
class Demos:
    episodes: int = num(MISSING, gt=0, le=MAX_ENVS, doc="expert episodes (states + actions stored)")
    batch: int = num(MISSING, gt=0, le=MAX_ENVS, doc="episodes per device batch")
    # + expert episodes from disjoint reset keys: evaluate's oracle starts (eval_*.npz)
    heldout: int = num(0, ge=0, le=MAX_ENVS, noun="an integer ")
    # + expert episodes from a third key stream: ablate-base's starts (select_*.npz), on which
    # recipes are chosen: states no policy trained on and evaluation never uses
    selection: int = num(0, ge=0, le=MAX_ENVS, noun="an integer ")


@dataclass
class Base:
    """The flow-matching chunk policy (the pi0 stand-in)."""

    horizon: int = num(20, gt=0, le=200, doc="action chunk length H")
    hidden: int = num(512, gt=0, le=8192)
    depth: int = num(3, gt=0, le=64)
    flow_steps: int = num(10, gt=0, le=1000)
    lr: float = num(3.0e-4, gt=0, le=1)
    steps: int = num(MISSING, gt=0, le=10_000_000)
    batch: int = num(MISSING, gt=0, le=MAX_ENVS, doc="samples per step and policy")
    warmup: int = num(500, ge=0, le=10_000_000, doc="linear lr warm-up steps, then cosine decay")
    ema: float = num(0.999, ge=0, lt=1, doc="EMA decay of the saved weights (0: the raw weights)")
    # 0 by measurement (NOTES.md, session 20): the third-person camera is fixed, so a random
    # shift hides the absolute pixel position that locates the handle; GRASP from held-out
    # starts 67.6 % without it vs 46.9 % with +-4 px (CPU, 256 demos, 256 episodes, paired).
    shift: int = num(0, ge=0, le=64, doc="random-shift augmentation, +-pixels (training only)")
    # The wrist camera moves with the hand, so shifting it alone keeps the third-person view's
    # absolute positions intact (a variant for ablate-base to measure).
    shift_views: str = choice("both", ("both", "wrist", "third"), "the views the random shift moves")
    normalize: bool = True  # per-dimension action/proprio normalisation from the demos
    chunk: int = num(250, gt=0, le=100_000, doc="steps per compiled chunk (steps round up to whole chunks)")
    checkpoint_every: int = num(8, gt=0, le=100_000, doc="chunks between resumable checkpoints (base/ckpt)")


@dataclass
class Ablate:
    """`frx ablate-base`: recipe variants beside the trained base, from the selection starts."""

    episodes: int = num(512, gt=0, le=MAX_ENVS, doc="rollouts per variant and phase")
    phases: list[int] = num([1, 2, 3], ge=1, le=3, doc="the phases whose policies are ablated")
    include_base: bool = True  # rows of the trained base (recipe) and of its raw weights (no_ema)
    # The consecutive rows (grasp_insert, insert_rotate, full) the ablated phases cover, from the
    # same starts: a variant's GRASP successes may be ones INSERT cannot finish from. The
    # GRASP and INSERT rollouts then run on through the next phases (about twice the steps).
    chained: bool = False
    # Each variant: {name: ..., <base.* key>: value, ...} (a list, so an override replaces it
    # whole: ablate.variants=[] or ablate.variants=[{name:short,steps:3000}]); frx.config
    # checks the keys and their ranges.
    variants: Any = field(default_factory=lambda: [
        {"name": "shift4", "shift": 4},
        {"name": "wrist_shift4", "shift": 4, "shift_views": "wrist"},
        {"name": "no_normalize", "normalize": False}],
                          metadata={"allowed": "a list of {name: ..., base.* key: value, ...}"})


@dataclass
class Residual:
    alpha: float = num(0.1, gt=0, le=1, allowed="(0, 1]", doc="a = base + alpha * residual")
    checkpoint_every: int = num(10, gt=0, doc="iterations between resumable checkpoints (ckpt/)")
    lstm: list[int] = num([256, 256], gt=0, le=4096)
    mlp: list[int] = num([512, 256, 128], gt=0, le=8192)
    # The residual Gaussian's initial log std (the actor's mean starts at 0). Measured (NOTES.md,
    # session 32): the joint stage's first rollouts with -0.5 take the base's GRASP from 90.6 %
    # to 31.2 % (a 20-step open-loop chunk random-walks the OSC target ~5 mm); -1.5: 68.8 %,
    # -2.5: 88.3 %. Added after the paper-scale residuals were trained: at -0.5 it is left out
    # of the manifests (frx.config.LATE_DEFAULTS), so they stay up to date.
    init_log_std: float = num(-0.5, ge=-10, le=2, doc="initial log std of the residual's Gaussian")
    bank_size: int = num(MISSING, gt=0, le=1_000_000, doc="start states per phase (resampled)")
    warmup_iters: int = num(MISSING, ge=0, le=100_000, doc="critic-only iterations")
    iters: int = num(MISSING, gt=0, le=100_000, doc="joint iterations")
    # `frx reproduce` trains the constant residuals of all phases as one program (a wider batch:
    # faster on a GPU); false trains them one after another in the program the foresight
    # residuals use, which on the CPU saves a whole compile.
    grouped: bool = True
    # > 0: every train-residual program has this many groups, whatever the runs it trains: a
    # lone run (backward's, one phase at a time) sits in group 0 and copies of it fill the rest,
    # their results dropped. One compiled program then serves lone and grouped runs; on a CPU,
    # where a compile costs minutes and the extra envs next to nothing, that saves a whole one.
    # 0: a program per group count (the GPU's choice: copies there are real simulation work).
    program_groups: int = num(0, ge=0, le=16, doc="groups per train-residual program (0: one per run)")


@dataclass
class Foresight:
    """collect-terminals, label-rollouts, fit-predictor (paper Sec. VI-A, Alg. 2)."""

    terminals: int = num(2560, gt=0, le=1_000_000, doc="N successful terminal states per boundary")
    batch: int = num(2048, gt=0, le=MAX_ENVS, doc="collect-terminals episodes per batch (= eval E x S)")
    max_batches: int = num(64, gt=0, le=1_000_000, doc="give up after this many batches")
    top_up_with_expert: bool = False  # fill a shortfall with expert boundary states (smoke only)
    # > 0: collect-terminals runs the base under a zero-mean residual of this std (a = base +
    # alpha * std * eps), the exploration a residual starts its RL with (exp(init_log_std) =
    # 0.607). Measured (NOTES.md, session 33): the constant GRASP residual grasps 93.8 +- 1.8 mm
    # along the handle where the deterministic base grasps 90.3 +- 0.8, so a predictor fitted on
    # the base's terminals never sees the grasps it must score; under noise 0.607 the base's
    # successful grasps span 81.6-100.6 mm (p10-p90). 0: the base alone (Algorithm 2 as written).
    terminal_noise: float = num(0.0, ge=0, le=10, doc="std of a zero-mean residual on the base "
                                "in collect-terminals (0: the base alone)")
    # The boundaries k (k -> k+1) whose collect-terminals runs under terminal_noise; elsewhere the
    # base alone. Per boundary because the residuals differ there (NOTES.md, session 34): GRASP's
    # leaves the base's grasps (the predictor must see such states), INSERT's ends inside the
    # base's own spread, where noise only makes the collection slower. A boundary's manifest
    # records the noise it ran with (config.select), so changing another's leaves it done.
    terminal_noise_phases: list[int] = num([1, 2], ge=1, le=2, doc="boundaries k whose terminal "
                                           "states are collected under terminal_noise")
    k_rep: int = num(5, gt=0, le=100, doc="label rollouts per terminal state")
    # true: label-rollouts sample pi_{k+1}'s residual from its Gaussian policy (its learned std),
    # so the K_rep rollouts from one state are independent draws and kappa / K_rep estimates a
    # success probability. false (as the paper-scale run was made): the residual's mean; with
    # the base's flow sampled from its centre and a deterministic simulator, the K_rep rollouts
    # of one state are then one outcome repeated (session 33: kappa in {0, K_rep} for 92 %).
    stochastic_labels: bool = False
    label_batch: int = num(2048, gt=0, le=MAX_ENVS, doc="label-rollouts envs per batch (= eval E x S)")
    # true: label-rollouts streams all terminals x k_rep episodes through label_batch env slots,
    # a slot taking the next episode as soon as its own ends (evaluate.make_stream); false:
    # batches of label_batch run until their last env is done, in evaluate's own compiled
    # program. An execution setting (each episode's outcome is the same up to its noise draws),
    # so no stage's config hash covers it; the smoke preset keeps evaluate's program (a CPU
    # compile costs more there than the stream saves).
    label_stream: bool = True
    epochs: int = num(20, gt=0, le=10_000)
    fit_batch: int = num(128, gt=0, le=MAX_ENVS)
    lr: float = num(3.0e-4, gt=0, le=1)
    token: int = num(128, gt=0, le=4096)
    heads: int = num(4, gt=0, le=64)
    init: str = choice("base", ("base", "scratch"), "predictor trunks from the base encoder or scratch")
    # Contact model of collect-terminals / label-rollouts. full: they are short (< 1-2 min each at
    # paper scale) and share evaluate's one compiled rollout program; a phase model would add one
    # compile (~1 min on an H100) per model for little physics saved.
    contacts: str = choice("full", ("phase", "full"), "contact pairs of the terminal/label rollouts")


@dataclass
class Eval:
    # "all" or a list of granularities: a union OmegaConf cannot type; frx.config checks it.
    granularities: Any = field(default="all", metadata={
        "allowed": "all or a list of grasp, insert, rotate, grasp_insert, insert_rotate, full"})
    episodes: int = num(MISSING, gt=0, le=MAX_ENVS, doc="E, per seed")
    seeds: int = num(MISSING, gt=0, le=64, doc="S")
    # true: a method's rollouts (from GRASP, INSERT and ROTATE starts) run as one stream through
    # E x S env slots, a slot taking the next episode as its own ends (evaluate.make_stream);
    # false: each rollout's batch runs until its last env is done. An execution setting (each
    # episode runs as it would; no rate's key covers it); the smoke preset keeps the batch
    # program, which collect-terminals and label-rollouts share there (a CPU compile fewer).
    stream: bool = True


@dataclass
class PPO:
    num_envs: int = num(MISSING, gt=0, le=MAX_ENVS)
    rollout_len: int = num(64, gt=0, le=10_000)
    epochs: int = num(4, gt=0, le=1000)
    minibatches: int = num(4, gt=0, le=MAX_ENVS)
    gamma: float = num(0.99, gt=0, le=1)
    lam: float = num(0.95, ge=0, le=1)
    clip: float = num(0.2, gt=0, le=10)
    vf_coef: float = num(0.5, ge=0, le=100)
    ent_coef: float = num(0.0, ge=0, le=10)
    lr: float = num(3.0e-4, gt=0, le=1)
    max_grad_norm: float = num(0.5, gt=0, le=1e6)


@dataclass
class Config:
    task_name: str = MISSING  # a run directory holds one task's artifacts (checked by every stage)
    scale_name: str = MISSING  # set by the scale preset
    run_dir: str = "runs/wrench"
    phase: int = num(1, ge=1, le=3, allowed="1..3", doc="GRASP, INSERT, ROTATE")
    seed: int = num(0, ge=0, le=2**31 - 1, noun="an integer ")
    reward: str = choice("constant", ("constant", "foresight"), "train-residual: beta or beta * p_phi")
    # Contact pairs of train-residual's env: phase = each run steps only the pairs its phase can
    # touch (WrenchTask.for_phase: GRASP 11 of 26, INSERT/ROTATE 23; cheaper physics, its own
    # compiled programs); full = all 26. Whatever chains phases (collect-demos, evaluate) always
    # uses all of them; collect-terminals / label-rollouts: foresight.contacts.
    contacts: str = choice("phase", ("phase", "full"), "contact pairs of train-residual's env")
    # How the gripper command acts (TaskConfig.binary_gripper): binary = open/close at 0, as a
    # parallel gripper's driver takes it; continuous = finger force proportional to the command.
    # Top-level, not under `task`: the expert commands +-1, so its demos and the bases cloned
    # from them are the same either way, and only the stages that roll policies out record it.
    gripper: str = choice("binary", ("binary", "continuous"),
                          "gripper command: open/close or force-proportional")
    # Per-env work only some envs need in a step (the base re-planning its chunk, with the
    # third-person view only it reads; restarts from a bank; terminal images for the predictor)
    # runs for this share of a batch at a time, gathered, in as many turns as it takes (one in
    # the usual step; frx.compact). An execution setting: each env draws from its own key,
    # so its rows come out the same either way (up to float rounding), and no stage's config
    # hash covers it. 1: always the whole batch.
    compact_share: float = num(0.25, gt=0, le=1, allowed="(0, 1]",
                               doc="share of a batch given per-env work at a time")
    task: Task = field(default_factory=Task)
    camera: Camera = field(default_factory=Camera)
    sampling: Sampling = field(default_factory=Sampling)
    bench: Bench = field(default_factory=Bench)
    video: Video = field(default_factory=Video)
    coupling: Coupling = field(default_factory=Coupling)
    demos: Demos = field(default_factory=Demos)
    base: Base = field(default_factory=Base)
    ablate: Ablate = field(default_factory=Ablate)
    residual: Residual = field(default_factory=Residual)
    foresight: Foresight = field(default_factory=Foresight)
    eval: Eval = field(default_factory=Eval)
    ppo: PPO = field(default_factory=PPO)


def register() -> None:
    """Make the schema composable as `frx_schema` (Hydra's ConfigStore)."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="frx_schema", node=Config)


def fields() -> dict[str, dataclasses.Field]:
    """Every leaf key, dotted ("ppo.lr"), with its field (type and metadata)."""
    out: dict[str, dataclasses.Field] = {}

    def walk(cls, prefix: str) -> None:
        for f in dataclasses.fields(cls):
            sub = _dataclass_of(f)
            if sub is not None:
                walk(sub, f"{prefix}{f.name}.")
            else:
                out[prefix + f.name] = f

    walk(Config, "")
    return out


def _dataclass_of(f: dataclasses.Field):
    if f.default_factory is not dataclasses.MISSING:
        made = f.default_factory()
        if dataclasses.is_dataclass(made):
            return type(made)
    return None


def type_phrase(f: dataclasses.Field) -> str:
    """What a value of this key must be, in words (for a type error)."""
    if f.metadata.get("allowed"):
        return f.metadata["allowed"]
    if f.metadata.get("choices"):
        return " | ".join(f.metadata["choices"])
    t = str(f.type)
    for name, words in (("list[int]", "a list of integers"), ("list[float]", "a list of numbers"),
                        ("int", "an integer"), ("float", "a number"), ("bool", "true or false"),
                        ("str", "a string")):
        if t == name:
            return words
    return "a value of type " + t


def violation(f: dataclasses.Field, value: Any) -> str | None:
    """The allowed range `value` falls outside of (as the error shows it), or None."""
    m = f.metadata
    if m.get("choices"):
        return None if value in m["choices"] else " | ".join(m["choices"])
    values = value if isinstance(value, list | tuple) else [value]
    tests = (("gt", operator.gt, "> {}"), ("ge", operator.ge, ">= {}"), ("lt", operator.lt, "< {}"),
             ("le", operator.le, "<= {}"))
    for v in values:
        if not isinstance(v, int | float) or isinstance(v, bool):
            continue
        for op, ok, text in tests:
            b = m.get(op)
            if b is not None and not ok(v, b):
                return m.get("allowed") or m.get("noun", "") + text.format(b)
    return None
