"""Distribution shift between datasets (the sim-to-real gap): world, map, label and input statistics.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_sim_to_real_gap.py \
        --data real=data/real paper=data/paper quickstart=data/quickstart \
        [--split test] [--shards-per-set paper=2] [--max-scenes 400] [--max-failures 5] [--out gap.md]

The first ``--data`` entry is the reference; every other dataset is compared with it. For each
quantity the table gives, per dataset, the median and the 10th/90th percentiles (``share`` for a
0/1 quantity: its mean), and per compared dataset the two-sample Kolmogorov-Smirnov statistic
(``KS``, scipy.stats.ks_2samp: 0 for equal distributions, 1 for disjoint ones; for a 0/1
quantity it is the difference of the shares) and the Wasserstein distance divided by the
reference's interquartile range (``W/IQR``; its standard deviation where the IQR is 0). Rows
are sorted by the KS against the second dataset (``--sort-by`` another), largest first.

Quantities (``unit`` column; positions relative to the ego at t0):

- ``scene/*``: the ego (speed, acceleration and yaw rate over the history, size, offset and
  heading error from its route's centerline), the agents at t0 (counts, within 30 m), the lights.
- ``agents/*``: every agent observed at t0: type shares, sizes and speeds per type, distance to
  the ego, history completeness, acceleration and yaw rate; for vehicles the offset and heading
  error to the nearest same-direction lane centerline (``lane_match``: one within 10 m, 45 deg).
- ``map/*``: within the features' ``map_radius`` of the ego: counts per polyline kind, lane
  widths, speed limits, lengths, curvature (heading change per metre at each interior vertex, of
  all lanes and of the route), vertex spacing (polyline density) per kind, connectivity (lanes
  without successor / predecessor whose end / start lies inside the radius: dead ends, missing
  connectors; neighbours; connector share).
- ``labels/*``: class shares of every valid plan and of the candidate plan, branch shares, valid
  plans per scene, per-sample shares of Risky / Critical plans.
- ``input/KIND.CHANNEL``: every channel of :func:`sparq.models.features.build_features` over its
  valid (masked) entries (the monitor channels over samples with a report); ``input_derived/*``:
  what the padding hides (kept agents and road chunks, the farthest kept chunk, chunk length).

Scene, map and road/plan inputs count once per scene group (its first failure), the rest once
per monitored scene (the first ``--max-failures`` failures of each group). ``--shards-per-set``
reads the first K shards of each set of the split (``K`` for all datasets or ``NAME=K`` for
one), in turn across the sets, until ``--max-scenes`` groups.
"""

from __future__ import annotations

import argparse
import math
import time
from collections import defaultdict
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import ks_2samp, wasserstein_distance

from sparq.config import load_conf
from sparq.dataset.manifest import iter_shard
from sparq.dataset.schema import SceneGroup
from sparq.evaluation.samples import read_manifest, samples_of
from sparq.failures import BRANCH_NAMES
from sparq.models.features import (
    AGENT_FEATURES, EGO_FEATURES, MONITOR_FEATURES, PLAN_FEATURES, ROAD_FEATURES, ROAD_KINDS, FeatureCache,
    FeatureConfig, build_features,
)
from sparq.planning.reward import CLASS_NAMES
from sparq.scene.geometry import LaneIndex, PolylineIndex, route_polyline
from sparq.scene.model import (
    AGENT_TYPES, HEADING, LANE_BOUNDARY, LENGTH, LIGHT_RED, ROAD_EDGE, VEHICLE, VX, VY, WIDTH, X, Y, Scene,
    wrap_angle,
)

NEAR = 30.0  # m: "agents within 30 m"
LANE_MATCH_OFFSET, LANE_MATCH_HEADING = 10.0, math.pi / 4  # a vehicle's nearest same-direction lane

INPUT_CHANNELS = {"ego": EGO_FEATURES, "agents": AGENT_FEATURES, "road": ROAD_FEATURES,
                  "monitor": MONITOR_FEATURES, "plans": PLAN_FEATURES}


# ---- collection ---------------------------------------------------------------------------
class Values:
    """Per-quantity values of one dataset: ``add(name, values)``, then :meth:`arrays`."""

    def __init__(self) -> None:
        self._parts: dict[str, list[np.ndarray]] = defaultdict(list)
        self.units: dict[str, str] = {}
        self.counts = {"scenes": 0, "samples": 0}

    def add(self, name: str, values, unit: str = "") -> None:
        self._parts[name].append(np.asarray(values, np.float64).reshape(-1))
        self.units.setdefault(name, unit)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.concatenate(v) for k, v in self._parts.items()}


