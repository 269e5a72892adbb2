"""The synthetic scene source: seed -> map family -> traffic -> warm-up -> :class:`Scene`.

``SyntheticSource(**cfg)`` (``hydra.utils.instantiate(cfg.generator)`` with
``conf/generator/synthetic.yaml``) exposes :meth:`SyntheticSource.scene` (one scene fully
determined by its seed) and :meth:`SyntheticSource.scenes` (an endless deterministic stream).
Scenes are in the world frame; consumers call :meth:`Scene.to_ego_frame`.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
from omegaconf import DictConfig

from sparq.scene.model import MapData, Scene
from sparq.scenes.synthetic.config import SyntheticConfig, pick
from sparq.scenes.synthetic.maps import World, build_world
from sparq.scenes.synthetic.overlap import box_overlaps, keep_non_overlapping
from sparq.scenes.synthetic.live import SyntheticRollout, SyntheticWorld, frame_states
from sparq.scenes.synthetic.traffic import LiveTraffic, SimResult, Scenario, populate, simulate

SOURCE_NAME = "synthetic"


def derive_seed(seed: int, index: int) -> int:
    """Seed of scene ``index`` of the stream started with ``seed`` (numpy ``SeedSequence``)."""
    state = np.random.SeedSequence(entropy=int(seed), spawn_key=(int(index),)).generate_state(2, np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1]))  # < 2**63, fits the scene's int64 seed


class SyntheticSource:
    """Procedural scenes: straight and curved roads, signalised 4-way and T intersections with
    crosswalks, merges; IDM traffic, cyclists, pedestrians, parked vehicles and static objects.

    Keyword arguments are the keys of ``conf/generator/synthetic.yaml``; invalid values raise
    :class:`sparq.config.ConfigError` naming the key.
    """

    def __init__(self, **cfg: Any) -> None:
        self.config = SyntheticConfig.from_mapping(cfg)

    @classmethod
    def from_conf(cls, cfg: Mapping | DictConfig) -> SyntheticSource:
        return cls(**{k: v for k, v in dict(cfg).items() if k != "_target_"})

    @property
    def families(self) -> tuple[str, ...]:
        return self.config.family_names

    def scene(self, seed: int, family: str | None = None) -> Scene:
        """The scene of ``seed`` (same seed and config -> byte-identical scene). ``family``
        forces a map family instead of drawing one by weight (the rest stays seeded)."""
        scenario, result, rng = self._draw(seed, family)
        return self._assemble(scenario, result, rng, int(seed))

    def world(self, seed: int, num_steps: int, family: str | None = None,
              visible_lateral: float = 2.0) -> SyntheticWorld:
        """The world of ``seed`` driven on from the scene's t0 for ``num_steps`` steps, with the
        ego driven from outside and the traffic reacting to it (closed loop).
        ``world(seed, n).scene()`` at the start equals ``scene(seed)`` in its agents' states."""
        scenario, result, rng = self._draw(seed, family)
        frame_rng = copy.deepcopy(rng)
        scene = self._assemble(scenario, result, rng, int(seed))
        rot, shift, yaw = self._frame(frame_rng)
        traffic = LiveTraffic(scenario, self.config, num_steps, run=result.warmup)
        return SyntheticWorld(scene, traffic, result, rot, shift, yaw, scenario.world, visible_lateral)

    def rollout(self, seed: int, steps: int, visible_lateral: float = 2.0) -> SyntheticRollout:
        """The scene of ``seed`` and what its agents really do over ``steps`` steps after t0
        (``labels.futures: actual``): :meth:`world` driven on by the caller's ego."""
        return SyntheticRollout(self.world(seed, steps, visible_lateral=visible_lateral))

    def _draw(self, seed: int, family: str | None) -> tuple[Scenario, SimResult, np.random.Generator]:
        cfg = self.config
        rng = np.random.default_rng(int(seed))
        forced = family
        # A scene whose ego crawls at t0 (queues, red lights) is kept with crawl_keep_prob, else
        # redrawn from the same generator: stopped egos stay in the data without dominating it.
        for attempt in range(cfg.ego.max_redraws + 1):
            k = pick(rng, list(cfg.family_weights))
            family = cfg.family_names[k] if forced is None else forced
            world = build_world(family, cfg, rng)
            scenario = populate(world, cfg, rng)
            result = simulate(scenario, cfg)
            speed = float(np.hypot(*result.states[0, -1, 3:5]))
            if (speed >= cfg.ego.crawl_speed or attempt == cfg.ego.max_redraws
                    or rng.random() < cfg.ego.crawl_keep_prob):
                break
        return scenario, result, rng

    def _frame(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
        """The random world frame of a scene: rotation, shift and yaw."""
        yaw = float(rng.uniform(-np.pi, np.pi))
        shift = rng.uniform(-self.config.world_offset, self.config.world_offset, 2)
        c, s = np.cos(yaw), np.sin(yaw)
        return np.array([[c, -s], [s, c]]), shift, yaw

    def scenes(self, seed: int) -> Iterator[Scene]:
        """Endless stream: scene ``i`` is ``scene(derive_seed(seed, i))``."""
        i = 0
        while True:
            yield self.scene(derive_seed(seed, i))
            i += 1

    # ---- assembling the scene ---------------------------------------------------------------
    def _assemble(self, sc: Scenario, res: SimResult, rng: np.random.Generator, seed: int) -> Scene:
        cfg, w = self.config, sc.world
        states = res.states
        t0 = states[:, -1]
        near = np.hypot(t0[:, 0] - t0[0, 0], t0[:, 1] - t0[0, 1]) <= cfg.agent_radius
        keep = near.copy()
        idx = np.flatnonzero(near)
        ov = box_overlaps(t0[idx, 0], t0[idx, 1], t0[idx, 2], t0[idx, 5], t0[idx, 6], cfg.overlap_margin)
        keep[idx] = keep_non_overlapping(ov, res.priority[idx])
        keep[0] = True
        agents = np.flatnonzero(keep)[1:]
        route = self._route(sc, res.ego_s_t0)
        light_lane = np.flatnonzero(np.asarray(w.lane_signal) >= 0)
        times = res.times[-1] + np.arange(cfg.horizon + 1) * cfg.dt
        light_state = (w.signals.states(times)[np.asarray(w.lane_signal)[light_lane]]
                       if len(light_lane) else np.zeros((0, cfg.horizon + 1), np.int8))
        rot, shift, yaw = self._frame(rng)
        mp = _map_data(w, rot, shift)
        st = frame_states(states, rot, shift, yaw)
        A, H = len(agents), cfg.history
        return Scene(ego=st[0], route=np.asarray(route, np.int64), agents=st[agents],
                     agents_valid=np.ones((A, H), bool), agents_type=res.kind[agents].astype(np.int8),
                     agents_id=agents.astype(np.int64), map=mp, light_lane=light_lane.astype(np.int64),
                     light_state=light_state.astype(np.int8), dt=cfg.dt, source=SOURCE_NAME,
                     log_id=w.family, time_index=int(round(cfg.t0 / cfg.dt)), seed=seed)

    @staticmethod
    def _route(sc: Scenario, s_t0: float) -> list[int]:
        """Lanes of the ego's path from the one it is on at t0 to the end of the path."""
        lanes = sc.ego_lanes
        starts = np.concatenate([[0.0], np.cumsum(sc.world.lane_length[list(lanes)])])
        k = int(np.clip(np.searchsorted(starts, s_t0, side="right") - 1, 0, len(lanes) - 1))
        return list(lanes[k:])


def _map_data(w: World, rot: np.ndarray, shift: np.ndarray) -> MapData:
    """The world's map under ``p -> rot p + shift`` as :class:`MapData`."""
    tf = lambda p: p @ rot.T + shift  # noqa: E731

    def pack(polys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        off = np.zeros(len(polys) + 1, np.int64)
        if not polys:
            return np.zeros((0, 2)), off
        off[1:] = np.cumsum([len(p) for p in polys])
        return tf(np.concatenate(polys, axis=0)), off

    succ = w.successors
    s_off = np.zeros(w.num_lanes + 1, np.int64)
    s_off[1:] = np.cumsum([len(x) for x in succ])
    s_ids = np.array([j for x in succ for j in x], np.int64)
    pred: list[list[int]] = [[] for _ in range(w.num_lanes)]
    for i, x in enumerate(succ):
        for j in x:
            pred[j].append(i)
    p_off = np.zeros(w.num_lanes + 1, np.int64)
    p_off[1:] = np.cumsum([len(x) for x in pred])
    p_ids = np.array([j for x in pred for j in x], np.int64)
    line_xy, line_off = pack(w.lines)
    cw_xy, cw_off = pack(w.crosswalks)
    ar_xy, ar_off = pack(w.areas)
    stop = np.asarray(w.stop_lines, np.float64).reshape(-1, 2, 2)
    return MapData(
        lane_xy=tf(w.lane_xy), lane_offsets=w.lane_offsets, lane_width=np.asarray(w.lane_width),
        lane_speed_limit=np.asarray(w.lane_speed_limit), lane_is_connector=np.asarray(w.lane_is_connector, bool),
        lane_left=np.asarray(w.lane_left, np.int64), lane_right=np.asarray(w.lane_right, np.int64),
        lane_succ_offsets=s_off, lane_succ=s_ids, lane_pred_offsets=p_off, lane_pred=p_ids,
        line_xy=line_xy, line_offsets=line_off, line_type=np.asarray(w.line_type, np.int8),
        crosswalk_xy=cw_xy, crosswalk_offsets=cw_off, area_xy=ar_xy, area_offsets=ar_off,
        stop_line_xy=tf(stop.reshape(-1, 2)).reshape(-1, 2, 2),
        stop_line_lane=np.asarray(w.stop_line_lane, np.int64))
