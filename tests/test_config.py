"""The shipped configs: one time base, one set of class thresholds, every key read strictly."""

from __future__ import annotations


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


def _readers():
    from sparq.failures import FailureConfig, ReportConfig
    from sparq.models.features import FeatureConfig
    from sparq.models.heads import build_head
    from sparq.models.network import NetConfig
    from sparq.planning.labeller import LabellerConfig
    from sparq.planning.predict import PredictorConfig
    from sparq.planning.tree import TreeConfig
    from sparq.scenes.scenarionet.config import ScenarioNetConfig
    from sparq.scenes.synthetic.config import SyntheticConfig
    from sparq.evaluation.baselines import BaselineConfig

    features = FeatureConfig.from_conf(load_conf("model/features/default"))
    model = load_conf("model/default")
    return {
        # config file -> (how the library reads it, the key path it is composed at)
        "generator/synthetic": (SyntheticConfig.from_mapping, "generator"),
        "generator/scenarionet": (ScenarioNetConfig.from_mapping, "generator"),
        "planner/tree": (TreeConfig.from_conf, "planner.tree"),
        "planner/predictor": (PredictorConfig.from_conf, "planner.predictor"),
        "planner/rules": (lambda c: LabellerConfig.from_conf(c, load_conf("planner/predictor")), "planner.rules"),
        "failure/paper": (_failure_and_report, "failure"),
        "failure/report/noisy": (ReportConfig.from_conf, "failure.report"),
        "failure/report/position": (ReportConfig.from_conf, "failure.report"),
        "model/features/default": (FeatureConfig.from_conf, "model.features"),
        "model/backbone/axial": (lambda c: NetConfig.from_conf(model.net, c, features), "model.backbone"),
        "model/backbone/full": (lambda c: NetConfig.from_conf(model.net, c, features), "model.backbone"),
        "model/head/classification": (build_head, "model.head"),
        "model/head/regression": (build_head, "model.head"),
        "baseline/default": (BaselineConfig.from_conf, "baseline"),
    }


def _failure_and_report(cfg):
    """``failure/paper`` as generate.py reads it: Algorithm 1's settings and the report model."""
    from sparq.failures import FailureConfig, ReportConfig

    ReportConfig.from_conf(cfg.report)
    return FailureConfig.from_conf(cfg)


def _sections(cfg, path=""):
    """Every mapping of ``cfg`` (dotted path, node), the top first."""
    yield path, cfg
    for k, v in cfg.items():
        if OmegaConf.is_dict(v) and k != "types" and k != "states" and k != "families" and k != "classes":
            yield from _sections(v, f"{path}.{k}" if path else str(k))


@pytest.mark.parametrize("name", sorted(_readers()))
def test_a_mistyped_key_in_any_section_is_refused_with_its_full_path(name):
    from sparq.config import ConfigError

    read, prefix = _readers()[name]
    read(load_conf(name))  # the shipped config reads
    sections = list(_sections(load_conf(name)))
    for section, node in sections:
        key = f"{section}.{sorted(node)[0]}" if section else sorted(node)[0]
        cfg = load_conf(name)
        OmegaConf.update(cfg, key + "x", 1, force_add=True)
        with pytest.raises(ConfigError) as e:
            read(cfg)
        assert str(e.value).startswith(f"{prefix}.{key}x: "), str(e.value)


def test_a_model_net_typo_is_refused():
    from sparq.config import ConfigError
    from sparq.models.features import FeatureConfig
    from sparq.models.network import NetConfig

    m = load_conf("model/default")
    m.net.d_modle = 64
    with pytest.raises(ConfigError, match=r"^model\.net\.d_modle: unknown key"):
        NetConfig.from_conf(m.net, load_conf("model/backbone/axial"), FeatureConfig.from_conf(load_conf("model/features/default")))


@pytest.mark.parametrize("name,key,value,problem", [
    ("generator/synthetic", "history", 2.5, "expected an integer"),
    ("generator/synthetic", "road.lane_width", [3.0, "wide"], "expected a finite number"),
    ("generator/synthetic", "ego.max_redraws", 1.5, "expected an integer"),
    ("generator/scenarionet", "route.match_max_offset", -1.0, "must be > 0.0"),
    ("planner/tree", "num_stages", 2.0, "expected an integer"),
    ("failure/paper", "plausible.speed_factor", [0.5], "expected 2 values"),
    ("model/features/default", "drivable_margin", "yes", "expected true or false"),
    ("baseline/default", "frt3d.grid", [101, 101], "expected 3 values"),
    ("baseline/default", "game.ego_mode", "avoid", "must be one of"),
])
def test_wrong_types_and_fractional_counts_are_refused_with_the_full_path(name, key, value, problem):
    from sparq.config import ConfigError

    read, prefix = _readers()[name]
    cfg = load_conf(name)
    OmegaConf.update(cfg, key, value, merge=False)
    with pytest.raises(ConfigError) as e:
        read(cfg)
    assert str(e.value).startswith(f"{prefix}.{key}") and problem in str(e.value), str(e.value)
