"""The ScenarioNet scene source: safe reading, map/track conversion, scene cutting and routes.

Small hand-written logs (built below in ScenarioNet's format) check exact behaviour; the five
sample logs (the ``scenarionet_dir`` fixture; skipped when absent) check the real thing.
"""

from __future__ import annotations

import collections
import io
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
from hydra.utils import instantiate

from sparq.config import ConfigError, load_conf
from sparq.scene.geometry import PolylineIndex, route_centerline
from sparq.scene.model import (
    CYCLIST, HEADING, LENGTH, LIGHT_RED, STATIC, VEHICLE, VX, VY, WIDTH, X, Y, wrap_angle,
)
from sparq.scenes.scenarionet import (
    RestrictedUnpickler, ScenarioFormatError, ScenarioNetConfig, ScenarioNetSource, UnsafePickleError,
    load_log, load_pickle, read_scenario,
)
from sparq.scenes.scenarionet.tracks import time_grid

RULES = ("collision", "offroad", "traffic_light", "speed_limit", "progression",
         "route_centerline_distance", "route_alignment")


# ---- hand-written logs ---------------------------------------------------------------------
def _lane(x0: float, x1: float, y: float, width: float = 3.5, links: dict | None = None) -> dict:
    """A straight lane along +x, nuScenes style (list of (x, y, yaw) tuples and a polygon)."""
    x = np.arange(x0, x1 + 1e-9, 2.0)
    f = {"type": "LANE_SURFACE_STREET", "polyline": [(float(a), y, 0.0) for a in x],
         "polygon": [[x0, y - width / 2], [x1, y - width / 2], [x1, y + width / 2], [x0, y + width / 2],
                     [x0, y - width / 2]]}
    f.update(links or {})
    return f


def _track(T: int, x: np.ndarray, y: np.ndarray, heading: float, vx: float, valid: np.ndarray,
           kind: str = "VEHICLE", size: tuple[float, float] = (4.5, 1.9)) -> dict:
    return {"type": kind, "metadata": {"type": kind},
            "state": {"position": np.stack([x, y, np.zeros(T)], 1), "heading": np.full(T, heading),
                      "velocity": np.stack([np.full(T, vx), np.zeros(T)], 1),
                      "valid": valid.astype(np.float64), "length": np.full((T, 1), size[0]),
                      "width": np.full((T, 1), size[1]), "height": np.full((T, 1), 1.5)}}


def make_log(T: int = 80, dt: float = 0.1, ego_speed: float = 8.0, ego_x0: float = 0.0,
             ego_y: float = 0.0, links: bool = False, lights: dict | None = None) -> dict:
    """Two parallel lanes along +x (y = 0 and y = 3.5), each cut at x = 60: a0 -> a1, b0 -> b1.

    ``links``: Waymo style (entry/exit lanes, neighbours, mph speed limits); else nuScenes style
    (no connectivity: it must be inferred). Tracks: the ego on y = ego_y, a car on lane b, a
    cone, a cyclist, an object of an unknown type and a 'ghost' valid only in the last 5 steps.
    """
    t = np.arange(T) * dt
    mk = {}
    if links:
        nb = {"feature_id": "b0", "self_start_index": 0, "self_end_index": 30}
        mk = {"a0": {"exit_lanes": ["a1"], "left_neighbor": [nb]},
              "a1": {"entry_lanes": ["a0"]}, "b0": {"exit_lanes": ["b1"]}, "b1": {"entry_lanes": ["b0"]}}
        for k in mk:
            mk[k]["speed_limit_mph"] = 30.0
    mf = {"a0": _lane(0, 60, 0.0, links=mk.get("a0")), "a1": _lane(60, 200, 0.0, links=mk.get("a1")),
          "b0": _lane(0, 60, 3.5, links=mk.get("b0")), "b1": _lane(60, 200, 3.5, links=mk.get("b1")),
          "edge": {"type": "ROAD_EDGE_BOUNDARY", "polyline": np.array([[0.0, -1.75, 0], [200, -1.75, 0]])},
          "line": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": [[0.0, 1.75], [200, 1.75]]},
          "cw": {"type": "CROSSWALK", "polygon": np.array([[100.0, -2], [104, -2], [104, 5], [100, 5]])}}
    ones = np.ones(T, bool)
    ghost_valid = np.zeros(T, bool)
    ghost_valid[-5:] = True
    tracks = {
        "ego": _track(T, ego_x0 + ego_speed * t, np.full(T, ego_y), 0.0, ego_speed, ones),
        "7": _track(T, 20 + 6 * t, np.full(T, 3.5), 0.0, 6.0, ones),
        "cone": _track(T, np.full(T, 30.0), np.full(T, -1.0), 0.0, 0.0, ones, "TRAFFIC_CONE", (0.4, 0.4)),
        "bike": _track(T, 5 + 4 * t, np.full(T, -1.2), 0.0, 4.0, ones, "CYCLIST", (1.8, 0.6)),
        "odd": _track(T, np.full(T, 40.0), np.full(T, 6.0), 0.0, 0.0, ones, "UNICORN", (1.0, 1.0)),
        "ghost": _track(T, np.full(T, 50.0), np.full(T, 3.5), 0.0, 0.0, ghost_valid),
    }
    dyn = {}
    for lane, states in (lights or {}).items():
        dyn[lane] = {"type": "TRAFFIC_LIGHT", "lane": lane, "stop_point": np.zeros(3),
                     "state": {"object_state": list(states)}}
    return {"id": "unit-log", "version": "test", "length": T,
            "metadata": {"dataset": "unit", "scenario_id": "unit-log", "sdc_id": "ego",
                         "sample_rate": dt, "ts": t},
            "tracks": tracks, "map_features": mf, "dynamic_map_states": dyn}


