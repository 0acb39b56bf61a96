"""Hydra composition and validation: every stage gets a checked, resolved config."""

from __future__ import annotations

import re
from pathlib import Path

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, OmegaConf

# Table II's columns; the evaluate stage defines what each one means.
GRANULARITIES = ("grasp", "insert", "rotate", "grasp_insert", "insert_rotate", "full")
CONF_DIR = Path(__file__).resolve().parents[1] / "conf"


class ConfigError(ValueError):
    """A bad config value: reported as one line, exit code 2."""


def load(name: str, overrides: list[str]) -> DictConfig:
    if not (CONF_DIR / f"{name}.yaml").exists():
        known = sorted(p.stem for p in CONF_DIR.glob("*.yaml"))
        raise ConfigError(f"unknown config '{name}'; known: {', '.join(known)}")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
        try:
            cfg = compose(config_name=name, overrides=overrides)
        except Exception as e:  # hydra's override errors are long; keep the first line
            first = str(e).splitlines()[0]
            m = re.match(r"Could not override '([^']+)'", first)
            if m:
                first = (f"unknown config key '{m.group(1)}' (no such key in conf/{name}.yaml or its "
                         "scale presets); check the spelling")
            raise ConfigError(first) from None
    validate(cfg)
    return cfg


def _check(ok: bool, key: str, allowed: str, value) -> None:
    if not ok:
        raise ConfigError(f"{key}={value} is invalid: allowed {allowed}")


def validate(cfg: DictConfig) -> None:
    _check(cfg.phase in (1, 2, 3), "phase", "1..3", cfg.phase)
    _check(isinstance(cfg.seed, int) and cfg.seed >= 0, "seed", "an integer >= 0", cfg.seed)
    _check(cfg.camera.cast in ("auto", "dense", "loop"), "camera.cast", "auto, dense or loop",
           cfg.camera.cast)
    _check(cfg.camera.height >= 16 and cfg.camera.width >= 16, "camera.height/width", ">= 16",
           f"{cfg.camera.height}x{cfg.camera.width}")
    _check(cfg.demos.episodes > 0, "demos.episodes", "> 0", cfg.demos.episodes)
    _check(cfg.demos.batch > 0, "demos.batch", "> 0", cfg.demos.batch)
    _check(cfg.task.substeps > 0, "task.substeps", "> 0", cfg.task.substeps)
    _check(len(cfg.task.horizons) == 3 and min(cfg.task.horizons) > 0, "task.horizons",
           "three positive integers", list(cfg.task.horizons))
    _check(0 < cfg.task.clearance < 0.002, "task.clearance", "(0, 0.002) m", cfg.task.clearance)
    _check(cfg.camera.height % 8 == 0 and cfg.camera.width % 8 == 0, "camera.height/width",
           "multiples of 8", f"{cfg.camera.height}x{cfg.camera.width}")
    _check(cfg.reward in ("constant", "foresight"), "reward", "constant | foresight", cfg.reward)
    _check(cfg.contacts in ("phase", "full"), "contacts", "phase | full", cfg.contacts)
    _check(cfg.foresight.contacts in ("phase", "full"), "foresight.contacts", "phase | full",
           cfg.foresight.contacts)
    _check(cfg.ppo.num_envs > 0 and cfg.ppo.minibatches > 0 and cfg.ppo.num_envs % cfg.ppo.minibatches == 0,
           "ppo.minibatches", f"a divisor of ppo.num_envs={cfg.ppo.num_envs}", cfg.ppo.minibatches)
    _check(0 < cfg.residual.alpha <= 1, "residual.alpha", "(0, 1]", cfg.residual.alpha)
    _check(cfg.residual.checkpoint_every > 0, "residual.checkpoint_every", "> 0",
           cfg.residual.checkpoint_every)
    _check(cfg.eval.episodes > 0 and cfg.eval.seeds > 0, "eval.episodes/seeds", "> 0",
           f"{cfg.eval.episodes}/{cfg.eval.seeds}")
    g = cfg.eval.granularities
    g = [g] if isinstance(g, str) else list(g)
    _check(g == ["all"] or (g and set(g) <= set(GRANULARITIES)), "eval.granularities",
           f"all or a list from {list(GRANULARITIES)}", g)
    _check(cfg.base.steps > 0 and cfg.base.batch > 0, "base.steps/batch", "> 0",
           f"{cfg.base.steps}/{cfg.base.batch}")


def select(cfg: DictConfig, keys: list[str]) -> dict:
    """{key: resolved value} for dotted keys (what a stage's manifest records it was made with)."""
    out = {}
    for k in keys:
        v = OmegaConf.select(cfg, k)
        out[k] = OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v
    return out


def to_yaml(cfg: DictConfig) -> str:
    return OmegaConf.to_yaml(cfg, resolve=True)
