"""Label correctness checked against exact geometry (shapely), on synthetic and real-log scenes:

- the drivable-area raster has no off-road pinholes: no cell marked off-road has its centre
  within 5 mm of the exact union of lane strips and areas (and no cell marked on-road lies
  farther than ``raster_pad`` from it);
- the rear-end waiver (SPEC 6.1) never makes a plan collision-free through a contact whose agent
  was not in the ego's path: every waived contact is, at its first step, behind the ego's rear
  edge, within the heading bound and within ``rear_end_max_lateral_offset`` of the ego's axis.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import shapely

from sparq.config import load_conf
from sparq.planning.labeller import Labeller, default_config
from sparq.planning.predict import predict_agents
from sparq.planning.reward import SAFE
from sparq.planning.rules import EgoFootprints, OFFROAD, agent_sizes, collision_per_agent, drivable_area_for
from sparq.planning.tree import TreeConfig, build_tree
from sparq.scene.geometry import lane_polygon
from sparq.scene.model import LENGTH, WIDTH, Scene

CFG = default_config()
TREE = TreeConfig.from_conf(load_conf("planner/tree"))
NEAR = 0.005  # m: an off-road cell centre this close to the exact union is a pinhole


@pytest.fixture(scope="module")
def synthetic():
    from sparq.scenes.synthetic import SyntheticSource
    return SyntheticSource.from_conf(load_conf("generator/synthetic"))


@pytest.fixture(scope="module")
def real_scenes(scenarionet_dir):
    from sparq.scenes.scenarionet import ScenarioNetSource
    src = ScenarioNetSource.from_conf(load_conf("generator/scenarionet", paths=[str(scenarionet_dir)]))
    return [src.scene(i).to_ego_frame() for i in range(len(src))]


def exact_union(m, lo: np.ndarray, hi: np.ndarray) -> shapely.Geometry:
    """The exact union of the map's lane strips and areas, within the rectangle ``[lo, hi]``."""
    def near(p: np.ndarray, reach: float) -> bool:
        return bool(np.all(p.min(axis=0) - reach <= hi) and np.all(p.max(axis=0) + reach >= lo))

    polys = [shapely.Polygon(lane_polygon(m.lane(i), m.lane_width[i])) for i in range(m.num_lanes)
             if near(m.lane(i), m.lane_width[i])]
    polys += [shapely.Polygon(p) for p in m.polylines("area") if len(p) >= 3 and near(p, 0.0)]
    union = shapely.union_all([shapely.make_valid(p) for p in polys])
    return shapely.clip_by_rect(union, *lo, *hi)


def raster_errors(scene: Scene, plans, cfg=CFG) -> tuple[int, int, int]:
    """(off-road cells within NEAR of the exact union, on-road cells farther than the pad from
    it, cells) of the raster the labels of ``plans`` read. Distances by exact buffers of the
    union (a round buffer's chords err inwards by < 1e-5 of its radius: the test for "within
    NEAR" takes NEAR, the test for "beyond the pad" takes the pad + 0.1 mm)."""
    traj = plans.traj[plans.mask]
    area = drivable_area_for(scene.map, traj, float(scene.ego[-1, LENGTH]), float(scene.ego[-1, WIDTH]), cfg.rules)
    nx, ny = area.n
    h = area.resolution
    gx, gy = np.meshgrid(area.origin[0] + (np.arange(nx) + 0.5) * h, area.origin[1] + (np.arange(ny) + 0.5) * h,
                         indexing="ij")
    union = exact_union(scene.map, area.lo - 1.0, area.hi + 1.0)
    near, far = union.buffer(NEAR, quad_segs=64), union.buffer(cfg.rules.raster_pad + 1e-4, quad_segs=64)
    shapely.prepare(near)
    shapely.prepare(far)
    off = ~area.inside
    pinholes = shapely.intersects_xy(near, gx[off], gy[off])
    grown = ~shapely.intersects_xy(far, gx[~off], gy[~off])
    return int(pinholes.sum()), int(grown.sum()), int(nx * ny)


def scenes_of_family(src, families: set[str], count: int, start: int = 0) -> list[Scene]:
    out, seed = [], start
    while len(out) < count:
        sc = src.scene(seed)
        if sc.log_id in families:
            out.append(sc.to_ego_frame())
        seed += 1
    return out


@pytest.mark.parametrize("families", [{"curved"}, {"intersection4", "intersection_t"}, {"merge"}])
def test_no_pinholes_on_synthetic_maps(synthetic, families):
    for sc in scenes_of_family(synthetic, families, 3):
        pinholes, grown, cells = raster_errors(sc, build_tree(sc, TREE))
        assert cells > 10000
        assert pinholes == 0, f"{sc.log_id} seed {sc.seed}: {pinholes} off-road cells within {NEAR} m of the road"
        assert grown == 0, f"{sc.log_id} seed {sc.seed}: {grown} on-road cells beyond the pad"


def check_real_rasters(scenes: list[Scene]) -> None:
    bad = {}
    for sc in scenes:
        pinholes, grown, _ = raster_errors(sc, build_tree(sc, TREE))
        assert grown == 0, (sc.log_id, sc.time_index, grown)
        if pinholes:
            bad[(sc.log_id, sc.time_index)] = pinholes
    assert not bad, f"off-road cells within {NEAR} m of the road: {bad}"


