"""Conversion of a ScenarioNet log's ``map_features`` into SPARQ's :class:`MapData`.

What comes from where (every tolerance is a key of ``conf/generator/scenarionet.yaml``, ``map``):

- **Lanes**: features whose type is in ``lane_types``; centerlines (x, y only: the third column
  is z for Waymo and a yaw angle for nuScenes) resampled to ``lane_spacing``. Lanes shorter than
  ``min_lane_length`` are dropped and the links through them bridged.
- **Width**: Waymo's per-point ``width`` (distances to the left/right boundary; median of their
  sum); else lateral probes from the centerline to the lane ``polygon`` (nuScenes, nuPlan;
  median of left + right hit distances); else the mean width of linked lanes (predecessors,
  successors, neighbours; nuScenes lane connectors have no polygon); else ``default_lane_width``.
  Widths are clipped to ``[min_lane_width, max_lane_width]``.
- **Speed limit**: ``speed_limit_mps``, ``speed_limit_mph`` (Waymo's original field) or
  ``speed_limit_kmh``, converted to m/s; ``default_speed_limit`` where absent, zero, above
  ``max_speed_limit``, or for datasets in ``speed_limit_ignore_datasets`` (the nuScenes converter
  writes a placeholder 100 km/h on lane connectors).
- **Intersection connector**: type in ``connector_types`` (ScenarioNet's newer nuScenes converter
  marks lane connectors ``LANE_SURFACE_UNSTRUCTURE``), Waymo's ``interpolating`` flag, or (older
  nuScenes conversions) no polygon in a log whose other lanes have one. nuPlan conversions carry
  no such information: their connectors are not flagged.
- **Successors/predecessors**: the log's ``exit_lanes``/``entry_lanes`` (Waymo, newer nuScenes);
  inferred where the log has none: B succeeds A when A's end lies within ``connect_distance`` of
  B's start and the heading changes by at most ``connect_heading`` at the joint.
- **Left/right neighbours**: the log's ``left_neighbor``/``right_neighbor`` (Waymo: the one with
  the longest shared stretch; plain id lists: the nearest); inferred where the log has none: the
  nearest lane, on each side, whose centerline passes the lane's midpoint at a lateral offset of
  ``neighbour_min_offset`` .. ``neighbour_max_offset`` times the two lanes' mean width with a
  heading within ``neighbour_heading``.
- **Road lines**: ``ROAD_LINE_*`` features are lane boundaries, ``ROAD_EDGE_*`` road edges, and so
  are the drivable-area outlines that the nuScenes/nuPlan converters store as white lines with
  ids ``boundary_<n>`` (``road_edge_id_prefixes``). Resampled to ``line_spacing`` (null: as
  logged): the logs draw lines every ~0.5 m, the synthetic maps (and the features' densifying)
  every 1 m, and a road chunk of the features holds a fixed number of points, so at the logged
  density a chunk covers half the road and a dense map fills the chunk budget at half the range.
- **Crosswalks**: ``CROSSWALK`` polygons. **Areas** (extra drivable surface): lane polygons
  (``lane_polygons_as_areas``) and polygon features of ``area_types`` (Waymo driveways).
- **Stop lines**: SPARQ puts a stop line at the *end* of the lane it controls. ScenarioNet's lights
  (and Waymo's stop signs) name the lane that *starts* at the stop point (Waymo: the lane entering
  the intersection; nuPlan: the lane connector), so the stop line goes across the end of each
  predecessor of that lane, and those predecessors (the approach lanes) carry the light.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from sparq.scene.geometry import cumulative_length, resample_polyline
from sparq.scene.model import LANE_BOUNDARY, NO_LANE, ROAD_EDGE, MapData, wrap_angle
from sparq.scenes.scenarionet.config import MapSettings
from sparq.scenes.scenarionet.reader import ScenarioFormatError

_MPH = 0.44704  # m/s per mph
_KMH = 1.0 / 3.6  # m/s per km/h


@dataclass(frozen=True, eq=False)
class LogMap:
    """A converted map plus what the scene builder needs to resolve lights and routes."""

    map: MapData
    lane_ids: tuple[str, ...]  # raw feature id of each lane index
    lane_length: np.ndarray  # [L] m
    start_heading: np.ndarray  # [L] rad
    end_heading: np.ndarray  # [L] rad
    straightest: np.ndarray  # [L] successor with the smallest heading change, or -1
    # controlled raw lane id -> [(approach lane index, heading change into the controlled lane)]
    approaches: dict[str, list[tuple[int, float]]]
    stats: dict[str, int] = field(default_factory=dict)

    def approach_lanes(self, controlled: str) -> list[tuple[int, float]]:
        return self.approaches.get(str(controlled), [])


@dataclass
class _RawLane:
    fid: str
    xy: np.ndarray  # [P, 2] raw centerline
    feat: dict
    length: float


def _xy(a: object) -> np.ndarray:
    p = np.asarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 2:
        return np.zeros((0, 2))
    p = p[:, :2]
    return p[np.all(np.isfinite(p), axis=1)]


def _open_ring(p: np.ndarray) -> np.ndarray:
    if len(p) >= 2 and np.allclose(p[0], p[-1]):
        return p[:-1]
    return p


def _end_headings(poly: np.ndarray) -> tuple[float, float]:
    d0, d1 = poly[1] - poly[0], poly[-1] - poly[-2]
    return float(np.arctan2(d0[1], d0[0])), float(np.arctan2(d1[1], d1[0]))


def polygon_width(center: np.ndarray, polygon: np.ndarray, probe: float) -> float | None:
    """Median lane width (m) measured by lateral probes from the centerline vertices to the
    polygon boundary (nearest left hit + nearest right hit, each within ``probe``); vertices
    outside the polygon (odd/even crossing count of the left probe) are left out. ``None`` when
    no vertex has hits on both sides."""
    ring = _open_ring(polygon)
    if len(ring) < 3 or len(center) < 2:
        return None
    tang = np.gradient(center, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-12)
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)  # [P, 2], to the left
    q0, edge = ring, np.roll(ring, -1, axis=0) - ring  # [E, 2]
    w = q0[None] - center[:, None]  # [P, E, 2]
    denom = normal[:, None, 0] * edge[None, :, 1] - normal[:, None, 1] * edge[None, :, 0]
    ok = np.abs(denom) > 1e-12
    denom = np.where(ok, denom, 1.0)
    t = (w[..., 0] * edge[None, :, 1] - w[..., 1] * edge[None, :, 0]) / denom  # along the probe
    u = (w[..., 0] * normal[:, None, 1] - w[..., 1] * normal[:, None, 0]) / denom  # along the edge
    hit = ok & (u >= 0.0) & (u < 1.0)
    left = np.where(hit & (t > 0), t, np.inf)
    right = np.where(hit & (t < 0), -t, np.inf)
    inside = (np.sum(hit & (t > 0), axis=1) % 2) == 1  # ray casting over the whole left ray
    width = left.min(axis=1) + right.min(axis=1)
    good = inside & (left.min(axis=1) <= probe) & (right.min(axis=1) <= probe)
    return float(np.median(width[good])) if good.any() else None


def _speed_limit(feat: dict, dataset: str, cfg: MapSettings) -> float | None:
    if dataset in cfg.speed_limit_ignore_datasets:
        return None
    for key, factor in (("speed_limit_mps", 1.0), ("speed_limit_mph", _MPH), ("speed_limit_kmh", _KMH)):
        v = feat.get(key)
        if v is None:
            continue
        try:
            v = float(v) * factor
        except (TypeError, ValueError):
            continue
        if np.isfinite(v) and 0.0 < v <= cfg.max_speed_limit:
            return v
        return None
    return None


def _log_width(feat: dict) -> float | None:
    w = feat.get("width")
    if w is None:
        return None
    w = np.asarray(w, dtype=np.float64)
    if w.ndim == 0:
        return float(w) if np.isfinite(w) and w > 0 else None
    s = w.reshape(len(w), -1).sum(axis=1)
    s = s[np.isfinite(s) & (s > 0)]
    return float(np.median(s)) if len(s) else None


def _ids(v: object) -> list[str]:
    if v is None:
        return []
    if isinstance(v, (str, int, np.integer)):
        return [str(v)]
    return [str(x) for x in v]


def _log_neighbour(entries: object, lane: int, lanes: list[np.ndarray], index: dict[str, int]) -> int:
    """The lane's neighbour on one side from the log: Waymo's entries (dicts with index ranges)
    give the one sharing the longest stretch; plain id lists (newer nuPlan conversions list every
    lane of the block on that side) give the one nearest to the lane's midpoint."""
    best, best_key = NO_LANE, None
    mid = lanes[lane][len(lanes[lane]) // 2]
    for e in entries or []:
        fid = str(e["feature_id"]) if isinstance(e, dict) and "feature_id" in e else (
            None if isinstance(e, dict) else str(e))
        if fid is None or fid not in index or index[fid] == lane:
            continue
        if isinstance(e, dict):
            try:
                key = -(int(e.get("self_end_index", 0)) - int(e.get("self_start_index", 0)))
            except (TypeError, ValueError):
                key = 0
        else:
            key = float(np.min(np.linalg.norm(lanes[index[fid]] - mid, axis=1)))
        if best_key is None or key < best_key:
            best, best_key = index[fid], key
    return best


def infer_successors(starts: np.ndarray, ends: np.ndarray, start_heading: np.ndarray,
                     end_heading: np.ndarray, max_distance: float, max_turn: float) -> list[list[int]]:
    """B succeeds A when A's end is within ``max_distance`` of B's start and the heading turns by
    at most ``max_turn`` at the joint."""
    L = len(starts)
    succ: list[list[int]] = [[] for _ in range(L)]
    if L == 0:
        return succ
    hits = cKDTree(starts).query_ball_point(ends, r=max_distance)
    for a, cand in enumerate(hits):
        for b in sorted(cand):
            if b != a and abs(float(wrap_angle(start_heading[b] - end_heading[a]))) <= max_turn:
                succ[a].append(b)
    return succ


def infer_neighbours(lanes: list[np.ndarray], width: np.ndarray, cfg: MapSettings) -> tuple[np.ndarray, np.ndarray]:
    """Left/right neighbour of each lane, judged at the lane's midpoint (see module docstring)."""
    L = len(lanes)
    left = np.full(L, NO_LANE, np.int64)
    right = np.full(L, NO_LANE, np.int64)
    if L < 2:
        return left, right
    xy = np.concatenate(lanes)
    off = np.concatenate([[0], np.cumsum([len(p) for p in lanes])])
    vertex_lane = np.repeat(np.arange(L), np.diff(off))
    tree = cKDTree(xy)
    reach = cfg.neighbour_max_offset * float(np.max(width)) + cfg.lane_spacing
    for a, p in enumerate(lanes):
        cum = cumulative_length(p)
        s_mid = cum[-1] / 2
        k = int(np.clip(np.searchsorted(cum, s_mid) - 1, 0, len(p) - 2))
        t = (s_mid - cum[k]) / max(cum[k + 1] - cum[k], 1e-12)
        mid = p[k] + t * (p[k + 1] - p[k])
        h_a = np.arctan2(*(p[k + 1] - p[k])[::-1])
        cand = np.unique(vertex_lane[tree.query_ball_point(mid, r=reach)])
        cand = cand[cand != a]
        if len(cand) == 0:
            continue
        segs = np.concatenate([np.arange(off[b], off[b + 1] - 1) for b in cand])
        seg_lane = vertex_lane[segs]
        A, B = xy[segs], xy[segs + 1]
        ab = B - A
        l2 = np.maximum(np.sum(ab * ab, axis=1), 1e-12)
        t_raw = np.sum((mid - A) * ab, axis=1) / l2
        tc = np.clip(t_raw, 0.0, 1.0)
        foot = A + tc[:, None] * ab
        dist = np.linalg.norm(mid - foot, axis=1)
        order = np.lexsort((dist, seg_lane))
        first = np.ones(len(order), bool)
        first[1:] = seg_lane[order][1:] != seg_lane[order][:-1]
        j = order[first]  # nearest segment of each candidate lane
        b = seg_lane[j]
        outside = (((segs[j] == off[b]) & (t_raw[j] < 0)) | ((segs[j] == off[b + 1] - 2) & (t_raw[j] > 1)))
        h_b = np.arctan2(ab[j, 1], ab[j, 0])
        cross = ab[j, 0] * (mid[1] - A[j, 1]) - ab[j, 1] * (mid[0] - A[j, 0])
        d = dist[j] * np.where(cross >= 0, 1.0, -1.0)  # > 0: lane a lies left of lane b
        mean_w = (width[a] + width[b]) / 2
        ok = (~outside & (np.abs(wrap_angle(h_b - h_a)) <= cfg.neighbour_heading)
              & (dist[j] >= cfg.neighbour_min_offset * mean_w) & (dist[j] <= cfg.neighbour_max_offset * mean_w))
        for side, sel in ((right, ok & (d > 0)), (left, ok & (d < 0))):
            if sel.any():
                side[a] = int(b[sel][np.argmin(dist[j][sel])])
    return left, right


def convert_map(d: dict, dataset: str, cfg: MapSettings, light_lanes: list[str], path: Path) -> LogMap:
    """Convert ``d["map_features"]``; ``light_lanes`` are the raw ids of light-controlled lanes."""
    feats = {str(k): v for k, v in d["map_features"].items() if isinstance(v, dict)}
    stats = {"lanes_dropped_short": 0, "lanes_width_default": 0, "stop_signs_unplaced": 0,
             "lights_unplaced": 0}
    raw: list[_RawLane] = []
    for fid in sorted(feats):
        f = feats[fid]
        if str(f.get("type")) not in cfg.lane_types:
            continue
        p = _xy(f.get("polyline", []))
        length = float(cumulative_length(p)[-1]) if len(p) >= 2 else 0.0
        raw.append(_RawLane(fid, p, f, length))
    kept = [r for r in raw if r.length >= cfg.min_lane_length]
    if not kept:
        raise ScenarioFormatError(f"{path}: no lanes of types {list(cfg.lane_types)} in 'map_features'")
    stats["lanes_dropped_short"] = len(raw) - len(kept)
    raw_by_id = {r.fid: r for r in raw}
    lane_ids = tuple(r.fid for r in kept)
    index = {fid: i for i, fid in enumerate(lane_ids)}
    L = len(kept)
    lanes = [resample_polyline(r.xy, cfg.lane_spacing) for r in kept]
    heads = np.array([_end_headings(p) for p in lanes]).reshape(L, 2)
    start_heading, end_heading = heads[:, 0], heads[:, 1]
    lane_length = np.array([float(cumulative_length(p)[-1]) for p in lanes])

    # Width, speed limit, connector flag.
    width = np.full(L, np.nan)
    any_polygon = any("polygon" in r.feat for r in kept)
    connector = np.zeros(L, bool)
    speed = np.full(L, cfg.default_speed_limit)
    for i, r in enumerate(kept):
        f = r.feat
        w = _log_width(f)
        if w is None and "polygon" in f:
            w = polygon_width(lanes[i], _xy(f["polygon"]), cfg.width_probe)
        if w is not None:
            width[i] = np.clip(w, cfg.min_lane_width, cfg.max_lane_width)
        v = _speed_limit(f, dataset, cfg)
        if v is not None:
            speed[i] = v
        connector[i] = (str(f.get("type")) in cfg.connector_types
                        or (cfg.connector_if_interpolating and bool(f.get("interpolating", False)))
                        or (cfg.connector_if_no_polygon and any_polygon and "polygon" not in f))

    # Successors / predecessors.
    has_links = any(_ids(r.feat.get("exit_lanes")) or _ids(r.feat.get("entry_lanes")) for r in raw)
    use_log = cfg.connectivity == "log" or (cfg.connectivity == "auto" and has_links)
    if use_log:
        raw_succ: dict[str, set[str]] = {r.fid: set() for r in raw}
        for r in raw:
            for b in _ids(r.feat.get("exit_lanes")):
                if b in raw_succ:
                    raw_succ[r.fid].add(b)
            for a in _ids(r.feat.get("entry_lanes")):
                if a in raw_succ:
                    raw_succ[a].add(r.fid)
        for x in [r.fid for r in raw if r.fid not in index]:  # bridge dropped lanes
            preds = [a for a, s in raw_succ.items() if x in s]
            for a in preds:
                raw_succ[a].discard(x)
                raw_succ[a] |= raw_succ[x] - {a}
            raw_succ.pop(x)
        succ = [sorted(index[b] for b in raw_succ[fid] if b in index and b != fid) for fid in lane_ids]
    else:
        starts = np.array([p[0] for p in lanes]).reshape(L, 2)
        ends = np.array([p[-1] for p in lanes]).reshape(L, 2)
        succ = infer_successors(starts, ends, start_heading, end_heading, cfg.connect_distance,
                                cfg.connect_heading)
    pred: list[list[int]] = [[] for _ in range(L)]
    for a, ss in enumerate(succ):
        for b in ss:
            pred[b].append(a)

    # Widths of lanes without information: mean of linked lanes, else the default.
    has_nb = any(r.feat.get("left_neighbor") or r.feat.get("right_neighbor") for r in kept)
    use_log_nb = cfg.neighbours == "log" or (cfg.neighbours == "auto" and has_nb)
    links = [set(succ[i]) | set(pred[i]) for i in range(L)]
    for _ in range(3):
        missing = np.flatnonzero(np.isnan(width))
        if len(missing) == 0:
            break
        new = width.copy()
        for i in missing:
            known = [width[j] for j in links[i] if np.isfinite(width[j])]
            if known:
                new[i] = float(np.mean(known))
        width = new
    stats["lanes_width_default"] = int(np.isnan(width).sum())
    width = np.where(np.isnan(width), cfg.default_lane_width, width)

    if use_log_nb:
        left = np.full(L, NO_LANE, np.int64)
        right = np.full(L, NO_LANE, np.int64)
        for i, r in enumerate(kept):
            left[i] = _log_neighbour(r.feat.get("left_neighbor"), i, lanes, index)
            right[i] = _log_neighbour(r.feat.get("right_neighbor"), i, lanes, index)
    else:
        left, right = infer_neighbours(lanes, width, cfg)

    straightest = np.full(L, NO_LANE, np.int64)
    for a, ss in enumerate(succ):
        if ss:
            turn = [abs(float(wrap_angle(start_heading[b] - end_heading[a]))) for b in ss]
            straightest[a] = ss[int(np.argmin(turn))]

    # Approach lanes of light- and stop-sign-controlled lanes; stop lines at their ends.
    def approaches_of(controlled: str) -> list[tuple[int, float]]:
        if controlled in index:
            c = index[controlled]
            return [(a, abs(float(wrap_angle(start_heading[c] - end_heading[a])))) for a in pred[c]]
        r = raw_by_id.get(controlled)
        if r is None or len(r.xy) == 0:
            return []
        gap = np.linalg.norm(np.array([p[-1] for p in lanes]).reshape(L, 2) - r.xy[0], axis=1)
        h = _end_headings(r.xy)[0] if r.length > 0 and len(r.xy) >= 2 else None
        out = []
        for a in np.flatnonzero(gap <= cfg.connect_distance):
            turn = np.pi if h is None else abs(float(wrap_angle(h - end_heading[a])))
            out.append((int(a), turn))
        return out

    approaches = {}
    for c in sorted(set(light_lanes)):
        approaches[c] = approaches_of(c)
        stats["lights_unplaced"] += int(not approaches[c])
    stop_lanes = sorted({a for ap in approaches.values() for a, _ in ap})
    for fid in sorted(feats):
        f = feats[fid]
        if str(f.get("type")) != "STOP_SIGN":
            continue
        placed = [a for c in _ids(f.get("lane")) for a, _ in approaches_of(c)]
        stats["stop_signs_unplaced"] += int(not placed)
        stop_lanes = sorted(set(stop_lanes) | set(placed))
    stop_xy = []
    for a in stop_lanes:
        e = lanes[a][-1]
        n = np.array([-np.sin(end_heading[a]), np.cos(end_heading[a])]) * width[a] / 2
        stop_xy.append([e - n, e + n])

    # Road lines, crosswalks, extra drivable areas.
    lines, line_type, crosswalks, areas = [], [], [], []
    for fid in sorted(feats):
        f = feats[fid]
        t = str(f.get("type"))
        if t.startswith("ROAD_LINE") or t.startswith("ROAD_EDGE"):
            p = _xy(f.get("polyline", []))
            if len(p) >= 2 and cfg.line_spacing is not None:
                p = resample_polyline(p, cfg.line_spacing)
            if len(p) >= 2:
                lines.append(p)
                edge = t.startswith("ROAD_EDGE") or any(fid.startswith(x) for x in cfg.road_edge_id_prefixes)
                line_type.append(ROAD_EDGE if edge else LANE_BOUNDARY)
        elif t == "CROSSWALK":
            p = _open_ring(_xy(f.get("polygon", [])))
            if len(p) >= 3:
                crosswalks.append(p)
        elif t in cfg.area_types:
            p = _open_ring(_xy(f.get("polygon", [])))
            if len(p) >= 3:
                areas.append(p)
    if cfg.lane_polygons_as_areas:
        for r in kept:
            if "polygon" in r.feat:
                p = _open_ring(_xy(r.feat["polygon"]))
                if len(p) >= 3:
                    areas.append(p)

    m = MapData.from_lists(
        lanes=lanes, successors=succ, predecessors=pred, lane_width=width, lane_speed_limit=speed,
        lane_is_connector=connector, lane_left=left, lane_right=right, lines=lines,
        line_type=np.array(line_type, np.int8), crosswalks=crosswalks, areas=areas,
        stop_lines=np.array(stop_xy, np.float64).reshape(-1, 2, 2), stop_line_lane=stop_lanes)
    return LogMap(map=m, lane_ids=lane_ids, lane_length=lane_length, start_heading=start_heading,
                  end_heading=end_heading, straightest=straightest, approaches=approaches, stats=stats)
