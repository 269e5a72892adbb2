"""Where a checkpoint's plan-level errors come from, bucket by bucket, on one or more datasets.

    nice -n 19 env OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python benchmarks/diagnose_real_errors.py \
        --ckpt outputs/quickstart/runs/RUN/checkpoints/epoch_005.ckpt \
        --data real=data/real paper=data/paper --max-scenes paper=400 [--max-failures 5] [--out diag.md]

The checkpoint classifies every valid plan of every monitored scene (scene group x failure, the
first ``--max-failures`` failures of each group) of the ``--split`` split, as the DataModule
feeds it (:func:`sparq.models.features.build_features` on the perceived scene, the report and
the plans). ``--max-scenes`` (``K`` for every dataset, ``NAME=K`` for one) caps the scene groups,
read from the shards of the split in turn across the sets (``multi``'s first shard, ``single``'s
first, ``multi``'s second, ...), so a capped synthetic test split still holds both sets.

Every table has one block of columns per dataset. Per bucket of plans:

- ``samples`` (monitored scenes with a plan in it), ``plans`` (valid plans), the true-class mix,
- ``F1``: plan-level macro F1 over the classes present in the bucket (true or predicted;
  torchmetrics' ``MulticlassF1Score(average="macro")`` rule),
- ``FCR``: false Critical rate, the share of the truly-Safe plans predicted Critical,
- ``MCR``: missed Critical rate, the share of the truly-Critical plans predicted Safe or Risky,
- ``FC share``: the bucket's share of all the dataset's false Criticals (Safe predicted Critical).

Buckets (1-3 and 5 per monitored scene, 4 and 6 per plan; numbered as in the issue):

1. the log (``meta.source`` and ``meta.log_id``);
2. the ego speed at t0 and the ego's offset from its route centerline at t0;
3. the failure branch (1 no agents: a plausible vehicle is reported; 2 not nearby: the report
   duplicates a perceived agent, labels as without failure; 3 missed agent), the reported type and
   whether the reported agent is stationary (< 0.5 m/s);
4. truly-Safe plans only: the plan's minimum clearance (exact box distance, the collision rule's
   definition and predictor, clipped at the rule clip) to any *perceived* agent and to the
   *reported* agent; what the nearest perceived agent is (static object, stationary or moving
   vehicle / pedestrian / cyclist, none within the clip) and whether its centre lies in a lane
   strip; the network's own ``gap_agents`` / ``gap_monitor`` inputs (circle approximation,
   constant velocity); the plan's maximum lateral offset from the
   route centerline and whether it leaves the route lane (centre beyond half the lane width, or
   the footprint across the lane boundary); its minimum ``drivable_margin`` input;
5. the number of valid plans, the number of (true-scene) agents within 30 m at t0;
6. the rules (the stored per-rule robustness ``labels.npz:robustness [K, N, 7]``, violated where
   ``<= 0``): per true class, the most important violated rule, and for truly-Risky plans the
   rule that made them Risky next to what the checkpoint predicted.

All-plan versions of some plan buckets (4k-4m; 4n for Risky plans) give the true class mix
there: the prior a checkpoint trained on one dataset carries to the other. 4m splits the plans by
whether their nearest perceived agent is a stationary road user or static object within 2 m.

Cost: about 35 s for the 171 real test scenes (855 monitored scenes) and 40 s for 400 synthetic
ones at one thread, plus numba compilation on a first run.
"""

from __future__ import annotations

import argparse
import math
import time
from collections import defaultdict
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sparq.planning.reward import CRITICAL, NUM_CLASSES, RISKY, SAFE

STATIONARY_SPEED = 0.5  # m/s: slower agents count as stationary (as in the gap benchmark)
NEAR = 30.0  # m: "agents within 30 m"


# ---- metrics and bins (pure numpy: tested on synthetic arrays) --------------------------
def confusion(true: np.ndarray, pred: np.ndarray, num_classes: int = NUM_CLASSES) -> np.ndarray:
    """``[C, C]`` counts, rows true, columns predicted."""
    true, pred = np.asarray(true, np.int64).ravel(), np.asarray(pred, np.int64).ravel()
    return np.bincount(true * num_classes + pred, minlength=num_classes * num_classes).reshape(num_classes, num_classes)


