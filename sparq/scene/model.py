"""The scene model: one moment t0 of a driving scene, as numpy arrays with masks.

A :class:`Scene` is what every stage of SPARQ consumes. It holds the ego history, the other
agents' histories, the map (:class:`MapData`) and the traffic-light states over the horizon.
Scenes are treated as immutable values: edits (:meth:`Scene.remove_agent`,
:meth:`Scene.add_agent`, :meth:`Scene.to_ego_frame`) return a new scene that shares every array
it did not change, so copying and editing is cheap. Serialisation is numpy-only (``.npz``
without pickle) and its round trip is exact.
"""

from __future__ import annotations

import dataclasses
import io
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

# Agent state columns (SPEC section 1).
X, Y, HEADING, VX, VY, LENGTH, WIDTH = range(7)
STATE_DIM = 7
STATE_COLUMNS = ("x", "y", "heading", "vx", "vy", "length", "width")

# Agent types.
VEHICLE, PEDESTRIAN, CYCLIST, STATIC = 0, 1, 2, 3
AGENT_TYPES = ("vehicle", "pedestrian", "cyclist", "static")

# Traffic-light states.
LIGHT_UNKNOWN, LIGHT_GREEN, LIGHT_YELLOW, LIGHT_RED = 0, 1, 2, 3
LIGHT_STATES = ("unknown", "green", "yellow", "red")

# Road-line types (MapData.line_type).
ROAD_EDGE, LANE_BOUNDARY = 0, 1

NO_LANE = -1

# Physical plausibility bounds used by validation (units: m, m/s). Generous on purpose: they
# catch unit mistakes (km/h, cm) and garbage, not unusual but real traffic.
_MAX_ABS_COORD = 1.0e6
_MAX_SPEED = 80.0
_MAX_SIZE = 30.0
_MAX_ROUTE_GAP = 15.0  # the ego at t0 lies within this distance (m) of its route's centerlines


class SceneValidationError(ValueError):
    """A scene or map array is malformed; the message names the field and the problem."""


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    a = np.asarray(a, dtype=np.float64)
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)


def _check(cond: bool, name: str, problem: str) -> None:
    if not cond:
        raise SceneValidationError(f"{name}: {problem}")


def _as(arr: Any, name: str, dtype: Any, ndim: int, shape: tuple | None = None) -> np.ndarray:
    a = np.asarray(arr)
    kind = np.dtype(dtype).kind
    if kind == "f":
        _check(a.dtype.kind in "fiu", name, f"expected a numeric array, got dtype {a.dtype}")
    elif kind in "iu":
        _check(a.dtype.kind in "iu" or a.size == 0, name,
               f"expected an integer array, got dtype {a.dtype}")
    elif kind == "b":
        _check(a.dtype.kind == "b" or a.size == 0, name, f"expected a bool array, got dtype {a.dtype}")
    a = a.astype(dtype, copy=False)
    _check(a.ndim == ndim, name, f"expected {ndim} dimensions, got shape {a.shape}")
    if shape is not None:
        for i, (want, got) in enumerate(zip(shape, a.shape)):
            _check(want is None or want == got, name,
                   f"expected size {want} in dimension {i}, got shape {a.shape}")
    if kind == "f":
        _check(bool(np.all(np.isfinite(a))), name, "contains NaN or inf")
    return a


def _moved(obj: Any, **changes: Any) -> Any:
    """``dataclasses.replace(obj, **changes)`` for a rigid transform of validated data: what
    ``__post_init__`` checks (dtypes, shapes, ids, offsets, distances to the route, finiteness)
    holds by construction, so it is not checked again (the scene frame change is done once per
    generated scene); the new arrays are made read-only like checked ones."""
    new = object.__new__(type(obj))
    for f in fields(obj):
        v = changes[f.name] if f.name in changes else getattr(obj, f.name)
        if f.name in changes and isinstance(v, np.ndarray):
            v.flags.writeable = False
        object.__setattr__(new, f.name, v)
    return new