def write(tmp_path: Path, d: object, name: str = "sd_unit.pkl") -> Path:
    p = tmp_path / name
    with p.open("wb") as fh:
        pickle.dump(d, fh, protocol=4)
    return p


def source(paths: list, **overrides) -> ScenarioNetSource:
    return ScenarioNetSource.from_conf(load_conf("generator/scenarionet", paths=[str(p) for p in paths], **overrides))


class Payload:
    """A custom class a malicious or foreign pickle might carry."""

    def __init__(self) -> None:
        self.x = 1


class Exploit:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (str(self.marker),))


# ---- restricted unpickler and format errors ------------------------------------------------
def test_refuses_ordered_dict_naming_type_and_file(tmp_path):
    p = write(tmp_path, collections.OrderedDict(tracks={}), "od.pkl")
    with pytest.raises(UnsafePickleError, match=r"collections\.OrderedDict") as e:
        load_pickle(p)
    assert "od.pkl" in str(e.value)
    assert isinstance(e.value, ValueError) and isinstance(e.value, pickle.UnpicklingError)


def test_refuses_custom_class_and_code_execution(tmp_path):
    p = write(tmp_path, {"tracks": Payload()}, "custom.pkl")
    with pytest.raises(UnsafePickleError, match=r"test_scenarionet\.Payload"):
        read_scenario(p)
    marker = tmp_path / "pwned"
    p = write(tmp_path, {"x": Exploit(marker)}, "exploit.pkl")
    with pytest.raises(UnsafePickleError, match=r"(posix|nt|os)\.mkdir"):
        load_pickle(p)
    assert not marker.exists()


def test_accepts_numpy_and_builtin_containers():
    counts = collections.defaultdict(int, {"VEHICLE": 3})
    obj = {"a": np.arange(5.0), "b": np.array([[1, 2]], np.int32), "c": [np.float32(2.5), np.bool_(True)],
           "d": (1, "x", None, b"raw", {1, 2}), "e": np.array(["s", "t"]), "counts": counts}
    for proto in (2, 4, 5):
        out = RestrictedUnpickler(io.BytesIO(pickle.dumps(obj, protocol=proto))).load()
        np.testing.assert_array_equal(out["a"], obj["a"])
        assert out["b"].dtype == np.int32 and out["c"][0] == np.float32(2.5)
        assert out["d"] == obj["d"] and list(out["e"]) == ["s", "t"] and out["counts"]["VEHICLE"] == 3


def test_truncated_file_names_file(tmp_path):
    data = pickle.dumps(make_log(), protocol=4)
    p = tmp_path / "sd_cut.pkl"
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(ScenarioFormatError, match="sd_cut.pkl.*truncated"):
        read_scenario(p)


