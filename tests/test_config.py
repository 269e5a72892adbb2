"""The shipped configs: one time base, one set of class thresholds, every key read strictly."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from sparq.config import CONF_DIR, load_conf

TIME_KEYS = {"dt", "history", "horizon", "horizon_steps", "plan_horizon"}


def _walk(node, path=""):
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _walk(v, f"{path}.{k}" if path else str(k))
    else:
        yield path, node


def test_the_time_base_is_written_once_and_referred_to_everywhere():
    base = OmegaConf.load(CONF_DIR / "time" / "default.yaml")
    seen = 0
    for path in sorted(CONF_DIR.rglob("*.yaml")):
        if path == CONF_DIR / "time" / "default.yaml":
            continue
        raw = OmegaConf.to_container(OmegaConf.load(path), resolve=False)
        for key, value in _walk(raw):
            if key.split(".")[-1] in TIME_KEYS:
                seen += 1
                assert isinstance(value, str) and value.startswith("${time."), \
                    f"{path.relative_to(CONF_DIR)}: {key} = {value!r} restates the time base; use ${{time...}}"
    assert seen >= 8
    assert load_conf("planner/predictor").horizon_steps == base.horizon
    assert load_conf("generator/synthetic").dt == base.dt
    assert load_conf("model/features/default").history == base.history


@pytest.mark.parametrize("name,overrides", [("generate", []), ("train", ["model/head=regression"])])
def test_composed_configs_share_the_time_base_and_thresholds(name, overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
        cfg = compose(name, overrides=["time.horizon=40", "time.dt=0.2", *overrides])
    if name == "generate":
        assert cfg.generator.horizon == cfg.planner.predictor.horizon_steps == 40
        assert cfg.generator.dt == cfg.planner.tree.dt == cfg.planner.predictor.dt == 0.2
    else:
        assert cfg.model.features.plan_horizon == cfg.data.features.plan_horizon == 40
        rules = cfg.planner.rules.classes
        assert (cfg.model.head.safe_above, cfg.model.head.critical_below) == (rules.safe_above, rules.critical_below)
    assert load_conf("model/head/regression").safe_above == load_conf("planner/rules").classes.safe_above
