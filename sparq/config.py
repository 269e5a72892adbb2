"""Access to the project's YAML defaults (``conf/``) from library code and tests.

Every default number lives in ``conf/``; library functions take their settings as arguments
(dataclasses or ``DictConfig``), and :func:`load_conf` gives the shipped defaults to code that
is not started through Hydra (tests, notebooks, benchmarks).
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"


def load_conf(name: str, **overrides: Any) -> DictConfig:
    """Load ``conf/<name>.yaml`` (e.g. ``"planner/default"``) and apply dotted ``overrides``."""
    path = CONF_DIR / f"{name}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"no config {name!r}: {path} does not exist")
    cfg = OmegaConf.load(path)
    cfg.pop("defaults", None)
    for key, value in overrides.items():
        OmegaConf.update(cfg, key, value, merge=False)
    return cfg


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the key."""


def require(cond: bool, key: str, problem: str) -> None:
    """Raise :class:`ConfigError` naming ``key`` unless ``cond`` holds."""
    if not cond:
        raise ConfigError(f"config key {key!r}: {problem}")


def code_version() -> str:
    """The git commit of the code (``unknown`` outside a checkout)."""
    try:
        root = Path(__file__).resolve().parents[1]
        return subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"
