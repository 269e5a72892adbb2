"""The SPARQ network: input features, masks, heads, metrics against scikit-learn."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from model_data import fan_of_plans, make_group
from sklearn import metrics as skm

from sparq.config import ConfigError, load_conf
from sparq.dataset.schema import decode_group
from sparq.models.features import (
    AGENT_FEATURES, MONITOR_FEATURES, PLAN_FEATURES, ROAD_FEATURES, ROAD_KINDS, FeatureCache, FeatureConfig,
    build_features, collate,
)
from sparq.models.heads import CRITICAL, RISKY, SAFE, RegressionHead, build_head
from sparq.models.metrics import SafetyMetrics
from sparq.models.module import SparqModule
from sparq.planning.plans import Plans
from sparq.scene.model import LIGHT_RED, PEDESTRIAN, VEHICLE, Scene, wrap_angle
from sparq.scenes.handmade import make_scene, straight_road


@pytest.fixture(scope="module")
def fcfg() -> FeatureConfig:
    return FeatureConfig.from_conf(load_conf("model/features/default"))


@pytest.fixture(scope="module")
def group():
    return decode_group(make_group(np.random.default_rng(3), 0, failures=3))


def small_module(backbone: str = "axial", head: str = "classification", **net) -> SparqModule:
    m = load_conf("model/default")
    torch.manual_seed(0)
    return SparqModule(net={**m.net, "d_model": 32, "num_heads": 4, **net},
                       backbone=load_conf(f"model/backbone/{backbone}"), head=load_conf(f"model/head/{head}"),
                       features=load_conf("model/features/default"), optimizer=m.optimizer, scheduler=None,
                       metrics={"auroc_thresholds": None})


def scene_with(agents, red=(), ego=(0.0, 0.0, 0.0, 8.0)) -> Scene:
    return make_scene(straight_road(2, breaks=(40.0,)), ego, agents=agents, red_lanes=list(red))


# ---- features ---------------------------------------------------------------------------
def test_feature_shapes_and_masks(group, fcfg):
    x = build_features(group.perceived_scene(0), group.labels["failure"][0], group.plans, fcfg)
    H, A, R, P, N = fcfg.history, fcfg.max_agents, fcfg.max_polylines, fcfg.points_per_polyline, 48
    assert x["ego"].shape == (H, 9) and x["ego_mask"].all()
    assert x["agents"].shape == (A, H, len(AGENT_FEATURES)) and x["agents_mask"].shape == (A, H)
    assert x["road"].shape == (R, P, len(ROAD_FEATURES)) and x["road_mask"].shape == (R, P)
    assert x["monitor"].shape == (len(MONITOR_FEATURES),) and x["monitor"][-1] == 1.0
    assert x["plans"].shape == (N, fcfg.plan_steps, len(PLAN_FEATURES)) and x["plans_mask"].sum() == group.plans.mask.sum()
    assert all(v.dtype in (np.float32, np.bool_) for v in x.values())
    # padding is zero and masked
    assert not x["agents"][~x["agents_mask"]].any() and not x["road"][~x["road_mask"]].any()
    assert x["agents_mask"].any(-1).sum() == group.perceived_scene(0).num_agents


def test_plan_tokens_are_every_stride_th_step(fcfg):
    plans = fan_of_plans(10.0, 16)
    x = build_features(scene_with([]), None, plans, fcfg)
    steps = np.arange(5, 51, 5)
    np.testing.assert_allclose(x["plans"][..., 0] * fcfg.position_scale, plans.traj[:, steps, 0], atol=1e-4)
    np.testing.assert_allclose(x["plans"][..., 4] * fcfg.speed_scale, plans.traj[:, steps, 3], atol=1e-4)


def test_plan_points_relative_to_route_and_road(fcfg):
    """Route progress / offset / speed over the limit and the drivable margin of plan points."""
    s = make_scene(straight_road(2, speed_limit=10.0), (0.0, 0.0, 0.0, 8.0))  # route: lane 0 at y = 0
    t = np.arange(51) * 0.1
    traj = np.zeros((2, 51, 6))
    traj[:, :, 0] = 12.0 * t  # 12 m/s, 2 m/s over the limit
    traj[:, :, 3] = 12.0
    traj[0, :, 1] = 1.5  # 1.5 m left of the route centerline, on the road
    traj[1, :, 1] = -6.0  # right of the road edge at y = -1.75
    x = build_features(s, None, Plans(traj=traj, mask=np.ones(2, bool)), fcfg)["plans"]
    col = {n: i for i, n in enumerate(PLAN_FEATURES)}
    steps = np.arange(5, 51, 5)
    np.testing.assert_allclose(x[0, :, col["route_progress"]] * fcfg.position_scale, 12.0 * t[steps], atol=1e-3)
    np.testing.assert_allclose(x[:, :, col["route_offset"]] * fcfg.lateral_scale, [[1.5] * 10, [-6.0] * 10], atol=1e-4)
    np.testing.assert_allclose(x[..., col["route_over_limit"]] * fcfg.speed_scale, 2.0, atol=1e-4)
    np.testing.assert_allclose(x[..., col["route_cos_error"]], 1.0, atol=1e-6)
    margin = x[..., col["drivable_margin"]] * fcfg.margin_clip
    assert (margin[0] > 1.0).all() and (margin[1] < -3.0).all()
    off = build_features(s, None, Plans(traj=traj, mask=np.ones(2, bool)),
                         dataclasses.replace(fcfg, drivable_margin=False))["plans"]
    assert not off[..., col["drivable_margin"]].any()


def test_agent_gaps_of_plan_points(fcfg):
    """Clearance to a stopped car ahead (perceived) and to a reported car (the monitor)."""
    s = make_scene(straight_road(2), (0.0, 0.0, 0.0, 10.0), agents=[((30.0, 0.0, 0.0, 0.0, 4.0, 2.0), VEHICLE)])
    t = np.arange(51) * 0.1
    traj = np.zeros((1, 51, 6))
    traj[0, :, 0], traj[0, :, 3] = 10.0 * t, 10.0
    plans = Plans(traj=traj, mask=np.ones(1, bool))
    report = np.array([0.0, 3.5, 0.0, 10.0, 4.0, 2.0, float(VEHICLE), 1.0])  # alongside, same speed
    x = build_features(s, report, plans, fcfg)["plans"][0]
    col = {n: i for i, n in enumerate(PLAN_FEATURES)}
    steps = np.arange(5, 51, 5) * 0.1
    r = 0.5 * np.hypot(4.0, 2.0) + 0.5 * np.hypot(4.6, 1.9)
    want = np.clip(np.abs(30.0 - 10.0 * steps) - r, -10, 10) / fcfg.gap_clip
    np.testing.assert_allclose(x[:, col["gap_agents"]], want, atol=1e-5)
    np.testing.assert_allclose(x[:, col["gap_monitor"]], (3.5 - r) / fcfg.gap_clip, atol=1e-5)
    none = build_features(s, None, plans, fcfg)["plans"][0]
    assert (none[:, col["gap_monitor"]] == 1.0).all()  # no report: as far as can be



def test_compiled_gaps_equal_the_plain_reference():
    """The one-pass gap kernel gives the numpy reference's clearances bit for bit (0, 1 and many
    agents, plan points on both sides of them)."""
    from sparq.models.features import _nearest_gaps, gaps_reference

    rng = np.random.default_rng(7)
    xy = rng.normal(0.0, 30.0, (64, 10, 2))
    t = np.arange(1, 11) * 0.5
    for m in (0, 1, 5, 33):
        pos, vel, radius = rng.normal(0, 30, (m, 2)), rng.normal(0, 8, (m, 2)), rng.uniform(0.3, 3, m)
        got = _nearest_gaps(xy, t, pos, vel, radius, 1.2)
        want = gaps_reference(xy, t, pos, vel, radius, 1.2)
        assert got.shape == (64, 10) and np.array_equal(got, want), m
        assert (got == np.inf).all() == (m == 0)

def test_no_monitor_report_is_accepted(fcfg):
    s, plans = scene_with([]), fan_of_plans(8.0, 8)
    off = np.array([10.0, 2.0, 0.3, 5.0, 4.5, 1.8, 0.0, 0.0])  # valid = 0
    for failure in (None, off, np.zeros(8)):
        x = build_features(s, failure, plans, fcfg)
        assert not x["monitor"].any()
    on = build_features(s, np.array([10.0, 2.0, 0.3, 5.0, 4.5, 1.8, float(PEDESTRIAN), 1.0]), plans, fcfg)["monitor"]
    assert on[-1] == 1.0 and on[7 + PEDESTRIAN] == 1.0
    np.testing.assert_allclose(on[:2] * fcfg.position_scale, [10.0, 2.0], atol=1e-5)
    with pytest.raises(ValueError, match="expected 10 values"):
        build_features(s, np.zeros(7), plans, fcfg)


def test_nearest_agents_are_kept_nearest_first(fcfg):
    cfg = dataclasses.replace(fcfg, max_agents=3)
    xs = [60.0, 10.0, 35.0, 20.0, 90.0]
    s = scene_with([((x, 0.0, 0.0, 5.0), VEHICLE) for x in xs])
    x = build_features(s, None, fan_of_plans(8.0, 4), cfg)
    kept = x["agents"][:, -1, 0] * cfg.position_scale
    np.testing.assert_allclose(kept, [10.0, 20.0, 35.0], atol=1e-4)
    far = dataclasses.replace(fcfg, agent_radius=15.0)
    assert build_features(s, None, fan_of_plans(8.0, 4), far)["agents_mask"].any(-1).sum() == 1


def _rigid(xy: np.ndarray, x0: float, y0: float, th: float) -> np.ndarray:
    c, s = np.cos(th), np.sin(th)
    return np.stack([x0 + c * xy[..., 0] - s * xy[..., 1], y0 + s * xy[..., 0] + c * xy[..., 1]], -1)


def test_features_are_in_the_ego_frame_whatever_the_scene_frame(fcfg):
    """A scene given in a world frame yields the same features as the same scene in the ego frame."""
    ego_frame = scene_with([((20.0, 3.5, 0.1, 6.0), VEHICLE), ((-8.0, 0.0, 0.0, 9.0), VEHICLE)], red=(2, 3))
    plans = fan_of_plans(8.0, 12)
    failure = np.array([15.0, -1.0, 0.4, 3.0, 4.4, 1.8, 0.0, 1.0])
    x0, y0, th = 120.0, -40.0, 2.3
    world = ego_frame.to_ego_frame()  # identity here; now move everything into a world frame
    m = world.map
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    moved = {"map": m.transformed(rot, np.array([x0, y0]))}  # one replace: a scene is validated whole
    for name in ("ego", "agents"):
        st = np.array(getattr(world, name))
        st[..., :2] = _rigid(st[..., :2], x0, y0, th)
        st[..., 3:5] = st[..., 3:5] @ rot.T
        st[..., 2] = wrap_angle(st[..., 2] + th)
        moved[name] = st
    world = world.replace(**moved)
    traj = plans.traj.astype(np.float64).copy()
    traj[..., :2] = _rigid(traj[..., :2], x0, y0, th)
    traj[..., 2] = wrap_angle(traj[..., 2] + th)
    f_world = failure.copy()
    f_world[:2] = _rigid(failure[:2], x0, y0, th)
    f_world[2] = float(wrap_angle(failure[2] + th))
    a = build_features(ego_frame, failure, plans, fcfg)
    b = build_features(world, f_world, Plans(traj=traj, mask=plans.mask), fcfg)
    for k in a:
        if k not in ("road", "road_mask"):
            np.testing.assert_allclose(a[k], b[k], atol=2e-4, err_msg=k)
    # polylines at equal distance may come in another order: compare them as sets
    rows = lambda x: sorted(tuple(np.round(r.ravel(), 2) + 0.0) for r in x["road"])  # noqa: E731
    assert rows(a) == rows(b)


def _reference_road(scene: Scene, cfg: FeatureConfig) -> list[tuple[int, np.ndarray]]:
    """Plain loop version of the road polylines: (kind, points [n, 2]) of every chunk in range."""
    m = scene.map
    polys = [(0, lane) for lane in m.polylines("lane")]
    polys += [(1 if t == 0 else 2, ln) for ln, t in zip(m.polylines("line"), m.line_type)]
    polys += [(3, np.vstack([c, c[:1]])) for c in m.polylines("crosswalk")]
    polys += [(4, s) for s in m.stop_line_xy]
    out = []
    for kind, pts in polys:
        dense = []
        for a, b in zip(pts[:-1], pts[1:]):
            n = max(int(np.ceil(np.linalg.norm(b - a) / cfg.point_spacing - 1e-6)), 1)
            dense += [a + (b - a) * j / n for j in range(n)]
        dense.append(pts[-1])
        dense = np.array(dense)
        P = cfg.points_per_polyline
        for start in range(0, max(len(dense) - 1, 1), P - 1):
            chunk = dense[start:start + P]
            if np.linalg.norm(chunk, axis=1).min() <= cfg.map_radius:
                out.append((kind, chunk))
    return out


def test_road_polylines_match_a_plain_reference(fcfg):
    m = straight_road(3, breaks=(25.0, 70.0), x_start=-60.0, x_end=150.0)
    m = m.__class__.from_lists(
        lanes=m.polylines("lane"), successors=[list(m.successors(i)) for i in range(m.num_lanes)],
        lane_width=m.lane_width, lane_speed_limit=m.lane_speed_limit, lines=m.polylines("line"),
        line_type=m.line_type, crosswalks=[np.array([[30.0, -2.0], [33.0, -2.0], [33.0, 9.0], [30.0, 9.0]])],
        stop_lines=m.stop_line_xy, stop_line_lane=m.stop_line_lane)
    s = make_scene(m, (0.0, 0.0, 0.0, 8.0), red_lanes=[0])
    cfg = dataclasses.replace(fcfg, max_polylines=1000, map_radius=60.0)
    x = build_features(s, None, fan_of_plans(8.0, 4), cfg)
    ref = _reference_road(s, cfg)
    n = int(x["road_mask"].any(-1).sum())
    assert n == len(ref)
    got = sorted((int(np.argmax(x["road"][i, 0, 4:4 + len(ROAD_KINDS)])),
                  tuple(np.round(x["road"][i][x["road_mask"][i], :2].ravel() * cfg.position_scale, 3)))
                 for i in range(n))
    want = sorted((k, tuple(np.round(c.ravel(), 3))) for k, c in ref)
    assert got == want
    assert x["road_mask"].sum(-1).max() <= cfg.points_per_polyline
    # directions are unit vectors along the polyline; lane 0 carries its red light and the route flag
    valid = x["road_mask"]
    np.testing.assert_allclose(np.hypot(x["road"][..., 2], x["road"][..., 3])[valid], 1.0, atol=1e-5)
    red = ROAD_FEATURES.index("light_red")
    on_route = ROAD_FEATURES.index("on_route")
    lane_rows = x["road"][:n, 0, 4] == 1.0
    assert (x["road"][:n, 0, red][lane_rows] == 1.0).any() and (x["road"][:n, 0, on_route][lane_rows] == 1.0).any()
    # with the default budget only the nearest max_polylines survive, nearest first
    few = dataclasses.replace(cfg, max_polylines=5)
    y = build_features(s, None, fan_of_plans(8.0, 4), few)
    d = [np.hypot(*(y["road"][i][y["road_mask"][i], :2] * cfg.position_scale).T).min() for i in range(5)]
    assert d == sorted(d)
    assert LIGHT_RED == 3


def test_cache_reuses_road_and_plans_of_a_group(group, fcfg):
    cache = FeatureCache()
    a = build_features(group.perceived_scene(0), group.labels["failure"][0], group.plans, fcfg, cache)
    b = build_features(group.perceived_scene(1), group.labels["failure"][1], group.plans, fcfg, cache)
    assert a["road"] is b["road"]  # shared; the plans share all but the per-failure agent gaps
    np.testing.assert_array_equal(a["plans"][..., :-2], b["plans"][..., :-2])
    fresh = build_features(group.perceived_scene(1), group.labels["failure"][1], group.plans, fcfg)
    for k in fresh:
        np.testing.assert_array_equal(fresh[k], b[k])


def test_collate_trims_padding(group, fcfg):
    xs = [build_features(group.perceived_scene(k), group.labels["failure"][k], group.plans, fcfg) for k in range(3)]
    b = collate(xs)
    n_agents = max(int(x["agents_mask"].any(-1).sum()) for x in xs)
    assert b["agents"].shape[:2] == (3, max(n_agents, 1))
    assert b["road"].shape[1] == max(int(x["road_mask"].any(-1).sum()) for x in xs)
    assert collate(xs, trim=False)["agents"].shape[1] == fcfg.max_agents


def test_collate_of_one_sample_equals_stacking_and_never_shares_a_cached_array(group, fcfg):
    cache = FeatureCache()
    x = build_features(group.perceived_scene(0), group.labels["failure"][0], group.plans, fcfg, cache)
    b = collate([x], trim=False)
    for k, v in x.items():
        np.testing.assert_array_equal(b[k].numpy(), np.stack([v]))
        if not v.flags.writeable:  # cached (road, plan mask): handed over as a copy
            assert not np.shares_memory(b[k].numpy(), v)
    b["road"][:] = 7.0  # writing into the batch leaves the cache as it was
    again = build_features(group.perceived_scene(0), group.labels["failure"][0], group.plans, fcfg, cache)
    assert not (again["road"] == 7.0).any()


def test_route_features_of_shared_tree_steps_equal_those_computed_for_every_point(fcfg):
    """Plans of a trajectory tree share their first steps; the plan features compute the route
    features once per run of equal states and copy them: the same as computing every point."""
    from sparq.models.features import MapCache, _ego_pose, _route_features, _shared_steps

    scene = scene_with([])
    plans = fan_of_plans(9.0, 12)
    traj = plans.traj.astype(np.float64).copy()
    traj[1::3] = traj[0::3][: len(traj[1::3])]  # runs of equal plans ...
    traj[2::3, :20] = traj[1::3, :20][: len(traj[2::3])]  # ... and of equal first steps
    t = traj[:, fcfg.plan_stride:fcfg.plan_horizon + 1:fcfg.plan_stride]
    first, rep = _shared_steps(t)
    assert 0 < first.sum() < first.size
    np.testing.assert_array_equal(t[first][rep], t)
    pose, route = _ego_pose(scene), MapCache(scene.map, fcfg).route(scene.route)
    every = _route_features(scene, t[..., :2], t[..., 2], t[..., 3], pose, fcfg, route)
    got = build_features(scene, None, Plans(traj=traj, mask=plans.mask), fcfg)["plans"]
    cols = [PLAN_FEATURES.index(f) for f in ("route_progress", "route_offset", "route_cos_error",
                                               "route_sin_error", "route_speed_limit", "route_over_limit")]
    np.testing.assert_array_equal(got[..., cols], every.astype(np.float32) * plans.mask[:, None, None])


def test_feature_config_errors_name_the_key(fcfg):
    d = dataclasses.asdict(fcfg)
    with pytest.raises(ConfigError, match="plan_stride"):
        FeatureConfig.from_conf({**d, "plan_stride": 7})
    with pytest.raises(ConfigError, match="points_per_polyline"):
        FeatureConfig.from_conf({**d, "points_per_polyline": 1})
    with pytest.raises(ConfigError, match=r"^model\.features\.map_radius: missing"):
        FeatureConfig.from_conf({k: v for k, v in d.items() if k != "map_radius"})


# ---- network ----------------------------------------------------------------------------
def _batch(group, fcfg, trim=True):
    xs = [build_features(group.perceived_scene(k), group.labels["failure"][k], group.plans, fcfg) for k in range(3)]
    return collate(xs, trim=trim)


@pytest.mark.parametrize("backbone", ["axial", "full"])
def test_scene_encoder_runs_once_per_scene(group, fcfg, backbone):
    mod = small_module(backbone)
    calls = []
    mod.net.scene_encoder.register_forward_hook(lambda m, inp, out: calls.append(inp[0]["ego"].shape[0]))
    b = _batch(group, fcfg)
    out = mod(b)
    assert out.shape == (3, 48, 3)
    assert calls == [3]  # one call, batch = number of scenes (not scenes x 48 plans)


@pytest.mark.parametrize("backbone", ["axial", "full"])
def test_padding_does_not_change_valid_outputs(group, fcfg, backbone):
    mod = small_module(backbone).eval()
    with torch.no_grad():
        trimmed = mod(_batch(group, fcfg, trim=True))
        padded = _batch(group, fcfg, trim=False)
        ref = mod(padded)
        # garbage in padded agents, polylines and plans must not leak into valid outputs
        noisy = {k: v.clone() for k, v in padded.items()}
        noisy["agents"][~noisy["agents_mask"]] = 7.0
        noisy["road"][~noisy["road_mask"]] = -5.0
        noisy["plans"][~noisy["plans_mask"]] = 3.0
        out = mod(noisy)
    valid = padded["plans_mask"]
    torch.testing.assert_close(trimmed[valid], ref[valid], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(out[valid], ref[valid], atol=1e-5, rtol=1e-4)


def test_a_plans_output_does_not_depend_on_the_other_plans(group, fcfg):
    mod = small_module().eval()
    b = _batch(group, fcfg)
    keep = torch.tensor([5, 0, 17])
    sub = {**b, "plans": b["plans"][:, keep], "plans_mask": b["plans_mask"][:, keep]}
    with torch.no_grad():
        torch.testing.assert_close(mod(sub), mod(b)[:, keep], atol=1e-5, rtol=1e-4)


def test_monitor_report_changes_the_answer(group, fcfg):
    mod = small_module().eval()
    b = _batch(group, fcfg)
    none = {**b, "monitor": torch.zeros_like(b["monitor"])}
    with torch.no_grad():
        assert not torch.allclose(mod(b), mod(none))


def test_training_reduces_the_loss_on_one_batch(group, fcfg):
    mod = small_module()
    b = _batch(group, dataclasses.replace(fcfg, max_polylines=48))  # a cheaper scene
    b["cls"] = torch.from_numpy(group.labels["cls"].astype(np.int64))
    b = {**b, "plans": b["plans"][:, :16], "plans_mask": b["plans_mask"][:, :16], "cls": b["cls"][:, :16]}
    opt = torch.optim.Adam(mod.parameters(), lr=5e-3)
    losses = []
    for _ in range(20):
        out = mod(b)
        m = b["plans_mask"]
        loss = mod.head.loss(out[m], b["cls"][m], torch.zeros(int(m.sum())))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]


def test_net_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="num_heads"):
        small_module(num_heads=5)
    with pytest.raises(ConfigError, match="model.head.name"):
        build_head({"name": "ordinal"})


# ---- heads ------------------------------------------------------------------------------
def test_regression_classes_exactly_at_the_thresholds():
    head = build_head(load_conf("model/head/regression"))
    assert isinstance(head, RegressionHead)
    r = torch.tensor([255.0, 225.0001, 225.0, 187.5, 150.0, 149.9999, 0.0, -1.0], dtype=torch.float64)
    want = [SAFE, SAFE, RISKY, RISKY, RISKY, CRITICAL, CRITICAL, CRITICAL]
    assert head.classes_of_reward(r).tolist() == want
    out = ((r - head.reward_offset) / head.reward_scale)[:, None]
    assert head.classes(out).tolist() == want  # through the network's output scale
    p = head.probs(out.float())
    torch.testing.assert_close(p.sum(-1), torch.ones(len(r)))
    assert p[0, SAFE] > 0.99 and p[-1, CRITICAL] > 0.99 and p[3, RISKY] > 0.99


def test_class_weights_weight_the_cross_entropy():
    logits = torch.tensor([[2.0, 0.0, 0.0], [0.0, 0.0, 2.0]])
    cls = torch.tensor([1, 2])
    plain = build_head({"name": "classification", "class_weights": [1, 1, 1]})
    heavy = build_head({"name": "classification", "class_weights": [1, 1, 10]})
    per = torch.nn.functional.cross_entropy(logits, cls, reduction="none")
    torch.testing.assert_close(plain.loss(logits, cls, None), per.mean())
    torch.testing.assert_close(heavy.loss(logits, cls, None), (per[0] + 10 * per[1]) / 11)


# ---- metrics ----------------------------------------------------------------------------
def test_metrics_match_scikit_learn():
    rng = np.random.default_rng(0)
    y = rng.integers(0, 3, 400)
    scores = rng.random((400, 3)) + np.eye(3)[y] * rng.random((400, 1)) * 1.5
    probs = scores / scores.sum(1, keepdims=True)
    pred = probs.argmax(1)
    cand = np.arange(0, 400, 7)
    m = SafetyMetrics(auroc_thresholds=None)
    for chunk in np.array_split(np.arange(400), 3):  # several updates, as in an epoch
        cc = np.intersect1d(cand, chunk)
        t = lambda a: torch.from_numpy(a)  # noqa: E731
        m.update(t(pred[chunk]), t(probs[chunk]).float(), t(y[chunk]), t(pred[cc]), t(probs[cc]).float(), t(y[cc]))
    v = {k: float(x) for k, x in m.compute().items()}
    for pre, idx in (("", np.arange(400)), ("cand/", cand)):
        yt, yp, pp = y[idx], pred[idx], probs[idx]
        assert v[pre + "acc"] == pytest.approx(skm.accuracy_score(yt, yp), abs=1e-6)
        assert v[pre + "acc_balanced"] == pytest.approx(skm.balanced_accuracy_score(yt, yp), abs=1e-6)
        for avg in ("macro",):
            assert v[pre + f"precision_{avg}"] == pytest.approx(skm.precision_score(yt, yp, average=avg), abs=1e-6)
            assert v[pre + f"recall_{avg}"] == pytest.approx(skm.recall_score(yt, yp, average=avg), abs=1e-6)
            assert v[pre + f"f1_{avg}"] == pytest.approx(skm.f1_score(yt, yp, average=avg), abs=1e-6)
        assert v[pre + "auroc_macro"] == pytest.approx(skm.roc_auc_score(yt, pp, multi_class="ovr"), abs=1e-5)
        rec = skm.recall_score(yt, yp, average=None)
        f1 = skm.f1_score(yt, yp, average=None)
        cm = skm.confusion_matrix(yt, yp, labels=[0, 1, 2])
        for i, c in enumerate(("safe", "risky", "critical")):
            assert v[pre + f"recall_{c}"] == pytest.approx(rec[i], abs=1e-6)
            assert v[pre + f"acc_{c}"] == pytest.approx(rec[i], abs=1e-6)  # per-class accuracy = recall
            assert v[pre + f"f1_{c}"] == pytest.approx(f1[i], abs=1e-6)
            assert v[pre + f"auroc_{c}"] == pytest.approx(skm.roc_auc_score(yt == i, pp[:, i]), abs=1e-5)
            for j, p in enumerate(("safe", "risky", "critical")):
                assert v[pre + f"cm/{c}_as_{p}"] == cm[i, j]
    m.reset()
    assert m.count == 0


@pytest.mark.parametrize("backbone", ["axial", "full"])
@pytest.mark.parametrize("head", ["classification", "regression"])
def test_every_parameter_gets_a_gradient(group, fcfg, backbone, head):
    """DDP (find_unused_parameters=False) requires that the loss uses every parameter."""
    mod = small_module(backbone, head)
    b = _batch(group, fcfg)
    m = b["plans_mask"]
    cls = torch.from_numpy(group.labels["cls"].astype(np.int64))[m]
    mod.head.loss(mod(b)[m], cls, torch.full((int(m.sum()),), 200.0)).backward()
    unused = [n for n, p in mod.named_parameters() if p.grad is None]
    assert unused == []


# ---- fast paths against plain references -------------------------------------------------
def _moved(scene: Scene, x0: float, y0: float, th: float) -> Scene:
    """``scene`` moved by a rigid transform (the same scene in another frame)."""
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    moved = {"map": scene.map.transformed(rot, np.array([x0, y0]))}
    for name in ("ego", "agents"):
        st = np.array(getattr(scene, name))
        st[..., :2] = _rigid(st[..., :2], x0, y0, th)
        st[..., 3:5] = st[..., 3:5] @ rot.T
        st[..., 2] = wrap_angle(st[..., 2] + th)
        moved[name] = st
    return scene.replace(**moved)


def _reference_margin(scene: Scene, xy: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """Plain version of the margin feature: the whole square raster of the ego-frame map."""
    from sparq.scene.geometry import DrivableArea

    reach = float(np.abs(xy).max()) + 2 * cfg.margin_clip
    area = DrivableArea(scene.to_ego_frame().map, (0.0, 0.0), min(reach, 2 * cfg.map_radius),
                        cfg.margin_resolution, cfg.margin_clip)
    return area.margin(xy) / cfg.margin_clip


@pytest.mark.parametrize("road", ["straight", "curved"])
@pytest.mark.parametrize("frame", [(0.0, 0.0, 0.0), (310.0, -75.0, 2.1)])
def test_margins_equal_the_whole_raster(fcfg, road, frame):
    """The margin feature builds only the part of the raster around the plans (and culls rings):
    it equals the margins of the whole square raster, for points inside, outside and beyond it."""
    from sparq.models.features import MapCache, _margin_features
    from sparq.scenes.handmade import curved_road

    m = straight_road(3, breaks=(25.0, 70.0)) if road == "straight" else curved_road(60.0, 2)
    scene = _moved(make_scene(m, (0.0, 0.0, 0.0, 8.0)), *frame)
    rng = np.random.default_rng(0)
    xy = np.concatenate([rng.uniform(-20, 80, (300, 2)) * [1.0, 0.3],  # near the road, both sides
                         rng.uniform(-200, 200, (40, 2))])[None]  # some beyond the square
    # (map_radius 40.3: no cell centre exactly on a lane edge, where the last bit of a moved vertex
    # decides whether the cell is inside)
    for cfg in (fcfg, dataclasses.replace(fcfg, margin_resolution=0.5, margin_clip=3.0, map_radius=40.3)):
        pose = (float(scene.ego[-1, 0]), float(scene.ego[-1, 1]), float(scene.ego[-1, 2]))
        got = _margin_features(scene, xy, pose, cfg, MapCache(scene.map, cfg).rings())
        want = _reference_margin(scene, xy, cfg)
        assert (np.abs(want) < 1).any() and (want == -1).any()  # the points meet the boundary and the outside
        np.testing.assert_allclose(got, want, atol=1e-9)


def test_a_stream_of_scenes_on_one_map_reuses_its_caches(fcfg):
    """One cache over scenes on one map (other ego poses, agents, routes, reports, plans) gives
    exactly what a fresh cache gives, and builds the map's part once per map object."""
    m = straight_road(3, breaks=(25.0, 70.0), x_start=-60.0, x_end=250.0)
    cache = FeatureCache()
    maps, world_map = {}, None
    for i, (x, lane_y) in enumerate([(0.0, 0.0), (12.0, 3.5), (40.0, 0.0), (75.0, 7.0)]):
        s = make_scene(m, (x, lane_y, 0.02 * i, 8.0), agents=[((x + 15.0, 3.5, 0.0, 5.0), VEHICLE)],
                       red_lanes=[i % 3])
        plans = fan_of_plans(7.0 + i, 16)
        traj = plans.traj.astype(np.float64).copy()
        traj[..., :2] += [x, lane_y]
        if i >= 2:  # the last two in a world frame, on one map object
            s = _moved(s, 150.0, 20.0, 0.7)
            world_map = world_map or s.map
            s = s.replace(map=world_map)
            traj[..., :2] = _rigid(traj[..., :2], 150.0, 20.0, 0.7)
            traj[..., 2] = wrap_angle(traj[..., 2] + 0.7)
        plans = Plans(traj=traj, mask=plans.mask)
        ego = s.ego[-1]
        report = np.array([ego[0] + 10 * np.cos(ego[2]), ego[1] + 10 * np.sin(ego[2]), ego[2], 3.0, 4.5, 1.9, 0.0, 1.0])
        warm = build_features(s, report, plans, fcfg, cache)
        fresh = build_features(s, report, plans, fcfg)
        for k in fresh:
            np.testing.assert_array_equal(warm[k], fresh[k], err_msg=f"scene {i}: {k}")
        maps.setdefault(id(s.map), cache.map(s.map, fcfg))
        assert cache.map(s.map, fcfg) is maps[id(s.map)]  # built once per map object
    assert len(maps) == 2
