"""Map geometry: projection, lane look-up, route centerline and drivable-area margin."""

import numpy as np
import pytest
import shapely

from sparq.scene import MapData
from sparq.scene.geometry import (
    DrivableArea, LaneIndex, PolylineIndex, lane_polygon, lane_polygons, project_few_to_polyline,
    project_to_polyline, rasterize_rings, resample_polyline, route_centerline,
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
    assert list(got[:4] > 0) == [True, True, False, False]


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


def _curvy_map() -> MapData:
    """Curved and straight lanes of several widths and spacings, two areas (one crossing a lane)."""
    lanes = [arc(30.0, 2.0, 0.7), arc(12.0, 3.0, 0.4) + [5.0, -20.0], np.array([[-40.0, -5.0], [-39.9, -5.0], [0.0, -5.0]]),
             resample_polyline(np.array([[-30.0, 20.0], [10.0, 26.0], [25.0, 40.0]]), 0.9)]
    areas = [np.array([[-20.0, -15.0], [-5.0, -15.0], [-5.0, -2.0], [-20.0, -2.0]]),
             np.array([[20.0, 20.0], [34.0, 26.0], [26.0, 38.0]])]
    return MapData.from_lists(lanes=lanes, lane_width=np.array([3.5, 3.0, 4.0, 3.0]),
                              lane_speed_limit=np.full(4, 10.0), areas=areas)


def test_lane_polygons_equal_lane_polygon_per_lane():
    m = _curvy_map()
    rings, off = lane_polygons(m)
    for i in range(m.num_lanes):
        np.testing.assert_array_equal(rings[off[i]:off[i + 1]], lane_polygon(m.lane(i), m.lane_width[i]))


def test_drivable_raster_is_the_cell_centre_test_of_the_polygons():
    m = _curvy_map()
    polys = [shapely.Polygon(lane_polygon(m.lane(i), m.lane_width[i])) for i in range(m.num_lanes)]
    polys += [shapely.Polygon(p) for p in m.polylines("area")]
    assert all(p.is_valid for p in polys)
    union = shapely.union_all(polys)
    da = DrivableArea.covering(m, np.array([-45.0, -30.0]), np.array([40.0, 70.0]), 0.25, 10.0)
    nx, ny = da.n
    gx, gy = np.meshgrid(da.origin[0] + (np.arange(nx) + 0.5) * 0.25, da.origin[1] + (np.arange(ny) + 0.5) * 0.25,
                         indexing="ij")
    exact = shapely.intersects_xy(union, gx, gy)
    assert exact.sum() > 12000 and (~exact).sum() > 50000
    differ = exact != da.inside
    # only cell centres on the boundary itself may go either way
    assert np.all(shapely.distance(union.boundary, shapely.points(gx[differ], gy[differ])) < 1e-9)
    # the margin is the signed distance to the boundary, to within one cell, where it is not clipped
    rng = np.random.default_rng(1)
    pts = rng.uniform([-35.0, -20.0], [30.0, 60.0], (3000, 2))
    dist = shapely.distance(union.boundary, shapely.points(pts))
    signed = np.where(shapely.intersects_xy(union, pts[:, 0], pts[:, 1]), dist, -dist)
    sel = np.abs(signed) < 9.0
    np.testing.assert_allclose(da.margin(pts[sel]), signed[sel], atol=0.25)


def test_rasters_on_the_same_grid_agree_where_both_cover():
    m = _curvy_map()
    big = DrivableArea.covering(m, np.array([-45.0, -30.0]), np.array([40.0, 70.0]), 0.25, 10.0)
    small = DrivableArea.covering(m, np.array([-21.3, -11.1]), np.array([19.7, 31.9]), 0.25, 10.0)
    pts = np.random.default_rng(2).uniform([-10.0, 0.0], [9.0, 21.0], (2000, 2))  # > clip + 2 cells inside small
    np.testing.assert_allclose(small.margin(pts), big.margin(pts), atol=1e-12)
    assert np.all(big.margin(np.array([[500.0, 0.0], [-45.5, 0.0]])) == -10.0)  # outside the raster


def test_rasterize_rings_winding_and_partial_cover():
    # a square ring, listed clockwise, half outside the grid; and a self-overlapping (doubled) ring
    sq = np.array([[-1.0, -1.0], [-1.0, 1.0], [1.0, 1.0], [1.0, -1.0]])
    twice = np.concatenate([sq, sq]) + [3.0, 0.0]
    xy = np.concatenate([sq, twice])
    inside = rasterize_rings(xy, np.array([0, 4, 12]), np.array([0.0, -2.0]), (20, 16), 0.25)
    cx = (np.arange(20) + 0.5) * 0.25
    cy = -2.0 + (np.arange(16) + 0.5) * 0.25
    want = (((cx < 1.0)[:, None] | ((cx > 2.0) & (cx < 4.0))[:, None]) & (np.abs(cy) < 1.0)[None, :])
    np.testing.assert_array_equal(inside, want)


def test_projection_is_exact_near_folds_and_uneven_spacing():
    # a hairpin (two legs 3 m apart, points midway are exact ties) with uneven vertex spacing:
    # many points have their nearest segment away from their nearest vertices
    leg = np.concatenate([np.linspace(0.0, 30.0, 301)[:-1], np.linspace(30.0, 60.0, 31)])
    turn = arc(1.5, np.pi, 0.3)
    poly = np.concatenate([np.stack([leg, np.zeros_like(leg)], 1),
                           np.stack([60.0 + turn[1:-1, 0], turn[1:-1, 1]], 1),
                           np.stack([leg[::-1], np.full_like(leg, 3.0)], 1)])
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform([-5.0, -4.0], [65.0, 7.0], (3000, 2)),
                          np.stack([rng.uniform(0, 60, 500), np.full(500, 1.5)], 1)])  # midway between legs
    fast, ref = PolylineIndex(poly).project(pts), project_to_polyline(pts, poly)
    np.testing.assert_allclose(fast.s, ref.s, atol=1e-9)
    np.testing.assert_allclose(fast.d, ref.d, atol=1e-9)