@pytest.mark.parametrize("remove, message", [
    (("tracks",), "missing key 'tracks'"),
    (("map_features",), "missing key 'map_features'"),
    (("metadata", "sdc_id"), r"missing key 'metadata\.sdc_id'"),
    (("tracks", "7", "state", "velocity"), r"tracks\['7'\]\.state\.velocity"),
])
def test_missing_keys_are_named(tmp_path, remove, message):
    d = make_log()
    parent = d
    for k in remove[:-1]:
        parent = parent[k]
    del parent[remove[-1]]
    p = write(tmp_path, d, "sd_missing.pkl")
    with pytest.raises(ScenarioFormatError, match=message) as e:
        read_scenario(p)
    assert "sd_missing.pkl" in str(e.value)


def test_ego_not_among_tracks(tmp_path):
    d = make_log()
    d["metadata"]["sdc_id"] = "nobody"
    with pytest.raises(ScenarioFormatError, match="'nobody' is not among the 6 tracks"):
        read_scenario(write(tmp_path, d))


def test_unknown_light_state_is_an_error(tmp_path):
    p = write(tmp_path, make_log(lights={"a1": ["LANE_STATE_PURPLE"] * 80}))
    with pytest.raises(ScenarioFormatError, match="LANE_STATE_PURPLE"):
        load_log(p, ScenarioNetConfig.default(paths=[str(p)]))


def test_config_errors_name_the_key(tmp_path):
    p = write(tmp_path, make_log())
    with pytest.raises(ConfigError, match="^generator.stride: "):
        source([p], stride=0)
    with pytest.raises(ConfigError, match="^generator.map.connectivity: "):
        source([p], **{"map.connectivity": "guess"})
    with pytest.raises(ConfigError, match="^generator.paths: .*matches no file"):
        source([tmp_path / "nothing_here_*.pkl"])
    with pytest.raises(ConfigError, match="^generator.paths: "):
        ScenarioNetSource.from_conf(load_conf("generator/scenarionet"))  # shipped default: no paths
    cfg = load_conf("generator/scenarionet", paths=[str(p)])
    cfg.extra_key = 1
    with pytest.raises(ConfigError, match="^generator.extra_key: unknown key"):
        ScenarioNetSource.from_conf(cfg)


# ---- conversion on hand-written logs -------------------------------------------------------
def test_inferred_connectivity_neighbours_widths(tmp_path):
    src = source([write(tmp_path, make_log())])
    log = src.log(0)
    m, ids = log.map.map, list(log.map.lane_ids)
    a0, a1, b0, b1 = (ids.index(k) for k in ("a0", "a1", "b0", "b1"))
    assert list(m.successors(a0)) == [a1] and list(m.successors(b0)) == [b1]
    assert list(m.successors(a1)) == [] and list(m.predecessors(a1)) == [a0]
    assert m.lane_left[a0] == b0 and m.lane_right[b0] == a0 and m.lane_right[a0] == -1
    np.testing.assert_allclose(m.lane_width, 3.5, atol=1e-9)  # from the polygons
    np.testing.assert_allclose(m.lane_speed_limit, src.cfg.map.default_speed_limit)
    assert np.all(np.diff(m.lane_xy[m.lane_offsets[a1]:m.lane_offsets[a1 + 1]], axis=0)[:, 0] <= 1.0 + 1e-9)
    assert sorted(m.line_type.tolist()) == [0, 1]  # one road edge, one lane boundary
    assert len(m.crosswalk_offsets) == 2 and len(m.area_offsets) == 5  # 4 lane polygons
    assert not m.lane_is_connector.any()


def test_road_lines_resampled_to_line_spacing_or_kept_as_logged(tmp_path):
    path = write(tmp_path, make_log())
    for spacing, points in ((1.0, 201), (4.0, 51), (None, 2)):  # the 200 m lines are logged as 2 points
        m = source([path], **{"map.line_spacing": spacing}).log(0).map.map
        counts = np.diff(m.line_offsets)
        assert counts.tolist() == [points, points], spacing
        xy = m.line_xy[m.line_offsets[0]:m.line_offsets[1]]
        assert xy[0, 0] == pytest.approx(0.0) and xy[-1, 0] == pytest.approx(200.0)  # ends kept