def _segments(xy: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Segments of CSR polylines: ``(start index [S], vector [S, 2])`` of every segment whose two
    ends belong to the same polyline."""
    if len(xy) < 2:
        return np.zeros(0, np.int64), np.zeros((0, 2))
    poly = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    same = np.flatnonzero(poly[1:] == poly[:-1])
    return same, xy[same + 1] - xy[same]


def _curvature(xy: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(|heading change| per metre [V], vertex index [V])`` at every interior vertex of CSR
    polylines (zero-length segments skipped)."""
    start, vec = _segments(xy, offsets)
    length = np.hypot(vec[:, 0], vec[:, 1])
    keep = length > 1e-6
    start, vec, length = start[keep], vec[keep], length[keep]
    if len(start) < 2:
        return np.zeros(0), np.zeros(0, np.int64)
    poly = np.searchsorted(offsets, start, side="right") - 1
    nxt = poly[1:] == poly[:-1]  # consecutive kept segments of one polyline share a vertex
    h = np.arctan2(vec[:, 1], vec[:, 0])
    dh = np.abs(wrap_angle(h[1:] - h[:-1]))[nxt]
    ds = 0.5 * (length[1:] + length[:-1])[nxt]
    return dh / ds, start[1:][nxt]


def _near_polylines(xy: np.ndarray, offsets: np.ndarray, radius: float) -> np.ndarray:
    """``[B] bool``: the polyline has a vertex within ``radius`` of the origin."""
    n = len(offsets) - 1
    if n == 0 or len(xy) == 0:
        return np.zeros(n, bool)
    near_v = np.hypot(xy[:, 0], xy[:, 1]) <= radius
    poly = np.repeat(np.arange(n), np.diff(offsets))
    out = np.zeros(n, bool)
    out[poly[near_v]] = True
    return out


def _to_ego(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = np.asarray(xy, np.float64).reshape(-1, 2) - pose[:2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def _history_rates(states: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(acceleration, |yaw rate|)`` between the first and last history step of ``[..., H, 7]``."""
    span = (states.shape[-2] - 1) * dt
    speed = np.hypot(states[..., VX], states[..., VY])
    if span <= 0:
        return np.zeros(speed.shape[:-1]), np.zeros(speed.shape[:-1])
    acc = (speed[..., -1] - speed[..., 0]) / span
    yaw = np.abs(wrap_angle(states[..., -1, HEADING] - states[..., 0, HEADING])) / span
    return acc, yaw


def scene_quantities(scene: Scene, cfg: FeatureConfig, out: Values) -> None:
    """Ego, agents and lights of one (ground-truth) scene."""
    ego = scene.ego
    pose = ego[-1, [X, Y, HEADING]]
    acc, yaw = _history_rates(ego, scene.dt)
    out.add("scene/ego_speed", scene.ego_speed, "m/s")
    out.add("scene/ego_accel", acc, "m/s2")
    out.add("scene/ego_yaw_rate", yaw, "rad/s")
    out.add("scene/ego_length", ego[-1, LENGTH], "m")
    out.add("scene/ego_width", ego[-1, WIDTH], "m")
    route = route_polyline(scene.map, scene.route).points
    if len(route) >= 2:
        proj = PolylineIndex(route).project(ego[-1, :2][None])
        out.add("scene/ego_route_offset", np.abs(proj.d), "m")
        out.add("scene/ego_route_heading_error", np.abs(wrap_angle(ego[-1, HEADING] - proj.heading)), "rad")
    seen = scene.agents_valid[:, -1] if scene.num_agents else np.zeros(0, bool)
    a = scene.agents[seen, -1] if seen.any() else np.zeros((0, 7))
    dist = np.hypot(*_to_ego(a[:, :2], pose).T) if len(a) else np.zeros(0)
    out.add("scene/num_agents", len(a), "count")
    out.add("scene/agents_within_30m", int((dist <= NEAR).sum()), "count")
    out.add("scene/num_lights", len(scene.light_lane), "count")
    out.add("scene/lights_red_t0", scene.light_state[:, 0] == LIGHT_RED, "share")

    # every agent observed at t0
    types = scene.agents_type[seen]
    for t, name in enumerate(AGENT_TYPES):
        out.add(f"agents/type_{name}", types == t, "share")
    speed = np.hypot(a[:, VX], a[:, VY])
    out.add("agents/speed", speed, "m/s")
    out.add("agents/stationary", speed < 0.5, "share")
    out.add("agents/distance", dist, "m")
    out.add("agents/length", a[:, LENGTH], "m")
    out.add("agents/width", a[:, WIDTH], "m")
    for t, name in enumerate(AGENT_TYPES):
        k = types == t
        out.add(f"agents/{name}_length", a[k, LENGTH], "m")
        out.add(f"agents/{name}_width", a[k, WIDTH], "m")
        if name != "static":
            out.add(f"agents/{name}_speed", speed[k], "m/s")
    out.add("agents/history_valid", scene.agents_valid[seen].mean(axis=1) if seen.any() else [], "share")
    full = scene.agents_valid[seen].all(axis=1) if seen.any() else np.zeros(0, bool)
    acc, yaw = _history_rates(scene.agents[seen][full], scene.dt) if full.any() else ([], [])
    out.add("agents/accel", acc, "m/s2")
    out.add("agents/yaw_rate", yaw, "rad/s")
    veh = types == VEHICLE
    if veh.any():
        match = LaneIndex(scene.map).lookup(a[veh, :2], a[veh, HEADING], max_offset=LANE_MATCH_OFFSET,
                                            max_heading_error=LANE_MATCH_HEADING, require_inside=False)
        found = match.lane >= 0
        out.add("agents/vehicle_lane_match", found, "share")
        out.add("agents/vehicle_lane_offset", np.abs(match.d[found]), "m")
        out.add("agents/vehicle_lane_heading_error", match.heading_error[found], "rad")


def map_quantities(scene: Scene, cfg: FeatureConfig, out: Values) -> None:
    """The map within ``cfg.map_radius`` of the ego."""
    m, R = scene.map, cfg.map_radius
    pose = scene.ego[-1, [X, Y, HEADING]]
    lane_xy = _to_ego(m.lane_xy, pose)
    near = _near_polylines(lane_xy, m.lane_offsets, R)
    line_xy = _to_ego(m.line_xy, pose)
    near_line = _near_polylines(line_xy, m.line_offsets, R)
    cw_xy = _to_ego(m.crosswalk_xy, pose)
    near_cw = _near_polylines(cw_xy, m.crosswalk_offsets, R)
    near_area = _near_polylines(_to_ego(m.area_xy, pose), m.area_offsets, R)
    stop = _to_ego(m.stop_line_xy.reshape(-1, 2), pose).reshape(-1, 2, 2)
    near_stop = (np.hypot(stop[..., 0], stop[..., 1]) <= R).any(axis=1)
    out.add("map/lanes_near", near.sum(), "count")
    out.add("map/road_edges_near", (near_line & (m.line_type == ROAD_EDGE)).sum(), "count")
    out.add("map/lane_boundaries_near", (near_line & (m.line_type == LANE_BOUNDARY)).sum(), "count")
    out.add("map/crosswalks_near", near_cw.sum(), "count")
    out.add("map/areas_near", near_area.sum(), "count")
    out.add("map/stop_lines_near", near_stop.sum(), "count")
    out.add("map/lane_width", m.lane_width[near], "m")
    on_route = np.unique(scene.route)
    out.add("map/route_lane_width", m.lane_width[on_route[near[on_route]]], "m")
    out.add("map/lane_speed_limit", m.lane_speed_limit[near], "m/s")
    out.add("map/lane_connector", m.lane_is_connector[near], "share")
    start, vec = _segments(m.lane_xy, m.lane_offsets)
    seg_len = np.hypot(vec[:, 0], vec[:, 1])
    lane_of_seg = np.searchsorted(m.lane_offsets, start, side="right") - 1
    lane_len = np.bincount(lane_of_seg, seg_len, minlength=m.num_lanes)
    out.add("map/lane_length", lane_len[near], "m")
    v_near = np.hypot(lane_xy[:, 0], lane_xy[:, 1]) <= R
    out.add("map/lane_vertex_spacing", seg_len[v_near[start]], "m")
    kappa, vi = _curvature(m.lane_xy, m.lane_offsets)
    out.add("map/lane_curvature", kappa[v_near[vi]], "1/m")
    route = route_polyline(m, scene.route).points
    if len(route) >= 3:
        rk, rv = _curvature(route, np.array([0, len(route)]))
        r_near = np.hypot(*_to_ego(route, pose).T) <= R
        out.add("map/route_curvature", rk[r_near[rv]], "1/m")
        out.add("map/route_length", float(np.hypot(*np.diff(route, axis=0).T).sum()), "m")
    for t, name in ((ROAD_EDGE, "road_edge"), (LANE_BOUNDARY, "lane_boundary")):
        s, v = _segments(m.line_xy, m.line_offsets)
        poly = np.searchsorted(m.line_offsets, s, side="right") - 1
        k = (m.line_type[poly] == t) & (np.hypot(*line_xy[s].T) <= R)
        out.add(f"map/{name}_vertex_spacing", np.hypot(v[k, 0], v[k, 1]), "m")
    # connectivity: a lane end (start) inside the radius without a successor (predecessor)
    first, last = m.lane_offsets[:-1], m.lane_offsets[1:] - 1
    n_succ, n_pred = np.diff(m.lane_succ_offsets), np.diff(m.lane_pred_offsets)
    end_in = np.hypot(*lane_xy[last].T) <= R
    start_in = np.hypot(*lane_xy[first].T) <= R
    out.add("map/lane_dead_end", n_succ[end_in] == 0, "share")
    out.add("map/lane_no_predecessor", n_pred[start_in] == 0, "share")
    out.add("map/lane_successors", n_succ[near], "count")
    out.add("map/lane_has_left", m.lane_left[near] >= 0, "share")
    out.add("map/lane_has_right", m.lane_right[near] >= 0, "share")


def label_quantities(group: SceneGroup, max_failures: int | None, out: Values) -> None:
    lab, mask = group.labels, np.asarray(group.plans.mask, bool)
    K = group.num_failures if max_failures is None else min(group.num_failures, max_failures)
    cls = np.asarray(lab["cls"][:K], np.int64)
    out.add("labels/valid_plans", mask.sum(), "count")
    valid_cls = cls[:, mask]
    cand = cls[np.arange(K), np.asarray(lab["candidate"][:K], np.int64)]
    for c, name in enumerate(CLASS_NAMES):
        out.add(f"labels/plan_{name}", valid_cls == c, "share")
        out.add(f"labels/candidate_{name}", cand == c, "share")
        if c:
            out.add(f"labels/{name}_share_per_sample", (valid_cls == c).mean(axis=1), "share")
    branch = np.asarray(lab["branch"][:K])
    for b, name in BRANCH_NAMES.items():
        out.add(f"labels/branch_{name}", branch == b, "share")


def _add_channels(kind: str, x: np.ndarray, out: Values) -> None:
    for c, name in enumerate(INPUT_CHANNELS[kind]):
        out.add(f"input/{kind}.{name}", x[:, c], "scaled")


def feature_quantities(feats: Mapping[str, np.ndarray], first: bool, cfg: FeatureConfig, out: Values) -> None:
    """Input channels of one sample over their valid entries; road and plans only for the
    ``first`` sample of a group (a group's samples share them, but for the gap channels)."""
    _add_channels("ego", feats["ego"][feats["ego_mask"]], out)
    _add_channels("agents", feats["agents"][feats["agents_mask"]], out)
    mon = feats["monitor"]
    if mon[-1] >= 0.5:
        _add_channels("monitor", mon[None], out)
    else:
        out.add("input/monitor.valid", 0.0, "scaled")
    kept = feats["agents_mask"].any(axis=1)
    out.add("input_derived/agents_kept", kept.sum(), "count")
    if not first:
        return
    road, rmask = feats["road"], feats["road_mask"]
    _add_channels("road", road[rmask], out)
    chunk = rmask.any(axis=1)
    out.add("input_derived/road_chunks_kept", chunk.sum(), "count")
    xy = road[..., :2].astype(np.float64) * cfg.position_scale
    dist = np.where(rmask, np.hypot(xy[..., 0], xy[..., 1]), np.inf).min(axis=1)
    out.add("input_derived/road_farthest_chunk", dist[chunk].max() if chunk.any() else 0.0, "m")
    seg = np.hypot(*np.diff(xy, axis=1).transpose(2, 0, 1)) * (rmask[:, 1:] & rmask[:, :-1])
    out.add("input_derived/road_chunk_length", seg.sum(axis=1)[chunk], "m")
    lane_chunk = chunk & (road[:, 0, 4 + ROAD_KINDS.index("lane")] > 0.5)
    out.add("input_derived/road_chunk_length_lane", seg.sum(axis=1)[lane_chunk], "m")
    pm = feats["plans_mask"]
    _add_channels("plans", feats["plans"][pm].reshape(-1, len(PLAN_FEATURES)), out)


def collect(groups: Iterable[SceneGroup], cfg: FeatureConfig, max_failures: int | None = 5) -> Values:
    """Every quantity of the scene groups (see the module docstring)."""
    out = Values()
    for group in groups:
        scene_quantities(group.scene, cfg, out)
        map_quantities(group.scene, cfg, out)
        label_quantities(group, max_failures, out)
        cache = FeatureCache()
        for k, s in enumerate(samples_of(group, max_failures)):
            feats = build_features(s.perceived_scene, s.report, s.plans, cfg, cache)
            feature_quantities(feats, k == 0, cfg, out)
            out.counts["samples"] += 1
        out.counts["scenes"] += 1
    return out


# ---- reading ------------------------------------------------------------------------------
def select_shards(data_dir: str | Path, split: str, shards_per_set: int | None) -> list[dict]:
    """The manifest entries of ``split``: the first ``shards_per_set`` of each set (all: None),
    in turn across the sets (set A's first, set B's first, A's second, ...)."""
    entries = [s for s in read_manifest(data_dir)["shards"] if s["split"] == split]
    if not entries:
        raise ValueError(f"{data_dir}: the manifest lists no shard of split {split!r}")
    by_set: dict[str, list[dict]] = defaultdict(list)
    for e in entries:
        by_set[str(e.get("set", ""))].append(e)
    lists = [v if shards_per_set is None else v[:shards_per_set] for v in by_set.values()]
    return [lst[i] for i in range(max(map(len, lists))) for lst in lists if i < len(lst)]


def read_dataset(data_dir: str | Path, split: str = "test", shards_per_set: int | None = None,
                 max_scenes: int | None = None) -> Iterator[SceneGroup]:
    n = 0
    for e in select_shards(data_dir, split, shards_per_set):
        for group in iter_shard(Path(data_dir) / e["path"], record=e):
            if max_scenes is not None and n >= max_scenes:
                return
            n += 1
            yield group


# ---- comparison ---------------------------------------------------------------------------
def _binary(x: np.ndarray) -> bool:
    return bool(np.all((x == 0) | (x == 1)))


def shift(ref: np.ndarray, other: np.ndarray) -> tuple[float, float]:
    """``(KS statistic, Wasserstein distance / reference IQR)``; NaN where either is empty."""
    if len(ref) == 0 or len(other) == 0:
        return math.nan, math.nan
    ks = float(ks_2samp(ref, other).statistic)
    q1, q3 = np.percentile(ref, [25, 75])
    tiny = 1e-9 * max(1.0, float(np.max(np.abs(ref))), float(np.max(np.abs(other))))
    scale = float(q3 - q1)
    if scale <= tiny:  # a (nearly) constant reference: the spread of both samples together
        scale = float(np.std(np.concatenate([ref, other])))
    w = float(wasserstein_distance(ref, other))
    if scale <= tiny:
        return ks, 0.0 if w <= tiny else math.inf
    return ks, w / scale


@dataclass(frozen=True)
class Row:
    name: str
    unit: str
    summary: dict[str, tuple[int, float, float, float, float, bool]]  # n, mean, p10, median, p90, binary
    ks: dict[str, float]
    w_iqr: dict[str, float]


def _summary(x: np.ndarray, binary: bool) -> tuple[int, float, float, float, float, bool]:
    if len(x) == 0:
        return 0, math.nan, math.nan, math.nan, math.nan, binary
    p10, p50, p90 = np.percentile(x, [10, 50, 90])
    return len(x), float(x.mean()), float(p10), float(p50), float(p90), binary


def compare(values: Mapping[str, Mapping[str, np.ndarray]], units: Mapping[str, str] | None = None,
            sort_by: str | None = None) -> list[Row]:
    """One :class:`Row` per quantity (of any dataset): per-dataset summaries and the shift of
    every dataset after the first against the first, sorted by the shift of ``sort_by``
    (default: the second dataset) largest first, rows without a KS last."""
    names = list(values)
    ref_name, others = names[0], names[1:]
    sort_by = sort_by or (others[0] if others else ref_name)
    empty = np.zeros(0)
    rows = []
    for q in sorted(set().union(*(v.keys() for v in values.values()))):
        xs = {d: values[d].get(q, empty) for d in names}
        binary = all(_binary(x) for x in xs.values())
        ks, w = {}, {}
        for d in others:
            ks[d], w[d] = shift(xs[ref_name], xs[d])
        rows.append(Row(q, (units or {}).get(q, ""), {d: _summary(x, binary) for d, x in xs.items()}, ks, w))

    def key(r: Row) -> tuple:
        k = r.ks.get(sort_by, 0.0)
        wi = r.w_iqr.get(sort_by, 0.0)
        return (math.isnan(k), -(0.0 if math.isnan(k) else k), -(0.0 if math.isnan(wi) else wi), r.name)
    return sorted(rows, key=key)


def _g(v: float) -> str:
    if math.isnan(v):
        return "-"
    if math.isinf(v):
        return "inf"
    return "0" if abs(v) < 1e-9 else f"{v:.3g}"


def markdown(rows: Sequence[Row], names: Sequence[str]) -> str:
    ref = names[0]
    head = ["quantity", "unit"]
    for d in names:
        head.append(f"{d}: median [p10, p90]")
        if d != ref:
            head += [f"KS {d}", f"W/IQR {d}"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    for r in rows:
        cells = [r.name, r.unit]
        for d in names:
            n, mean, p10, p50, p90, binary = r.summary[d]
            if n == 0:
                cells.append("(none)")
            elif binary:
                cells.append(f"share {mean:.3f}")
            else:
                cells.append(f"{_g(p50)} [{_g(p10)}, {_g(p90)}]")
            if d != ref:
                cells += [_g(r.ks[d]), _g(r.w_iqr[d])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---- command line -------------------------------------------------------------------------
def _named(entries: Sequence[str], what: str) -> dict[str, str]:
    out = {}
    for e in entries:
        if "=" not in e:
            raise SystemExit(f"{what}: expected NAME=VALUE, got {e!r}")
        k, v = e.split("=", 1)
        out[k] = v
    return out


def _per_dataset(entries: Sequence[str], names: Sequence[str]) -> dict[str, int | None]:
    """``K`` (every dataset) and ``NAME=K`` (one) -> {name: K or None}."""
    default: int | None = None
    out: dict[str, int | None] = {}
    for e in entries:
        if "=" in e:
            k, v = e.split("=", 1)
            if k not in names:
                raise SystemExit(f"--shards-per-set: no dataset named {k!r} (have {list(names)})")
            out[k] = int(v)
        else:
            default = int(e)
    return {n: out.get(n, default) for n in names}


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", nargs="+", required=True, metavar="NAME=DIR",
                    help="datasets (the first is the reference)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--shards-per-set", nargs="*", default=[], metavar="K|NAME=K",
                    help="read the first K shards of each set (default: all)")
    ap.add_argument("--max-scenes", type=int, default=None, help="scene groups per dataset at most")
    ap.add_argument("--max-failures", type=int, default=5, help="failures (monitored scenes) per group")
    ap.add_argument("--features", default="model/features/default", help="feature config (conf/ path)")
    ap.add_argument("--sort-by", default=None, help="dataset whose KS orders the rows (default: the second)")
    ap.add_argument("--out", type=Path, default=None, help="also write the tables to this markdown file")
    args = ap.parse_args(argv)

    data = _named(args.data, "--data")
    names = list(data)
    if args.sort_by is not None and args.sort_by not in names[1:]:
        raise SystemExit(f"--sort-by: {args.sort_by!r} is not a compared dataset ({names[1:]})")
    shards = _per_dataset(args.shards_per_set, names)
    cfg = FeatureConfig.from_conf(load_conf(args.features))
    values, units, info = {}, {}, []
    for name, d in data.items():
        t = time.perf_counter()
        v = collect(read_dataset(d, args.split, shards[name], args.max_scenes), cfg, args.max_failures)
        values[name] = v.arrays()
        units.update(v.units)
        info.append(f"- {name}: `{d}` split {args.split}, {v.counts['scenes']} scenes, {v.counts['samples']} "
                    f"monitored scenes (shards per set: {shards[name] or 'all'}), {time.perf_counter() - t:.1f} s")
    rows = compare(values, units, args.sort_by)
    text = "\n".join([f"Distribution shift against `{names[0]}` (sorted by the KS of "
                      f"`{args.sort_by or (names[1] if len(names) > 1 else names[0])}`):", "", *info, "",
                      markdown(rows, names)])
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
