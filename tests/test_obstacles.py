"""Obstacle geometry, the potential's shape and reference evaluation against brute force.

Every kernel of ``rti_mpc._kernels`` that the re-planner uses for geometry is
checked against an independent computation: nearest points and clearances
against dense sampling of each obstacle (refined to ~1e-12 around the best
sample), the potential against finite differences, the reference kernels against the
plain-numpy classes of ``rti_mpc.geometry``, and the clearance half-planes
(with the tilt of their normals) against the documented rule written here by angles.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from rti_mpc import Controller, Limits, ReplannerSettings, TrackerSettings
from rti_mpc import _kernels as K
from rti_mpc.geometry import (
    CircleObstacle,
    CircleReference,
    PointObstacle,
    SegmentObstacle,
    WaypointReference,
    pack_obstacles,
    path_reference_time,
)
from rti_mpc.model import euler_step


def staged(obstacle_points, x_lin):
    """Static obstacle geometry (n, 2) as the kernels' per-stage arrays (N+1, n, 2)."""
    points = np.asarray(obstacle_points, dtype=float)
    return np.ascontiguousarray(np.broadcast_to(points, (x_lin.shape[0],) + points.shape))

SAMPLES = 20001
TOL = 1e-6

# ---------------------------------------------------------------------------
# brute force
# ---------------------------------------------------------------------------


def _refine(slope, lo, hi, iterations=200):
    """Minimiser on [lo, hi] of a function with increasing derivative ``slope``.

    Bisection on the derivative's sign: the distance is flat near its minimum, so
    comparing distances (golden section) would stall at ~sqrt(rounding) * distance.
    """
    if slope(lo) >= 0.0:
        return lo
    if slope(hi) <= 0.0:
        return hi
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if slope(mid) > 0.0:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


def brute_segment(p, a, b):
    """Nearest point of segment a-b to p and its distance, by sampling and refinement."""
    p, a, b = (np.asarray(v, dtype=float) for v in (p, a, b))
    s = np.linspace(0.0, 1.0, SAMPLES)
    pts = a + s[:, None] * (b - a)
    dist = np.hypot(*(pts - p).T)
    i = int(np.argmin(dist))

    d = b - a

    def slope(u):  # d/du of |a + u d - p|^2 / 2
        return float(np.dot(a + u * d - p, d))

    u = _refine(slope, s[max(i - 1, 0)], s[min(i + 1, SAMPLES - 1)])
    q = a + u * d
    return q, math.hypot(p[0] - q[0], p[1] - q[1])


def brute_circle(p, c, radius):
    """Nearest boundary point of the circle and the signed distance to the disc."""
    p, c = np.asarray(p, dtype=float), np.asarray(c, dtype=float)
    theta = np.linspace(-math.pi, math.pi, SAMPLES)
    pts = c + radius * np.column_stack([np.cos(theta), np.sin(theta)])
    dist = np.hypot(*(pts - p).T)
    i = int(np.argmin(dist))

    rel = p - c

    def slope(th):  # d/dth of |c + R (cos th, sin th) - p|^2 / 2
        return float(radius * (rel[0] * math.sin(th) - rel[1] * math.cos(th)))

    th = _refine(slope, theta[max(i - 1, 0)], theta[min(i + 1, SAMPLES - 1)])
    q = c + radius * np.array([math.cos(th), math.sin(th)])
    dist = math.hypot(p[0] - q[0], p[1] - q[1])
    inside = math.hypot(*rel) < radius
    return q, (-dist if inside else dist)


def kernel_nearest(packed, p):
    nearest = np.full((packed.count, 2), np.nan)
    clearance = np.full(packed.count, np.nan)
    K.obstacle_clearances(float(p[0]), float(p[1]), packed.a, packed.b, packed.radius,
                          nearest, clearance)
    return nearest, clearance


# ---------------------------------------------------------------------------
# obstacles
# ---------------------------------------------------------------------------

SEGMENTS = {
    "oblique": ((-9.406, -0.92), (-10.579, 0.168)),
    "horizontal": ((1.0, 2.0), (4.0, 2.0)),
    "vertical": ((0.5, -1.0), (0.5, 3.0)),
    "long": ((-20.0, -5.0), (30.0, 12.0)),
    "short": ((2.0, 2.0), (2.0 + 3e-4, 2.0 - 2e-4)),
    "zero-length": ((1.5, -0.5), (1.5, -0.5)),
}
CIRCLES = {
    "unit": ((0.0, 0.0), 1.0),
    "offset": ((7.781, 6.282), 0.35),
    "large": ((-3.0, 4.0), 5.0),
}
POINTS = {"origin": (0.0, 0.0), "paper": (9.256, -5.943), "far": (-2.0, -3.0)}


def _segment_queries(a, b, rng):
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    length = math.hypot(*d)
    n = np.array([-d[1], d[0]]) / length if length > 0 else np.array([0.0, 1.0])
    scale = max(length, 1.0)
    mid = (a + b) / 2
    special = [
        a, b, mid,  # on the segment
        a + 0.3 * d, a + 0.3 * d + 0.7 * n, a + 0.8 * d - 2.0 * n,  # perpendicular feet
        a - 0.5 * d, b + 0.5 * d,  # on the extension beyond each end
        a - 0.5 * d + 0.2 * n, b + 0.25 * d - 0.3 * n,  # beyond the ends, off the line
        a + 1e-9 * n, b - 1e-9 * d,  # nearly on it
    ]
    random = mid + scale * rng.uniform(-2.0, 2.0, size=(40, 2))
    return np.vstack([special, random])


