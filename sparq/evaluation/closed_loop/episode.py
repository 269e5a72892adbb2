"""One closed-loop episode, every arm on the same world, seed and failure.

Every ``replan_steps`` steps each arm perceives the world (the true scene, minus the missed
agent while the failure lasts, for the arms that suffer it), plans with the trajectory tree and
the rule hierarchy on the perceived scene (the candidate: the best plan), lets its policy keep or
replace the candidate, and follows the chosen plan until the next replan; the world moves one
step at a time (the synthetic traffic reacts to the ego). Policies:

- ``planner`` (arms ``perfect`` and ``no_monitor``): the candidate;
- ``sparq``: SPARQ's classes of every plan given the report, then the repair rule
  (:func:`sparq.monitor.repair.choose_repair`);
- a reachability baseline (``frt3d``, ``frt4d``, ``game``): its classes, the same repair rule;
- ``brake_on_report``: the comfortable-stop plan whenever a report arrives;
- ``rule_check``: the repair rule on the rule check on the report (the labels of the perceived
  scene plus the reported agent, as reported: the same input SPARQ gets), the strongest simple
  alternative.

Monitor arms act only on replans that get a report; without one they drive like the planner.
Arms whose states are equal share the planning work: the tree, labels and method outputs are
memoised per perceived scene within an episode, which is exact (the same input gives the same
output) and makes arms that never diverge cost little more than one.
"""

from __future__ import annotations

import copy
import hashlib
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from sparq.evaluation.closed_loop.config import SimulateConfig
from sparq.evaluation.closed_loop.contacts import ContactTracker
from sparq.evaluation.closed_loop.worlds import World
from sparq.failures import (F_VALID, FailureConfig, MonteCarloConfig, ReportConfig, complete_report, draw_report,
                            monte_carlo_rule_check, rule_check_labels)
from sparq.failures.injection import anchor_weights
from sparq.monitor.repair import choose_repair
from sparq.planning.labeller import Labeller, LabellerConfig
from sparq.planning.plans import PACCEL, PHEADING, PSPEED, PX, PY
from sparq.planning.reward import SAFE, reward
from sparq.planning.rules import COLLISION
from sparq.planning.tree import TreeConfig, build_tree
from sparq.scene.model import (HEADING, LENGTH, VX, VY, WIDTH, X, Y, Scene, SceneValidationError, transform_states,
                               wrap_angle)

POLICIES = {"perfect": "planner", "no_monitor": "planner", "sparq": "sparq", "brake_on_report": "brake",
            "rule_check": "rule_check", "mc_rule_check": "mc_rule_check", "oracle": "oracle"}


@dataclass
class Context:
    """What every episode needs: configs, the monitor and the baselines (loaded once per process)."""

    sim: SimulateConfig
    tree: TreeConfig
    labeller: LabellerConfig
    failure: FailureConfig
    report: ReportConfig
    agent_radius: float
    monitor: Any = None  # SparqMonitor
    baselines: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class EpisodeSpec:
    """Which world, which failure: ``seed`` seeds the missed agent, the failure length and
    every report of the episode (the same for every arm)."""

    index: int
    seed: int
    onset_step: int
    duration_steps: int


@dataclass
class ArmRecord:
    """What one arm did in one episode (world frame)."""

    ego: np.ndarray  # [H + T, 7] history, then every simulated step
    accel: np.ndarray  # [T] longitudinal acceleration executed at each step
    agents: np.ndarray  # [M, H + T, 7]
    agents_valid: np.ndarray  # [M, H + T]
    replans: int = 0
    reports: int = 0  # replans that got a monitor report
    interventions: int = 0  # replans whose executed plan is not the candidate
    false_interventions: int = 0  # ... while the candidate was truly Safe
    no_plan: int = 0  # replans without a feasible plan (the ego then brakes comfortably)
    left_route: int = 0  # replans with the ego too far from its route for a scene (it brakes, no plan)
    plans: list = field(default_factory=list)  # (step, chosen plan [51, 6] world frame, repaired)
    collision_step: int = -1  # step of the first at-fault collision (the arm's episode ends there); -1: none
    collision_body: int = -1  # body id it hit
    steps: int = 0  # steps driven: the episode's length, or up to the collision

    @property
    def collided(self) -> bool:
        return self.collision_step >= 0