def test_no_pinholes_on_real_logs(real_scenes):
    check_real_rasters(real_scenes[::3])


@pytest.mark.slow
def test_no_pinholes_on_all_real_log_scenes(real_scenes):
    check_real_rasters(real_scenes)


def test_curved_road_sliver_plan_is_safe(synthetic):
    # synthetic seed 54 (curved road), plan 116: a sub-millimetre sliver between two lane strips
    # used to be a whole off-road cell at the front-left corner's step 35 (offroad -0.016 m,
    # R 170.2, Risky); its exact margin there is 3.55 m
    sc = synthetic.scene(54).to_ego_frame()
    assert sc.log_id == "curved"
    plans = build_tree(sc, TREE)
    lab = Labeller(sc, plans, CFG).labels()
    assert lab.robustness[116, OFFROAD] > 2.0
    assert lab.reward[116] > 225.0 and lab.cls[116] == SAFE


# ---- the rear-end waiver ---------------------------------------------------------------------
def boxes(x: np.ndarray, y: np.ndarray, heading: np.ndarray, length: float, width: float) -> np.ndarray:
    """shapely polygons of boxes (centres, headings ``[T]``)."""
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    lx = 0.5 * length * np.array([1.0, -1.0, -1.0, 1.0])
    ly = 0.5 * width * np.array([1.0, 1.0, -1.0, -1.0])
    return shapely.polygons(np.stack([x[:, None] + c * lx - s * ly, y[:, None] + s * lx + c * ly], axis=-1))


def waived_contacts(scene: Scene, plans, cfg=CFG) -> list[tuple[int, int, float, float, float]]:
    """(plan, agent, along, lateral, heading difference) at the first contact (exact shapely
    boxes) of every contact that the labels (settings ``cfg``) waive on a collision-free plan."""
    traj = plans.traj[plans.mask]
    fut = predict_agents(scene, cfg.predictor)
    sizes, active = agent_sizes(scene)
    length, width = float(scene.ego[-1, LENGTH]), float(scene.ego[-1, WIDTH])
    ego = EgoFootprints.from_traj(traj, length, width)
    cols = collision_per_agent(ego, fut, sizes, cfg.rules, active)
    strict = collision_per_agent(ego, fut, sizes, dataclasses.replace(cfg.rules, ignore_rear_end=False), active)
    free = cols.min(axis=1, initial=cfg.rules.clip) > 0
    out = []
    for n, a in zip(*np.nonzero(free[:, None] & (strict <= 0))):
        e = traj[n, 1:]
        eg = boxes(e[:, 0], e[:, 1], e[:, 2], length, width)
        ag = boxes(fut[a, :, 0], fut[a, :, 1], fut[a, :, 2], sizes[a, 0], sizes[a, 1])
        touch = shapely.intersects(eg, ag)
        assert touch.any(), (n, a)
        t = int(np.argmax(touch))
        c, s = np.cos(e[t, 2]), np.sin(e[t, 2])
        dx, dy = fut[a, t, 0] - e[t, 0], fut[a, t, 1] - e[t, 1]
        dh = (fut[a, t, 2] - e[t, 2] + np.pi) % (2 * np.pi) - np.pi
        out.append((int(n), int(a), float(c * dx + s * dy), float(c * dy - s * dx), float(dh)))
    return out


def check_waivers(scenes: list[Scene], cfg=CFG) -> int:
    """Assert that every contact waived by labels with settings ``cfg`` meets the shipped
    waiver's conditions; the number of waived contacts."""
    rules, total = CFG.rules, 0
    for sc in scenes:
        length = float(sc.ego[-1, LENGTH])
        for n, a, along, lateral, dh in waived_contacts(sc, build_tree(sc, TREE), cfg):
            where = f"{sc.source} {sc.log_id} seed {sc.seed} t {sc.time_index}, plan {n}, agent {a}"
            assert abs(lateral) <= rules.rear_end_max_lateral_offset + 1e-9, f"{where}: lateral {lateral:.3f} m"
            assert along < -length / 2 + 1e-9, f"{where}: along {along:.3f} m"
            assert abs(dh) < rules.rear_end_max_heading_diff + 1e-9, f"{where}: heading {dh:.3f}"
            total += 1
    return total


def test_waived_contacts_are_in_the_ego_path_on_synthetic_scenes(synthetic):
    scenes = [synthetic.scene(s).to_ego_frame() for s in range(20)]
    assert check_waivers(scenes) > 0
    # the check catches the waiver without the lateral bound (cut-ins waived)
    unbounded = dataclasses.replace(CFG, rules=dataclasses.replace(CFG.rules, rear_end_max_lateral_offset=1e9))
    with pytest.raises(AssertionError, match="lateral"):
        check_waivers(scenes, unbounded)


def test_waived_contacts_are_in_the_ego_path_on_real_logs(real_scenes):
    check_waivers(real_scenes[::6])


@pytest.mark.slow
def test_waived_contacts_are_in_the_ego_path_on_300_synthetic_scenes(synthetic):
    assert check_waivers([synthetic.scene(s).to_ego_frame() for s in range(300)]) > 0


@pytest.mark.slow
def test_waived_contacts_are_in_the_ego_path_on_all_real_log_scenes(real_scenes):
    check_waivers(real_scenes)
