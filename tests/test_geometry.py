"""Map geometry: projection, lane look-up, route centerline and drivable-area margin."""

import numpy as np
import pytest

from sparq.scene import MapData
from sparq.scene.geometry import (
    DrivableArea, LaneIndex, PolylineIndex, project_to_polyline, resample_polyline, route_centerline,
)
from sparq.scenes.handmade import straight_road


def arc(radius: float, angle: float, spacing: float = 1.0) -> np.ndarray:
    n = int(np.ceil(radius * angle / spacing)) + 1
    a = np.linspace(0, angle, n)
    return np.stack([radius * np.sin(a), radius * (1 - np.cos(a))], axis=1)  # left turn from origin


def test_fast_projection_matches_reference_on_curves():
    rng = np.random.default_rng(0)
    for radius in (40.0, 120.0, 400.0):
        poly = arc(radius, 1.2)
        pts = poly[rng.integers(0, len(poly), 2000)] + rng.normal(0, 3.0, (2000, 2))
        fast, ref = PolylineIndex(poly).project(pts), project_to_polyline(pts, poly)
        np.testing.assert_allclose(fast.s, ref.s, atol=1e-9)
        np.testing.assert_allclose(fast.d, ref.d, atol=1e-9)
        np.testing.assert_allclose(fast.heading, ref.heading, atol=1e-12)


def test_projection_sign_and_heading():
    poly = arc(50.0, 1.0)
    p = PolylineIndex(poly).project(np.array([[0.0, 2.0], [0.0, -2.0], [10.0, 0.0]]))
    assert p.d[0] == pytest.approx(2.0, abs=0.02) and p.d[1] == pytest.approx(-2.0, abs=0.02)
    assert p.heading[0] == pytest.approx(0.0, abs=0.03)
    xy, h = PolylineIndex(poly).interpolate(np.array([0.0, 50.0]))
    np.testing.assert_allclose(xy[1], [50 * np.sin(1.0), 50 * (1 - np.cos(1.0))], atol=0.02)
    assert h[1] == pytest.approx(1.0, abs=0.02)


def test_lane_lookup_many_points():
    m = straight_road(3, breaks=[50.0])  # lanes 0..2 up to x=50, 3..5 after
    li = LaneIndex(m)
    pts = np.array([[10.0, 0.2], [10.0, 3.4], [10.0, 7.2], [60.0, 0.0], [10.0, 20.0], [-150.0, 0.0]])
    r = li.lookup(pts)
    assert list(r.lane) == [0, 1, 2, 3, -1, -1]
    np.testing.assert_allclose(r.d[:4], [0.2, -0.1, 0.2, 0.0], atol=1e-9)
    np.testing.assert_allclose(r.s[0], 110.0, atol=1e-9)  # road starts at x=-100
    # Heading filter: a car driving against the lane direction matches no lane.
    r2 = li.lookup(pts[:1], headings=np.array([np.pi]))
    assert r2.lane[0] == -1
    r3 = li.lookup(pts[:1], headings=np.array([0.3]))
    assert r3.lane[0] == 0 and r3.heading_error[0] == pytest.approx(0.3)


def test_route_centerline_joins_lanes():
    m = straight_road(1, breaks=[0.0, 50.0])
    c = route_centerline(m, np.array([0, 1, 2]))
    assert np.all(np.diff(c[:, 0]) > 0)  # no duplicated joint points
    assert c[0, 0] == -100 and c[-1, 0] == 300


def test_drivable_margin_on_two_lane_road():
    m = straight_road(2, x_start=-100, x_end=200)  # drivable y in [-1.75, 5.25]
    da = DrivableArea(m, center=(0.0, 0.0), radius=60.0, resolution=0.25, clip=10.0)
    pts = np.array([[0.0, 0.0], [0.0, 1.75], [0.0, 5.25], [0.0, -3.0], [0.0, 30.0], [500.0, 0.0]])
    got = da.margin(pts)
    np.testing.assert_allclose(got[:4], [1.75, 3.5, 0.0, -1.25], atol=0.2)
    assert got[4] == -10.0 and got[5] == -10.0  # clipped / outside the raster
    assert list(da.contains(pts[:4])) == [True, True, False, False]


def test_drivable_area_includes_area_polygons():
    m0 = straight_road(1)
    box = [np.array([[10.0, 5.0], [20.0, 5.0], [20.0, 15.0], [10.0, 15.0]])]
    m = MapData.from_lists(lanes=m0.polylines("lane"), lane_width=m0.lane_width,
                           lane_speed_limit=m0.lane_speed_limit, areas=box)
    da = DrivableArea(m, center=(0, 0), radius=40.0, resolution=0.25)
    assert da.margin(np.array([[15.0, 10.0]]))[0] == pytest.approx(5.0, abs=0.2)


def test_resample_polyline_spacing():
    r = resample_polyline(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.5]]), 1.0)
    assert np.all(np.linalg.norm(np.diff(r, axis=0), axis=1) <= 1.0 + 1e-9)
    np.testing.assert_allclose(r[-1], [10.0, 5.5])