@dataclass
class Episode:
    spec: EpisodeSpec
    provenance: dict
    missed_id: int  # body id of the missed agent (-1: none)
    body_ids: np.ndarray
    body_types: np.ndarray
    light_lane: np.ndarray
    light_state: np.ndarray  # [L, T + 1] from the start
    map: Any
    route: np.ndarray
    history: int
    dt: float
    arms: dict[str, ArmRecord]


def _key(*arrays: np.ndarray) -> bytes:
    h = hashlib.blake2b(digest_size=20)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.digest()


def _to_world(traj: np.ndarray, origin: np.ndarray) -> np.ndarray:
    ox, oy, oh = origin
    c, s = np.cos(oh), np.sin(oh)
    out = np.array(traj, dtype=np.float64, copy=True)
    out[:, PX] = ox + c * traj[:, PX] - s * traj[:, PY]
    out[:, PY] = oy + s * traj[:, PX] + c * traj[:, PY]
    out[:, PHEADING] = wrap_angle(traj[:, PHEADING] + oh)
    return out


def _to_frame(state: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """A world-frame state ``[7]`` in the frame whose origin pose (world frame) is ``origin``."""
    ox, oy, oh = origin
    c, s = np.cos(-oh), np.sin(-oh)
    out = np.array(state, dtype=np.float64, copy=True)
    dx, dy = state[X] - ox, state[Y] - oy
    out[X], out[Y] = c * dx - s * dy, s * dx + c * dy
    out[VX], out[VY] = c * state[VX] - s * state[VY], s * state[VX] + c * state[VY]
    out[HEADING] = wrap_angle(state[HEADING] - oh)
    return out


class _Planner:
    """Tree, labels and method outputs per perceived scene, memoised within one episode."""

    def __init__(self, ctx: Context) -> None:
        self.ctx = ctx
        self.cache: dict[bytes, dict] = {}

    def plan(self, scene: Scene, key: bytes, waived: np.ndarray | None = None) -> dict:
        """``waived [A]``: the scene's agents in a rear-end overlap with the ego whose first
        contact the arm's contact tracker saw (part of ``key``)."""
        hit = self.cache.get(key)
        if hit is None:
            se = scene
            tree = build_tree(se, self.ctx.tree)
            plans = tree.as_plans()
            hit = {"scene": se, "tree": tree, "plans": plans, "methods": {}}
            if plans.mask.any():
                lab = Labeller(se, plans, self.ctx.labeller, waived=waived)
                labels = lab.labels()
                hit.update(labeller=lab, labels=labels, candidate=self._choose(labels, plans.mask))
            self.cache[key] = hit
        return hit

    def _choose(self, labels: Any, mask: np.ndarray) -> int:
        return choose_with_margin(labels.robustness, mask, self.ctx.sim.base_planner.clearance_margin,
                                  self.ctx.labeller, int(labels.candidate))

    def method(self, p: dict, name: str, report: np.ndarray, seed: tuple = ()) -> tuple[np.ndarray, np.ndarray]:
        """``(classes [N], critical score [N])`` of a method on the perceived scene and report
        (``oracle``: ``report`` is the missed agent's true future ``[T, 3]`` and size, flattened:
        :func:`_true_future`)."""
        k = (name, report.tobytes())
        if k in p["methods"]:
            return p["methods"][k]
        se, plans, lab = p["scene"], p["plans"], p["labeller"]
        if name == "sparq":
            mon = self.ctx.monitor
            kw = {"planner_labels": p["labels"]} if getattr(mon, "takes_planner_labels", False) else {}
            s = mon.score(se, report, plans, **kw)
            probs = np.asarray(s.probs, np.float64)
            out = (np.asarray(s.classes, np.int64), probs[:, 2])
        elif name == "rule_check":
            labels = rule_check_labels(lab, report, self.ctx.report.unknown)
            out = (labels.cls.astype(np.int64), -labels.reward)
        elif name == "mc_rule_check":
            mc = self.ctx.sim.mc_rule_check
            rng = np.random.default_rng([mc.seed, *seed])
            cls, r, critical_share = monte_carlo_rule_check(lab, report, self.ctx.report,
                                                            MonteCarloConfig(mc.draws, mc.quantile), rng)
            out = (np.asarray(cls, np.int64), critical_share - np.tanh(r) / (2.0 * mc.draws))
        elif name == "oracle":
            T = plans.traj.shape[1] - 1
            future, size = report[:T * 3].reshape(T, 3), report[T * 3:]
            labels = lab.with_column(lab.future_column(future, size))
            out = (labels.cls.astype(np.int64), -labels.reward)
        else:
            full = complete_report(report, se, self.ctx.report.unknown)  # a tube starts from a full state
            _, reward, cls = self.ctx.baselines[name].classify(se, full, plans, labeller=lab)
            out = (np.asarray(cls, np.int64), -np.asarray(reward, np.float64))
        p["methods"][k] = out
        return out

    def true_candidate_class(self, p: dict, missed_state: np.ndarray | None, missed_type: int) -> int:
        """True class of the candidate: the labels of the perceived scene plus the missed agent."""
        if missed_state is None:
            return int(p["labels"].cls[p["candidate"]])
        k = ("truth", missed_state.tobytes())
        if k not in p["methods"]:
            p["methods"][k] = p["labeller"].with_agent(missed_state, missed_type).cls
        return int(p["methods"][k][p["candidate"]])


def choose_with_margin(robustness: np.ndarray, mask: np.ndarray, margin: float, labeller: LabellerConfig,
                       candidate: int | None = None) -> int:
    """The base planner's candidate with a clearance margin: among the plans that keep at least
    ``margin`` m from every agent and satisfy the same rules as the labels' best plan
    (``candidate``; computed when not given), the one of best reward; the labels' best where none
    does, or where it does not keep clear of every agent itself. So a margin never trades a
    lower rule (staying on the road, the route) for room, and a contact is never preferred to a
    near miss. A margin in the choice, not in the labels; 0: the labels' best."""
    rob = np.asarray(robustness, np.float64)
    r = np.where(mask, reward(rob, labeller.reward), -np.inf)
    best = int(np.argmax(r)) if candidate is None else int(candidate)
    if margin <= 0 or rob[best, COLLISION] <= 0:
        return best
    sat = rob > 0
    ok = mask & (rob[:, COLLISION] >= margin) & (sat[:, 1:] == sat[best, 1:]).all(axis=1)
    if not ok.any() or ok[best]:
        return best
    return int(np.argmax(np.where(ok, r, -np.inf)))


def _true_future(world: World, ego: np.ndarray, plan: np.ndarray, row: int, horizon: int, origin: np.ndarray,
                 state: np.ndarray) -> np.ndarray:
    """What the oracle knows of the missed agent (body ``row``): its future ``[horizon, 3]``
    (x, y, heading in the scene frame of ``origin``) if the ego drove the plan ``plan``
    (``[horizon + 1, 6]``, world frame), from a copy of the world rolled on (the reactive traffic
    answers that ego), then its length and width, flattened. Past the world's end it moves on at
    its last velocity; steps where it is gone are far away."""
    w = copy.deepcopy(world, memo={id(world.map): world.map})
    out = np.zeros((horizon, 3))
    prev, last = ego, state
    for j in range(horizon):
        try:
            ag, va = w.step(prev)
            cur = ag[row] if va[row] else np.array([1e6, 1e6, 0.0, 0.0, 0.0, state[LENGTH], state[WIDTH]])
            last = cur
        except IndexError:  # the world ends (a log, or the steps prepared): constant velocity from there
            cur = last.copy()
            cur[X] += cur[VX] * world.dt
            cur[Y] += cur[VY] * world.dt
            last = cur
        out[j] = _to_frame(cur, origin)[[X, Y, HEADING]]
        q = plan[j + 1]
        prev = np.array([q[PX], q[PY], q[PHEADING], q[PSPEED] * np.cos(q[PHEADING]), q[PSPEED] * np.sin(q[PHEADING]),
                         ego[LENGTH], ego[WIDTH]])
    return np.concatenate([out.ravel(), [state[LENGTH], state[WIDTH]]])


def _report(state: np.ndarray, agent_type: int, rng: np.random.Generator, ctx: Context) -> np.ndarray | None:
    """The monitor's report ``[REPORT_DIM]`` of the missed agent (scene frame) under the report
    model ``failure.report`` (the one the dataset uses), or None when the monitor misses it."""
    r = draw_report(state, agent_type, ctx.report, rng)
    return r if r[F_VALID] >= 0.5 else None


class _ArmState:
    def __init__(self, name: str, world: World, H: int, T: int) -> None:
        self.name, self.world = name, world
        self.policy = POLICIES.get(name, "baseline")
        self.failure = name != "perfect"
        hist, hv = world.history()
        M = len(world.body_ids)
        self.ego = np.zeros((H + T, 7))
        self.ego[:H] = world.ego_history
        self.agents = np.zeros((M, H + T, 7))
        self.valid = np.zeros((M, H + T), bool)
        self.agents[:, :H], self.valid[:, :H] = hist, hv
        self.accel = np.zeros(T)
        self.rec = ArmRecord(self.ego, self.accel, self.agents, self.valid, steps=T)
        self.contacts: ContactTracker | None = None

    def end(self, step: int, row: int) -> None:
        """The first at-fault collision, at ``step`` with body row ``row``: the arm's episode ends."""
        self.rec.collision_step, self.rec.steps = step, step
        self.rec.collision_body = int(self.world.body_ids[row])

    @property
    def ended(self) -> bool:
        return self.rec.collided


@dataclass(frozen=True)
class _Frame:
    """The episode frame: the ego frame at the start of the episode. Every scene of the episode
    is built in it, so that the map (and what the planner memoises per map) is shared by every
    replan and arm; the monitor's inputs are moved to the ego frame of each replan anyway."""

    rot: np.ndarray
    trans: np.ndarray
    dheading: float
    origin: np.ndarray  # pose of the frame in the world frame
    map: Any

    @classmethod
    def at(cls, ego: np.ndarray, m: Any) -> _Frame:
        ex, ey, eh = float(ego[X]), float(ego[Y]), float(ego[HEADING])
        c, s = np.cos(-eh), np.sin(-eh)
        rot = np.array([[c, -s], [s, c]])
        trans = -rot @ np.array([ex, ey])
        return cls(rot, trans, -eh, np.array([ex, ey, eh]), m.transformed(rot, trans))


def _scene_at(st: _ArmState, n: int, H: int, world: World, ctx: Context, seed: int, drop_id: int,
              horizon: int, frame: _Frame) -> tuple[Scene, int, np.ndarray]:
    """The true scene at step ``n`` (episode frame) minus body ``drop_id``; also the row of the
    dropped body in the scene's agents before dropping (-1: not in the scene), and which of the
    scene's agents are in a waived rear-end overlap with the ego (the arm's contact tracker)."""
    ego = st.ego[n:n + H]
    ag, va = st.agents[:, n:n + H], st.valid[:, n:n + H]
    last = np.where(va[:, -1], np.hypot(ag[:, -1, X] - ego[-1, X], ag[:, -1, Y] - ego[-1, Y]), np.inf)
    keep = va.any(axis=1) & (last <= ctx.agent_radius)
    dropped = keep & (world.body_ids == drop_id)
    rows = np.flatnonzero(keep & ~dropped)
    lanes, lights = world.lights(horizon + 1)
    f = frame
    agents = transform_states(ag[rows], f.rot, f.trans, f.dheading) * va[rows][..., None]
    scene = Scene(ego=transform_states(ego, f.rot, f.trans, f.dheading), route=world.route, agents=agents,
                  agents_valid=va[rows], agents_type=world.body_types[rows], agents_id=world.body_ids[rows], map=f.map,
                  light_lane=lanes, light_state=lights, dt=world.dt, source=str(world.provenance["source"]),
                  log_id=str(world.provenance["log_id"]), time_index=n, seed=seed, frame_origin=f.origin)
    waived = st.contacts.waived[rows] if st.contacts is not None else np.zeros(len(rows), bool)
    return scene, int(np.flatnonzero(dropped)[0]) if dropped.any() else -1, waived


def _brake_plan(ego: np.ndarray, steps: int, dt: float, decel: float) -> np.ndarray:
    """Straight comfortable stop from the ego state (when the tree has no feasible plan)."""
    v0 = float(np.hypot(ego[VX], ego[VY]))
    t = np.arange(steps + 1) * dt
    t_stop = v0 / decel if decel > 0 else np.inf
    tt = np.minimum(t, t_stop)
    dist = v0 * tt - 0.5 * decel * tt * tt
    out = np.zeros((steps + 1, 6))
    out[:, PX] = ego[X] + dist * np.cos(ego[HEADING])
    out[:, PY] = ego[Y] + dist * np.sin(ego[HEADING])
    out[:, PHEADING] = ego[HEADING]
    out[:, PSPEED] = np.maximum(v0 - decel * tt, 0.0)
    out[:, PACCEL] = np.where(t < t_stop, -decel, 0.0)
    return out


def run_episode(make_world: Callable[[], World], spec: EpisodeSpec, ctx: Context, arms: list[str]) -> Episode:
    """Run every arm of ``arms`` on the world ``make_world()`` builds, with the failure of ``spec``."""
    sim = ctx.sim
    world0 = make_world()
    dt = world0.dt
    R = int(round(sim.episodes.replan_interval / dt))
    T = int(min(round(sim.episodes.duration / dt), world0.num_steps))
    H = world0.ego_history.shape[0]
    horizon = ctx.tree.horizon_steps
    lanes0, lights0 = world0.lights(T + 1)
    frame = _Frame.at(world0.ego_history[-1], world0.map)
    worlds = {a: copy.deepcopy(world0, memo={id(world0.map): world0.map}) for a in arms}
    states = {a: _ArmState(a, worlds[a], H, T) for a in arms}
    for st in states.values():
        st.contacts = ContactTracker(st.ego[:H], st.agents[:, :H], st.valid[:, :H], ctx.labeller.rules)
        if st.contacts.start_hit >= 0:  # an at-fault overlap already at t0
            st.end(0, st.contacts.start_hit)
    planner = _Planner(ctx)
    rng = np.random.default_rng([spec.seed, 7])
    missed_id, missed_type = -1, 0
    fail_lo, fail_hi = spec.onset_step, spec.onset_step + spec.duration_steps
    decel = float(ctx.tree.comfortable_deceleration)
    for n in range(0, T, R):
        if n >= fail_lo and missed_id < 0 and n < fail_hi and n == (fail_lo + R - 1) // R * R:
            missed_id, missed_type = _choose_missed(states["perfect"], n, H, worlds["perfect"], ctx, spec, rng,
                                                    horizon, frame, planner)
        active = fail_lo <= n < fail_hi and missed_id >= 0
        for a in arms:
            st, w = states[a], worlds[a]
            if st.ended:
                continue
            drop = missed_id if (active and st.failure) else -1
            st.rec.replans += 1
            try:
                scene, drop_row, waived = _scene_at(st, n, H, w, ctx, spec.seed, drop, horizon, frame)
            except SceneValidationError:  # the ego left its route (after a crash or a bad repair)
                scene, p = None, {}
                st.rec.left_route += 1
            if scene is not None:
                p = planner.plan(scene, _scene_key(scene, n, waived), waived)
                se = p["scene"]
            if "candidate" not in p:
                st.rec.no_plan += 1
                traj = _brake_plan(st.ego[H - 1 + n], R, dt, decel)
                repaired = False
            else:
                cand = chosen = p["candidate"]
                missed_state = None
                row = int(np.flatnonzero(w.body_ids == missed_id)[0]) if drop_row >= 0 else -1
                if row >= 0 and st.valid[row, n + H - 1]:  # the missed agent is there now
                    missed_state = _to_frame(st.agents[row, n + H - 1], se.frame_origin)
                report = None
                if missed_state is not None and st.policy == "oracle":  # the truth, not a report
                    plan_world = _to_world(p["plans"].traj[cand], se.frame_origin)
                    report = _true_future(w, st.ego[H - 1 + n], plan_world, row, horizon, se.frame_origin,
                                          st.agents[row, n + H - 1])
                elif missed_state is not None and st.policy != "planner":
                    report = _report(missed_state, missed_type, np.random.default_rng([spec.seed, 11, n]), ctx)
                if report is not None:
                    st.rec.reports += 1
                    if st.policy == "brake":
                        stop = p["tree"].comfort_stop_plan
                        chosen = stop if stop >= 0 else cand
                    else:
                        name = a if st.policy == "baseline" else st.policy
                        cls, score = planner.method(p, name, report, seed=(spec.seed, n))
                        chosen = choose_repair(cls, score, p["labels"].reward, cand, p["plans"].mask).index
                repaired = chosen != cand
                if repaired:
                    st.rec.interventions += 1
                    if planner.true_candidate_class(p, missed_state, missed_type) == SAFE:
                        st.rec.false_interventions += 1
                traj = _to_world(p["plans"].traj[chosen], se.frame_origin)
            st.rec.plans.append((n, traj, repaired))
            L, W = st.ego[H - 1 + n, LENGTH], st.ego[H - 1 + n, WIDTH]
            for j in range(1, R + 1):
                k = n + j
                if k > T:
                    break
                ag, va = w.step(st.ego[H - 2 + k])  # the ego at step k - 1
                st.agents[:, H - 1 + k], st.valid[:, H - 1 + k] = ag, va
                row = traj[j]
                st.ego[H - 1 + k] = [row[PX], row[PY], row[PHEADING], row[PSPEED] * np.cos(row[PHEADING]),
                                     row[PSPEED] * np.sin(row[PHEADING]), L, W]
                st.accel[k - 1] = row[PACCEL]
                hit = st.contacts.step(st.ego[H - 1 + k], ag, va)
                if hit >= 0:
                    st.end(k, hit)
                    break
    return Episode(spec=spec, provenance=dict(world0.provenance), missed_id=missed_id, body_ids=world0.body_ids,
                   body_types=world0.body_types, light_lane=lanes0, light_state=lights0, map=world0.map,
                   route=world0.route, history=H, dt=dt, arms={a: states[a].rec for a in arms})


def _choose_missed(st: _ArmState, n: int, H: int, world: World, ctx: Context, spec: EpisodeSpec,
                   rng: np.random.Generator, horizon: int, frame: _Frame, planner: _Planner) -> tuple[int, int]:
    """The body perception misses: drawn with the failure injector's anchor weights (ahead of
    the ego, near its route) among the agents of the true scene at step ``n``; with
    ``perception_failure.matters_only`` only among the agents whose absence makes the planner's
    candidate truly not Safe (when there is none: among all)."""
    se, _, waived = _scene_at(st, n, H, world, ctx, spec.seed, -1, horizon, frame)
    present = np.flatnonzero(se.agents_valid[:, -1])
    if len(present) == 0:
        return -1, 0
    w = anchor_weights(se, present, ctx.failure)
    w = np.full(len(present), 1.0 / len(present)) if w is None else w
    p = planner.plan(se, _scene_key(se, n, waived), waived)
    if ctx.sim.failure.matters_only and "labeller" in p:
        truth = p["labels"].cls
        matters = np.array([truth[p["labeller"].without_agent(int(j)).candidate] != SAFE for j in present])
        if matters.any():
            w = np.where(matters, w, 0.0)
            w = w / w.sum() if w.sum() > 0 else matters / matters.sum()
    j = int(present[rng.choice(len(present), p=w)])
    return int(se.agents_id[j]), int(se.agents_type[j])


def _scene_key(scene: Scene, n: int, waived: np.ndarray) -> bytes:
    return _key(scene.ego, scene.agents, scene.agents_valid, scene.agents_id, scene.light_state, np.array([n]), waived)
