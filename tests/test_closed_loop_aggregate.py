"""Closed loop (issue 30, item 3): tests that can catch a wrong answer.

- :func:`aggregate` on hand-made per-episode records whose rates are known: every value equals
  the one worked out here, the intervals are paired bootstrap intervals over episodes (the same
  resamples for every arm) and contain the point estimate;
- the arms of one episode receive identical reports (the reports themselves, logged per arm and
  replan);
- a collision with a moving body is flagged at the step the bodies first overlap, not one step
  later (or earlier).
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from sparq.evaluation.closed_loop import episode as episode_mod
from sparq.evaluation.closed_loop.config import MetricsConfig
from sparq.evaluation.closed_loop.episode import Episode, EpisodeSpec, run_episode
from sparq.evaluation.closed_loop.metrics import PER_EPISODE, aggregate, episode_metrics
from sparq.evaluation.closed_loop.run import make_context
from sparq.evaluation.closed_loop.worlds import replay_scene
from sparq.failures.injection import F_HEADING, F_SPEED, F_X, F_Y
from sparq.models.intervals import bootstrap_counts
from sparq.planning.plans import PHEADING, PX, PY
from sparq.scene.model import HEADING, VX, VY, VEHICLE, X, Y
from sparq.scenes.handmade import make_scene, straight_road

CONF = Path(__file__).resolve().parents[1] / "conf"


def _cfg(*overrides: str) -> DictConfig:
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        return compose("simulate", overrides=["arms.sparq=false", "arms.baselines=[]", "paths.output_dir=.",
                                              "paths.root_dir=.", *overrides])


# ---------------------------------------------------------------------------------------------
# 1. aggregate() on hand-made records
# ---------------------------------------------------------------------------------------------
ARMS = ["perfect", "no_monitor", "rule_check", "brake_on_report"]
E = 6
# per arm, per episode (6 episodes); the metrics aggregate() treats specially are spelt out
RECORDS = {
    "perfect": {
        "collision": [0, 0, 0, 1, 0, 0],
        "progress": [50.0, 40.0, 60.0, 30.0, 45.0, 55.0],
        "interventions": [0, 0, 0, 0, 0, 0],
        "false_interventions": [0, 0, 0, 0, 0, 0],
        "score": [1.0, 1.0, 1.0, 0.0, 1.0, 1.0],
    },
    "no_monitor": {
        "collision": [1, 1, 0, 1, 1, 0],
        "progress": [52.0, 38.0, 60.0, 20.0, 47.0, 55.0],
        "interventions": [0, 0, 0, 0, 0, 0],
        "false_interventions": [0, 0, 0, 0, 0, 0],
        "score": [0.0, 0.0, 0.9, 0.0, 0.0, 0.8],
    },
    "rule_check": {
        "collision": [0, 1, 0, 1, 0, 0],
        "progress": [48.0, 40.0, 58.0, 30.0, 44.0, 54.0],
        "interventions": [2, 3, 0, 1, 2, 0],
        "false_interventions": [0, 1, 0, 0, 1, 0],
        "score": [0.9, 0.0, 0.8, 0.0, 1.0, 0.7],
    },
    "brake_on_report": {  # collides exactly where no_monitor does
        "collision": [1, 1, 0, 1, 1, 0],
        "progress": [20.0, 15.0, 25.0, 10.0, 30.0, 20.0],
        "interventions": [4, 4, 0, 4, 4, 0],
        "false_interventions": [4, 3, 0, 2, 4, 0],
        "score": [0.0, 0.0, 0.6, 0.0, 0.0, 0.5],
    },
}
# metrics aggregate() only averages: distinct made-up values per arm and episode
for _i, _arm in enumerate(ARMS):
    _r = RECORDS[_arm]
    _r["offroad"] = [float((e + _i) % 5 == 0) for e in range(E)]
    _r["red_light"] = [float((e + 2 * _i) % 4 == 1) for e in range(E)]
    _r["speed_limit"] = [float((e * _i) % 3 == 2) for e in range(E)]
    _r["progress_ratio"] = [min(1.0, p / q) for p, q in zip(_r["progress"], RECORDS["perfect"]["progress"])]
    _r["reports"] = [0.0 if _arm in ("perfect", "no_monitor") else float(4 + (e % 3)) for e in range(E)]
    _r["min_ttc"] = [round(3.0 - 0.4 * ((e + _i) % 4), 2) for e in range(E)]
    _r["mean_abs_jerk"] = [0.25 * _i + 0.1 * e for e in range(E)]
    _r["max_abs_jerk"] = [2.0 * _i + 0.5 * e for e in range(E)]
assert all(set(r) == set(PER_EPISODE) for r in RECORDS.values())


def _per_episode() -> list[dict[str, dict[str, float]]]:
    """What :func:`episode_metrics` returns, one dict per episode."""
    return [{arm: {**{m: float(RECORDS[arm][m][e]) for m in PER_EPISODE},
                   "collision_time": e + 0.5 if RECORDS[arm]["collision"][e] else None} for arm in ARMS}
            for e in range(E)]


def _mcfg(replicates: int = 2000, confidence: float = 0.9, seed: int = 7) -> MetricsConfig:
    return MetricsConfig(ttc_horizon=3.0, ttc_bound=0.95, jerk_bound=4.13, making_progress=0.2,
                         score_weights={"ttc": 5.0, "progress": 5.0, "speed_limit": 4.0, "comfort": 2.0},
                         replicates=replicates, confidence=confidence, seed=seed)


# rates worked out by hand from RECORDS
HAND = {
    "perfect": {"prevented": 1.0, "collision": 1 / 6, "collision_reduction": 1 - 1 / 4, "progress_vs_perfect": 1.0,
                "false_share": float("nan"), "false_interventions": 0.0, "interventions": 0.0, "score": 5 / 6},
    "no_monitor": {"prevented": 0.0, "collision": 4 / 6, "collision_reduction": 0.0, "progress_vs_perfect": 272 / 280,
                   "false_share": float("nan"), "false_interventions": 0.0, "interventions": 0.0, "score": 1.7 / 6},
    "rule_check": {"prevented": 2 / 3, "collision": 2 / 6, "collision_reduction": 1 - 2 / 4, "progress_vs_perfect": 274 / 280,
               "false_share": 2 / 8, "false_interventions": 2 / 6, "interventions": 8 / 6, "score": 3.4 / 6},
    "brake_on_report": {"prevented": 0.0, "collision": 4 / 6, "collision_reduction": 0.0, "progress_vs_perfect": 120 / 280,
                        "false_share": 13 / 16, "false_interventions": 13 / 6, "interventions": 16 / 6,
                        "score": 1.1 / 6},
}


def test_aggregate_values_equal_the_rates_worked_out_by_hand() -> None:
    agg = aggregate(_per_episode(), ARMS, _mcfg())
    assert agg["episodes"] == E and list(agg["arms"]) == ARMS
    for arm in ARMS:
        r = agg["arms"][arm]
        for key, want in HAND[arm].items():
            got = r[key]["value"]
            if np.isnan(want):
                assert np.isnan(got), f"{arm} {key}: {got}, expected nan (no repairs)"
            else:
                assert got == pytest.approx(want, abs=1e-12), f"{arm} {key}: {got}, by hand {want}"
        for m in PER_EPISODE:  # every per-episode metric: its mean over the episodes
            want = sum(RECORDS[arm][m]) / E
            assert r[m]["value"] == pytest.approx(want, abs=1e-12), f"{arm} {m}: {r[m]['value']}, by hand {want}"


def test_prevented_share_is_paired_and_exact_for_perfect_perception() -> None:
    agg = aggregate(_per_episode(), ARMS, _mcfg())
    perfect, check = agg["arms"]["perfect"]["prevented"], agg["arms"]["rule_check"]["prevented"]
    # every resample with a preventable collision gives perfect perception exactly 1 (paired)
    assert (perfect["low"], perfect["value"], perfect["high"]) == (1.0, 1.0, 1.0)
    assert check["low"] <= check["value"] <= check["high"] and check["low"] < check["high"]
    times = agg["arms"]["no_monitor"]["collision_time"]
    assert times["count"] == 4 and sum(times["histogram"].values()) == 4


def test_collision_reduction_is_against_no_monitor_and_nan_without_its_collisions() -> None:
    per = _per_episode()
    # perfect collides once, no_monitor four times: the reduction of an arm colliding twice is 1/2
    # against no_monitor (it would be -1 against perfect)
    r = aggregate(per, ARMS, _mcfg())["arms"]
    assert r["rule_check"]["collision_reduction"]["value"] == pytest.approx(0.5)
    assert r["perfect"]["collision_reduction"]["value"] == pytest.approx(0.75)
    for ep in per:
        ep["no_monitor"]["collision"] = 0.0
    r = aggregate(per, ARMS, _mcfg())["arms"]
    assert all(np.isnan(r[a]["collision_reduction"]["value"]) for a in ARMS)  # nothing to reduce


def test_aggregate_intervals_are_paired_bootstrap_intervals_over_episodes() -> None:
    cfg = _mcfg()
    agg = aggregate(_per_episode(), ARMS, cfg)["arms"]
    # the resamples of episodes, the same for every arm: resample b counts episode e w[b, e] times
    w = bootstrap_counts(E, cfg.replicates, cfg.seed)
    lo_q, hi_q = (1 - cfg.confidence) / 2, 1 - (1 - cfg.confidence) / 2

    def q(reps: np.ndarray) -> tuple[float, float]:
        reps = reps[np.isfinite(reps)]
        return float(np.quantile(reps, lo_q)), float(np.quantile(reps, hi_q))

    def total(arm: str, m: str) -> np.ndarray:  # per resample: the sum of the metric over its episodes
        return w @ np.array(RECORDS[arm][m], np.float64)

    with np.errstate(divide="ignore", invalid="ignore"):
        for arm in ARMS:
            r = agg[arm]
            want = {m: q(total(arm, m) / E) for m in PER_EPISODE}
            want["progress_vs_perfect"] = q(total(arm, "progress") / total("perfect", "progress"))
            ratio = total(arm, "collision") / total("no_monitor", "collision")
            rl, rh = q(np.where(total("no_monitor", "collision") > 0, ratio, np.nan))
            want["collision_reduction"] = (1 - rh, 1 - rl)
            if sum(RECORDS[arm]["interventions"]):
                want["false_share"] = q(total(arm, "false_interventions") / total(arm, "interventions"))
            for key, (lo, hi) in want.items():
                assert (r[key]["low"], r[key]["high"]) == pytest.approx((lo, hi), abs=1e-12), (arm, key)
                v = r[key]["value"]
                assert lo - 1e-12 <= v <= hi + 1e-12, f"{arm} {key}: {v} outside its interval [{lo}, {hi}]"
    # the resampling is real (no_monitor's collision rate is not certain) ...
    assert agg["no_monitor"]["collision"]["low"] < agg["no_monitor"]["collision"]["value"] < \
        agg["no_monitor"]["collision"]["high"]
    # ... and paired: an arm that collides exactly where no_monitor does has reduction exactly 0,
    # perfect's progress against itself is exactly 1, in every resample
    for arm in ("no_monitor", "brake_on_report"):
        red = agg[arm]["collision_reduction"]
        assert (red["low"], red["value"], red["high"]) == (0.0, 0.0, 0.0), arm
    pvp = agg["perfect"]["progress_vs_perfect"]
    assert (pvp["low"], pvp["value"], pvp["high"]) == (1.0, 1.0, 1.0)
    # no repairs at all: no false share, no interval
    assert all(np.isnan(agg["perfect"]["false_share"][k]) for k in ("value", "low", "high"))


# ---------------------------------------------------------------------------------------------
# 2. every arm of an episode gets the same reports
# ---------------------------------------------------------------------------------------------
def test_the_arms_of_one_episode_receive_identical_reports(monkeypatch: pytest.MonkeyPatch) -> None:
    log: list[tuple[str, int, np.ndarray, np.ndarray | None]] = []
    real = episode_mod._report

    def logged(state, agent_type, rng, ctx):
        out = real(state, agent_type, rng, ctx)
        caller = sys._getframe(1).f_locals  # run_episode: the arm ``a`` replanning at step ``n``
        assert "a" in caller and "n" in caller, "run_episode's arm / step variables were renamed: update the test"
        log.append((caller["a"], int(caller["n"]), np.array(state, copy=True), None if out is None else out.copy()))
        return out

    monkeypatch.setattr(episode_mod, "_report", logged)
    # noisy reports that sometimes do not come (the default noise; more misses than the default)
    cfg = _cfg("episodes.duration=3.0", "failure.report.miss_prob=0.3")
    ctx = make_context(cfg, with_methods=False)
    scene = make_scene(straight_road(2), (0.0, 0.0, 0.0, 12.0), agents=[((35.0, 0.0, 0.0, 0.0), VEHICLE)])
    arms = ["perfect", "no_monitor", "brake_on_report", "rule_check"]
    ep = run_episode(lambda: replay_scene(scene, 30), EpisodeSpec(index=0, seed=5, onset_step=0, duration_steps=30),
                     ctx, arms)
    assert ep.missed_id == int(scene.agents_id[0])
    monitored = ("brake_on_report", "rule_check")
    assert {a for a, *_ in log} == set(monitored)  # the planner arms get no report
    by = {(a, n): (s, r) for a, n, s, r in log}
    assert len(by) == len(log)  # one report per arm and replan
    steps = sorted({n for _, n, *_ in log})
    assert steps == list(range(0, 30, 5))  # the stopped car is seen (missed) at every replan
    for n in steps:
        (s0, r0), (s1, r1) = by[(monitored[0], n)], by[(monitored[1], n)]
        np.testing.assert_array_equal(s0, s1)  # same world, same truth
        assert (r0 is None) == (r1 is None), f"step {n}: one arm got a report, the other none"
        if r0 is not None:
            np.testing.assert_array_equal(r0, r1, err_msg=f"step {n}: the arms got different reports")
    for a in monitored:  # what the arms counted is what they got
        assert ep.arms[a].reports == sum(by[(a, n)][1] is not None for n in steps)
    got = [(by[(monitored[0], n)][0], by[(monitored[0], n)][1]) for n in steps if by[(monitored[0], n)][1] is not None]
    assert 2 <= len(got) < len(steps)  # some reports came, some did not
    # the reports are noisy (so per-arm noise could not hide) and drawn anew every replan
    for s, r in got:
        truth = [s[X], s[Y], s[HEADING], np.hypot(s[VX], s[VY])]
        assert not np.allclose([r[F_X], r[F_Y], r[F_HEADING], r[F_SPEED]], truth)
    noise = [r[F_X] - s[X] for s, r in got]
    assert len(set(noise)) == len(noise)


# ---------------------------------------------------------------------------------------------
# 3. a collision with a moving body, at the step the boxes first overlap
# ---------------------------------------------------------------------------------------------
def _sat_gap(p: np.ndarray, ph: float, pl: float, pw: float, q: np.ndarray, qh: float, ql: float, qw: float) -> float:
    """Separating-axis gap of two boxes (centre, heading, length, width): < 0 iff they overlap
    (then minus the penetration depth)."""
    gaps = []
    for h in (ph, qh):
        for axis in (np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])):
            rp = sum(abs(axis @ d) for d in _half_axes(ph, pl, pw))
            rq = sum(abs(axis @ d) for d in _half_axes(qh, ql, qw))
            gaps.append(abs(axis @ (q - p)) - rp - rq)
    return max(gaps)


def _half_axes(h: float, length: float, width: float) -> tuple[np.ndarray, np.ndarray]:
    return (0.5 * length * np.array([np.cos(h), np.sin(h)]), 0.5 * width * np.array([-np.sin(h), np.cos(h)]))


def _planned_ego(ep: Episode, arm: str) -> np.ndarray:
    """``[T + 1, 3]`` (x, y, heading) of the ego at every step, from the plans the arm chose (it
    follows each plan for ``replan_steps`` steps), not from the recorded track."""
    T = len(ep.arms[arm].accel)
    out = np.full((T + 1, 3), np.nan)
    out[0] = ep.arms[arm].ego[ep.history - 1, [X, Y, HEADING]]
    plans = ep.arms[arm].plans
    for i, (n, traj, _) in enumerate(plans):
        end = plans[i + 1][0] if i + 1 < len(plans) else T
        out[n + 1:end + 1] = traj[1:end - n + 1][:, [PX, PY, PHEADING]]
    assert np.isfinite(out).all()
    return out


def test_a_collision_with_a_moving_body_is_flagged_at_the_step_the_boxes_first_overlap() -> None:
    """An oncoming car in the ego's lane, missed the whole episode: no_monitor drives into it.
    Its track is known (constant velocity), the ego's is that of its plans; they first overlap at
    step K (shallowly: one step earlier, or with either body one step behind, they do not)."""
    cfg = _cfg("episodes.duration=3.0", "failure/report=exact")
    ctx = make_context(cfg, with_methods=False)
    dt, T, K, depth = 0.1, 30, 15, 0.3
    ego_size, car = (4.6, 1.9), (15.0, 4.0, 1.8)  # ego length, width; oncoming speed, length, width
    road = straight_road(1)
    spec = EpisodeSpec(index=0, seed=3, onset_step=0, duration_steps=T)

    def run(x0: float) -> Episode:
        scene = make_scene(road, (0.0, 0.0, 0.0, 12.0), ego_size=ego_size,
                           agents=[((x0, 0.0, np.pi, car[0], car[1], car[2]), VEHICLE)])
        return run_episode(lambda: replay_scene(scene, T), spec, ctx, ["perfect", "no_monitor"])

    # no_monitor never sees the car, so its drive does not depend on where the car starts: put
    # the car where its front meets the ego's front ``depth`` deep at step K
    far = _planned_ego(run(90.0), "no_monitor")
    front = far[K, 0] + 0.5 * ego_size[0]
    x0 = front + 0.5 * car[1] + car[0] * K * dt - depth
    ep = run(x0)
    assert ep.missed_id == 0
    ego = _planned_ego(ep, "no_monitor")
    np.testing.assert_array_equal(ego[:K + 1], far[:K + 1])  # the same drive up to the collision
    ego = far

    def gap(i: int, j: int) -> float:  # the ego at step i, the car at step j
        return _sat_gap(ego[i, :2], ego[i, 2], *ego_size, np.array([x0 - car[0] * j * dt, 0.0]), np.pi, car[1], car[2])

    first = next(k for k in range(1, T + 1) if gap(k, k) < 0)
    assert first == K and gap(K, K) == pytest.approx(-depth, abs=1e-6)
    assert gap(K - 1, K) > 0 and gap(K, K - 1) > 0  # a check one step late sees no contact at K
    m = episode_metrics(ep, ctx.labeller, ctx.sim.metrics)["no_monitor"]
    assert m["collision"] == 1.0
    rec = ep.arms["no_monitor"]
    assert rec.collision_step == K, f"the collision is flagged at step {rec.collision_step}; the boxes first overlap at step {K}"
    assert rec.collision_body == 0 and m["collision_time"] == pytest.approx(K * dt)
    # the arm's episode ends there: nothing is driven after it, progress counts up to it
    assert rec.steps == K and not rec.ego[ep.history + K:].any()
    assert m["progress"] == pytest.approx(ego[K, 0] - ego[0, 0], abs=1e-6)
    # and the recorded tracks up to it are the ones the collision check should see, step by step
    H = ep.history
    np.testing.assert_allclose(rec.ego[H - 1:H + K, [X, Y]], ego[:K + 1, :2], atol=1e-9)
    np.testing.assert_allclose(rec.agents[0, H - 1:H + K, X], x0 - car[0] * dt * np.arange(K + 1), atol=1e-9)