def macro_f1(conf: np.ndarray) -> float:
    """Macro F1 over the classes that occur (as truth or prediction); NaN for an empty matrix."""
    conf = np.asarray(conf, np.float64)
    tp = np.diag(conf)
    fp, fn = conf.sum(axis=0) - tp, conf.sum(axis=1) - tp
    present = tp + fp + fn > 0
    if not present.any():
        return math.nan
    f1 = np.divide(2 * tp, 2 * tp + fp + fn, out=np.zeros_like(tp), where=present)
    return float(f1[present].mean())


def false_critical_rate(conf: np.ndarray) -> float:
    """Share of the truly-Safe plans predicted Critical (NaN without Safe plans)."""
    n = conf[SAFE].sum()
    return float(conf[SAFE, CRITICAL] / n) if n else math.nan


def missed_critical_rate(conf: np.ndarray) -> float:
    """Share of the truly-Critical plans predicted Safe or Risky (NaN without Critical plans)."""
    n = conf[CRITICAL].sum()
    return float((conf[CRITICAL, SAFE] + conf[CRITICAL, RISKY]) / n) if n else math.nan


def bin_labels(edges: Sequence[float], unit: str = "") -> list[str]:
    """Names of the bins ``(-inf, e0), [e0, e1), ..., [e_last, inf)`` of :func:`assign_bins`."""
    g = lambda v: f"{v:g}"  # noqa: E731
    u = f" {unit}" if unit else ""
    out = [f"< {g(edges[0])}{u}"]
    out += [f"{g(a)}-{g(b)}{u}" for a, b in zip(edges[:-1], edges[1:])]
    out.append(f">= {g(edges[-1])}{u}")
    return out


def assign_bins(x: np.ndarray, edges: Sequence[float], unit: str = "") -> np.ndarray:
    """``[M]`` object array: the :func:`bin_labels` name of each value (bin ``[a, b)``)."""
    labels = np.array(bin_labels(edges, unit), dtype=object)
    return labels[np.searchsorted(np.asarray(edges, np.float64), np.asarray(x, np.float64), side="right")]


