"""Hydra composition and validation: every stage gets a checked, resolved config.

Types and single-key ranges come from the schema (frx/schema.py); this module turns Hydra's and
OmegaConf's failures into one line each and holds the rules that relate several keys."""

from __future__ import annotations

import re
import threading
from pathlib import Path

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, OmegaConf

from frx import schema
from frx.pipeline import SCENE

# Table II's columns; the evaluate stage defines what each one means.
GRANULARITIES = ("grasp", "insert", "rotate", "grasp_insert", "insert_rotate", "full")
CONF_DIR = Path(__file__).resolve().parents[1] / "conf"
# XLA indexes arrays with int32: a batch of images (B x H x W x 3 values) must stay below this.
MAX_IMAGE_BATCH_VALUES = 2**31 - 1


class ConfigError(ValueError):
    """A bad config value: reported as one line, exit code 2."""


def known(group: str = "") -> list[str]:
    """The configs (or, with group="scale", the scale presets) under conf/."""
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


_COMPOSE = threading.RLock()


def load(name: str, overrides: list[str]) -> DictConfig:
    if name not in known():
        raise ConfigError(f"unknown config '{name}'; known: {', '.join(known())}")
    for o in overrides:
        m = re.fullmatch(r"scale=(.*)", o)
        if m and m.group(1) not in known("scale"):
            raise ConfigError(f"unknown scale '{m.group(1)}'; known: {', '.join(known('scale'))}")
    schema.register()
    # Hydra's initialize/compose keep process-global state: one thread at a time (frx.prebuild
    # loads a config beside the main lane's).
    with _COMPOSE, initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
        try:
            cfg = compose(config_name=name, overrides=overrides)
        except Exception as e:  # hydra's and omegaconf's errors are long: one line of what to fix
            raise ConfigError(_explain(e, name, overrides)) from None
    extra = sorted(set(_leaves(cfg)) - set(schema.fields()))
    if extra:  # `+key=value` adds keys even to a typed config
        raise ConfigError(_unknown_key(extra[0], name))
    missing = sorted(OmegaConf.missing_keys(cfg))
    if missing:
        raise ConfigError(f"{missing[0]} has no value: the scale preset conf/scale/"
                          f"{cfg.get('scale_name', '?')}.yaml must set it (or give {missing[0]}=)")
    check_bounds(cfg)
    validate(cfg)
    return cfg


def _unknown_key(key: str, name: str) -> str:
    return (f"unknown config key '{key}' (no such key in conf/{name}.yaml or its scale presets); "
            "check the spelling")


def _explain(e: Exception, name: str, overrides: list[str]) -> str:
    first = (str(e).splitlines() or [type(e).__name__])[0]
    m = re.match(r"Could not override '([^']+)'", first)
    if m:
        return _unknown_key(m.group(1), name)
    cause = e.__cause__
    key = getattr(cause, "full_key", None)
    if key:  # a value OmegaConf could not convert to the key's type
        key = re.sub(r"\[\d+\]$", "", key)
        f = schema.fields().get(key)
        given = next((o.split("=", 1)[1] for o in overrides if o.split("=", 1)[0].lstrip("+") == key), None)
        if f is not None:
            return f"{key}={given if given is not None else '?'} is invalid: allowed {schema.type_phrase(f)}"
        inner = [k for k in schema.fields() if k.startswith(key + ".")]
        if inner:
            return f"{key} is a group of keys, not a value; set one of them, e.g. {inner[0]}=..."
    return first


def _leaves(cfg: DictConfig, prefix: str = "") -> list[str]:
    out, leaf = [], schema.fields()
    for k in cfg:
        v = cfg._get_node(k)
        if isinstance(v, DictConfig) and f"{prefix}{k}" not in leaf:  # a key of Any type is one leaf
            out += _leaves(v, f"{prefix}{k}.")
        else:
            out.append(f"{prefix}{k}")
    return out


def _check(ok: bool, key: str, allowed: str, value) -> None:
    if not ok:
        raise ConfigError(f"{key}={value} is invalid: allowed {allowed}")


def check_bounds(cfg: DictConfig) -> None:
    """Every key's range as the schema declares it, in the schema's order."""
    for key, f in schema.fields().items():
        value = OmegaConf.select(cfg, key)
        value = OmegaConf.to_container(value) if OmegaConf.is_config(value) else value
        bad = schema.violation(f, value)
        _check(bad is None, key, bad or "", value)


# train_base.Recipe's fields: the base.* keys an ablate-base variant may override
RECIPE_KEYS = ("steps", "batch", "lr", "warmup", "ema", "shift", "shift_views", "normalize")


