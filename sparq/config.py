"""Access to the project's YAML defaults (``conf/``) from library code and tests.

Every default number lives in ``conf/``; library functions take their settings as arguments
(dataclasses or ``DictConfig``), and :func:`load_conf` gives the shipped defaults to code that
is not started through Hydra (tests, notebooks, benchmarks).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"

# Configs that others refer to by interpolation, under the key the entry points compose them at:
# the time base (``${time.dt}``) and the rules (the regression head's class thresholds).
SHARED_CONFIGS = {"time": "time/default", "planner.rules": "planner/rules"}
_REFERENCE = re.compile(r"^\$\{([\w.]+)\}$")


def load_conf(name: str, **overrides: Any) -> DictConfig:
    """Load ``conf/<name>.yaml`` (e.g. ``"planner/rules"``) and apply dotted ``overrides``.

    References to the shared configs (``${time.horizon}``) are replaced by their shipped values,
    as Hydra's composition would; other interpolations are left as they are."""
    path = CONF_DIR / f"{name}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"no config {name!r}: {path} does not exist")
    cfg = OmegaConf.load(path)
    cfg.pop("defaults", None)
    cfg = OmegaConf.create(_with_shared_values(OmegaConf.to_container(cfg, resolve=False)))
    for key, value in overrides.items():
        OmegaConf.update(cfg, key, value, merge=False)
    return cfg


def _with_shared_values(node: Any) -> Any:
    if isinstance(node, dict):
        return {k: _with_shared_values(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_with_shared_values(v) for v in node]
    m = _REFERENCE.match(node) if isinstance(node, str) else None
    if m:
        for key, name in SHARED_CONFIGS.items():
            if m.group(1).startswith(key + "."):
                value = OmegaConf.select(OmegaConf.load(CONF_DIR / f"{name}.yaml"), m.group(1)[len(key) + 1:],
                                         throw_on_missing=True)
                if value is None:
                    raise KeyError(f"{node}: no such key in conf/{name}.yaml")
                return value
    return node


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the key."""


def require(cond: bool, key: str, problem: str) -> None:
    """Raise :class:`ConfigError` naming ``key`` unless ``cond`` holds."""
    if not cond:
        raise ConfigError(f"config key {key!r}: {problem}")
