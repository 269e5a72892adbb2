"""benchmarks/bench_sim_to_real_gap.py: the shift table on tiny shard sets (tests/model_data.py)."""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from model_data import write_dataset
from sparq.config import load_conf
from sparq.models.features import FeatureConfig
from sparq.scene.model import VX

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def gap():
    spec = importlib.util.spec_from_file_location("bench_sim_to_real_gap",
                                                  REPO / "benchmarks" / "bench_sim_to_real_gap.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # (its dataclasses look their module up there)
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """Two datasets written with the same seed (equal content, separate files)."""
    root = tmp_path_factory.mktemp("gap")
    return [write_dataset(root / name, {"test": 6}, groups_per_shard=3, failures=2, num_plans=16, seed=3)
            for name in ("a", "b")]


@pytest.fixture(scope="module")
def cfg():
    return FeatureConfig.from_conf(load_conf("model/features/default"))


def test_equal_datasets_show_no_shift(gap, datasets, cfg):
    vals = {name: gap.collect(gap.read_dataset(d, "test"), cfg, max_failures=2).arrays()
            for name, d in zip(("a", "b"), datasets)}
    rows = gap.compare(vals)
    assert len(rows) > 100  # scene, map, label and every input channel
    for r in rows:
        ks, w = r.ks["b"], r.w_iqr["b"]
        assert math.isnan(ks) or ks == 0.0, r.name
        assert math.isnan(w) or w == 0.0, r.name
    names = {r.name for r in rows}
    assert {"scene/ego_speed", "map/lane_width", "labels/plan_critical", "input/road.kind_lane",
            "input/plans.gap_monitor"} <= names


def test_shifted_ego_speed_leads_the_table(gap, datasets, cfg):
    groups = list(gap.read_dataset(datasets[0], "test"))

    def faster(g):
        ego = np.array(g.scene.ego)
        ego[:, VX] += 30.0  # every scene drives along +x
        return dataclasses.replace(g, scene=g.scene.replace(ego=ego))

    vals = {"ref": gap.collect(groups, cfg, max_failures=2).arrays(),
            "fast": gap.collect(map(faster, groups), cfg, max_failures=2).arrays()}
    rows = gap.compare(vals)
    by_name = {r.name: r for r in rows}
    assert by_name["scene/ego_speed"].ks["fast"] == 1.0
    assert by_name["scene/ego_speed"].w_iqr["fast"] > 1.0
    top = {r.name for r in rows if r.ks["fast"] == 1.0}
    assert top == {"scene/ego_speed", "input/ego.vx", "input/ego.speed"}
    assert rows[0].name in top  # sorted: the shifted rows first
    for q in ("map/lane_width", "scene/num_agents", "labels/plan_safe", "input/road.x"):
        assert by_name[q].ks["fast"] == 0.0, q
    table = gap.markdown(rows, ["ref", "fast"])
    assert table.splitlines()[0].startswith("| quantity | unit | ref: median")
    assert table.splitlines()[2].split(" | ")[0].lstrip("| ") in top


def test_shift_statistics(gap):
    rng = np.random.default_rng(0)
    a = rng.normal(0.0, 1.0, 2000)
    ks, w = gap.shift(a, a + 1.349)  # a normal's IQR is 1.349 sigma
    assert 0.4 < ks < 0.6 and w == pytest.approx(1.0, rel=0.05)
    assert gap.shift(np.zeros(5), np.ones(5)) == (1.0, 2.0)  # constants: W over the pooled std (0.5)
    assert gap.shift(np.array([0, 0, 1, 1.0]), np.array([0, 1, 1, 1.0]))[0] == pytest.approx(0.25)  # shares
    assert all(math.isnan(x) for x in gap.shift(np.zeros(0), a))


def test_shards_are_taken_per_set_in_turn(gap, tmp_path):
    import json
    shards = [{"path": f"test/{s}-{i}.tar", "set": s, "split": "test"} for s in ("multi", "single")
              for i in range(3)]
    (tmp_path / "manifest.json").write_text(json.dumps({"shards": shards}))
    got = [e["path"] for e in gap.select_shards(tmp_path, "test", 2)]
    assert got == ["test/multi-0.tar", "test/single-0.tar", "test/multi-1.tar", "test/single-1.tar"]
    assert len(gap.select_shards(tmp_path, "test", None)) == 6