def first_violated(robustness: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """``[M]`` name of the most important violated rule (robustness ``<= 0``) of each row of
    ``robustness [M, R]`` (rules in order of importance), ``"none"`` where none is violated."""
    rob = np.asarray(robustness)
    bad = rob <= 0.0
    idx = np.argmax(bad, axis=1)
    out = np.array(list(names), dtype=object)[idx]
    out[~bad.any(axis=1)] = "none"
    return out


def agent_kinds(types: np.ndarray, speed: np.ndarray, type_names: Sequence[str], static: int) -> np.ndarray:
    """``[A]`` "static object" for the static type, else "stationary TYPE" (slower than
    :data:`STATIONARY_SPEED`) or "moving TYPE"."""
    names = np.array(list(type_names), dtype=object)[np.asarray(types, np.int64)]
    motion = np.where(np.asarray(speed) < STATIONARY_SPEED, "stationary ", "moving ").astype(object)
    out = (motion + names).astype(object)
    out[np.asarray(types) == static] = "static object"
    return out


@dataclass
class BucketStats:
    samples: int
    plans: int
    conf: np.ndarray

    @property
    def f1(self) -> float:
        return macro_f1(self.conf)

    @property
    def fcr(self) -> float:
        return false_critical_rate(self.conf)

    @property
    def mcr(self) -> float:
        return missed_critical_rate(self.conf)


def bucket_stats(buckets: np.ndarray, sample: np.ndarray, true: np.ndarray,
                 pred: np.ndarray) -> dict[str, BucketStats]:
    """Per bucket name (one per plan): distinct samples, plans and the confusion matrix."""
    buckets = np.asarray(buckets, dtype=object)
    out = {}
    for b in dict.fromkeys(buckets.tolist()):
        k = buckets == b
        out[b] = BucketStats(int(len(np.unique(sample[k]))), int(k.sum()), confusion(true[k], pred[k]))
    return out


# ---- collection --------------------------------------------------------------------------
@dataclass
class Collected:
    """Per valid plan of every monitored scene of one dataset (``plan``), per monitored scene
    (``sample``; ``plan['sample']`` indexes it)."""

    plan: dict[str, list] = field(default_factory=lambda: defaultdict(list))
    sample: dict[str, list] = field(default_factory=lambda: defaultdict(list))
    scenes: int = 0
    seconds: float = 0.0

    def arrays(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        plan = {k: np.concatenate(v) for k, v in self.plan.items()}
        return plan, {k: np.array(v, dtype=object) for k, v in self.sample.items()}


def select_shards(data_dir: str | Path, split: str) -> list[dict]:
    """The manifest entries of ``split``, in turn across the sets (A's first, B's first, A's second ...)."""
    from sparq.evaluation.samples import read_manifest

    entries = [s for s in read_manifest(data_dir)["shards"] if s["split"] == split]
    if not entries:
        raise SystemExit(f"{data_dir}: the manifest lists no shard of split {split!r}")
    by_set: dict[str, list[dict]] = defaultdict(list)
    for e in entries:
        by_set[str(e.get("set", ""))].append(e)
    lists = list(by_set.values())
    return [lst[i] for i in range(max(map(len, lists))) for lst in lists if i < len(lst)]


def read_groups_across_sets(data_dir: str | Path, split: str, max_scenes: int | None) -> Iterator:
    from sparq.dataset.manifest import iter_shard

    n = 0
    for e in select_shards(data_dir, split):
        for group in iter_shard(Path(data_dir) / e["path"], record=e):
            if max_scenes is not None and n >= max_scenes:
                return
            n += 1
            yield group


def collect(data_dir: str | Path, split: str, model, max_scenes: int | None, max_failures: int) -> Collected:
    """Run ``model`` over the monitored scenes and gather every quantity the tables bucket by."""
    import torch

    from sparq.evaluation.samples import read_manifest
    from sparq.failures import BRANCH_MISSED_AGENT, BRANCH_NO_AGENTS, F_SPEED, F_TYPE
    from sparq.models.features import PLAN_FEATURES, FeatureCache, build_features, collate
    from sparq.planning.labeller import LabellerConfig
    from sparq.planning.plans import PX, PY
    from sparq.planning.predict import predict_agent_state, predict_agents
    from sparq.planning.rules import RULE_NAMES, EgoFootprints, agent_sizes, collision_per_agent
    from sparq.scene.geometry import LaneIndex, PolylineIndex, route_polyline
    from sparq.scene.model import AGENT_TYPES, LENGTH, STATIC, VX, VY, WIDTH, last_valid_step

    fcfg = model.feature_config
    planner = read_manifest(data_dir)["config"]["planner"]
    lcfg = LabellerConfig.from_conf(planner["rules"], planner["predictor"])  # what the labels used
    clip = lcfg.rules.clip
    col_of = {n: PLAN_FEATURES.index(n) for n in ("gap_agents", "gap_monitor", "drivable_margin", "route_offset")}
    stride, horizon = fcfg.plan_stride, fcfg.plan_horizon
    out = Collected()
    t_start = time.perf_counter()
    for group in read_groups_across_sets(data_dir, split, max_scenes):
        out.scenes += 1
        scene, plans, lab = group.scene, group.plans, group.labels
        K = min(group.num_failures, max_failures)
        cache = FeatureCache()
        xs = [build_features(group.perceived_scene(k), lab["failure"][k], plans, fcfg, cache) for k in range(K)]
        with torch.no_grad():
            pred = model.predict_plans(collate(xs))[0].numpy()  # [K, N]
        valid = np.flatnonzero(plans.mask)
        traj = np.asarray(plans.traj[valid], np.float64)
        # exact box clearance (the collision rule) of every valid plan to every true-scene agent
        ego_len, ego_wid = float(scene.ego[-1, LENGTH]), float(scene.ego[-1, WIDTH])
        ego_fp = EgoFootprints.from_traj(traj, ego_len, ego_wid)
        sizes, active = agent_sizes(scene)
        futures = predict_agents(scene, lcfg.predictor)
        columns = collision_per_agent(ego_fp, futures, sizes, lcfg.rules, active)  # [Nv, A]
        A = scene.num_agents
        st = scene.agents[np.arange(A), last_valid_step(scene.agents_valid)] if A else np.zeros((0, 7))
        speed = np.hypot(st[:, VX], st[:, VY])
        kind = agent_kinds(scene.agents_type, speed, AGENT_TYPES, STATIC)
        # is the agent (its centre) inside a lane strip of the map
        in_lane = (LaneIndex(scene.map).lookup(st[:, :2], require_inside=False).lane >= 0) if A else np.zeros(0, bool)
        seen = scene.agents_valid[:, -1] if A else np.zeros(0, bool)
        dist0 = np.hypot(*(scene.agents[seen, -1, :2] - scene.ego[-1, :2]).T) if seen.any() else np.zeros(0)
        # lateral offset from the route centerline and the route lane's width at each plan token
        pts = traj[:, stride:horizon + 1:stride, PX:PY + 1]
        joined = route_polyline(scene.map, scene.route)
        if len(joined.points) >= 2:
            route_idx = PolylineIndex(joined.points)
            proj = route_idx.project(pts.reshape(-1, 2))
            ego_offset = float(abs(route_idx.project(scene.ego[-1, :2][None]).d[0]))
            lane_w = np.asarray(scene.map.lane_width)[np.asarray(scene.route)[joined.vertex_lanes[proj.segment]]]
            d = np.abs(proj.d).reshape(pts.shape[:2])
            half_w = 0.5 * lane_w.reshape(pts.shape[:2])
        else:
            d, half_w = np.zeros(pts.shape[:2]), np.full(pts.shape[:2], np.inf)
            ego_offset = 0.0
        max_off = d.max(axis=1)
        centre_out = (d > half_w).any(axis=1)
        body_out = (d + 0.5 * ego_wid > half_w).any(axis=1)
        lane = np.where(centre_out, "centre leaves lane",
                        np.where(body_out, "footprint crosses lane boundary", "inside lane")).astype(object)
        for k in range(K):
            s = len(out.sample["log"])
            branch, fa = int(lab["branch"][k]), int(lab["failure_agent"][k])
            rep = np.asarray(lab["failure"][k], np.float64)
            perceived = np.ones(A, bool)
            if branch == BRANCH_MISSED_AGENT:
                perceived[fa] = False
                rep_col = columns[:, fa]
            elif branch == BRANCH_NO_AGENTS or fa < 0:  # the reported agent is not in the scene
                state = np.array([rep[0], rep[1], rep[2], rep[F_SPEED] * math.cos(rep[2]),
                                  rep[F_SPEED] * math.sin(rep[2]), rep[4], rep[5]])
                fut = predict_agent_state(scene, state, int(rep[F_TYPE]), lcfg.predictor)
                rep_col = collision_per_agent(ego_fp, fut[None], state[None, [LENGTH, WIDTH]], lcfg.rules)[:, 0]
            else:  # branch 2: the report is agent fa's state at t0
                state = scene.agents[fa, -1]
                fut = predict_agent_state(scene, state, int(rep[F_TYPE]), lcfg.predictor)
                rep_col = collision_per_agent(ego_fp, fut[None], state[None, [LENGTH, WIDTH]], lcfg.rules)[:, 0]
            pc = columns[:, perceived]
            if pc.shape[1]:
                nearest = np.argmin(pc, axis=1)
                clearance = pc[np.arange(len(valid)), nearest]
                near_kind = kind[perceived][nearest]
                near_kind[clearance >= clip] = f"none within {clip:g} m"
                near_lane = np.where(in_lane[perceived][nearest], "in a lane", "outside lanes").astype(object)
                near_lane[clearance >= clip] = "-"
            else:
                clearance = np.full(len(valid), clip)
                near_kind = np.full(len(valid), f"none within {clip:g} m", dtype=object)
                near_lane = np.full(len(valid), "-", dtype=object)
            x = xs[k]["plans"][valid]  # [Nv, T_p, 16]
            p = out.plan
            p["sample"].append(np.full(len(valid), s))
            p["true"].append(np.asarray(lab["cls"][k][valid], np.int64))
            p["pred"].append(pred[k, valid].astype(np.int64))
            p["clearance"].append(clearance)
            p["nearest_kind"].append(near_kind)
            p["nearest_in_lane"].append(near_lane)
            p["report_clearance"].append(rep_col)
            p["gap_agents"].append(x[..., col_of["gap_agents"]].min(axis=1) * fcfg.gap_clip)
            p["gap_monitor"].append(x[..., col_of["gap_monitor"]].min(axis=1) * fcfg.gap_clip)
            p["margin"].append(x[..., col_of["drivable_margin"]].min(axis=1) * fcfg.margin_clip)
            p["max_offset"].append(max_off)
            p["lane"].append(lane)
            p["first_rule"].append(first_violated(lab["robustness"][k][valid], RULE_NAMES))
            p["violated"].append(np.asarray(lab["robustness"][k][valid] <= 0.0))
            q = out.sample
            q["log"].append(f"{group.meta.get('source', '?')} {group.meta.get('log_id') or group.key}")
            q["ego_speed"].append(scene.ego_speed)
            q["ego_offset"].append(ego_offset)
            q["branch"].append(branch)
            q["report_type"].append(AGENT_TYPES[int(rep[F_TYPE])])
            q["report_stationary"].append(bool(rep[F_SPEED] < STATIONARY_SPEED))
            q["num_valid"].append(len(valid))
            q["near30"].append(int((dist0 <= NEAR).sum()))
    out.seconds = time.perf_counter() - t_start
    return out


# ---- tables ------------------------------------------------------------------------------
def _pct(v: float) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f}"


def _f(v: float) -> str:
    return "-" if math.isnan(v) else f"{v:.3f}"


def bucket_table(title: str, data: Mapping[str, Mapping[str, np.ndarray]], key: str,
                 order: Sequence[str] | None = None, only_true: int | None = None) -> str:
    """One markdown table, a block of columns per dataset; ``data[name]`` holds plan-level
    ``sample``, ``true``, ``pred`` and ``key`` (the bucket of each plan); ``only_true`` keeps the
    plans of one true class (then the columns are that class's predicted shares)."""
    stats, totals = {}, {}
    for name, d in data.items():
        keep = np.ones(len(d["true"]), bool) if only_true is None else d["true"] == only_true
        stats[name] = bucket_stats(d[key][keep], d["sample"][keep], d["true"][keep], d["pred"][keep])
        totals[name] = confusion(d["true"], d["pred"])
    seen = list(dict.fromkeys(b for s in stats.values() for b in s))
    rows = [b for b in order if b in seen] + [b for b in seen if b not in order] if order else sorted(seen, key=str)
    head = ["bucket"]
    for name in data:
        if only_true is None:
            head += [f"{name} samples", "plans", "S/R/C %", "F1", "FCR %", "MCR %", "FC share %"]
        elif only_true == SAFE:
            head += [f"{name} safe plans", "pred S/R/C %", "FCR %", "FC share %"]
        else:
            cname = ("Safe", "Risky", "Critical")[only_true]
            head += [f"{name} {cname.lower()} plans", "pred S/R/C %", "share of these %"]
    lines = [f"**{title}**", "", "| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    for b in rows:
        cells = [str(b)]
        for name in data:
            s = stats[name].get(b)
            if s is None:
                cells += ["-"] * (7 if only_true is None else (4 if only_true == SAFE else 3))
                continue
            fc_total = totals[name][SAFE, CRITICAL]
            fc_share = s.conf[SAFE, CRITICAL] / fc_total if fc_total else math.nan
            if only_true is None:
                mix = s.conf.sum(axis=1) / max(s.plans, 1)
                cells += [str(s.samples), str(s.plans), "/".join(f"{100 * m:.0f}" for m in mix), _f(s.f1),
                          _pct(s.fcr), _pct(s.mcr), _pct(fc_share)]
            else:
                row = s.conf[only_true]
                shares = row / max(row.sum(), 1)
                mix = "/".join(f"{100 * m:.0f}" for m in shares)
                if only_true == SAFE:
                    cells += [str(s.plans), mix, _pct(s.fcr), _pct(fc_share)]
                else:
                    n_all = (data[name]["true"] == only_true).sum()
                    cells += [str(s.plans), mix, _pct(s.plans / n_all if n_all else math.nan)]
        lines.append("| " + " | ".join(cells) + " |")
    all_cells = ["all"]
    for name, d in data.items():
        c = totals[name]
        keep = np.ones(len(d["true"]), bool) if only_true is None else d["true"] == only_true
        n = int(keep.sum())
        if only_true is None:
            mix = c.sum(axis=1) / max(c.sum(), 1)
            all_cells += [str(len(np.unique(d["sample"]))), str(n), "/".join(f"{100 * m:.0f}" for m in mix),
                          _f(macro_f1(c)), _pct(false_critical_rate(c)), _pct(missed_critical_rate(c)), "100.0"]
        else:
            row = c[only_true] / max(c[only_true].sum(), 1)
            mix = "/".join(f"{100 * m:.0f}" for m in row)
            all_cells += [str(n), mix] + ([_pct(false_critical_rate(c)), "100.0"] if only_true == SAFE else ["100.0"])
    lines.append("| " + " | ".join(all_cells) + " |")
    return "\n".join(lines)


EGO_SPEED_EDGES = (0.5, 3.0, 8.0)
EGO_OFFSET_EDGES = (0.1, 0.25, 0.5, 1.0)
VALID_PLANS_EDGES = (6, 33, 129)
NEAR30_EDGES = (1, 6, 16, 31)
CLEARANCE_EDGES = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0)  # (< 0: a collision with a perceived agent)
GAP_EDGES = (-4.0, -2.0, -1.0, 0.0, 1.0, 2.0, 5.0, 10.0)
KIND_CLEARANCE_EDGES = (0.0, 0.5, 1.0, 2.0)
NEAR_STILL = 2.0  # m: "a stationary road user or static object within 2 m of the plan"
OFFSET_EDGES = (0.25, 0.5, 1.0, 1.75, 3.0)
MARGIN_EDGES = (0.0, 0.5, 1.0, 2.0, 5.0)


def _count_label(edges: Sequence[int], unit: str) -> list[str]:
    """Integer bins: "0", "1-5", ... for the edges of :func:`assign_bins` (``[a, b)``)."""
    out = [f"< {edges[0]}"] + [f"{a}-{b - 1}" for a, b in zip(edges[:-1], edges[1:])] + [f">= {edges[-1]}"]
    return [f"{o} {unit}" for o in out]


def build_tables(collected: Mapping[str, Collected]) -> list[str]:
    from sparq.failures import BRANCH_NAMES
    from sparq.planning.rules import RULE_NAMES

    data: dict[str, dict[str, np.ndarray]] = {}
    for name, c in collected.items():
        plan, sample = c.arrays()
        s = plan["sample"]
        d = dict(plan)
        d["log"] = sample["log"][s]
        d["ego_speed"] = assign_bins(sample["ego_speed"].astype(float)[s], EGO_SPEED_EDGES, "m/s")
        d["branch"] = np.array([f"{b} {BRANCH_NAMES[b]}" for b in sample["branch"]], dtype=object)[s]
        d["report"] = np.array([f"{b} {t} {'stationary' if st else 'moving'}" for b, t, st in
                                zip(sample["branch"], sample["report_type"], sample["report_stationary"])],
                               dtype=object)[s]
        d["report_type"] = sample["report_type"][s]
        d["report_motion"] = np.where(sample["report_stationary"].astype(bool), "stationary (< 0.5 m/s)",
                                      "moving").astype(object)[s]
        labels = _count_label(VALID_PLANS_EDGES, "plans")
        idx = np.searchsorted(VALID_PLANS_EDGES, sample["num_valid"].astype(float), side="right")
        d["num_valid"] = np.array(labels, dtype=object)[idx][s]
        labels = _count_label(NEAR30_EDGES, "agents")
        idx = np.searchsorted(NEAR30_EDGES, sample["near30"].astype(float), side="right")
        d["near30"] = np.array(labels, dtype=object)[idx][s]
        d["ego_offset"] = assign_bins(sample["ego_offset"].astype(float)[s], EGO_OFFSET_EDGES, "m")
        d["clearance_bin"] = assign_bins(plan["clearance"], CLEARANCE_EDGES, "m")
        kind = plan["nearest_kind"].astype(str)
        still = np.char.startswith(kind, "stationary") | (kind == "static object")
        d["near_still"] = np.where(still & (plan["clearance"] < NEAR_STILL), f"within {NEAR_STILL:g} m",
                                   f"not within {NEAR_STILL:g} m").astype(object)
        d["kind_x_lane"] = np.array([f"{k}, {c}" for k, c in zip(plan["nearest_kind"], plan["nearest_in_lane"])],
                                    dtype=object)
        d["report_clearance_bin"] = assign_bins(plan["report_clearance"], CLEARANCE_EDGES, "m")
        d["gap_agents_bin"] = assign_bins(plan["gap_agents"], GAP_EDGES, "m")
        d["gap_monitor_bin"] = assign_bins(plan["gap_monitor"], GAP_EDGES, "m")
        d["offset_bin"] = assign_bins(plan["max_offset"], OFFSET_EDGES, "m")
        d["margin_bin"] = assign_bins(plan["margin"], MARGIN_EDGES, "m")
        # the network's circle gap against the true box clearance: where the input says "overlap"
        # for a plan that clears every perceived agent
        circ = plan["gap_agents"] < 0.0
        d["gap_vs_clearance"] = np.where(circ & (plan["clearance"] >= 1.0), "input gap < 0, box clearance >= 1 m",
                                         np.where(circ, "input gap < 0, box clearance < 1 m",
                                                  "input gap >= 0")).astype(object)
        d["kind_x_clearance"] = np.array([f"{k}, {c}" for k, c in zip(
            plan["nearest_kind"], assign_bins(plan["clearance"], KIND_CLEARANCE_EDGES, "m"))], dtype=object)
        v = plan["violated"]
        d["violated_set"] = np.array(["+".join(RULE_NAMES[i] for i in np.flatnonzero(r)) or "none" for r in v],
                                     dtype=object)
        data[name] = d
    order_rules = ["none", *RULE_NAMES]
    kinds = sorted({k for d in data.values() for k in d["nearest_kind"]})
    kind_clear_order = [f"{k}, {b}" for k in kinds for b in bin_labels(KIND_CLEARANCE_EDGES, "m")]
    t = []
    t.append(bucket_table("1. Per log", data, "log"))
    t.append(bucket_table("2. Ego speed at t0", data, "ego_speed", bin_labels(EGO_SPEED_EDGES, "m/s")))
    t.append(bucket_table("2b. Ego |offset| from its route centerline at t0", data, "ego_offset",
                          bin_labels(EGO_OFFSET_EDGES, "m")))
    t.append(bucket_table("3a. Failure branch", data, "branch"))
    t.append(bucket_table("3b. Reported agent type", data, "report_type"))
    t.append(bucket_table("3c. Reported agent motion", data, "report_motion"))
    t.append(bucket_table("3d. Branch x reported type x motion", data, "report"))
    t.append(bucket_table("5a. Valid plans per sample", data, "num_valid", _count_label(VALID_PLANS_EDGES, "plans")))
    t.append(bucket_table("5b. Agents within 30 m of the ego at t0 (true scene)", data, "near30",
                          _count_label(NEAR30_EDGES, "agents")))
    clear_order = bin_labels(CLEARANCE_EDGES, "m")
    t.append(bucket_table("4a. Truly-Safe plans: min box clearance to any perceived agent (collision-rule "
                          "predictor; clipped at the rule clip)", data, "clearance_bin", clear_order, SAFE))
    t.append(bucket_table("4b. Truly-Safe plans: what the nearest perceived agent is", data, "nearest_kind",
                          None, SAFE))
    t.append(bucket_table("4c. Truly-Safe plans: nearest perceived agent x its clearance", data, "kind_x_clearance",
                          kind_clear_order, SAFE))
    t.append(bucket_table("4c2. Truly-Safe plans: nearest perceived agent (within the clip), its centre in a lane "
                          "strip of the map or not", data, "kind_x_lane", None, SAFE))
    t.append(bucket_table("4d. Truly-Safe plans: min box clearance to the reported agent", data,
                          "report_clearance_bin", clear_order, SAFE))
    gap_order = bin_labels(GAP_EDGES, "m")
    t.append(bucket_table("4e. Truly-Safe plans: the network input gap_agents (circle gap to the nearest perceived "
                          "agent, constant velocity; min over the plan tokens)", data, "gap_agents_bin", gap_order,
                          SAFE))
    t.append(bucket_table("4f. Truly-Safe plans: input gap_agents < 0 against the true box clearance", data,
                          "gap_vs_clearance", None, SAFE))
    t.append(bucket_table("4g. Truly-Safe plans: the network input gap_monitor (circle gap to the reported agent)",
                          data, "gap_monitor_bin", gap_order, SAFE))
    t.append(bucket_table("4h. Truly-Safe plans: max |lateral offset| from the route centerline (plan tokens)",
                          data, "offset_bin", bin_labels(OFFSET_EDGES, "m"), SAFE))
    t.append(bucket_table("4i. Truly-Safe plans: does the plan leave the route lane", data, "lane", None, SAFE))
    t.append(bucket_table("4j. Truly-Safe plans: min drivable_margin input (clipped at margin_clip)", data,
                          "margin_bin", bin_labels(MARGIN_EDGES, "m"), SAFE))
    t.append(bucket_table("4k. All plans: nearest perceived agent x its clearance (the true class mix is each "
                          "dataset's prior there)", data, "kind_x_clearance",
                          kind_clear_order))
    t.append(bucket_table("4l. All plans: does the plan leave the route lane", data, "lane"))
    t.append(bucket_table(f"4m. All plans: is the nearest perceived agent a stationary road user or static object "
                          f"within {NEAR_STILL:g} m (box clearance)", data, "near_still"))
    t.append(bucket_table(f"4n. Truly-Risky plans: the same ({NEAR_STILL:g} m)", data, "near_still", None, RISKY))
    t.append(bucket_table("6a. Most important violated rule, all plans", data, "first_rule", order_rules))
    t.append(bucket_table("6b. Truly-Safe plans: most important violated rule", data, "first_rule", order_rules, SAFE))
    t.append(bucket_table("6c. Truly-Risky plans: the rule that made them Risky (most important violated)", data,
                          "first_rule", order_rules, RISKY))
    t.append(bucket_table("6d. Truly-Risky plans: set of violated rules", data, "violated_set", None, RISKY))
    t.append(bucket_table("6e. Truly-Critical plans: most important violated rule", data, "first_rule",
                          order_rules, CRITICAL))
    t.append(bucket_table("6f. Truly-Risky plans: nearest perceived agent x its clearance", data, "kind_x_clearance",
                          kind_clear_order, RISKY))
    return t


# ---- command line ------------------------------------------------------------------------
def _named(entries: Sequence[str]) -> dict[str, str]:
    out = {}
    for e in entries:
        if "=" not in e:
            raise SystemExit(f"--data: expected NAME=DIR, got {e!r}")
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
                raise SystemExit(f"--max-scenes: no dataset named {k!r} (have {list(names)})")
            out[k] = int(v)
        else:
            default = int(e)
    return {n: out.get(n, default) for n in names}


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="checkpoint (SparqModule)")
    ap.add_argument("--data", nargs="+", required=True, metavar="NAME=DIR", help="datasets, one column block each")
    ap.add_argument("--split", default="test")
    ap.add_argument("--max-scenes", nargs="*", default=[], metavar="K|NAME=K",
                    help="scene groups per dataset at most, taken in turn across the sets (default: all)")
    ap.add_argument("--max-failures", type=int, default=5, help="failures (monitored scenes) per group")
    ap.add_argument("--out", type=Path, default=None, help="also write the tables to this markdown file")
    args = ap.parse_args(argv)

    import torch

    from sparq.models.module import SparqModule

    torch.set_num_threads(1)
    data = _named(args.data)
    caps = _per_dataset(args.max_scenes, list(data))
    model = SparqModule.load_from_checkpoint(args.ckpt, map_location="cpu").eval()
    collected, info = {}, []
    for name, d in data.items():
        c = collect(d, args.split, model, caps[name], args.max_failures)
        collected[name] = c
        n_samples = len(c.sample["log"])
        info.append(f"- {name}: `{d}` split {args.split}, {c.scenes} scene groups, {n_samples} monitored scenes "
                    f"(first {args.max_failures} failures each), {len(np.concatenate(c.plan['true']))} valid plans, "
                    f"{c.seconds:.0f} s")
        print(info[-1], flush=True)
    text = "\n\n".join([
        f"Plan-level errors of `{Path(args.ckpt).name}` by bucket. FCR: truly-Safe plans predicted Critical; "
        "MCR: truly-Critical plans predicted Safe or Risky; FC share: the bucket's share of the dataset's false "
        "Criticals; S/R/C %: true (or, in the one-class tables, predicted) class mix.",
        "\n".join(info), *build_tables(collected)])
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