def test_compiled_brute_force_projection_is_the_reference_to_the_bit():
    """project_few_to_polyline (the failure injector's route projection) gives exactly what
    project_to_polyline gives: hairpin ties, uneven spacing, points beyond the ends, a polyline
    with a repeated vertex (a zero-length segment)."""
    leg = np.concatenate([np.linspace(0.0, 30.0, 301)[:-1], np.linspace(30.0, 60.0, 31)])
    turn = arc(1.5, np.pi, 0.3)
    hairpin = np.concatenate([np.stack([leg, np.zeros_like(leg)], 1),
                              np.stack([60.0 + turn[1:-1, 0], turn[1:-1, 1]], 1),
                              np.stack([leg[::-1], np.full_like(leg, 3.0)], 1)])
    repeated = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [20.0, 5.0]])
    rng = np.random.default_rng(5)
    for poly in (hairpin, arc(120.0, 1.2), repeated):
        lo, hi = poly.min(axis=0) - 10.0, poly.max(axis=0) + 10.0
        pts = np.concatenate([rng.uniform(lo, hi, (400, 2)), poly[:-1] + 0.5 * np.diff(poly, axis=0)])
        got, want = project_few_to_polyline(pts, poly), project_to_polyline(pts, poly)
        for name in ("s", "d", "heading", "segment", "t"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    with pytest.raises(ValueError, match="at least 2 points"):
        project_few_to_polyline(np.zeros((1, 2)), np.zeros((1, 2)))


def test_compiled_signed_margin_equals_scipy_distance_transforms():
    from scipy import ndimage

    from sparq.scene.kernels import signed_margin
    rng = np.random.default_rng(0)
    for _ in range(150):
        nx, ny = rng.integers(1, 50, 2)
        m = rng.random((nx, ny)) < rng.uniform(0.05, 0.95)
        if m.all() or not m.any():
            continue
        d_in, d_out = ndimage.distance_transform_edt(m), ndimage.distance_transform_edt(~m)
        expected = np.clip(np.where(m, d_in - 0.5, 0.5 - d_out) * 0.25, -2.0, 2.0)
        np.testing.assert_allclose(signed_margin(m, 0.25, 2.0), expected, rtol=0, atol=1e-12)


def test_margin_lookup_is_bilinear_in_the_cell_centres():
    from scipy.interpolate import RegularGridInterpolator
    m = straight_road(2)
    area = DrivableArea(m, center=(10.0, 2.0), radius=(30.0, 12.0), resolution=0.5, clip=5.0)
    h = area.resolution
    cx = area.origin[0] + (np.arange(area.n[0]) + 0.5) * h
    cy = area.origin[1] + (np.arange(area.n[1]) + 0.5) * h
    interp = RegularGridInterpolator((cx, cy), area.sdf)
    rng = np.random.default_rng(1)
    pts = np.stack([rng.uniform(cx[0], cx[-1], 2000), rng.uniform(cy[0], cy[-1], 2000)], 1)
    np.testing.assert_allclose(area.margin(pts), interp(pts), atol=1e-9)
    assert np.all(area.margin(np.array([[area.hi[0] + 1.0, 0.0], [0.0, area.lo[1] - 0.1]])) == -5.0)


def test_non_finite_points_are_refused_or_give_nan():
    poly = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 5.0]])
    with pytest.raises(ValueError, match="not finite"):
        PolylineIndex(poly).project(np.array([[1.0, 1.0], [np.nan, 0.0]]))
    area = DrivableArea(straight_road(1), radius=20.0)
    got = area.margin(np.array([[0.0, 0.0], [np.nan, 0.0], [0.0, np.inf]]))
    assert got[0] > 0 and np.isnan(got[1]) and got[2] == -area.clip