def test_log_connectivity_speed_limits_and_lights(tmp_path):
    states = ["LANE_STATE_STOP"] * 40 + ["LANE_STATE_GO"] * 40
    src = source([write(tmp_path, make_log(links=True, lights={"a1": states}))])
    log = src.log(0)
    m, ids = log.map.map, list(log.map.lane_ids)
    a0, a1, b0 = ids.index("a0"), ids.index("a1"), ids.index("b0")
    assert list(m.successors(a0)) == [a1] and m.lane_left[a0] == b0
    assert m.lane_left[b0] == -1  # the log's neighbours are used as given, none inferred
    np.testing.assert_allclose(m.lane_speed_limit, 30 * 0.44704)  # mph -> m/s
    # The light controls a1 (starting at the stop point): the approach lane a0 carries it and
    # has a stop line across its end.
    assert list(m.stop_line_lane) == [a0]
    np.testing.assert_allclose(m.stop_line_xy[0], [[60, -1.75], [60, 1.75]], atol=1e-9)
    s = src.scene(0)  # t0 = 10
    assert list(s.light_lane) == [a0]
    assert s.light_state.shape == (1, 51)
    assert np.all(s.light_state[0, :30] == LIGHT_RED) and np.all(s.light_state[0, 30:] == 1)
    last = src.scene(len(src) - 1)  # near the end of the log: the last state is held
    assert last.light_state.shape == (1, 51) and np.all(last.light_state[0] == 1)


def test_approach_lane_takes_the_light_of_the_route_else_the_straightest(tmp_path):
    T = 80
    d = make_log(T=T, lights={"a1": ["LANE_STATE_STOP"] * T, "t1": ["LANE_STATE_GO"] * T,
                              "b1": ["LANE_STATE_GO"] * T, "bt": ["LANE_STATE_ARROW_STOP"] * T})
    for fid, y, h in (("t1", 0.0, -0.4), ("bt", 3.5, 0.4)):  # turning lanes from the cut at x = 60
        r = np.arange(0, 41, 1.0)
        d["map_features"][fid] = {"type": "LANE_SURFACE_STREET",
                                  "polyline": np.stack([60 + r * np.cos(h), y + r * np.sin(h)], 1)}
    src = source([write(tmp_path, d)])
    ids = list(src.log(0).map.lane_ids)
    a0, a1, b0, t1 = (ids.index(k) for k in ("a0", "a1", "b0", "t1"))
    assert set(src.log(0).map.map.successors(a0)) == {a1, t1}
    s = src.scene(0)
    assert list(s.route[:2]) == [a0, a1]
    state = dict(zip(s.light_lane.tolist(), s.light_state[:, 0].tolist()))
    assert state == {a0: LIGHT_RED, b0: 1}  # a0: the route's a1 (red); b0: straight on b1 (green)
    assert sorted(s.map.stop_line_lane.tolist()) == [a0, b0]


def test_plain_id_neighbour_lists_and_mps(tmp_path):
    """Newer nuPlan conversions list every lane of the block on each side and give m/s limits."""
    d = make_log(links=True)
    d["map_features"]["c0"] = _lane(0, 60, 7.0)
    d["map_features"]["a0"]["left_neighbor"] = ["c0", "b0"]  # the nearer one is b0
    d["map_features"]["c0"]["speed_limit_mps"] = 11.0
    d["map_features"]["c0"]["type"] = "LANE_SURFACE_UNSTRUCTURE"
    log = source([write(tmp_path, d)]).log(0)
    m, ids = log.map.map, list(log.map.lane_ids)
    assert m.lane_left[ids.index("a0")] == ids.index("b0")
    assert m.lane_speed_limit[ids.index("c0")] == 11.0
    assert m.lane_is_connector[ids.index("c0")] and m.lane_is_connector.sum() == 1


def test_scene_cutting_agents_and_types(tmp_path):
    src = source([write(tmp_path, make_log(T=80))])
    # t0 from history - 1 = 10 every 5 steps while min_future (20) steps follow: 10 .. 55.
    assert len(src) == 10 and [e.t0 for e in src.index] == list(range(10, 60, 5))
    s = src.scene(3)
    assert s.time_index == 25 and s.source == "scenarionet/unit" and s.log_id == "unit-log" and s.seed == 3
    raw = make_log(T=80)["tracks"]
    np.testing.assert_allclose(s.ego[-1, [X, Y]], raw["ego"]["state"]["position"][25, :2], atol=1e-12)
    tr = src.log(0).tracks
    raw_of = dict(zip(tr.ids.tolist(), tr.raw_ids))
    types = {raw_of[i]: t for i, t in zip(s.agents_id.tolist(), s.agents_type.tolist())}
    # The ghost (never valid in the history window) is dropped; cone and unknown type are static.
    assert types == {"7": VEHICLE, "cone": STATIC, "bike": CYCLIST, "odd": STATIC}
    assert "ghost" in tr.raw_ids and len(set(tr.ids.tolist())) == 6
    assert src.scene(3 + len(src)).replace(seed=3).equals(src.scene(3))  # seed modulo len
    late = src.scene(9)
    np.testing.assert_array_equal(np.isnan(src.logged_future(9)[:, 0]), np.arange(51) > 24)  # 80-1-55
    assert np.all(np.isfinite(src.logged_future(0)))
    assert late.ego.shape == (11, 7)


