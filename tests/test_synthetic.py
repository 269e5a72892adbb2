"""Tests of the procedural synthetic world (SPEC 3.1): API, determinism, map validity, traffic
physics, configuration errors, and the interaction statistics over many seeds."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import OmegaConf

from sparq.config import ConfigError, load_conf, read_config
from sparq.scene.geometry import DrivableArea, LaneIndex, cumulative_length
from sparq.scene.model import (
    CYCLIST, HEADING, LIGHT_GREEN, LIGHT_RED, LIGHT_YELLOW, PEDESTRIAN, VX, VY, Scene, wrap_angle,
)
from sparq.scenes.synthetic import FAMILIES, SyntheticSource, derive_seed
from sparq.scenes.synthetic.idm import IDMBodies, IDMSimulation
from sparq.scenes.synthetic.overlap import box_overlaps, keep_non_overlapping
from sparq.scenes.synthetic.config import IDMConfig
from sparq.scenes.synthetic.stats import scene_stats, summarize


@pytest.fixture(scope="module")
def source() -> SyntheticSource:
    return instantiate(load_conf("generator/synthetic"))


@pytest.fixture(scope="module")
def family_scenes(source: SyntheticSource) -> dict[str, list[Scene]]:
    return {f: [source.scene(seed, family=f) for seed in range(6)] for f in FAMILIES}


def _corners(states: np.ndarray) -> np.ndarray:
    x, y, h, hl, hw = states[:, 0], states[:, 1], states[:, 2], states[:, 5] / 2, states[:, 6] / 2
    c, s = np.cos(h), np.sin(h)
    lx = np.array([1, 1, -1, -1]) * hl[:, None]
    ly = np.array([1, -1, -1, 1]) * hw[:, None]
    return np.stack([x[:, None] + lx * c[:, None] - ly * s[:, None],
                     y[:, None] + lx * s[:, None] + ly * c[:, None]], axis=-1)


def _overlapping_pairs(scene: Scene) -> np.ndarray:
    """Pairs of footprints (ego = 0) whose polygons intersect at t0 (shapely reference)."""
    boxes = np.concatenate([scene.ego[None, -1], scene.agents[:, -1]], axis=0)
    polys = shapely.polygons(_corners(boxes))
    pairs = shapely.STRtree(polys).query(polys, predicate="intersects")
    return pairs[:, pairs[0] < pairs[1]]


# ---- API and determinism ------------------------------------------------------------------------
def test_instantiated_from_the_shipped_config(source: SyntheticSource) -> None:
    scene = source.scene(3)
    assert isinstance(scene, Scene)
    assert scene.source == "synthetic" and scene.seed == 3 and scene.log_id in FAMILIES
    assert scene.ego.shape == (11, 7) and scene.light_state.shape[1] == 51 and scene.dt == 0.1
    assert scene.agents.shape[1:] == (11, 7) and scene.agents_valid.all()
    assert set(np.unique(scene.agents_type)) <= {0, 1, 2, 3}
    # World frame: the consumer moves it to the ego frame.
    assert np.hypot(*scene.ego[-1, :2]) > 1.0 or abs(scene.ego[-1, HEADING]) > 1e-3
    ego = scene.to_ego_frame()
    assert np.allclose(ego.ego[-1, :3], 0.0, atol=1e-9)


def test_same_seed_gives_byte_identical_scenes(source: SyntheticSource) -> None:
    other = instantiate(load_conf("generator/synthetic"))
    for seed in (0, 7, 123456789):
        assert source.scene(seed).to_bytes() == other.scene(seed).to_bytes()
    assert source.scene(1).to_bytes() != source.scene(2).to_bytes()


def test_stream_is_deterministic_and_uses_derived_seeds(source: SyntheticSource) -> None:
    a = source.scenes(42)
    b = source.scenes(42)
    for i in range(4):
        sa, sb = next(a), next(b)
        assert sa.to_bytes() == sb.to_bytes()
        assert sa.seed == derive_seed(42, i)
        assert source.scene(sa.seed).to_bytes() == sa.to_bytes()
    assert derive_seed(42, 0) != derive_seed(43, 0) and derive_seed(42, 0) != derive_seed(42, 1)
    assert 0 <= derive_seed(2**40, 10**6) < 2**63


def test_scene_round_trips_through_bytes(source: SyntheticSource) -> None:
    scene = source.scene(11)
    assert Scene.from_bytes(scene.to_bytes()).equals(scene)


# ---- maps ----------------------------------------------------------------------------------------
def test_forced_family_is_recorded(family_scenes: dict[str, list[Scene]]) -> None:
    for fam, scenes in family_scenes.items():
        assert all(s.log_id == fam for s in scenes)


def test_lane_geometry_and_topology(family_scenes: dict[str, list[Scene]]) -> None:
    for fam, scenes in family_scenes.items():
        for scene in scenes:
            m = scene.map
            for i in range(m.num_lanes):
                p = m.lane(i)
                assert np.linalg.norm(np.diff(p, axis=0), axis=1).max() <= 1.0 + 1e-9, (fam, i)
                for j in m.successors(i):
                    assert np.linalg.norm(m.lane(int(j))[0] - p[-1]) < 1e-3, (fam, i, j)
                    assert i in m.predecessors(int(j))
                for j, back in ((m.lane_left[i], m.lane_right), (m.lane_right[i], m.lane_left)):
                    if j >= 0:
                        assert back[j] == i
                        assert not m.lane_is_connector[j]
                        # Neighbours drive the same way: centrelines run parallel.
                        q = m.lane(int(j))
                        hi = np.arctan2(*(p[-1] - p[0])[::-1])
                        hj = np.arctan2(*(q[-1] - q[0])[::-1])
                        assert abs(wrap_angle(hi - hj)) < 0.3, (fam, i, j)
            assert 3.0 <= m.lane_width.min() and m.lane_width.max() <= 3.8
            assert 8.0 <= m.lane_speed_limit.min() and m.lane_speed_limit.max() <= 30.0
            assert np.any(m.line_type == 0), "road edges"
            for seg, lane in zip(m.stop_line_xy, m.stop_line_lane):
                end = m.lane(int(lane))[-1]
                assert np.linalg.norm(seg.mean(axis=0) - end) < 1e-6


def test_intersections_have_connectors_signals_areas_and_crosswalks(family_scenes) -> None:
    for fam in ("intersection4", "intersection_t"):
        scenes = family_scenes[fam]
        n_arms = 4 if fam == "intersection4" else 3
        for scene in scenes:
            m = scene.map
            assert m.lane_is_connector.any() and len(m.polylines("area")) == n_arms + 1
            assert len(scene.light_lane) == len(m.stop_line_lane) > 0
            assert set(scene.light_lane) == set(m.stop_line_lane)
            conn = np.flatnonzero(m.lane_is_connector)
            # Every connector joins an approach (a stop-line lane) to an exit lane.
            for c in conn:
                assert len(m.predecessors(c)) == 1 and m.predecessors(c)[0] in set(m.stop_line_lane)
                assert len(m.successors(c)) == 1 and not m.lane_is_connector[m.successors(c)[0]]
            # Straight, left and right movements exist (heading change ~0, +90, -90 degrees).
            turns = []
            for c in conn:
                p = m.lane(int(c))
                d0, d1 = p[1] - p[0], p[-1] - p[-2]
                turns.append(np.degrees(wrap_angle(np.arctan2(d1[1], d1[0]) - np.arctan2(d0[1], d0[0]))))
            turns = np.asarray(turns)
            assert np.any(np.abs(turns) < 5) and np.any(np.abs(turns - 90) < 5) and np.any(np.abs(turns + 90) < 5)
        assert any(len(s.map.polylines("crosswalk")) for s in scenes)


def test_curved_roads_have_radius_in_range(family_scenes) -> None:
    for scene in family_scenes["curved"]:
        p = scene.map.lane(0)
        d = np.diff(p, axis=0)
        h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        k = np.abs(np.diff(h)) / np.linalg.norm(d[1:], axis=1)
        assert k.max() > 1 / 500  # it does curve
        # Lanes are offset from a reference of radius 40-400 m by at most 4 lanes.
        assert 1 / k.max() > 40 - 4 * 3.8 - 1


def test_merge_has_a_lane_with_two_predecessors(family_scenes) -> None:
    for scene in family_scenes["merge"]:
        m = scene.map
        n_pred = np.diff(m.lane_pred_offsets)
        assert n_pred.max() == 2


def test_light_phases_change_within_the_horizon(source: SyntheticSource) -> None:
    changes = 0
    seen = set()
    for seed in range(60):
        s = source.scene(seed, family="intersection4")
        ls = s.light_state
        seen |= set(np.unique(ls))
        changes += bool(np.any(ls[:, 1:] != ls[:, :-1]))
    assert {LIGHT_GREEN, LIGHT_YELLOW, LIGHT_RED} <= seen
    assert changes >= 6


def test_route_follows_successors_from_the_ego_lane(source: SyntheticSource) -> None:
    turned = 0
    for seed in range(40):
        scene = source.scene(seed)
        m, r = scene.map, scene.route
        for a, b in zip(r[:-1], r[1:]):
            assert b in m.successors(int(a))
        match = LaneIndex(m).lookup(scene.ego[-1:, :2], scene.ego[-1:, HEADING], max_offset=2.0)
        on = int(match.lane[0])
        # The route starts at the ego's lane (or, mid lane change, at a neighbour of it); an ego
        # on no lane (-1) or a missing neighbour (-1) never counts as a match.
        neighbours = {int(m.lane_left[r[0]]), int(m.lane_right[r[0]])} - {-1}
        assert on >= 0, f"seed {seed}: the ego at t0 is on no lane"
        assert on == r[0] or on in neighbours, f"seed {seed}: ego on lane {on}, route starts at {r[0]}"
        st = scene_stats(scene)
        assert st.route_length_ahead >= 5.0 * st.ego_speed
        turned += any(m.lane_is_connector[int(x)] for x in r)
    assert turned > 0


# ---- traffic -------------------------------------------------------------------------------------
def test_sidewalk_pedestrians_are_off_the_road_and_cyclists_ride_at_the_right_edge(source) -> None:
    checked_peds = checked_cyc = 0
    for seed in range(40):
        scene = source.scene(seed)
        ped = np.flatnonzero(scene.agents_type == PEDESTRIAN)
        cyc = np.flatnonzero(scene.agents_type == CYCLIST)
        if not len(ped) and not len(cyc):
            continue
        m = scene.map
        t0 = scene.agents[:, -1]
        lanes = LaneIndex(m)
        if len(ped):
            area = DrivableArea(m, center=scene.ego[-1, :2], radius=160.0, resolution=0.5)
            match = lanes.lookup(t0[ped, :2], max_offset=30.0, require_inside=False)
            along = np.abs(np.cos(t0[ped, HEADING] - match.heading)) > np.cos(np.radians(20))
            # Pedestrians facing along the road (walking or standing) are on sidewalks.
            on_sidewalk = along & (match.lane >= 0)
            margin = area.margin(t0[ped, :2])
            inside_raster = np.hypot(*(t0[ped, :2] - scene.ego[-1, :2]).T) < 150
            sel = on_sidewalk & inside_raster
            assert np.all(margin[sel] < -0.5), (seed, margin[sel])
            checked_peds += int(sel.sum())
        if len(cyc):
            match = lanes.lookup(t0[cyc, :2], t0[cyc, HEADING])
            ok = match.lane >= 0
            assert np.all(match.d[ok] < 0), seed  # right of the centreline
            half = m.lane_width[match.lane[ok]] / 2
            assert np.all(-match.d[ok] + t0[cyc][ok, 6] / 2 <= half), seed
            checked_cyc += int(ok.sum())
    assert checked_peds > 20 and checked_cyc > 3


def test_no_overlap_and_consistent_kinematics(source: SyntheticSource) -> None:
    for seed in range(30):
        scene = source.scene(seed)
        assert _overlapping_pairs(scene).shape[1] == 0, seed
        assert scene_stats(scene).max_kinematic_error < 0.5, seed
        # Moving bodies face where they go (lane changes included).
        states = np.concatenate([scene.ego[None], scene.agents], axis=0)
        speed = np.hypot(states[..., VX], states[..., VY])
        moving = speed > 2.0
        course = np.arctan2(states[..., VY], states[..., VX])
        assert np.all(np.abs(wrap_angle(states[..., HEADING] - course))[moving] < 0.1), seed


def test_histories_show_motion_and_queues(source: SyntheticSource) -> None:
    """Histories come from the simulation, not from constant velocities: over a few scenes some
    vehicles brake, some accelerate and many stand or cruise."""
    accel = []
    for seed in range(40):
        scene = source.scene(seed)
        v = np.hypot(scene.agents[..., VX], scene.agents[..., VY])
        accel.append(((v[:, -1] - v[:, 0]) / (scene.dt * (scene.history - 1)))[scene.agents_type == 0])
    accel = np.concatenate(accel)
    assert (accel < -1.0).mean() > 0.02 and (accel > 0.5).mean() > 0.02 and (np.abs(accel) < 0.05).mean() > 0.1


def _idm_cfg() -> IDMConfig:
    return read_config(IDMConfig, load_conf("generator/synthetic")["idm"], "generator.idm")


def _bodies(s, v, v_des, parked, events=None) -> IDMBodies:
    n = len(s)
    ev_s = np.full((n, 1), np.inf) if events is None else np.asarray(events, float).reshape(n, 1)
    return IDMBodies(s=np.asarray(s, float), v=np.asarray(v, float), v_des=np.asarray(v_des, float),
                     max_accel=np.full(n, 1.5), headway=np.full(n, 1.4), half_length=np.full(n, 2.3),
                     parked=np.asarray(parked, bool), lanes=np.zeros((n, 1), np.int64),
                     lane_start=np.tile([0.0, np.inf], (n, 1)), lane2=np.full(n, -1), lane2_until=np.zeros(n),
                     event_s=ev_s, event_row=np.zeros((n, 1), np.int64))


def test_compiled_idm_step_gives_the_reference_scenes(source: SyntheticSource, monkeypatch) -> None:
    """The compiled IDM step and the numpy definition (step_reference) simulate the same scenes,
    to the bit, over seeds with merges, traffic lights, curves and lane changes."""
    seen = {"merge": 0, "events": 0, "curves": 0, "lane_change": 0}
    init = IDMSimulation.__init__

    def counting_init(self, *args, **kwargs):
        init(self, *args, **kwargs)
        seen["merge"] += len(self.merge) > 0
        seen["events"] += self.has_events
        seen["curves"] += self.has_curves
        seen["lane_change"] += self.lane_change

    monkeypatch.setattr(IDMSimulation, "__init__", counting_init)
    seeds = range(12)
    fast = [source.scene(seed).to_arrays() for seed in seeds]
    assert all(seen.values()), seen
    monkeypatch.setattr(IDMSimulation, "step", IDMSimulation.step_reference)
    for seed, want in zip(seeds, fast):
        got = source.scene(seed).to_arrays()
        for name in want:
            np.testing.assert_array_equal(got[name], want[name], err_msg=f"seed {seed}: {name}")
    # and on the hand-built bodies of the tests below (a stop, a red light, a merge)
    cfg = _idm_cfg()
    merge = _bodies([0.0, 5.0, 30.0], [10.0, 10.0, 0.0], [10.0, 10.0, 0.0], [False, False, True], events=[[60.0]] * 3)
    merge.lanes = np.array([[0, 2], [1, 2], [2, -1]])
    merge.lane_start = np.array([[0.0, 50.0, np.inf], [0.0, 50.0, np.inf], [0.0, np.inf, np.inf]])
    states = np.full((1, 200), LIGHT_RED, np.int8)
    states[0, 120:] = LIGHT_GREEN
    runs = []
    for step in (IDMSimulation.step, IDMSimulation.step_reference):
        monkeypatch.setattr(IDMSimulation, "step", step)
        runs.append(IDMSimulation(merge, 3, np.array([np.inf, 8.0, np.inf]), cfg, 0.1).run(states, np.full(200, 0.1)))
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)


def test_idm_follower_stops_behind_a_stopped_vehicle() -> None:
    cfg = _idm_cfg()
    sim = IDMSimulation(_bodies([0.0, 80.0], [15.0, 0.0], [15.0, 0.0], [False, True]), 1,
                        np.array([np.inf]), cfg, 0.1)
    S, V, _ = sim.run(np.zeros((1, 300), np.int8), np.full(300, 0.1))
    gap = S[1] - S[0] - 4.6
    assert gap.min() > 0.5 and V[0, -1] < 0.05 and gap[-1] < cfg.min_gap + 1.0
    assert np.all(np.diff(V[0]) >= -cfg.max_decel * 0.1 - 1e-9)


def test_idm_stops_at_red_and_goes_at_green() -> None:
    cfg = _idm_cfg()
    states = np.full((1, 300), LIGHT_RED, np.int8)
    states[0, 200:] = LIGHT_GREEN
    sim = IDMSimulation(_bodies([0.0], [12.0], [12.0], [False], events=[[60.0]]), 1, np.array([np.inf]), cfg, 0.1)
    S, V, _ = sim.run(states, np.full(300, 0.1))
    front = S[0] + 2.3
    assert front[:200].max() <= 60.0 and V[0, 199] < 0.05
    assert front[-1] > 70.0 and V[0, -1] > 3.0


def test_idm_zipper_merge_lets_the_nearer_vehicle_go_first() -> None:
    cfg = _idm_cfg()
    # Two lanes (0, 1) merging into lane 2 at s = 50 on both paths.
    b = _bodies([0.0, 5.0], [10.0, 10.0], [10.0, 10.0], [False, False])
    b.lanes = np.array([[0, 2], [1, 2]])
    b.lane_start = np.array([[0.0, 50.0, np.inf], [0.0, 50.0, np.inf]])
    b.event_s = np.full((2, 1), np.inf)
    b.event_row = np.zeros((2, 1), np.int64)
    sim = IDMSimulation(b, 3, np.full(3, np.inf), cfg, 0.1)
    S, _, _ = sim.run(np.zeros((1, 150), np.int8), np.full(150, 0.1))
    assert np.all(S[1] - S[0] > 4.6 - 1e-6)  # body 1 started nearer the merge and stays ahead


def _reference_leader_gaps(sim: IDMSimulation, s: np.ndarray) -> np.ndarray:
    """Plain per-pair loop: bumper gap from each body to its nearest leader (inf when none)."""
    b = sim.b
    out = np.full(len(s), np.inf)
    for i in range(len(s)):
        lanes_i = [int(x) for x in b.lanes[i] if x >= 0]
        start_i = {ln: b.lane_start[i, q] for q, ln in enumerate(lanes_i)}
        for j in range(len(s)):
            if i == j:
                continue
            lanes_j = [int(x) for x in b.lanes[j] if x >= 0]
            start_j = {ln: b.lane_start[j, q] for q, ln in enumerate(lanes_j)}
            q = int(np.sum(s[j] >= b.lane_start[j, :len(lanes_j)])) - 1
            lane_j, local_j = lanes_j[q], s[j] - b.lane_start[j, q]
            gaps = []
            if lane_j in start_i:  # j drives on a lane of i's path
                gaps.append(start_i[lane_j] + local_j - s[i])
            shared = [ln for ln in lanes_i if ln in start_j]
            if shared and start_i[shared[0]] > 0 and start_j[shared[0]] > 0 and s[j] < start_j[shared[0]]:
                gaps.append((start_i[shared[0]] - s[i]) - (start_j[shared[0]] - s[j]))  # merging
            if b.lane2[j] >= 0 and s[j] < b.lane2_until[j] and int(b.lane2[j]) in start_i:  # lane change
                gaps.append(start_i[int(b.lane2[j])] + s[j] - s[i])
            ahead = [g for g in gaps if g > 0]
            if ahead:
                out[i] = min(out[i], min(ahead) - b.half_length[i] - b.half_length[j])
    return out


def test_pairwise_leader_gaps_match_a_plain_reference(source: SyntheticSource) -> None:
    from sparq.scenes.synthetic import traffic
    from sparq.scenes.synthetic.config import pick
    from sparq.scenes.synthetic.maps import build_world
    cfg = source.config
    merges = 0
    for seed in range(12):
        rng = np.random.default_rng(seed)
        family = FAMILIES[seed % len(FAMILIES)]
        pick(rng, list(cfg.family_weights))
        sc = traffic.populate(build_world(family, cfg, rng), cfg, rng)
        b = sc.bodies.arrays()
        idm = np.flatnonzero(b["idm"])
        times = np.concatenate([[0.0], np.cumsum(cfg.step_lengths())])
        table, events = traffic._event_table(sc, cfg, times)
        bodies = traffic._idm_bodies(sc, b, idm, events, table.shape[0] - 1)
        sim = IDMSimulation(bodies, sc.world.num_lanes, traffic._curve_speeds(sc.world, cfg), cfg.idm, cfg.dt)
        merges += len(sim.merge)
        for s in (bodies.s, bodies.s + rng.uniform(0, 40, len(bodies.s))):
            k = np.sum(s[:, None] >= bodies.lane_start, axis=1) - 1
            fast = np.minimum.reduceat(sim.pair_gaps(s, k, bodies.lanes[sim.rows, k]), sim.seg)
            ref = _reference_leader_gaps(sim, s)
            assert np.allclose(fast, ref, equal_nan=False), (seed, family)
    assert merges > 0


def test_poses_match_plain_polyline_interpolation(source: SyntheticSource) -> None:
    from sparq.scenes.synthetic import traffic
    from sparq.scenes.synthetic.config import pick
    from sparq.scenes.synthetic.maps import build_world
    cfg = source.config
    rng = np.random.default_rng(5)
    pick(rng, list(cfg.family_weights))
    w = build_world("intersection4", cfg, rng)
    sc = traffic.populate(w, cfg, rng)
    path = np.asarray(sc.bodies.path)
    s = np.asarray(sc.bodies.s)[:, None] + np.linspace(0.0, 30.0, 4)[None, :]
    x, y, _ = sc.paths.pose(path, s)
    for i, p in enumerate(path):
        lanes = sc.paths.lane_seq[p]
        poly = (np.concatenate([w.lanes[ln] for ln in lanes]) if lanes else sc.paths.free_poly[p])
        cum = cumulative_length(poly)
        inside = (s[i] >= 0) & (s[i] <= cum[-1])
        assert np.allclose(x[i, inside], np.interp(s[i, inside], cum, poly[:, 0]), atol=1e-6)
        assert np.allclose(y[i, inside], np.interp(s[i, inside], cum, poly[:, 1]), atol=1e-6)


# ---- overlap test --------------------------------------------------------------------------------
def test_box_overlap_matches_shapely() -> None:
    rng = np.random.default_rng(0)
    n = 300
    b = np.stack([rng.uniform(0, 40, n), rng.uniform(0, 40, n), rng.uniform(-np.pi, np.pi, n),
                  np.zeros(n), np.zeros(n), rng.uniform(0.4, 8, n), rng.uniform(0.4, 3, n)], axis=1)
    fast = box_overlaps(b[:, 0], b[:, 1], b[:, 2], b[:, 5], b[:, 6])
    polys = shapely.polygons(_corners(b))
    ref = shapely.intersects(polys[:, None], polys[None, :])
    np.fill_diagonal(ref, False)
    assert fast.sum() > 100
    assert np.array_equal(fast, ref)
    keep = keep_non_overlapping(fast, np.zeros(n, int))
    assert not fast[np.ix_(keep, keep)].any()
    assert keep[0]


# ---- configuration -------------------------------------------------------------------------------
def _cfg(**overrides):
    return load_conf("generator/synthetic", **overrides)


@pytest.mark.parametrize("key,value", [
    ("road.lanes_per_direction", [0, 1, 2, 3]),
    ("road.lanes_per_direction", []),
    ("straight.speed_limit", [0.0, 30.0]),
    ("intersection.speed_limit", [-5.0, 10.0]),
    ("families", {}),
    ("families.straight", -1.0),
    ("road.lane_width", [3.8, 3.0]),
    ("curved.radius", [400.0, 40.0]),
    ("pedestrians.crossing_prob", 1.5),
    ("history", 1),
    ("dt", 0.0),
    ("idm.max_decel", 1.0),
    ("vehicles.classes.car.length", {"mean": 4.6, "std": 0.3, "min": -1.0, "max": 5.0}),
])
def test_invalid_config_raises_config_error_naming_the_key(key: str, value) -> None:
    cfg = _cfg()
    OmegaConf.update(cfg, key, value, merge=False)
    with pytest.raises(ConfigError) as e:
        SyntheticSource.from_conf(cfg)
    assert key in str(e.value)
    # Through Hydra the ConfigError arrives as the cause of Hydra's InstantiationException.
    with pytest.raises(InstantiationException) as e2:
        instantiate(cfg)
    assert isinstance(e2.value.__cause__, ConfigError) and key in str(e2.value.__cause__)


def test_unknown_family_and_all_zero_weights_are_rejected() -> None:
    cfg = _cfg()
    OmegaConf.update(cfg, "families", {"straight": 0.0, "merge": 0.0}, merge=False)
    with pytest.raises(ConfigError, match="families"):
        SyntheticSource.from_conf(cfg)
    cfg = _cfg()
    OmegaConf.update(cfg, "families", {"roundabout": 1.0}, merge=False)
    with pytest.raises(ConfigError, match="roundabout"):
        SyntheticSource.from_conf(cfg)


def test_family_weights_select_families() -> None:
    cfg = _cfg()
    OmegaConf.update(cfg, "families", {"merge": 1.0}, merge=False)
    src = instantiate(cfg)
    assert {src.scene(s).log_id for s in range(5)} == {"merge"}


# ---- statistics over many seeds ------------------------------------------------------------------
def _check_statistics(source: SyntheticSource, seeds: range) -> dict[str, float]:
    stats, overlaps = [], []
    for seed in seeds:
        scene = source.scene(seed)
        stats.append(scene_stats(scene))
        if _overlapping_pairs(scene).shape[1]:
            overlaps.append(seed)
    summary = summarize(stats)
    print({k: round(v, 4) for k, v in summary.items()})
    assert not overlaps, overlaps
    assert {s.family for s in stats} == set(FAMILIES)
    assert summary["agent_within_30m"] >= 0.90
    assert summary["has_pedestrian"] >= 0.20
    assert summary["red_light_ahead_50m"] >= 0.10
    assert summary["stopped_vehicle_ahead_60m"] >= 0.10
    assert summary["max_kinematic_error"] < 0.5
    return summary


def test_statistics_fast_sample(source: SyntheticSource) -> None:
    _check_statistics(source, range(150))


@pytest.mark.slow
def test_statistics_over_1000_seeds(source: SyntheticSource) -> None:
    _check_statistics(source, range(1000))


def test_scene_with_an_empty_vehicle_block_regression(source) -> None:
    """A seed whose placement adds an empty block of vehicles (it once left the body arrays
    with different lengths and crashed the simulation)."""
    scene = source.scene(3246709669)
    assert scene.num_agents > 0
