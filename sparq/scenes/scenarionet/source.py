"""``ScenarioNetSource``: scenes cut from real driving logs in ScenarioNet format (SPEC 3.2).

Each log (one ``sd_*.pkl`` file) is read with the restricted unpickler, converted once into a
world-frame map, tracks on the 0.1 s grid and light series (:class:`LogData`), and kept in a
small LRU cache, so that cutting many scenes from one log parses it once. Scenes are cut every
``stride`` steps wherever the ego is valid over the ``history`` window and at least
``min_future`` steps after t0, and a route can be derived from its logged future
(:mod:`~sparq.scenes.scenarionet.route`); the other candidates are skipped and counted
(:attr:`ScenarioNetSource.skipped`). The list of scenes (the index) is built on first use by one
pass over all logs.

The interface is that of the synthetic source: ``scene(seed)`` (scene number ``seed`` modulo
``len(source)``), ``scenes(seed)`` (every scene, cycling, in a seeded order) and ``len``; plus
``logged_future(index)``, the ego's own logged trajectory for evaluating it as a plan.
"""

from __future__ import annotations

import glob
from collections import Counter, OrderedDict
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sparq.config import ConfigError, require
from sparq.scene.geometry import LaneIndex
from sparq.scene.model import HEADING, NO_LANE, VX, VY, X, Y, Scene, last_valid_step, wrap_angle
from sparq.scenes.scenarionet.config import ScenarioNetConfig
from sparq.scenes.scenarionet.mapconv import LogMap, convert_map
from sparq.scenes.scenarionet.reader import read_scenario
from sparq.scenes.scenarionet.route import derive_route
from sparq.scenes.scenarionet.tracks import LogTracks, convert_light_series, convert_tracks, time_grid

EGO_INVALID = "ego_invalid"  # skip reasons (keys of ScenarioNetSource.skipped) besides route's
OTHER_MAP = "logs_other_map"


@dataclass(frozen=True, eq=False)
class LogData:
    """One converted log: map, tracks and light series on the scene grid (world frame)."""

    path: Path
    dataset: str
    scenario_id: str
    map_name: str  # metadata.map ("" when absent)
    map: LogMap
    lane_index: LaneIndex
    tracks: LogTracks
    light_lanes: tuple[str, ...]  # raw id of the lane each light controls
    light_states: np.ndarray  # [G, T] int8

    @property
    def num_steps(self) -> int:
        return self.tracks.states.shape[1]


@dataclass(frozen=True)
class SceneEntry:
    """Where scene number ``i`` comes from."""

    file: int  # index into ScenarioNetSource.files
    t0: int  # step of t0 on the scene grid
    future: int  # valid logged ego steps after t0 (<= horizon)
    route: np.ndarray  # [R] int64 lane indices


def load_log(path: str | Path, cfg: ScenarioNetConfig) -> LogData:
    """Read and convert one ScenarioNet file (no caching)."""
    path = Path(path)
    d = read_scenario(path)
    md = d["metadata"]
    dataset = str(md.get("dataset") or d.get("version") or "unknown").lower()
    scenario_id = str(md.get("scenario_id") or md.get("id") or d.get("id") or path.stem)
    T_log = len(np.asarray(next(iter(d["tracks"].values()))["state"]["valid"]))
    grid = time_grid(md, T_log, cfg, path)
    tracks = convert_tracks(d, cfg, path, grid)
    light_lanes, light_states = convert_light_series(d, cfg, path, grid, T_log)
    log_map = convert_map(d, dataset, cfg.map, light_lanes, path)
    return LogData(path=path, dataset=dataset, scenario_id=scenario_id, map_name=str(md.get("map") or ""),
                   map=log_map,
                   lane_index=LaneIndex(log_map.map), tracks=tracks, light_lanes=tuple(light_lanes),
                   light_states=light_states)