def _check_offsets(offsets: np.ndarray, total: int, name: str) -> None:
    _check(offsets.size >= 1 and offsets[0] == 0, name, "must start with 0")
    _check(bool(np.all(np.diff(offsets) >= 0)), name, "must be non-decreasing")
    _check(int(offsets[-1]) == total, name, f"last offset {int(offsets[-1])} != number of points {total}")


def _check_ids(ids: np.ndarray, n: int, name: str, allow_none: bool = True) -> None:
    lo = NO_LANE if allow_none else 0
    _check(bool(np.all((ids >= lo) & (ids < n))), name, f"lane index out of range [{lo}, {n})")


@dataclass(frozen=True, eq=False)
class MapData:
    """The static map in a flat, vectorisable layout.

    Lanes are indexed 0..L-1; polylines of variable length are concatenated with an offsets
    array (CSR layout): the points of lane ``i`` are ``lane_xy[lane_offsets[i]:lane_offsets[i+1]]``.
    Neighbour/successor indices use ``-1`` for "none".
    """

    lane_xy: np.ndarray  # [P, 2] float64, centerline points, spacing <= 1 m, in driving direction
    lane_offsets: np.ndarray  # [L+1] int64
    lane_width: np.ndarray  # [L] float64, m
    lane_speed_limit: np.ndarray  # [L] float64, m/s
    lane_is_connector: np.ndarray  # [L] bool, intersection connector
    lane_left: np.ndarray  # [L] int64, left neighbour (same direction) or -1
    lane_right: np.ndarray  # [L] int64, right neighbour (same direction) or -1
    lane_succ_offsets: np.ndarray  # [L+1] int64
    lane_succ: np.ndarray  # [E] int64, successors of lane i: lane_succ[succ_offsets[i]:succ_offsets[i+1]]
    lane_pred_offsets: np.ndarray  # [L+1] int64
    lane_pred: np.ndarray  # [E'] int64
    line_xy: np.ndarray  # [Q, 2] float64, road edges and lane boundaries
    line_offsets: np.ndarray  # [B+1] int64
    line_type: np.ndarray  # [B] int8, ROAD_EDGE or LANE_BOUNDARY
    crosswalk_xy: np.ndarray  # [C_pts, 2] float64, polygon vertices (not closed)
    crosswalk_offsets: np.ndarray  # [C+1] int64
    area_xy: np.ndarray  # [K_pts, 2] float64, extra drivable polygons (intersection boxes)
    area_offsets: np.ndarray  # [K+1] int64
    stop_line_xy: np.ndarray  # [S, 2, 2] float64, the two end points of each stop line
    stop_line_lane: np.ndarray  # [S] int64, lane the stop line controls (stop line at its end)

    # ---- construction -------------------------------------------------------------------
    def __post_init__(self) -> None:
        f = "map."
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("lane_xy", _as(self.lane_xy, f + "lane_xy", np.float64, 2, (None, 2)))
        set_("lane_offsets", _as(self.lane_offsets, f + "lane_offsets", np.int64, 1))
        _check_offsets(self.lane_offsets, len(self.lane_xy), f + "lane_offsets")
        L = self.num_lanes
        _check(bool(np.all(np.diff(self.lane_offsets) >= 2)), f + "lane_offsets",
               "every lane needs at least 2 centerline points")
        for k, dt in (("lane_width", np.float64), ("lane_speed_limit", np.float64),
                      ("lane_is_connector", np.bool_), ("lane_left", np.int64),
                      ("lane_right", np.int64)):
            set_(k, _as(getattr(self, k), f + k, dt, 1, (L,)))
        _check(bool(np.all(self.lane_width > 0)), f + "lane_width", "must be > 0 (m)")
        _check(bool(np.all(self.lane_width < 20)), f + "lane_width", "must be < 20 m (unit error?)")
        _check(bool(np.all(self.lane_speed_limit > 0)), f + "lane_speed_limit", "must be > 0 (m/s)")
        _check(bool(np.all(self.lane_speed_limit <= _MAX_SPEED)), f + "lane_speed_limit",
               f"must be <= {_MAX_SPEED} m/s (km/h given?)")
        _check_ids(self.lane_left, L, f + "lane_left")
        _check_ids(self.lane_right, L, f + "lane_right")
        for rel in ("succ", "pred"):
            off = _as(getattr(self, f"lane_{rel}_offsets"), f + f"lane_{rel}_offsets", np.int64, 1, (L + 1,))
            ids = _as(getattr(self, f"lane_{rel}"), f + f"lane_{rel}", np.int64, 1)
            _check_offsets(off, len(ids), f + f"lane_{rel}_offsets")
            _check_ids(ids, L, f + f"lane_{rel}", allow_none=False)
            set_(f"lane_{rel}_offsets", off)
            set_(f"lane_{rel}", ids)
        for k in ("line", "crosswalk", "area"):
            set_(f"{k}_xy", _as(getattr(self, f"{k}_xy"), f + f"{k}_xy", np.float64, 2, (None, 2)))
            set_(f"{k}_offsets", _as(getattr(self, f"{k}_offsets"), f + f"{k}_offsets", np.int64, 1))
            _check_offsets(getattr(self, f"{k}_offsets"), len(getattr(self, f"{k}_xy")), f + f"{k}_offsets")
        set_("line_type", _as(self.line_type, f + "line_type", np.int8, 1, (len(self.line_offsets) - 1,)))
        set_("stop_line_xy", _as(self.stop_line_xy, f + "stop_line_xy", np.float64, 3, (None, 2, 2)))
        set_("stop_line_lane", _as(self.stop_line_lane, f + "stop_line_lane", np.int64, 1,
                                   (len(self.stop_line_xy),)))
        _check_ids(self.stop_line_lane, L, f + "stop_line_lane", allow_none=False)
        for k in ("lane_xy", "line_xy", "crosswalk_xy", "area_xy", "stop_line_xy"):
            _check(bool(np.all(np.abs(getattr(self, k)) < _MAX_ABS_COORD)), f + k,
                   f"coordinates beyond {_MAX_ABS_COORD:g} m")
        for k in self.array_names():
            getattr(self, k).flags.writeable = False

    @classmethod
    def array_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    # ---- accessors ------------------------------------------------------------------------
    @property
    def num_lanes(self) -> int:
        return len(self.lane_offsets) - 1

    def lane(self, i: int) -> np.ndarray:
        """Centerline points ``[P_i, 2]`` of lane ``i``."""
        return self.lane_xy[self.lane_offsets[i]:self.lane_offsets[i + 1]]

    def successors(self, i: int) -> np.ndarray:
        return self.lane_succ[self.lane_succ_offsets[i]:self.lane_succ_offsets[i + 1]]

    def predecessors(self, i: int) -> np.ndarray:
        return self.lane_pred[self.lane_pred_offsets[i]:self.lane_pred_offsets[i + 1]]

    def polylines(self, kind: str) -> list[np.ndarray]:
        """All polylines of ``kind`` in {"lane", "line", "crosswalk", "area"} as a list."""
        xy, off = getattr(self, f"{kind}_xy"), getattr(self, f"{kind}_offsets")
        return [xy[off[i]:off[i + 1]] for i in range(len(off) - 1)]

    @property
    def lane_index(self) -> np.ndarray:
        """``[P]`` lane index of every centerline point."""
        return np.repeat(np.arange(self.num_lanes), np.diff(self.lane_offsets))

    def transformed(self, rot: np.ndarray, trans: np.ndarray) -> MapData:
        """The map under ``p -> rot @ p + trans`` (rot a 2x2 rotation)."""
        tf = lambda p: p @ rot.T + trans  # noqa: E731
        return _moved(
            self,
            lane_xy=tf(self.lane_xy), line_xy=tf(self.line_xy), crosswalk_xy=tf(self.crosswalk_xy),
            area_xy=tf(self.area_xy), stop_line_xy=tf(self.stop_line_xy.reshape(-1, 2)).reshape(-1, 2, 2),
        )

    @staticmethod
    def from_lists(**kw: Any) -> MapData:
        """Build from Python lists of polylines: ``lanes=[xy, ...]``, ``successors=[[j..], ...]``,
        ``lines=[xy, ...]``, ``crosswalks=[...]``, ``areas=[...]`` plus the per-lane arrays."""
        def pack(polys: list, name: str) -> tuple[np.ndarray, np.ndarray]:
            polys = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polys]
            off = np.zeros(len(polys) + 1, dtype=np.int64)
            off[1:] = np.cumsum([len(p) for p in polys]) if polys else []
            xy = np.concatenate(polys, axis=0) if polys else np.zeros((0, 2))
            return xy, off

        def pack_ids(lists: list) -> tuple[np.ndarray, np.ndarray]:
            off = np.zeros(len(lists) + 1, dtype=np.int64)
            off[1:] = np.cumsum([len(x) for x in lists]) if lists else []
            ids = np.array([j for x in lists for j in x], dtype=np.int64)
            return ids, off

        lanes = kw.pop("lanes")
        L = len(lanes)
        lane_xy, lane_off = pack(lanes, "lanes")
        succ = kw.pop("successors", None) or [[] for _ in range(L)]
        pred = kw.pop("predecessors", None)
        if pred is None:
            pred = [[] for _ in range(L)]
            for i, ss in enumerate(succ):
                for j in ss:
                    pred[j].append(i)
        s_ids, s_off = pack_ids(succ)
        p_ids, p_off = pack_ids(pred)
        line_xy, line_off = pack(kw.pop("lines", []), "lines")
        cw_xy, cw_off = pack(kw.pop("crosswalks", []), "crosswalks")
        ar_xy, ar_off = pack(kw.pop("areas", []), "areas")
        stop = kw.pop("stop_lines", [])
        return MapData(
            lane_xy=lane_xy, lane_offsets=lane_off,
            lane_width=kw.pop("lane_width"), lane_speed_limit=kw.pop("lane_speed_limit"),
            lane_is_connector=kw.pop("lane_is_connector", np.zeros(L, bool)),
            lane_left=kw.pop("lane_left", np.full(L, NO_LANE)),
            lane_right=kw.pop("lane_right", np.full(L, NO_LANE)),
            lane_succ_offsets=s_off, lane_succ=s_ids, lane_pred_offsets=p_off, lane_pred=p_ids,
            line_xy=line_xy, line_offsets=line_off,
            line_type=kw.pop("line_type", np.zeros(len(line_off) - 1, np.int8)),
            crosswalk_xy=cw_xy, crosswalk_offsets=cw_off, area_xy=ar_xy, area_offsets=ar_off,
            stop_line_xy=np.asarray(stop, dtype=np.float64).reshape(-1, 2, 2),
            stop_line_lane=np.asarray(kw.pop("stop_line_lane", []), dtype=np.int64),
        )