def test_logged_plan_columns(tmp_path):
    src = source([write(tmp_path, make_log(ego_speed=8.0))])
    plan = src.logged_plan(2)  # t0 = 20, full 50-step future
    k = np.arange(51)
    np.testing.assert_allclose(plan[:, 0], 0.8 * k, atol=1e-9)  # ego frame: ego at the origin
    np.testing.assert_allclose(plan[:, [1, 2, 4, 5]], 0.0, atol=1e-9)
    np.testing.assert_allclose(plan[:, 3], 8.0)
    world = src.logged_plan(2, ego_frame=False)
    np.testing.assert_allclose(world[:, 0], 8.0 * (20 + k) * 0.1, atol=1e-9)
    tail = src.logged_plan(len(src) - 1)
    assert np.isnan(tail[-1]).all() and np.isfinite(tail[0]).all()


def test_route_follows_successors_and_is_extended(tmp_path):
    src = source([write(tmp_path, make_log(ego_speed=0.0, ego_x0=50.0))])  # parked 10 m before a1
    log = src.log(0)
    a0, a1 = log.map.lane_ids.index("a0"), log.map.lane_ids.index("a1")
    for e in src.index:
        assert list(e.route) == [a0, a1]  # a0 alone leaves 10 m < min_route_length ahead
    src = source([write(tmp_path, make_log(ego_speed=0.0, ego_x0=50.0))], min_route_length=5.0)
    assert all(list(e.route) == [a0] for e in src.index)


def test_ego_off_the_map_is_skipped_and_counted(tmp_path):
    src = source([write(tmp_path, make_log(ego_y=40.0))])
    assert len(src) == 0 and src.skipped["route_unmatched"] == 10
    with pytest.raises(RuntimeError, match="no usable scenes.*route_unmatched"):
        src.scene(0)


def test_resampling_from_5_hz(tmp_path):
    fine = make_log(T=81, dt=0.1, ego_speed=8.0)
    coarse = make_log(T=41, dt=0.2, ego_speed=8.0)
    src = source([write(tmp_path, coarse)])
    log = src.log(0)
    assert log.tracks.grid.resampled and log.num_steps == 81
    ego = log.tracks.states[log.tracks.ego]
    np.testing.assert_allclose(ego[:, X], fine["tracks"]["ego"]["state"]["position"][:, 0], atol=1e-9)
    np.testing.assert_allclose(ego[:, VX], 8.0)
    ghost = log.tracks.raw_ids.index("ghost")
    assert log.tracks.valid[ghost].sum() == 2 * 5 - 1  # valid only between valid 5 Hz steps


def test_time_grid_keeps_log_steps_when_rate_matches():
    cfg = ScenarioNetConfig.default(paths=["x"])
    ts = np.arange(199) * 0.1 + np.random.default_rng(0).normal(0, 1e-4, 199)  # Waymo-like jitter
    g = time_grid({"ts": ts}, 199, cfg, Path("x"))
    assert not g.resampled and g.num_steps == 199
    with pytest.raises(ScenarioFormatError, match="strictly increasing"):
        time_grid({"ts": np.zeros(5)}, 5, cfg, Path("x"))


def test_instantiate_from_yaml(tmp_path):
    p = write(tmp_path, make_log())
    cfg = load_conf("generator/scenarionet", paths=[str(p)], stride=10)
    src = instantiate(cfg)
    assert isinstance(src, ScenarioNetSource) and len(src) == 5


# ---- the five sample logs ------------------------------------------------------------------
@pytest.fixture(scope="module")
def sample(scenarionet_dir):
    src = source([scenarionet_dir])
    len(src)  # build the index once
    return src