def resolve_paths(paths: tuple[str, ...], pattern: str) -> list[Path]:
    """Files named by ``paths``: files, directories (searched with ``pattern``) or globs."""
    out: list[Path] = []
    for entry in paths:
        p = Path(entry).expanduser()
        if any(c in entry for c in "*?["):
            found = sorted(Path(x) for x in glob.glob(str(p), recursive=True) if Path(x).is_file())
        elif p.is_dir():
            found = sorted(x for x in p.glob(pattern) if x.is_file())
        elif p.is_file():
            found = [p]
        else:
            found = []
        require(len(found) > 0, "generator.paths", f"{entry!r} matches no file")
        out.extend(found)
    unique = list(dict.fromkeys(x.resolve() for x in out))
    require(len(unique) > 0, "generator.paths", "no ScenarioNet files given (set generator.paths=[...])")
    return unique


class ScenarioNetSource:
    """Scenes from ScenarioNet logs; built from the keys of ``conf/generator/scenarionet.yaml``
    (``hydra.utils.instantiate(cfg.generator)``) or from a :class:`ScenarioNetConfig`."""

    def __init__(self, config: ScenarioNetConfig | None = None, **keys: Any) -> None:
        if config is None:
            config = ScenarioNetConfig.from_mapping(keys)
        elif keys:
            raise ConfigError(f"pass either a ScenarioNetConfig or config keys, not both ({sorted(keys)})")
        self.cfg = config
        self.files = resolve_paths(config.paths, config.file_pattern)
        self._cache: OrderedDict[int, LogData] = OrderedDict()
        self._index: list[SceneEntry] | None = None
        self.skipped: Counter[str] = Counter()
        self.logs_parsed = 0  # how often a file was read and converted (cache misses)

    @classmethod
    def from_conf(cls, cfg: Mapping | Any) -> ScenarioNetSource:
        return cls(ScenarioNetConfig.from_mapping(cfg))

    # ---- logs -----------------------------------------------------------------------------
    def log(self, file: int) -> LogData:
        """The converted log ``self.files[file]`` (cached, least recently used dropped)."""
        if file in self._cache:
            self._cache.move_to_end(file)
            return self._cache[file]
        data = load_log(self.files[file], self.cfg)
        self.logs_parsed += 1
        self._cache[file] = data
        while len(self._cache) > self.cfg.cache_logs:
            self._cache.popitem(last=False)
        return data

    def clear_cache(self) -> None:
        self._cache.clear()

    # ---- index ----------------------------------------------------------------------------
    @property
    def index(self) -> list[SceneEntry]:
        if self._index is None:
            self._index = self._build_index()
        return self._index

    def _build_index(self) -> list[SceneEntry]:
        entries: list[SceneEntry] = []
        for f in range(len(self.files)):
            entries.extend(self._log_entries(f))
        return entries

    def _log_entries(self, file: int) -> list[SceneEntry]:
        c = self.cfg
        log = self.log(file)
        if c.maps and log.map_name not in c.maps:
            self.skipped[OTHER_MAP] += 1
            return []
        tr = log.tracks
        ego_valid = tr.valid[tr.ego]
        ego = tr.states[tr.ego]
        T = log.num_steps
        out = []
        for t0 in range(c.history - 1, T - c.min_future, c.stride):
            window = ego_valid[t0 - c.history + 1:t0 + c.min_future + 1]
            if not window.all():
                self.skipped[EGO_INVALID] += 1
                continue
            after = ego_valid[t0 + 1:t0 + max(c.horizon, c.route.match_steps) + 1]
            driven = len(after) if after.all() else int(np.argmin(after))
            future = min(driven, c.horizon)
            poses = ego[t0:t0 + min(driven, c.route.match_steps) + 1]
            route, reason = derive_route(log.map.map, log.lane_index, log.map.straightest,
                                         poses[:, X:Y + 1], poses[:, HEADING], c.min_route_length, c.route)
            if route is None:
                self.skipped[reason] += 1
                continue
            out.append(SceneEntry(file=file, t0=t0, future=future, route=route))
        return out

    def __len__(self) -> int:
        return len(self.index)

    def entry(self, index: int) -> SceneEntry:
        n = len(self)
        if n == 0:
            raise RuntimeError(f"no usable scenes in {len(self.files)} ScenarioNet file(s); "
                               f"skipped: {dict(self.skipped)}")
        return self.index[index % n]

    def split_groups(self) -> np.ndarray:
        """``[len]`` log number of every scene: scenes cut from one log overlap in time, so a
        dataset puts all of them in the same split."""
        return np.array([e.file for e in self.index], dtype=np.int64)

    def scenes_per_log(self) -> dict[str, int]:
        """Number of scenes cut from each file (keyed by file name, or path where names repeat)."""
        names = [f.name for f in self.files]
        keys = [str(f) if names.count(f.name) > 1 else f.name for f in self.files]
        counts = Counter(keys[e.file] for e in self.index)
        return {k: counts.get(k, 0) for k in keys}

    # ---- scenes ---------------------------------------------------------------------------
    def scene(self, seed: int) -> Scene:
        """Scene number ``seed`` modulo ``len(self)`` (deterministic); ``scene.seed = seed``."""
        return self._make_scene(self.entry(seed), seed)

    def scenes(self, seed: int = 0) -> Iterator[Scene]:
        """Every scene, then again (cycling). With ``shuffle``, each cycle visits the logs in a
        seeded order and the scenes of each log in a seeded order (a log stays cached while its
        scenes are cut). ``scene.seed`` is the scene's number, so ``scene(s.seed)`` rebuilds it."""
        by_file: dict[int, list[int]] = {}
        for i, e in enumerate(self.index):
            by_file.setdefault(e.file, []).append(i)
        if not by_file:
            self.entry(0)  # raises with the skip counts
        cycle = 0
        while True:
            files = sorted(by_file)
            rng = np.random.default_rng([seed, cycle]) if self.cfg.shuffle else None
            if rng is not None:
                files = [files[i] for i in rng.permutation(len(files))]
            for f in files:
                ids = by_file[f]
                if rng is not None:
                    ids = [ids[i] for i in rng.permutation(len(ids))]
                for i in ids:
                    yield self._make_scene(self.index[i], i)
            cycle += 1

    def logged_future(self, index: int) -> np.ndarray:
        """``[horizon + 1, 4]`` the ego's logged x, y, heading, speed at t0 and each plan step
        (world frame); steps past the end of the log (or of the ego's track) are NaN."""
        e = self.entry(index)
        ego = self.log(e.file).tracks.states[self.log(e.file).tracks.ego]
        out = np.full((self.cfg.horizon + 1, 4), np.nan)
        rows = ego[e.t0:e.t0 + e.future + 1]
        out[:len(rows), 0:2] = rows[:, X:Y + 1]
        out[:len(rows), 2] = rows[:, HEADING]
        out[:len(rows), 3] = np.hypot(rows[:, VX], rows[:, VY])
        return out

    def logged_plan(self, index: int, ego_frame: bool = True) -> np.ndarray:
        """``[horizon + 1, 6]`` the logged ego future in plan columns (x, y, heading, speed,
        acceleration, curvature; ``sparq.planning.plans``) for evaluating it as a plan: in the
        ego frame at t0 (that of ``scene(index).to_ego_frame()``) or the world frame.
        Acceleration and curvature are finite differences (curvature 0 below
        ``logged_min_speed``); steps past the end of the log are NaN."""
        fut = self.logged_future(index)
        out = np.full((len(fut), 6), np.nan)
        n = int(np.sum(np.isfinite(fut[:, 0])))
        x, y, h, v = fut[:n].T
        if ego_frame:
            e = self.entry(index)
            tr = self.log(e.file).tracks
            ex, ey, eh = tr.states[tr.ego, e.t0, [X, Y, HEADING]]
            c, s = np.cos(-eh), np.sin(-eh)
            x, y = c * (x - ex) - s * (y - ey), s * (x - ex) + c * (y - ey)
            h = wrap_angle(h - eh)
        dt = self.cfg.dt
        if n >= 2:
            acc = np.gradient(v, dt)
            turn = np.gradient(np.unwrap(h), dt)
        else:
            acc = turn = np.zeros(n)
        moving = v >= self.cfg.logged_min_speed
        curv = np.where(moving, turn / np.maximum(v, self.cfg.logged_min_speed), 0.0)
        out[:n] = np.stack([x, y, h, v, acc, curv], axis=1)
        return out

    def _make_scene(self, e: SceneEntry, seed: int) -> Scene:
        c = self.cfg
        log = self.log(e.file)
        tr = log.tracks
        H = c.history
        window = slice(e.t0 - H + 1, e.t0 + 1)
        valid = tr.valid[:, window]
        states = tr.states[:, window] * valid[..., None]
        ego = tr.states[tr.ego, window]
        last = last_valid_step(valid)
        last_xy = states[np.arange(len(states)), last, X:Y + 1]
        near = np.hypot(*(last_xy - ego[-1, X:Y + 1]).T) <= c.agents.radius
        keep = valid.any(axis=1) & near
        keep[tr.ego] = False
        light_lane, light_state = self._lights(log, e)
        return Scene(
            ego=ego, route=e.route, agents=states[keep], agents_valid=valid[keep],
            agents_type=tr.types[keep], agents_id=tr.ids[keep], map=log.map.map,
            light_lane=light_lane, light_state=light_state, dt=c.dt,
            source=f"scenarionet/{log.dataset}", log_id=log.scenario_id, time_index=e.t0, seed=seed)

    def rollout(self, seed: int, steps: int, visible_lateral: float = 2.0) -> LoggedRollout:
        """Scene ``seed`` and its agents' logged tracks over ``steps`` steps after t0 (a log
        replay: the agents do what they did, whatever the ego does; ``visible_lateral`` is
        unused, a replay does not react)."""
        e = self.entry(seed)
        tr = self.log(e.file).tracks
        scene = self._make_scene(e, seed)
        row = {int(i): r for r, i in enumerate(tr.ids)}
        rows = np.array([row[int(a)] for a in scene.agents_id], np.int64)
        t = np.arange(e.t0 + 1, e.t0 + 1 + int(steps))
        inside = t < tr.states.shape[1]
        states = np.zeros((len(rows), int(steps), 7))
        valid = np.zeros((len(rows), int(steps)), bool)
        states[:, inside] = tr.states[rows][:, t[inside]]
        valid[:, inside] = tr.valid[rows][:, t[inside]]
        return LoggedRollout(scene, states, valid)

    def light_series(self, index: int, count: int) -> tuple[np.ndarray, np.ndarray]:
        """Light lanes of scene ``index`` and their states ``[L, count]`` from its t0 on (the
        last logged state held past the end of the log): what a replay of the log needs."""
        e = self.entry(index)
        return self._lights(self.log(e.file), e, count)

    def _lights(self, log: LogData, e: SceneEntry, count: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Light state of each approach lane over t0..t0+horizon (or ``count`` steps). An
        approach lane that feeds several controlled lanes takes the one the route continues
        into, else the one it enters most straight. Past the end of the log the last state is
        held."""
        T = log.num_steps
        count = self.cfg.horizon + 1 if count is None else int(count)
        steps = np.minimum(np.arange(e.t0, e.t0 + count), T - 1)
        route = [int(x) for x in e.route]
        index = {fid: i for i, fid in enumerate(log.map.lane_ids)}
        best: dict[int, tuple[tuple, np.ndarray]] = {}
        for g, controlled in enumerate(log.light_lanes):
            c_idx = index.get(controlled, NO_LANE)
            for approach, turn in log.map.approach_lanes(controlled):
                follows = approach in route and c_idx in route and route.index(c_idx) == route.index(approach) + 1
                key = (not follows, turn, g)  # smaller is better
                if approach not in best or key < best[approach][0]:
                    best[approach] = (key, log.light_states[g, steps])
        lanes = np.array(sorted(best), np.int64)
        states = np.array([best[int(a)][1] for a in lanes], np.int8).reshape(len(lanes), len(steps))
        return lanes, states


class LoggedRollout:
    """A real log's :class:`sparq.scenes.Rollout`: the agents' logged tracks, whatever the ego does."""

    def __init__(self, scene: Scene, states: np.ndarray, valid: np.ndarray) -> None:
        self.scene, self._states, self._valid = scene, states, valid

    def drive(self, ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        T = len(ego)
        if T > self._states.shape[1]:
            raise ValueError(f"LoggedRollout.drive: {T} steps asked, {self._states.shape[1]} recorded")
        return self._states[:, :T].copy(), self._valid[:, :T].copy()