@dataclass(frozen=True, eq=False)
class Scene:
    """One moment t0 of a driving scene (SPEC section 2). History index -1 is t0."""

    ego: np.ndarray  # [H, 7] float64
    route: np.ndarray  # [R] int64, ordered lane indices the ego intends to follow
    agents: np.ndarray  # [A, H, 7] float64
    agents_valid: np.ndarray  # [A, H] bool
    agents_type: np.ndarray  # [A] int8 (0 vehicle, 1 pedestrian, 2 cyclist, 3 static)
    agents_id: np.ndarray  # [A] int64, stable ids
    map: MapData
    light_lane: np.ndarray  # [G] int64, lane controlled by each light
    light_state: np.ndarray  # [G, T+1] int8, state at t0 and each plan step
    dt: float = 0.1
    source: str = ""
    log_id: str = ""
    time_index: int = 0
    seed: int = -1
    # Frame bookkeeping: pose (x, y, heading) of this scene's frame origin in the world frame.
    frame_origin: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        _check(isinstance(self.map, MapData), "map", f"expected MapData, got {type(self.map).__name__}")
        set_("ego", _as(self.ego, "ego", np.float64, 2, (None, STATE_DIM)))
        H = self.ego.shape[0]
        _check(H >= 1, "ego", "needs at least one history step")
        set_("agents", _as(self.agents, "agents", np.float64, 3, (None, H, STATE_DIM)))
        A = self.agents.shape[0]
        set_("agents_valid", _as(self.agents_valid, "agents_valid", np.bool_, 2, (A, H)))
        set_("agents_type", _as(self.agents_type, "agents_type", np.int8, 1, (A,)))
        _check(bool(np.all((self.agents_type >= 0) & (self.agents_type < len(AGENT_TYPES)))),
               "agents_type", f"values must be in 0..{len(AGENT_TYPES) - 1}")
        set_("agents_id", _as(self.agents_id, "agents_id", np.int64, 1, (A,)))
        _check(len(np.unique(self.agents_id)) == A, "agents_id", "ids must be unique")
        set_("route", _as(self.route, "route", np.int64, 1))
        _check_ids(self.route, self.map.num_lanes, "route", allow_none=False)
        set_("light_lane", _as(self.light_lane, "light_lane", np.int64, 1))
        _check_ids(self.light_lane, self.map.num_lanes, "light_lane", allow_none=False)
        set_("light_state", _as(self.light_state, "light_state", np.int8, 2, (len(self.light_lane), None)))
        _check(bool(np.all((self.light_state >= 0) & (self.light_state < len(LIGHT_STATES)))),
               "light_state", f"values must be in 0..{len(LIGHT_STATES) - 1}")
        set_("frame_origin", _as(self.frame_origin, "frame_origin", np.float64, 1, (3,)))
        _check(np.isfinite(self.dt) and self.dt > 0, "dt", f"must be > 0 s, got {self.dt}")
        _validate_states(self.ego, np.ones(H, bool), "ego")
        _validate_states(self.agents, self.agents_valid, "agents")
        _check(self.map.num_lanes >= 1, "map", "has no lanes (a scene needs the lanes its ego drives on)")
        _check_route(self)
        for k in ("ego", "route", "agents", "agents_valid", "agents_type", "agents_id",
                  "light_lane", "light_state", "frame_origin"):
            getattr(self, k).flags.writeable = False

    # ---- shapes ---------------------------------------------------------------------------
    @property
    def num_agents(self) -> int:
        return self.agents.shape[0]

    @property
    def history(self) -> int:
        return self.ego.shape[0]

    @property
    def ego_state(self) -> np.ndarray:
        """``[7]`` ego state at t0."""
        return self.ego[-1]

    @property
    def ego_speed(self) -> float:
        return float(np.hypot(self.ego[-1, VX], self.ego[-1, VY]))

    def light_state_of_lane(self) -> np.ndarray:
        """``[L, T+1]`` light state per lane (LIGHT_UNKNOWN where no light)."""
        out = np.zeros((self.map.num_lanes, self.light_state.shape[1]), np.int8)
        out[self.light_lane] = self.light_state
        return out

    # ---- edits ----------------------------------------------------------------------------
    def replace(self, **changes: Any) -> Scene:
        return dataclasses.replace(self, **changes)

    def remove_agent(self, i: int) -> Scene:
        """The scene without agent ``i`` (an index into the agent arrays)."""
        A = self.num_agents
        if not -A <= i < A:
            raise IndexError(f"remove_agent: index {i} out of range for {A} agents")
        keep = np.ones(A, bool)
        keep[i] = False
        return self.replace(agents=self.agents[keep], agents_valid=self.agents_valid[keep],
                            agents_type=self.agents_type[keep], agents_id=self.agents_id[keep])

    def add_agent(self, state: np.ndarray, agent_type: int, agent_id: int | None = None,
                  valid: np.ndarray | None = None) -> Scene:
        """The scene with one more agent. ``state`` is ``[7]`` (a state at t0, extrapolated
        backwards at constant velocity over the history) or a full ``[H, 7]`` history."""
        H = self.history
        state = np.asarray(state, dtype=np.float64)
        if state.shape == (STATE_DIM,):
            t = (np.arange(H) - (H - 1)) * self.dt
            hist = np.repeat(state[None], H, axis=0)
            hist[:, X] += t * state[VX]
            hist[:, Y] += t * state[VY]
        elif state.shape == (H, STATE_DIM):
            hist = state
        else:
            raise SceneValidationError(f"add_agent.state: expected shape (7,) or ({H}, 7), got {state.shape}")
        validate_agent(hist[-1], agent_type, "add_agent")
        if agent_id is None:
            agent_id = int(self.agents_id.max()) + 1 if self.num_agents else 0
        v = np.ones(H, bool) if valid is None else np.asarray(valid, bool)
        return self.replace(
            agents=np.concatenate([self.agents, hist[None]], axis=0),
            agents_valid=np.concatenate([self.agents_valid, v[None]], axis=0),
            agents_type=np.append(self.agents_type, np.int8(agent_type)),
            agents_id=np.append(self.agents_id, np.int64(agent_id)),
        )

    # ---- frames ---------------------------------------------------------------------------
    def to_ego_frame(self) -> Scene:
        """The same scene in the ego frame at t0 (ego at the origin, heading along +x)."""
        ex, ey, eh = self.ego[-1, X], self.ego[-1, Y], self.ego[-1, HEADING]
        c, s = np.cos(-eh), np.sin(-eh)
        rot = np.array([[c, -s], [s, c]])
        trans = -rot @ np.array([ex, ey])
        ego = transform_states(self.ego, rot, trans, -eh)
        agents = transform_states(self.agents, rot, trans, -eh)
        # Compose the frame origin: new frame = old frame moved to the ego pose.
        ox, oy, oh = self.frame_origin
        co, so = np.cos(oh), np.sin(oh)
        origin = np.array([ox + co * ex - so * ey, oy + so * ex + co * ey, float(wrap_angle(oh + eh))])
        return _moved(self, ego=ego, agents=agents, map=self.map.transformed(rot, trans), frame_origin=origin)

    # ---- serialisation --------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """Flat ``{name: array}`` dict (map arrays under ``map.``); numpy only, no objects."""
        out: dict[str, np.ndarray] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "map":
                for k in MapData.array_names():
                    out[f"map.{k}"] = getattr(v, k)
            else:
                out[f.name] = np.asarray(v)
        return out

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray]) -> Scene:
        missing = [k for k in cls.array_keys() if k not in d]
        if missing:
            raise SceneValidationError(f"scene arrays: missing keys {missing}")
        m = MapData(**{k: d[f"map.{k}"] for k in MapData.array_names()})
        kw: dict[str, Any] = {}
        for f in fields(cls):
            if f.name == "map":
                continue
            v = d[f.name]
            if f.name in ("source", "log_id"):
                v = str(v[()])
            elif f.name in ("time_index", "seed"):
                v = int(v[()])
            elif f.name == "dt":
                v = float(v[()])
            kw[f.name] = v
        return cls(map=m, **kw)

    @classmethod
    def array_keys(cls) -> list[str]:
        keys = [f.name for f in fields(cls) if f.name != "map"]
        return keys + [f"map.{k}" for k in MapData.array_names()]

    def to_bytes(self) -> bytes:
        """Uncompressed ``.npz`` bytes (loadable with ``allow_pickle=False``)."""
        buf = io.BytesIO()
        np.savez(buf, **self.to_arrays())
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> Scene:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return cls.from_arrays({k: z[k] for k in z.files})

    def save(self, path: str | Path) -> None:
        """Write atomically (temporary name, then rename)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(self.to_bytes())
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> Scene:
        try:
            return cls.from_bytes(Path(path).read_bytes())
        except SceneValidationError as e:
            raise SceneValidationError(f"{path}: {e}") from e

    def equals(self, other: Scene) -> bool:
        """Exact equality of every array and field."""
        a, b = self.to_arrays(), other.to_arrays()
        return a.keys() == b.keys() and all(
            a[k].dtype == b[k].dtype and a[k].shape == b[k].shape and np.array_equal(a[k], b[k])
            for k in a)


def transform_states(states: np.ndarray, rot: np.ndarray, trans: np.ndarray, dheading: float) -> np.ndarray:
    """Apply a rigid transform to ``[..., 7]`` agent states (positions, headings, velocities)."""
    out = np.array(states, dtype=np.float64, copy=True)
    xy = states[..., :2] @ rot.T + trans
    v = states[..., 3:5] @ rot.T
    out[..., 0:2] = xy
    out[..., HEADING] = wrap_angle(states[..., HEADING] + dheading)
    out[..., 3:5] = v
    return out


def last_valid_step(valid: np.ndarray) -> np.ndarray:
    """``[A]`` index of the last valid step of each row of ``valid [A, H]`` (``H - 1`` for a row
    that is never valid)."""
    valid = np.asarray(valid, bool)
    return valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)


def _validate_states(states: np.ndarray, valid: np.ndarray, name: str) -> None:
    s = states[valid]
    if s.size == 0:
        return
    _check(bool(np.all(np.abs(s[:, :2]) < _MAX_ABS_COORD)), name, f"positions beyond {_MAX_ABS_COORD:g} m")
    speed = np.hypot(s[:, VX], s[:, VY])
    _check(bool(np.all(speed <= _MAX_SPEED)), name,
           f"speed {speed.max():.1f} m/s exceeds {_MAX_SPEED} m/s (km/h given?)")
    _check(bool(np.all(s[:, LENGTH] > 0)) and bool(np.all(s[:, WIDTH] > 0)), name,
           "length and width must be > 0 m on valid steps")
    _check(bool(np.all(s[:, LENGTH] < _MAX_SIZE)) and bool(np.all(s[:, WIDTH] < _MAX_SIZE)), name,
           f"length/width must be < {_MAX_SIZE} m (cm given?)")


def _check_route(scene: Scene) -> None:
    """The route is a connected lane chain (each lane a successor or a same-direction neighbour
    of the one before) and passes within ``_MAX_ROUTE_GAP`` of the ego at t0."""
    m, route = scene.map, scene.route
    for i in range(len(route) - 1):
        a, b = int(route[i]), int(route[i + 1])
        if b not in m.successors(a) and b not in (m.lane_left[a], m.lane_right[a]):
            raise SceneValidationError(f"route: lane {b} (route[{i + 1}]) is neither a successor nor a neighbour "
                                       f"of lane {a} (route[{i}]): not a connected lane chain")
    if len(route):
        pts = np.concatenate([m.lane(int(r)) for r in route])
        gap = float(np.sqrt(np.min(np.sum((pts - scene.ego[-1, :2]) ** 2, axis=1))))
        _check(gap <= _MAX_ROUTE_GAP, "route", f"passes {gap:.1f} m from the ego at t0 (more than {_MAX_ROUTE_GAP:g} m: "
               "the route does not hold the ego's lane, or the ego is off the map)")


def validate_agent(state: np.ndarray, agent_type: Any, name: str) -> None:
    """Refuse (naming ``name`` and the field) an agent state ``[7]`` at t0 or a type that is not
    physical: NaN, unknown type, size <= 0 or beyond ``_MAX_SIZE``, speed beyond ``_MAX_SPEED``.
    Plain-float checks, messages built only on failure: it runs once per injected failure, on
    the labelling hot path."""
    state = np.asarray(state, dtype=np.float64)
    if state.shape != (STATE_DIM,):
        raise SceneValidationError(f"{name}.state: expected shape ({STATE_DIM},), got {state.shape}")
    x, y, h, vx, vy, length, width = state.tolist()
    if not math.isfinite(x + y + h + vx + vy + length + width):
        raise SceneValidationError(f"{name}.state: non-finite values {state.tolist()}")
    t = float(agent_type)
    if not (t.is_integer() and 0 <= t < len(AGENT_TYPES)):
        raise SceneValidationError(f"{name}.agent_type: must be an integer in 0..{len(AGENT_TYPES) - 1}, "
                                   f"got {agent_type!r}")
    if not (abs(x) < _MAX_ABS_COORD and abs(y) < _MAX_ABS_COORD):
        raise SceneValidationError(f"{name}.state: position beyond {_MAX_ABS_COORD:g} m")
    if vx * vx + vy * vy > _MAX_SPEED * _MAX_SPEED:
        raise SceneValidationError(f"{name}.state: speed {math.hypot(vx, vy):.1f} m/s exceeds {_MAX_SPEED} m/s "
                                   "(km/h given?)")
    if not (0 < length < _MAX_SIZE and 0 < width < _MAX_SIZE):
        raise SceneValidationError(f"{name}.state: length and width must be in (0, {_MAX_SIZE}) m, "
                                   f"got {length}, {width}")