def _circle_queries(c, radius, rng):
    c = np.asarray(c, float)
    special = [
        c + [radius, 0.0], c + [0.0, -radius], c + radius * np.array([0.6, 0.8]),  # boundary
        c + [0.5 * radius, 0.0], c + [0.0, 0.1 * radius], c + [-0.3 * radius, 0.2 * radius],
        c + [2.0 * radius, 0.0], c + [-0.5 * radius, 3.0 * radius],
    ]
    random = c + radius * rng.uniform(-3.0, 3.0, size=(40, 2))
    return np.vstack([special, random])


@pytest.mark.parametrize("hull", [0.0, 0.3])
@pytest.mark.parametrize("name", list(SEGMENTS))
def test_segment_nearest_and_clearance_match_brute_force(name, hull):
    a, b = SEGMENTS[name]
    packed = pack_obstacles([SegmentObstacle(a, b)], hull)
    rng = np.random.default_rng(1 + len(name))
    for p in _segment_queries(a, b, rng):
        q, dist = brute_segment(p, a, b)
        nearest, clearance = packed.nearest(p)
        k_nearest, k_clearance = kernel_nearest(packed, p)
        np.testing.assert_allclose(nearest[0], q, rtol=0, atol=TOL, err_msg=f"p={p}")
        np.testing.assert_allclose(clearance[0], dist - hull, rtol=0, atol=TOL, err_msg=f"p={p}")
        np.testing.assert_allclose(k_nearest[0], q, rtol=0, atol=TOL, err_msg=f"p={p}")
        np.testing.assert_allclose(k_clearance[0], dist - hull, rtol=0, atol=TOL,
                                   err_msg=f"p={p}")
        # the two implementations agree to rounding
        np.testing.assert_allclose(k_nearest, nearest, rtol=0, atol=1e-12)
        np.testing.assert_allclose(k_clearance, clearance, rtol=0, atol=1e-12)