def test_rasterize_rings_pad_grows_the_union_exactly():
    # random triangles and thin slivers between two squares: with a pad, a cell is marked exactly
    # when its centre lies within the pad of the union (shapely), ties on the pad's edge aside
    rng = np.random.default_rng(4)
    rings = [np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 3.0], [0.0, 3.0]]),
             np.array([[3.004, 0.0], [6.0, 0.0], [6.0, 3.0], [3.004, 3.0]])]  # a 4 mm gap at x = 3
    rings += [rng.uniform(-1.0, 7.0, (3, 2)) for _ in range(6)]
    xy = np.concatenate(rings)
    off = np.concatenate([[0], np.cumsum([len(r) for r in rings])])
    union = shapely.union_all([shapely.Polygon(r).buffer(0) for r in rings])
    h, origin, shape = 0.25, np.array([3.002 - 20.5 * 0.25, -2.0625]), (40, 30)  # column 20 at x = 3.002
    gx, gy = np.meshgrid(origin[0] + (np.arange(40) + 0.5) * h, origin[1] + (np.arange(30) + 0.5) * h,
                         indexing="ij")
    pts = shapely.points(gx, gy)
    bare = rasterize_rings(xy, off, origin, shape, h)
    assert not bare[20, 8:20].all()  # the gap's column (its centres 2 mm from both squares) has holes
    for pad in (0.003, 0.02, 0.1):
        grown = rasterize_rings(xy, off, origin, shape, h, pad)
        want = shapely.dwithin(union, pts, pad)
        differ = grown != want
        assert np.all(np.abs(shapely.distance(union, pts[differ]) - pad) < 1e-9)
        assert grown[20, 8:20].all() and np.all(grown >= bare)
    with pytest.raises(ValueError, match="pad"):
        rasterize_rings(xy, off, origin, shape, h, -0.01)