def test_sample_logs_load_with_enough_scenes(sample):
    per_log = sample.scenes_per_log()
    assert len(per_log) == 5 and all(n > 0 for n in per_log.values())
    for name, n in per_log.items():
        if "nuscenes" in name:
            assert n >= 30, (name, n)
    datasets = {sample.log(f).dataset for f in range(5)}
    assert datasets == {"nuscenes", "waymo"}


def test_sample_map_filter(scenarionet_dir):
    src = source([scenarionet_dir], maps=["boston-seaport"])
    assert {src.files[e.file].name for e in src.index} == {
        f"sd_nuscenes_v1.0-mini_scene-{k}.pkl" for k in ("0103", "0553", "0655")}
    assert src.skipped["logs_other_map"] == 2


def test_sample_scene_invariants(sample):
    raw = {f: read_scenario(sample.files[f]) for f in range(len(sample.files))}
    for i in range(len(sample)):
        e = sample.entry(i)
        s = sample.scene(i)
        log = sample.log(e.file)
        d = raw[e.file]
        sdc = d["tracks"][str(d["metadata"]["sdc_id"])]["state"]
        assert np.all(np.asarray(sdc["valid"])[e.t0 - 10:e.t0 + 1] > 0.5)
        ego_xy = s.ego[-1, [X, Y]]
        assert np.min(np.hypot(*(s.map.lane_xy - ego_xy).T)) <= 5.0
        line = PolylineIndex(route_centerline(s.map, s.route))
        assert line.length - float(line.project(ego_xy[None]).s[0]) >= 20.0
        for a, r in zip(s.route[:-1], s.route[1:]):
            assert r in s.map.successors(a)
        # Agent states at t0 are the raw log's (world frame).
        index = {int(x): k for k, x in enumerate(log.tracks.ids)}
        np.testing.assert_allclose(ego_xy, np.asarray(sdc["position"])[e.t0, :2], atol=1e-6)
        for k in np.flatnonzero(s.agents_valid[:, -1]):
            st = d["tracks"][log.tracks.raw_ids[index[int(s.agents_id[k])]]]["state"]
            np.testing.assert_allclose(s.agents[k, -1, [X, Y]], np.asarray(st["position"])[e.t0, :2], atol=1e-6)
            assert abs(wrap_angle(s.agents[k, -1, HEADING] - float(np.ravel(st["heading"])[e.t0]))) < 1e-6


def test_sample_waymo_map_lights_and_sizes(sample):
    f = next(i for i, p in enumerate(sample.files) if "waymo" in p.name)
    log = sample.log(f)
    raw = read_scenario(sample.files[f])
    m, ids = log.map.map, list(log.map.lane_ids)
    for i, fid in enumerate(ids):
        exits = [str(x) for x in raw["map_features"][fid]["exit_lanes"]]
        assert {ids[j] for j in m.successors(i)} >= {x for x in exits if x in ids}
    assert set(np.round(np.unique(m.lane_speed_limit), 2)) <= {6.71, 17.88, 29.06, 13.89}
    assert len(log.light_lanes) == 14 and len(m.stop_line_lane) > 0
    end = m.lane_xy[m.lane_offsets[1:] - 1]
    for seg, lane in zip(m.stop_line_xy, m.stop_line_lane):
        np.testing.assert_allclose(seg.mean(axis=0), end[lane], atol=1e-9)  # across the lane's end
    # The ego waits at a red light, which turns green at step 69 (raw log).
    s = sample.scene(next(i for i, e in enumerate(sample.index) if e.file == f and e.t0 == 50))
    on_route = [k for k, lane in enumerate(s.light_lane) if lane in s.route]
    assert on_route and np.all(s.light_state[on_route[0], :19] == LIGHT_RED)
    assert np.all(s.light_state[on_route[0], 19:] == 1)