def test_zero_length_segment_acts_as_point():
    a = (1.5, -0.5)
    seg = pack_obstacles([SegmentObstacle(a, a)], 0.2)
    point = pack_obstacles([PointObstacle(a)], 0.2)
    rng = np.random.default_rng(7)
    for p in np.vstack([[a], rng.uniform(-5, 5, size=(50, 2))]):
        ns, cs = seg.nearest(p)
        np_, cp = point.nearest(p)
        ks, kcs = kernel_nearest(seg, p)
        assert np.all(np.isfinite(ns)) and np.all(np.isfinite(cs)) and np.all(np.isfinite(kcs))
        np.testing.assert_array_equal(ns[0], a)
        np.testing.assert_array_equal(ks[0], a)
        expected = math.hypot(p[0] - a[0], p[1] - a[1]) - 0.2
        np.testing.assert_allclose(cs[0], expected, rtol=0, atol=1e-12)
        np.testing.assert_allclose(kcs[0], expected, rtol=0, atol=1e-12)
        np.testing.assert_allclose(cp[0], expected, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(np_, ns)


@pytest.mark.parametrize("hull", [0.0, 0.2])
@pytest.mark.parametrize("name", list(POINTS))
def test_point_nearest_and_clearance(name, hull):
    c = POINTS[name]
    packed = pack_obstacles([PointObstacle(c)], hull)
    rng = np.random.default_rng(11)
    queries = np.vstack([[c], np.asarray(c) + rng.uniform(-4, 4, size=(50, 2))])
    for p in queries:
        expected = math.hypot(p[0] - c[0], p[1] - c[1]) - hull
        nearest, clearance = packed.nearest(p)
        k_nearest, k_clearance = kernel_nearest(packed, p)
        np.testing.assert_array_equal(nearest[0], c)
        np.testing.assert_array_equal(k_nearest[0], c)
        np.testing.assert_allclose(clearance[0], expected, rtol=0, atol=1e-12)
        np.testing.assert_allclose(k_clearance[0], expected, rtol=0, atol=1e-12)
    # at the point itself the clearance is minus the hull radius
    assert packed.nearest(c)[1][0] == pytest.approx(-hull, abs=1e-15)


@pytest.mark.parametrize("hull", [0.0, 0.3])
@pytest.mark.parametrize("name", list(CIRCLES))
def test_circle_clearance_matches_brute_force(name, hull):
    c, radius = CIRCLES[name]
    packed = pack_obstacles([CircleObstacle(c, radius)], hull)
    assert packed.radius[0] == pytest.approx(radius + hull)
    rng = np.random.default_rng(3 + len(name))
    for p in _circle_queries(c, radius, rng):
        q, signed = brute_circle(p, c, radius)
        nearest, clearance = packed.nearest(p)
        k_nearest, k_clearance = kernel_nearest(packed, p)
        # the core of a circle is its centre; the clearance is to the inflated disc
        np.testing.assert_array_equal(nearest[0], c)
        np.testing.assert_array_equal(k_nearest[0], c)
        np.testing.assert_allclose(clearance[0], signed - hull, rtol=0, atol=TOL,
                                   err_msg=f"p={p}")
        np.testing.assert_allclose(k_clearance[0], signed - hull, rtol=0, atol=TOL,
                                   err_msg=f"p={p}")
        # the nearest boundary point lies on the ray from the core's nearest point
        offset = np.asarray(p) - nearest[0]
        dist = math.hypot(*offset)
        if dist > 1e-3:
            np.testing.assert_allclose(nearest[0] + radius * offset / dist, q, rtol=0, atol=TOL,
                                       err_msg=f"p={p}")
    # at the centre: minus the inflated radius
    assert packed.nearest(c)[1][0] == pytest.approx(-(radius + hull), abs=1e-12)
    assert kernel_nearest(packed, c)[1][0] == pytest.approx(-(radius + hull), abs=1e-12)


def test_mixed_obstacles_pack_in_order_and_match_brute_force():
    obstacles = [
        PointObstacle(POINTS["paper"]),
        SegmentObstacle(*SEGMENTS["oblique"]),
        CircleObstacle(*CIRCLES["offset"]),
        SegmentObstacle(*SEGMENTS["zero-length"]),
        SegmentObstacle(*SEGMENTS["horizontal"]),
    ]
    hull = 0.25
    packed = pack_obstacles(obstacles, hull)
    assert packed.count == len(obstacles)
    rng = np.random.default_rng(2024)
    for p in rng.uniform(-12.0, 12.0, size=(60, 2)):
        expected_near = []
        expected_clear = []
        for obstacle in obstacles:
            if isinstance(obstacle, CircleObstacle):
                _, signed = brute_circle(p, obstacle.center, obstacle.radius)
                expected_near.append(obstacle.center)
                expected_clear.append(signed - hull)
            else:
                a, b, _ = obstacle.core()
                q, dist = brute_segment(p, a, b)
                expected_near.append(q)
                expected_clear.append(dist - hull)
        nearest, clearance = packed.nearest(p)
        k_nearest, k_clearance = kernel_nearest(packed, p)
        for got_near, got_clear in ((nearest, clearance), (k_nearest, k_clearance)):
            np.testing.assert_allclose(got_near, expected_near, rtol=0, atol=TOL)
            np.testing.assert_allclose(got_clear, expected_clear, rtol=0, atol=TOL)


def test_nearest_on_segment_parameter():
    cases = [
        ((0.0, 0.0), (0.0, 0.0), (4.0, 0.0), 0.0),
        ((2.0, 5.0), (0.0, 0.0), (4.0, 0.0), 0.5),
        ((9.0, -1.0), (0.0, 0.0), (4.0, 0.0), 1.0),
        ((-3.0, 1.0), (0.0, 0.0), (4.0, 0.0), 0.0),
        ((1.0, 1.0), (2.0, 2.0), (2.0, 2.0), 0.0),  # zero length: s = 0, the point itself
    ]
    for p, a, b, s_expected in cases:
        x, y, s = K.nearest_on_segment(*p, *a, *b)
        assert s == pytest.approx(s_expected, abs=1e-15)
        q, _ = brute_segment(p, a, b)
        assert (x, y) == pytest.approx(tuple(q), abs=TOL)


# ---------------------------------------------------------------------------
# the potential's shape
# ---------------------------------------------------------------------------

POTENTIALS = [(1.0, 0.5), (0.1, 2.0), (1e-3, 0.3), (4.0, 10.0)]


@pytest.mark.parametrize("zeta, rng_", POTENTIALS)
def test_potential_shape_is_continuous_at_the_range(zeta, rng_):
    slope = rng_ / (rng_ * rng_ + zeta) ** 1.5  # |dg/dd| just below the range
    previous = math.inf
    for eps in (1e-1, 1e-2, 1e-3, 1e-6, 1e-9, 1e-12):
        d = rng_ - eps * rng_
        g, dg = K.potential_shape(d, zeta, rng_)
        assert 0.0 < g < previous and dg < 0.0, (eps, g, dg)
        previous = g
        if eps <= 1e-3:
            # g falls linearly to zero with the slope at the range ...
            assert g == pytest.approx(slope * eps * rng_, rel=1e-2, abs=1e-14), eps
            # ... so the squared residual S v^2 g^2 reaches zero with zero slope
            assert g * g / (eps * rng_) <= 1.1 * slope * slope * eps * rng_ + 1e-14
    # exactly zero at and beyond the range, value and derivative
    for d in (rng_, math.nextafter(rng_, math.inf), rng_ + 1e-12, rng_ + 1.0, 1e6, math.inf):
        g, dg = K.potential_shape(d, zeta, rng_)
        assert g == 0.0 and dg == 0.0, (d, g, dg)
    # the largest float below the range gives a value at rounding level
    g, _ = K.potential_shape(math.nextafter(rng_, -math.inf), zeta, rng_)
    assert 0.0 <= g < 1e-12


@pytest.mark.parametrize("zeta, rng_", POTENTIALS + [(1.0, math.inf), (0.2, math.inf)])
def test_potential_shape_derivative_matches_finite_differences(zeta, rng_):
    def g_of(d):
        return K.potential_shape(d, zeta, rng_)[0]

    offset = 0.0 if math.isinf(rng_) else 1.0 / math.sqrt(rng_ * rng_ + zeta)
    top = 5.0 if math.isinf(rng_) else rng_
    h = 1e-6
    for d in np.linspace(0.0, top, 41)[1:-1]:
        g, dg = K.potential_shape(d, zeta, rng_)
        assert g == pytest.approx(1.0 / math.sqrt(d * d + zeta) - offset, rel=1e-14, abs=1e-15)
        fd = (g_of(d + h) - g_of(d - h)) / (2.0 * h)
        assert dg == pytest.approx(fd, rel=1e-6, abs=1e-8), d
    # inside the obstacle the clearance is clipped at 0: constant value, zero derivative
    for d in (-1.0, -1e-3, -1e-12, 0.0):
        g, dg = K.potential_shape(d, zeta, rng_)
        assert g == pytest.approx(1.0 / math.sqrt(zeta) - offset, rel=1e-14)
        assert dg == 0.0
    if not math.isinf(rng_):
        for d in (rng_ + 1e-3, rng_ + 0.5, 3 * rng_):
            fd = (g_of(d + h) - g_of(d - h)) / (2.0 * h)
            assert fd == 0.0 and K.potential_shape(d, zeta, rng_)[1] == 0.0


def test_potential_shape_infinite_range_is_the_paper_potential():
    for d in (0.0, 0.1, 1.0, 10.0, 1e3):
        g, _ = K.potential_shape(d, 0.5, math.inf)
        assert g == pytest.approx(1.0 / math.sqrt(d * d + 0.5), rel=1e-15)
        assert g > 0.0


# ---------------------------------------------------------------------------
# reference evaluation
# ---------------------------------------------------------------------------

PAPER_POLYLINE = WaypointReference(
    points=((3.0, 0.0), (7.0, 4.0), (11.0, 4.0), (15.0, 8.0)),
    times=(0.0, 5.0, 10.0, 15.0),
    goal=(15.0, 8.0, math.pi / 4),
)

CIRCLE_REFS = [
    CircleReference(radius=10.0, omega=0.5),
    CircleReference(radius=3.0, omega=-1.2, center=(2.0, -1.0), psi0=0.7),
    CircleReference(radius=0.5, omega=4.0, center=(-5.0, 5.0), psi0=-3.0),
]
WAYPOINT_REFS = [
    PAPER_POLYLINE,
    WaypointReference(points=((0.0, 0.0), (20.0, 0.0)), times=(0.0, 20.0)),
    WaypointReference(points=((1.0, 1.0), (1.0, 5.0), (-2.0, 5.0), (4.0, -3.0), (4.0, 0.0)),
                      times=(2.0, 2.5, 7.0, 7.1, 12.0)),
]


def _kernel_point(reference, t):
    packed = reference.pack()
    out = np.full(3, np.nan)
    K.reference_point(packed.kind, packed.circle, packed.points, packed.times, float(t), out)
    return out


def _waypoint_times(reference):
    times = np.asarray(reference.times)
    first, last = times[0], times[-1]
    mids = (times[1:] + times[:-1]) / 2
    near = np.concatenate([times - 1e-9, times + 1e-9,
                           [math.nextafter(t, -math.inf) for t in times],
                           [math.nextafter(t, math.inf) for t in times]])
    rng = np.random.default_rng(5)
    return np.concatenate([
        [first - 100.0, first - 1.0, first - 1e-12],  # before the first time
        times,  # exactly at every waypoint time
        mids, near,
        rng.uniform(first, last, 50),
        [last + 1e-12, last + 0.5, last + 1e3],  # after the last time
    ])


@pytest.mark.parametrize("index", range(len(CIRCLE_REFS)))
def test_kernel_reference_point_matches_circle_reference(index):
    reference = CIRCLE_REFS[index]
    ts = np.concatenate([[-3.0, 0.0, 1e-9, 100.0, 12345.678],
                         np.random.default_rng(9).uniform(-20, 40, 60)])
    for t in ts:
        np.testing.assert_allclose(_kernel_point(reference, t), reference.evaluate(t),
                                   rtol=1e-14, atol=1e-12, err_msg=f"t={t}")
    np.testing.assert_allclose(np.array([_kernel_point(reference, t) for t in ts]),
                               reference.evaluate(ts), rtol=1e-14, atol=1e-12)


@pytest.mark.parametrize("index", range(len(WAYPOINT_REFS)))
def test_kernel_reference_point_matches_waypoint_reference(index):
    reference = WAYPOINT_REFS[index]
    ts = _waypoint_times(reference)
    for t in ts:
        np.testing.assert_allclose(_kernel_point(reference, t), reference.evaluate(t),
                                   rtol=0, atol=1e-12, err_msg=f"t={t}")
    np.testing.assert_allclose(np.array([_kernel_point(reference, t) for t in ts]),
                               reference.evaluate(ts), rtol=0, atol=1e-12)


def test_waypoint_reference_semantics_at_the_ends_and_waypoints():
    ref = PAPER_POLYLINE
    headings = [math.atan2(4, 4), 0.0, math.atan2(4, 4)]
    for source in (ref.evaluate, lambda t: _kernel_point(ref, t)):
        # before the first time: the first point, with the first heading
        np.testing.assert_allclose(source(-5.0), [3.0, 0.0, headings[0]], atol=1e-15)
        # at each waypoint time: the waypoint, with the heading of the segment it starts
        np.testing.assert_allclose(source(5.0), [7.0, 4.0, headings[1]], atol=1e-15)
        np.testing.assert_allclose(source(10.0), [11.0, 4.0, headings[2]], atol=1e-15)
        # at and after the last time: the last point, with the last heading
        np.testing.assert_allclose(source(15.0), [15.0, 8.0, headings[2]], atol=1e-15)
        np.testing.assert_allclose(source(99.0), [15.0, 8.0, headings[2]], atol=1e-15)
        np.testing.assert_allclose(source(7.5), [9.0, 4.0, 0.0], atol=1e-15)


@pytest.mark.parametrize("reference", CIRCLE_REFS[:2] + WAYPOINT_REFS,
                         ids=lambda r: type(r).__name__)
def test_kernel_reference_fill_matches_evaluate(reference):
    packed = reference.pack()
    out = np.zeros((12, 3))
    for t0 in (-1.0, 0.0, 4.8, 9.95, 14.9, 30.0):
        K.reference_fill(packed.kind, packed.circle, packed.points, packed.times, t0, 0.05, out)
        np.testing.assert_allclose(out, reference.evaluate(t0 + 0.05 * np.arange(12)),
                                   rtol=1e-14, atol=1e-12)


# ---------------------------------------------------------------------------
# the path-reference rule (section 3.3.1)
# ---------------------------------------------------------------------------


def _kernel_path_time(reference, position, t):
    packed = reference.pack()
    goal = reference.goal
    return K.path_reference_time(packed.kind, packed.circle, packed.points, packed.times,
                                 float(position[0]), float(position[1]),
                                 float(goal[0]), float(goal[1]), float(t))


PATH_REFS = {
    "polyline": PAPER_POLYLINE,
    "circle": CircleReference(radius=10.0, omega=0.5, goal=(10.0, 0.0, math.pi / 2)),
    "circle-cw": CircleReference(radius=4.0, omega=-0.8, center=(1.0, 2.0), psi0=0.3,
                                 goal=(-3.0, 2.0, 0.0)),
    "zigzag": WaypointReference(
        points=((0.0, 0.0), (4.0, 3.0), (8.0, 0.0), (8.0, 6.0), (2.0, 6.0)),
        times=(0.0, 3.0, 6.0, 9.0, 15.0), goal=(2.0, 6.0, math.pi)),
}


@pytest.mark.parametrize("name", list(PATH_REFS))
def test_kernel_path_reference_time_matches_geometry(name):
    reference = PATH_REFS[name]
    rng = np.random.default_rng(17)
    positions = rng.uniform(-14.0, 16.0, size=(400, 2))
    times = rng.uniform(0.0, 30.0, size=400)
    if isinstance(reference, WaypointReference):
        # on waypoint coordinates: cuts through waypoints, ties between segments
        pts = np.asarray(reference.points)
        positions = np.vstack([positions, pts, pts[:, ::-1], pts + [0.5, 0.0], pts + [0.0, 0.5]])
        times = np.concatenate([times, rng.uniform(0.0, 30.0, len(positions) - len(times))])
    for p, t in zip(positions, times):
        expected = path_reference_time(reference, p, t)
        got = _kernel_path_time(reference, p, t)
        assert got == pytest.approx(expected, rel=1e-13, abs=1e-12), (p, t)


def test_path_reference_time_picks_the_cut_nearest_the_goal():
    ref = PAPER_POLYLINE
    # From (8, 4.5): the vertical line x = 8 cuts the middle leg at (8, 4) (0.5 m away,
    # time 5 + 0.25 * 5 = 6.25); the horizontal line y = 4.5 cuts the last leg at
    # (11.5, 4.5) (3.5 m away, time 10 + 0.125 * 5 = 10.625). The rule takes the cut
    # nearest the goal (15, 8): 24.5 m^2 against 65 m^2, i.e. the far cut.
    for rule in (path_reference_time, _kernel_path_time):
        assert rule(ref, (8.0, 4.5), 0.0) == pytest.approx(10.625, abs=1e-12)
        # From (5, 3): x = 5 cuts the first leg at (5, 2) (t 2.5, 136 m^2 from the goal),
        # y = 3 at (6, 3) (t 3.75, 106 m^2): the latter.
        assert rule(ref, (5.0, 3.0), 7.0) == pytest.approx(3.75, abs=1e-12)
        # From the waypoint (7, 4): y = 4 also cuts the last leg's start (11, 4) at t = 10.
        assert rule(ref, (7.0, 4.0), 1.0) == pytest.approx(10.0, abs=1e-12)
        # No line through (0, -5) meets the path: the time itself.
        assert rule(ref, (0.0, -5.0), 1.234) == 1.234
    # the reference pose there is the cut point
    np.testing.assert_allclose(ref.evaluate(10.625)[:2], [11.5, 4.5], atol=1e-12)


def test_path_reference_time_on_a_circle_takes_the_lap_nearest_t():
    ref = PATH_REFS["circle"]  # R 10, w 0.5, goal (10, 0): the point reached at t = pi
    period = 2 * math.pi / 0.5
    # from (5, 0): the cuts of y = 0 are (+-10, 0); (10, 0) is the goal itself
    for t in (0.0, 3.0, period + 1.0, 5 * period - 2.0):
        for rule in (path_reference_time, _kernel_path_time):
            tau = rule(ref, (5.0, 0.0), t)
            np.testing.assert_allclose(ref.evaluate(tau)[:2], [10.0, 0.0], atol=1e-9)
            assert abs(tau - t) <= period / 2 + 1e-9


def test_path_reference_time_needs_a_goal():
    with pytest.raises(ValueError, match="goal"):
        path_reference_time(CircleReference(radius=1.0, omega=1.0), (0.0, 0.0), 0.0)


# ---------------------------------------------------------------------------
# clearance half-planes and the tilt of their normals
# ---------------------------------------------------------------------------

SAFE = 1e-7  # keep generated cases this far from a decision's threshold


def _expected_halfspace(p, travel, a, b, radius, margin, sin_tilt):
    """The documented rule in plain numpy, by angles: normal, rhs, and whether it was tilted.

    The normal points from the obstacle's nearest core point to the stage position. When
    it lies within asin(sin_tilt) of the reverse travel direction and the nearest point is
    a point or a segment's end, it is turned to exactly that angle from the reverse travel
    direction, on the side it already leans to (left of travel when exactly centred),
    unless the turned half-plane would hold a point of the segment (an end on its far
    side of the plane through the nearest point): that one keeps the tangent plane.
    """
    p, a, b = (np.asarray(v, dtype=float) for v in (p, a, b))
    d = b - a
    s = 0.0 if d @ d == 0 else float(np.clip((p - a) @ d / (d @ d), 0.0, 1.0))
    nearest = a + s * d
    t = np.asarray(travel, dtype=float) / np.linalg.norm(travel)
    dist = np.linalg.norm(p - nearest)
    # on the core itself the normal is undefined (the test leaves such cases out)
    normal = (p - nearest) / dist if dist > 0 else -t
    back = -t
    # signed angle from the reverse travel direction to the normal, positive to the left of travel
    left = np.array([-t[1], t[0]])
    angle = math.atan2(normal @ left, normal @ back)
    limit = math.asin(sin_tilt)
    at_end = s in (0.0, 1.0)
    reach = 0.0  # how far the segment's far end lies on the tilted row's feasible side
    if sin_tilt > 0 and at_end and abs(angle) < limit:
        turned = limit if angle >= 0 else -limit
        tilted = math.cos(turned) * back + math.sin(turned) * left
        far, near = (b, a) if s == 0.0 else (a, b)
        reach = float(tilted @ (far - near))
        if reach <= 0:
            normal = tilted
    return normal, radius + margin + normal @ nearest, (s, angle, limit, at_end, reach)


coordinate = st.floats(-20.0, 20.0)


@st.composite
def _stage_and_obstacle(draw):
    p = np.array([draw(coordinate), draw(coordinate)])
    heading = draw(st.floats(-math.pi, math.pi))
    travel = np.array([math.cos(heading), math.sin(heading)]) * draw(st.floats(0.01, 2.0))
    # the obstacle's nearest point ahead (often within the tilt cone), beside or behind
    bearing = heading + draw(st.one_of(st.floats(-0.6, 0.6), st.floats(-math.pi, math.pi)))
    distance = draw(st.floats(0.05, 5.0))
    core = p + distance * np.array([math.cos(bearing), math.sin(bearing)])
    kind = draw(st.sampled_from(["point", "end", "segment"]))
    if kind == "point":
        a = b = core
    else:
        direction = draw(st.floats(-math.pi, math.pi))
        length = draw(st.floats(0.1, 4.0))
        e = np.array([math.cos(direction), math.sin(direction)])
        a, b = (core, core + length * e) if kind == "end" else (core - length * e, core + length * e)
    return p, travel, a, b, draw(st.floats(0.0, 1.0)), draw(st.booleans())


@settings(max_examples=300, deadline=None)
@given(st.lists(_stage_and_obstacle(), min_size=1, max_size=4), st.floats(0.0, 0.5),
       st.floats(0.0, 0.9), st.data())
def test_clearance_normals_follow_the_documented_tilt_rule(cases, margin, sin_tilt, data):
    n_obs = len(cases)
    # one stage per case, each stage seeing every obstacle; the reference gives the travel
    stages = len(cases)
    x_lin = np.zeros((stages + 1, 3))
    ref = np.zeros((stages + 1, 3))
    for k, (p, travel, *_ignored) in enumerate(cases, start=1):
        x_lin[k, :2] = p
        ref[k, :2] = ref[k - 1, :2] + travel
    obs_a = np.array([c[2] for c in cases])
    obs_b = np.array([c[3] for c in cases])
    radius = np.array([c[4] for c in cases])
    active = np.array([c[5] for c in cases])
    normals = np.full((stages, n_obs, 2), np.nan)
    rhs = np.full((stages, n_obs), np.nan)
    K.clearance_halfspaces(x_lin, ref, 0, 1, 2, staged(obs_a, x_lin), staged(obs_b, x_lin),
                           radius, active, margin, sin_tilt,
                           np.zeros(len(radius)), np.zeros(len(radius)), np.zeros(0), normals, rhs)
    for k in range(1, stages + 1):
        travel = ref[k, :2] - ref[k - 1, :2]
        for o in range(n_obs):
            if not active[o]:
                assert np.array_equal(normals[k - 1, o], [0.0, 0.0]) and rhs[k - 1, o] == -K.INF
                continue
            normal, bound, (s, angle, limit, at_end, reach) = _expected_halfspace(
                x_lin[k, :2], travel, obs_a[o], obs_b[o], radius[o], margin, sin_tilt)
            # cases on a threshold could go either way in rounding: keep clear of them
            assume(abs(abs(angle) - limit) > SAFE and (at_end or SAFE < s < 1 - SAFE))
            assume(reach == 0.0 or abs(reach) > SAFE)
            # exactly centred (the left rule) is a rounding matter here: the test below pins it
            assume(abs(angle) > SAFE and abs(abs(angle) - math.pi) > SAFE)
            assume(np.linalg.norm(x_lin[k, :2] - (obs_a[o] + s * (obs_b[o] - obs_a[o]))) > 1e-6)
            np.testing.assert_allclose(normals[k - 1, o], normal, rtol=0, atol=1e-12,
                                       err_msg=f"stage {k}, obstacle {o}: s {s}, angle {angle}, "
                                               f"p {x_lin[k, :2]}, travel {travel}")
            np.testing.assert_allclose(rhs[k - 1, o], bound, rtol=0, atol=1e-12 * (1 + abs(bound)))


def test_clearance_tilt_turns_a_dead_ahead_point_to_the_left():
    # travelling +x with a point obstacle exactly ahead: the normal (pointing back, -x) is
    # turned to asin(0.5) = 30 degrees toward the left of travel (+y)
    x_lin = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    ref = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    normals, rhs = np.zeros((1, 1, 2)), np.zeros((1, 1))
    K.clearance_halfspaces(x_lin, ref, 0, 1, 2, staged([[3.0, 0.0]], x_lin),
                           staged([[3.0, 0.0]], x_lin),
                           np.array([0.5]), np.array([True]), 0.1, 0.5, np.zeros(1), np.zeros(1),
                           np.zeros(0), normals, rhs)
    np.testing.assert_allclose(normals[0, 0], [-math.sqrt(3) / 2, 0.5], atol=1e-15)
    np.testing.assert_allclose(rhs[0, 0], 0.6 - 3 * math.sqrt(3) / 2, atol=1e-15)


@pytest.mark.parametrize("near_end_first", [True, False])
@pytest.mark.parametrize("across, tilted", [(1.4, False), (1.2, True), (-1.4, True)])
def test_the_tilt_never_turns_a_row_into_a_segment(across, tilted, near_end_first):
    # a wall's end 1 m ahead, 0.1 rad to the right: the plan leans left of it, so the tilt
    # turns the normal 0.35 rad to the left. A wall running on from the end across the way
    # to the left at 1.4 rad would then lie partly on the row's feasible side (its far part
    # beyond 2.2 m from the end): the tangent row stays. At 1.2 rad, or running off to
    # the right, the tilted row keeps it out and the tilt acts.
    x_lin = np.zeros((2, 3))
    ref = np.zeros((2, 3))
    ref[1, 0] = 0.1
    end = np.array([math.cos(-0.1), math.sin(-0.1)])
    other = end + 3.0 * np.array([math.cos(across), math.sin(across)])
    normals, rhs = np.zeros((1, 1, 2)), np.zeros((1, 1))
    chosen = np.zeros(1)
    first, second = (end, other) if near_end_first else (other, end)  # nearest at s = 0 or 1
    count = K.clearance_halfspaces(x_lin, ref, 0, 1, 2, staged([first], x_lin),
                                   staged([second], x_lin),
                                   np.array([0.3]), np.array([True]), 0.1, math.sin(0.35),
                                   np.zeros(1), chosen, np.zeros(0), normals, rhs)
    normal = normals[0, 0]
    turned = np.array([-math.cos(0.35), math.sin(0.35)])
    if tilted:
        assert count == 1 and chosen[0] == 1.0
        np.testing.assert_allclose(normal, turned, atol=1e-12)
    else:
        assert count == 0 and chosen[0] == 0.0
        np.testing.assert_allclose(normal, -end, atol=1e-12)  # the tangent plane
    # either way no point of the wall is feasible for the row (its inflated radius 0.3 m)
    wall = end + np.linspace(0.0, 1.0, 301)[:, None] * (other - end)
    assert np.all(wall @ normal + 0.3 < rhs[0, 0])
    # what the refused tilt would have admitted
    assert tilted or np.any(wall @ turned + 0.3 >= 0.4 + turned @ end)


@settings(max_examples=300, deadline=None)
@given(st.floats(-20.0, 20.0), st.floats(-20.0, 20.0), st.floats(0.5, 5.0), st.floats(0.1, 4.0),
       st.floats(-0.3, 0.3))
def test_a_wall_running_away_ahead_is_tilted_at_either_end(x, y, distance, length, offset):
    # travel +x; the wall's near end ``distance`` ahead (``offset`` rad off the line of sight),
    # the wall running straight away along the travel: the tilted row keeps it out, so the
    # tilt acts whichever end the segment lists first (its nearest point at s = 0 or s = 1,
    # where a + 1 * (b - a) is b only up to rounding)
    x_lin = np.zeros((2, 3))
    x_lin[1, :2] = (x, y)
    ref = np.zeros((2, 3))
    ref[1, 0] = 0.1
    near = np.array([x, y]) + distance * np.array([math.cos(offset), math.sin(offset)])
    far = near + np.array([length, 0.0])
    for first, second in ((near, far), (far, near)):
        normals, rhs = np.zeros((1, 1, 2)), np.zeros((1, 1))
        count = K.clearance_halfspaces(x_lin, ref, 0, 1, 2, staged([first], x_lin),
                                       staged([second], x_lin), np.array([0.3]), np.array([True]),
                                       0.1, math.sin(0.35), np.zeros(1), np.zeros(1), np.zeros(0),
                                       normals, rhs)
        assert count == 1


def _dead_ahead(memory, ref_moves=True, chosen=None):
    """One stage 1 m behind a point obstacle dead ahead on a straight reference."""
    x_lin = np.zeros((2, 3))
    ref = np.zeros((2, 3))
    if ref_moves:
        ref[1, 0] = 0.05
    obs = np.array([[1.0, 0.0]])
    normals = np.zeros((1, 1, 2))
    rhs = np.zeros((1, 1))
    chosen = np.zeros_like(memory) if chosen is None else chosen
    tilted = K.clearance_halfspaces(x_lin, ref, 0, 1, 2, staged(obs, x_lin), staged(obs, x_lin),
                                    np.array([0.3]),
                                    np.array([True]), 0.1, 0.5, memory, chosen, np.zeros(0),
                                    normals, rhs)
    return normals[0, 0], tilted


def test_the_tilt_keeps_the_remembered_side():
    fresh, tilted = _dead_ahead(np.zeros(1))
    assert tilted == 1 and fresh[1] > 0.0  # exactly centred: left, the memoryless rule
    memory, chosen = np.array([-1.0]), np.zeros(1)
    kept, _ = _dead_ahead(memory, chosen=chosen)
    np.testing.assert_allclose(kept, [fresh[0], -fresh[1]], atol=1e-15)  # mirrored: right
    assert chosen[0] == -1.0 and memory[0] == -1.0  # chosen again; the memory is read only


def test_the_side_is_forgotten_once_nothing_is_tilted():
    memory, chosen = np.array([1.0]), np.array([1.0])
    x_lin = np.zeros((2, 3))
    x_lin[1, :2] = (0.0, 2.0)  # beside the obstacle, not ahead of it: no tilt
    ref = np.zeros((2, 3))
    ref[1, 0] = 0.05
    obs = np.array([[1.0, 0.0]])
    K.clearance_halfspaces(x_lin, ref, 0, 1, 2, staged(obs, x_lin), staged(obs, x_lin),
                           np.array([0.3]), np.array([True]),
                           0.1, 0.5, memory, chosen, np.zeros(0), np.zeros((1, 1, 2)),
                           np.zeros((1, 1)))
    assert chosen[0] == 0.0


def test_no_tilt_where_the_reference_has_stopped():
    normal, tilted = _dead_ahead(np.zeros(1), ref_moves=False)
    assert tilted == 0
    np.testing.assert_allclose(normal, [-1.0, 0.0], atol=1e-15)  # the plain tangent plane


@pytest.mark.parametrize("hysteresis", [True, False])
def test_parked_against_the_obstacle_holding_the_goal_there_is_no_sideways_kick(hysteresis):
    """The goal lies inside a circle obstacle: the vehicle stops in front of it and stays
    still (the first release kicked at the sway bound every few seconds here)."""
    reference = WaypointReference(((0.0, 0.0), (6.0, 0.0)), (0.0, 6.0))
    limits = Limits(2.0, 2.0, 1.0)
    controller = Controller(
        reference, [CircleObstacle((6.0, 0.0), 0.8)],
        replanner=ReplannerSettings(limits=limits, side_hysteresis=hysteresis,
                                    R_delta=(0.03, 0.3, 3.0)),
        tracker=TrackerSettings(limits=limits), vehicle_radius=0.2,
    )
    x = np.zeros(3)
    sway = []
    for n in range(800):
        nu = controller.step(x, n * 0.05)
        if n >= 300:
            sway.append(abs(nu[1]))
        x = euler_step(x, nu, 0.05)
    assert max(sway) < 1e-6
    assert controller.info.clearance > 0.0