def validate(cfg: DictConfig) -> None:
    """The rules that relate several keys (or a union type the schema cannot express)."""
    variants = OmegaConf.to_container(cfg.ablate.variants) if OmegaConf.is_config(cfg.ablate.variants) \
        else cfg.ablate.variants
    what = f"a list of {{name: ..., and overrides of base.{{{', '.join(RECIPE_KEYS)}}}}}"
    _check(isinstance(variants, list), "ablate.variants", what, variants)
    names = []
    for over in variants:
        _check(isinstance(over, dict) and isinstance(over.get("name"), str)
               and set(over) - {"name"} <= set(RECIPE_KEYS), "ablate.variants", what, variants)
        names.append(over["name"])
        for k, v in over.items():  # each value within its base.* key's range
            if k != "name":
                bad = schema.violation(schema.fields()[f"base.{k}"], v)
                _check(bad is None, f"ablate.variants {over['name']}.{k}", bad or "", v)
    _check(len(set(names)) == len(names) and not {"recipe", "no_ema"} & set(names), "ablate.variants",
           "distinct names other than recipe and no_ema (the trained base's rows)", names)
    h, w = cfg.camera.height, cfg.camera.width
    _check(h >= 16 and w >= 16, "camera.height/width", ">= 16", f"{h}x{w}")
    _check(h <= schema.MAX_SIDE and w <= schema.MAX_SIDE, "camera.height/width", f"<= {schema.MAX_SIDE}",
           f"{h}x{w}")
    _check(h % 8 == 0 and w % 8 == 0, "camera.height/width", "multiples of 8", f"{h}x{w}")
    _check(len(cfg.task.horizons) == 3, "task.horizons", "three positive integers", list(cfg.task.horizons))
    _check(len(cfg.task.across_flats) == 5, "task.across_flats", "five sizes (the scene's variants)",
           list(cfg.task.across_flats))
    _check(cfg.ppo.num_envs % cfg.ppo.minibatches == 0, "ppo.minibatches",
           f"a divisor of ppo.num_envs={cfg.ppo.num_envs}", cfg.ppo.minibatches)
    _check(cfg.foresight.token % cfg.foresight.heads == 0, "foresight.heads",
           f"a divisor of foresight.token={cfg.foresight.token}", cfg.foresight.heads)
    g = cfg.eval.granularities
    g = [g] if isinstance(g, str) else list(g)
    _check(g == ["all"] or (g and set(g) <= set(GRANULARITIES)), "eval.granularities",
           f"all or a list from {list(GRANULARITIES)}", g)
    # Every batch of envs or samples is rendered from both cameras in one program.
    e = cfg.eval
    f = cfg.foresight
    for key, n in (("base.batch", cfg.base.batch), ("ppo.num_envs", cfg.ppo.num_envs),
                   ("foresight.batch", f.batch), ("foresight.label_batch", f.label_batch),
                   ("foresight.fit_batch", f.fit_batch),
                   ("eval.episodes x eval.seeds", e.episodes * e.seeds)):
        most = MAX_IMAGE_BATCH_VALUES // (h * w * 3)
        _check(n <= most, key, f"<= {most} at camera.height/width={h}x{w} (a batch of images must "
               "stay under 2^31 values)", n)


# Keys added after run directories had been made without them: at these values they are left
# out of what `select` returns (what manifests record and hash), so those artifacts stay up to
# date; any other value is recorded, and makes them stale as a change should.
LATE_DEFAULTS = {"residual.init_log_std": -0.5, "foresight.terminal_noise": 0.0,
                 "foresight.stochastic_labels": False, "task.ls_iterations": 8,
                 "task.solver_chunk": 1}


def _drop_late_defaults(key: str, value):
    if not isinstance(value, dict):
        return value
    out = dict(value)
    for late, default in LATE_DEFAULTS.items():
        section, _, leaf = late.rpartition(".")
        if section == key and leaf in out and out[leaf] == default:
            del out[leaf]
    return out


def terminal_noise(cfg: DictConfig) -> float:
    """The terminal noise phase `cfg.phase`'s collect-terminals runs with (0 off the boundaries
    foresight.terminal_noise_phases names)."""
    f = cfg.foresight
    return float(f.terminal_noise) if int(cfg.phase) in list(f.terminal_noise_phases) else 0.0


# Keys a phase's job takes from other keys as well: their value for cfg.phase is what its stage
# runs with and its manifest records.
PER_PHASE = {"foresight.terminal_noise": terminal_noise}


def at_phase(cfg: DictConfig, k: int | None) -> DictConfig:
    """cfg as phase k's job is given it (`--phase k`); None: cfg itself."""
    if k is None:
        return cfg
    out = cfg.copy()
    out.phase = k
    return out


def select(cfg: DictConfig, keys: list[str]) -> dict:
    """{key: resolved value} for dotted keys (what a stage's manifest records it was made with).
    The key `scene` gives the fingerprint of the task's scene file (assets/*.xml: geometry and
    cameras), so editing the scene makes what was made from it stale like a config change."""
    out = {}
    for k in keys:
        if k == SCENE:
            from frx import manifest
            from frx.sim.wrench_task import ASSET

            out[k] = manifest.fingerprint(ASSET)
            continue
        v = PER_PHASE[k](cfg) if k in PER_PHASE else OmegaConf.select(cfg, k)
        v = OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v
        if k in LATE_DEFAULTS and v == LATE_DEFAULTS[k]:
            continue  # a late key named on its own, at its old value: recorded as before it existed
        out[k] = _drop_late_defaults(k, v)
    return out


def to_yaml(cfg: DictConfig) -> str:
    return OmegaConf.to_yaml(cfg, resolve=True)
