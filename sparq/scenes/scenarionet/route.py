"""The ego route of a logged scene: the lanes the ego actually drove in its logged future.

The log holds no route, only where the ego went. :func:`derive_route` map-matches the logged
future poses (positions with headings; every lane a pose lies on counts,
:func:`lane_membership`) and keeps the chain of lanes, connected through successor links, on
which the most poses lie (:func:`best_lane_chain`; after a lane change the side driven longer
wins). Predecessors are then
prepended until the route starts behind the ego at t0, and straightest successors appended until
at least ``min_length`` metres of route lie ahead of it. The result is a connected lane sequence
(each lane a successor of the previous one), or a reason why none could be built.
"""

from __future__ import annotations

import numpy as np

from sparq.scene.geometry import LaneIndex, PolylineIndex, project_to_polyline, route_centerline
from sparq.scene.model import NO_LANE, MapData, wrap_angle
from sparq.scenes.scenarionet.config import RouteSettings

# Reasons a route could not be derived (keys of the source's skip counter).
UNMATCHED = "route_unmatched"
TOO_SHORT = "route_too_short"
OFF_ROUTE = "ego_off_route"


def lane_membership(index: LaneIndex, xy: np.ndarray, heading: np.ndarray, max_offset: float | None,
                    max_heading_error: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which lanes each pose lies on: ``(lanes [K], member [F, K] bool, offset [F, K])``.

    A pose lies on a lane when its foot point is inside the lane (not beyond either end), its
    lateral offset is at most ``max_offset`` (``None``: half the lane width) and its heading is
    within ``max_heading_error`` of the lane's. Unlike a best-lane look-up this keeps *every*
    lane a pose lies on, so overlapping lanes (the first metres of a straight and a turning
    connector) both count. ``offset`` is ``|d|`` (inf where not a member).
    """
    m = index.map
    reach = (float(np.max(m.lane_width)) / 2 if max_offset is None else max_offset) + 1.0
    near = index.tree.query_ball_point(xy, r=reach)
    lanes = np.unique(index.vertex_lane[np.concatenate([np.asarray(v, np.int64) for v in near])])
    F, K = len(xy), len(lanes)
    member = np.zeros((F, K), bool)
    offset = np.full((F, K), np.inf)
    for k, lane in enumerate(lanes):
        p = m.lane(int(lane))
        A, B = p[:-1], p[1:]
        ab = B - A
        ap = xy[:, None, :] - A[None]
        l2 = np.maximum(np.sum(ab * ab, axis=1), 1e-12)
        t_raw = np.sum(ap * ab[None], axis=2) / l2
        t = np.clip(t_raw, 0.0, 1.0)
        dist = np.linalg.norm(ap - t[..., None] * ab[None], axis=2)  # [F, S]
        j = np.argmin(dist, axis=1)
        rows = np.arange(F)
        inside = ~(((j == 0) & (t_raw[rows, j] < -1e-9)) | ((j == len(ab) - 1) & (t_raw[rows, j] > 1 + 1e-9)))
        herr = np.abs(wrap_angle(heading - np.arctan2(ab[j, 1], ab[j, 0])))
        limit = m.lane_width[lane] / 2 if max_offset is None else max_offset
        ok = inside & (dist[rows, j] <= limit) & (herr <= max_heading_error)
        member[:, k] = ok
        offset[ok, k] = dist[rows, j][ok]
    keep = member.any(axis=0)
    return lanes[keep], member[:, keep], offset[:, keep]


def best_lane_chain(m: MapData, lanes: np.ndarray, member: np.ndarray, offset: np.ndarray,
                    max_gap: int, max_nodes: int) -> list[int]:
    """The connected lane sequence (successor links) on which the most poses lie.

    Chains start at lanes with no predecessor among the matched lanes, continue through
    successors (up to ``max_gap`` consecutive unmatched lanes may be crossed, but a chain ends
    on a matched lane) and are scored by the number of poses on any of their lanes; ties go to
    the smaller mean lateral offset, then the fewer lanes. At most ``max_nodes`` chains are
    examined. After a lane change the side driven longer wins.
    """
    col = {int(lane): k for k, lane in enumerate(lanes)}
    sources = [int(x) for x in lanes if not any(int(p) in col for p in m.predecessors(int(x)))]
    if not sources:
        sources = [int(x) for x in lanes]
    best_key, best_chain = None, [int(lanes[0])]
    stack = []
    for lane in sorted(sources, reverse=True):
        k = col[lane]
        stack.append(([lane], member[:, k].copy(), offset[:, k].copy(), 0))
    nodes = 0
    while stack and nodes < max_nodes:
        chain, cov, dmin, gaps = stack.pop()
        nodes += 1
        if gaps == 0:
            n = int(cov.sum())
            key = (-n, float(dmin[cov].mean()) if n else np.inf, len(chain))
            if best_key is None or key < best_key:
                best_key, best_chain = key, chain
        for nxt in sorted((int(x) for x in m.successors(chain[-1])), reverse=True):
            if nxt in chain:
                continue
            if nxt in col:
                k = col[nxt]
                stack.append((chain + [nxt], cov | member[:, k], np.minimum(dmin, offset[:, k]), 0))
            elif gaps < max_gap:
                stack.append((chain + [nxt], cov, dmin, gaps + 1))
    return best_chain


def _ego_on(m: MapData, route: list[int], p: np.ndarray) -> tuple[float, float, float, bool]:
    """(arc length, lateral offset, route length, behind-start) of point ``p`` on the route."""
    line = route_centerline(m, np.asarray(route))
    proj = PolylineIndex(line).project(p[None])
    s, d = float(proj.s[0]), float(proj.d[0])
    tangent = line[1] - line[0]
    behind = s <= 1e-9 and float(np.dot(p - line[0], tangent)) < 0.0
    cum_len = float(np.sum(np.linalg.norm(np.diff(line, axis=0), axis=1)))
    return s, d, cum_len, behind


def derive_route(m: MapData, index: LaneIndex, straightest: np.ndarray, xy: np.ndarray,
                 heading: np.ndarray, min_length: float, cfg: RouteSettings) -> tuple[np.ndarray | None, str]:
    """Route from the logged ego poses ``xy [F+1, 2]``, ``heading [F+1]`` (t0 first); returns
    ``(route, "")`` or ``(None, reason)`` with reason in {UNMATCHED, TOO_SHORT, OFF_ROUTE}."""
    lanes, member, offset = lane_membership(index, xy, heading, cfg.match_max_offset,
                                            cfg.match_max_heading_error)
    if len(lanes) == 0:
        lanes, member, offset = lane_membership(index, xy, heading, cfg.fallback_max_offset,
                                                cfg.match_max_heading_error)
    if len(lanes) == 0:
        return None, UNMATCHED
    route = best_lane_chain(m, lanes, member, offset, cfg.max_gap_lanes, cfg.max_search_nodes)
    ego = np.asarray(xy[0], dtype=np.float64)
    for _ in range(cfg.max_backfill_lanes):
        if not _ego_on(m, route, ego)[3]:
            break
        preds = [int(p) for p in m.predecessors(route[0]) if int(p) not in route]
        if not preds:
            break
        dist = [float(np.min(np.abs(project_to_polyline(ego[None], m.lane(p)).d))) for p in preds]
        route.insert(0, preds[int(np.argmin(dist))])
    s, d, length, _ = _ego_on(m, route, ego)
    extended = 0
    while length - s < min_length:
        if extended == cfg.max_extend_lanes:
            return None, TOO_SHORT
        last = route[-1]
        nxt = int(straightest[last])
        if nxt == NO_LANE or nxt in route:
            succ = [int(x) for x in m.successors(last) if int(x) not in route]
            if not succ:
                return None, TOO_SHORT
            end_h = np.arctan2(*(m.lane(last)[-1] - m.lane(last)[-2])[::-1])
            turn = [abs(float(wrap_angle(np.arctan2(*(m.lane(x)[1] - m.lane(x)[0])[::-1]) - end_h)))
                    for x in succ]
            nxt = succ[int(np.argmin(turn))]
        route.append(nxt)
        extended += 1
        length = float(np.sum(np.linalg.norm(np.diff(route_centerline(m, np.asarray(route)), axis=0), axis=1)))
    if abs(d) > cfg.max_ego_offset:
        return None, OFF_ROUTE
    return np.asarray(route, np.int64), ""