def test_sample_nuscenes_conversion(sample):
    f = next(i for i, p in enumerate(sample.files) if "nuscenes" in p.name)
    log = sample.log(f)
    m = log.map.map
    has_succ = np.diff(m.lane_succ_offsets) > 0
    assert has_succ.mean() > 0.85  # inferred: nuScenes lanes meet exactly at their ends
    src_end = m.lane_xy[m.lane_offsets[1:] - 1]
    dst_start = m.lane_xy[m.lane_offsets[:-1]]
    a = np.repeat(np.arange(m.num_lanes), np.diff(m.lane_succ_offsets))
    assert np.max(np.hypot(*(src_end[a] - dst_start[m.lane_succ]).T)) <= 0.5
    assert m.lane_is_connector.any() and (m.lane_left >= 0).any()
    assert (m.line_type == 0).any()  # the drivable-area outline is a road edge
    ego = log.tracks.states[log.tracks.ego]
    assert np.all(ego[:, LENGTH] > ego[:, WIDTH])  # the converter's swapped ego box is fixed
    assert not log.light_lanes


def test_sample_cache_parses_each_log_once(scenarionet_dir):
    src = source([scenarionet_dir], cache_logs=1)
    n = len(src)
    assert src.logs_parsed == 5
    it = src.scenes(seed=3)
    got = [next(it) for _ in range(n)]
    assert src.logs_parsed <= 5 + 5  # each log is parsed at most once per cycle
    assert sorted(s.seed for s in got) == list(range(n))
    again = src.scenes(seed=3)
    assert [next(again).seed for _ in range(10)] == [s.seed for s in got[:10]]
    other = src.scenes(seed=4)
    assert [next(other).seed for _ in range(20)] != [s.seed for s in got[:20]]


def test_sample_logged_plans_rarely_critical(sample):
    """The ego's own logged future, evaluated as a plan, is not Critical in >= 90 % of scenes."""
    from sparq.planning import labeller
    from sparq.planning.plans import Plans

    classes, rob = [], []
    for i in range(len(sample)):
        e = sample.entry(i)
        if e.future < sample.cfg.horizon:
            continue
        s = sample.scene(i).to_ego_frame()
        lab = labeller.label_plans(s, Plans(traj=sample.logged_plan(i)[None], mask=np.ones(1, bool)))
        classes.append(int(lab.cls[0]))
        rob.append(lab.robustness[0])
    classes = np.array(classes)
    assert len(classes) > 100
    assert np.mean(classes != 2) >= 0.9, np.bincount(classes, minlength=3)
    rob = np.array(rob)
    assert np.mean(rob[:, RULES.index("offroad")] > 0) >= 0.95  # the logged ego stays on the road


def test_sample_velocities_consistent_with_positions(sample):
    """Logged velocities agree with position differences (catches unit or frame mix-ups)."""
    for f in range(len(sample.files)):
        tr = sample.log(f).tracks
        ego = tr.states[tr.ego]
        step = np.hypot(*np.diff(ego[:, [X, Y]], axis=0).T) / sample.cfg.dt
        speed = np.hypot(ego[:-1, VX], ego[:-1, VY])
        assert np.median(np.abs(step - speed)) < 0.2


def test_sample_waymo_resampled_from_5_hz(scenarionet_dir, tmp_path):
    """The Waymo log thinned to 5 Hz and resampled to 10 Hz matches the original log."""
    path = next(p for p in sorted(scenarionet_dir.glob("*.pkl")) if "waymo" in p.name)
    d = read_scenario(path)
    for tr in d["tracks"].values():
        tr["state"] = {k: np.asarray(v)[::2] for k, v in tr["state"].items()}
    d["metadata"]["ts"] = np.asarray(d["metadata"]["ts"])[::2]
    for light in d["dynamic_map_states"].values():
        light["state"]["object_state"] = light["state"]["object_state"][::2]
    thin = source([write(tmp_path, d, "sd_thin.pkl")]).log(0)
    full = load_log(path, ScenarioNetConfig.default(paths=[str(path)]))
    assert thin.tracks.grid.resampled and not full.tracks.grid.resampled
    n = min(thin.num_steps, full.num_steps)
    ego_t, ego_f = (x.tracks.states[x.tracks.ego, :n] for x in (thin, full))
    np.testing.assert_allclose(ego_t[::2, [X, Y]], ego_f[::2, [X, Y]], atol=0.05)  # ts jitter only
    np.testing.assert_allclose(ego_t[1::2, [X, Y]], ego_f[1::2, [X, Y]], atol=0.1)
    assert np.max(np.abs(wrap_angle(ego_t[:, HEADING] - ego_f[:, HEADING]))) < 0.02
    assert np.mean(thin.light_states[:, :n] == full.light_states[:, :n]) > 0.95
