"""Geometry kernels: angles, references, obstacles and the potential's shape."""

from __future__ import annotations

import math

from numba import njit

INF = 1e30
"""Infinity as the QP backends take it (OSQP and DAQP both treat 1e30 as unbounded)."""
_TWO_PI = 2.0 * math.pi
_TINY = 1e-12


@njit(cache=True, inline="always")
def wrap_angle(angle):
    """Wrap an angle into (-pi, pi]."""
    wrapped = angle - _TWO_PI * math.floor((angle + math.pi) / _TWO_PI)
    if wrapped <= -math.pi:
        wrapped += _TWO_PI
    return wrapped


# ----------------------------------------------------------------------- references


@njit(cache=True)
def reference_point(kind, circle, points, times, t, out):
    """The reference pose at time ``t`` into ``out`` (3,); see ``geometry``."""
    if kind == 0:
        wt = circle[3] * t
        out[0] = circle[0] + circle[2] * math.sin(wt)
        out[1] = circle[1] - circle[2] * math.cos(wt)
        out[2] = circle[4] + wt
        return
    m = times.shape[0]
    seg = 0
    while seg < m - 2 and t >= times[seg + 1]:
        seg += 1
    frac = (t - times[seg]) / (times[seg + 1] - times[seg])
    frac = min(max(frac, 0.0), 1.0)
    dx = points[seg + 1, 0] - points[seg, 0]
    dy = points[seg + 1, 1] - points[seg, 1]
    out[0] = points[seg, 0] + frac * dx
    out[1] = points[seg, 1] + frac * dy
    out[2] = math.atan2(dy, dx)


@njit(cache=True)
def reference_fill(kind, circle, points, times, t0, dt, out):
    """Reference poses at ``t0 + k dt``, k = 0..len(out)-1, into ``out`` (N+1, 3)."""
    for k in range(out.shape[0]):
        reference_point(kind, circle, points, times, t0 + k * dt, out[k])


@njit(cache=True)
def path_reference_time(kind, circle, points, times, px, py, gx, gy, t):
    """Section 3.3.1's reference point as a reference time (``t`` when no cut).

    Lines through (px, py) parallel to the axes cut the path; the cut nearest the
    goal (gx, gy) wins, ties going to the earlier time.
    """
    best_d2 = math.inf
    best_tau = t
    if kind == 0:
        cx, cy, radius, omega = circle[0], circle[1], circle[2], circle[3]
        period = _TWO_PI / abs(omega)
        for along_x in (True, False):
            offset = (py - cy) if along_x else (px - cx)
            if abs(offset) > radius:
                continue
            half = math.sqrt(radius * radius - offset * offset)
            for sign in (-1.0, 1.0):
                if along_x:
                    x, y = cx + sign * half, py
                else:
                    x, y = px, cy + sign * half
                phase = math.atan2(x - cx, -(y - cy))
                tau = (phase - omega * t) / omega
                tau = t + (tau - round(tau / period) * period)
                d2 = (x - gx) ** 2 + (y - gy) ** 2
                if d2 < best_d2 or (d2 == best_d2 and tau < best_tau):
                    best_d2, best_tau = d2, tau
        return best_tau
    for i in range(points.shape[0] - 1):
        ax, ay = points[i, 0], points[i, 1]
        bx, by = points[i + 1, 0], points[i + 1, 1]
        for axis in range(2):
            if axis == 0:
                a, b, p = ay, by, py
            else:
                a, b, p = ax, bx, px
            if a == b:
                continue
            s = (p - a) / (b - a)
            if 0.0 <= s <= 1.0:
                x, y = ax + s * (bx - ax), ay + s * (by - ay)
                tau = times[i] + s * (times[i + 1] - times[i])
                d2 = (x - gx) ** 2 + (y - gy) ** 2
                if d2 < best_d2 or (d2 == best_d2 and tau < best_tau):
                    best_d2, best_tau = d2, tau
    return best_tau


# ------------------------------------------------------------------------ obstacles


@njit(cache=True, inline="always")
def nearest_on_segment(px, py, ax, ay, bx, by):
    """Nearest point of segment a-b to p and its parameter s in [0, 1]."""
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    s = 0.0
    if length2 > 0.0:
        s = ((px - ax) * dx + (py - ay) * dy) / length2
        s = min(max(s, 0.0), 1.0)
    return ax + s * dx, ay + s * dy, s


@njit(cache=True)
def obstacle_clearances(px, py, obs_a, obs_b, obs_radius, nearest_out, clearance_out):
    """Nearest core points (n, 2) and clearances (n,) from (px, py)."""
    for o in range(obs_radius.shape[0]):
        cx, cy, _ = nearest_on_segment(
            px, py, obs_a[o, 0], obs_a[o, 1], obs_b[o, 0], obs_b[o, 1]
        )
        nearest_out[o, 0] = cx
        nearest_out[o, 1] = cy
        clearance_out[o] = math.hypot(px - cx, py - cy) - obs_radius[o]


@njit(cache=True)
def min_active_clearance(px, py, obs_a, obs_b, obs_radius, obs_active):
    """Smallest clearance [m] from (px, py) to the active obstacles (inf if none)."""
    best = math.inf
    for o in range(obs_radius.shape[0]):
        if not obs_active[o]:
            continue
        cx, cy, _ = nearest_on_segment(
            px, py, obs_a[o, 0], obs_a[o, 1], obs_b[o, 0], obs_b[o, 1]
        )
        best = min(best, math.hypot(px - cx, py - cy) - obs_radius[o])
    return best


@njit(cache=True, inline="always")
def potential_shape(clearance, zeta, obstacle_range):
    """The potential's residual factor g(d) and its derivative dg/dd.

    ``g = 1/sqrt(d^2 + zeta) - 1/sqrt(range^2 + zeta)`` for ``d < range`` and 0
    beyond, with ``d`` clipped at 0 inside the obstacle; the squared residual
    S v^2 g^2 therefore falls to zero continuously (with zero slope) at the range.
    """
    if clearance >= obstacle_range:
        return 0.0, 0.0
    offset = 0.0
    if obstacle_range < math.inf:
        offset = 1.0 / math.sqrt(obstacle_range * obstacle_range + zeta)
    d = max(clearance, 0.0)
    denom = d * d + zeta
    g = 1.0 / math.sqrt(denom) - offset
    dg = 0.0
    if clearance > 0.0:
        dg = -d / (denom * math.sqrt(denom))
    return g, dg




@njit(cache=True)
def obstacle_stage_positions(
    t0, dt, obs_a, obs_b, velocity, origin, path_start, path_count, path_points, path_times,
    stage_a, stage_b,
):
    """Every obstacle's segment ends at each stage time ``t0 + k dt`` (k = 0..N).

    An obstacle with a path (``path_count[o] > 0``) is a point at its timed path's
    position: the first point before the first time, straight lines at constant speed
    between points, the last point after the last time. Any other is its segment
    ``obs_a[o]``-``obs_b[o]`` shifted by ``(t - origin[o]) velocity[o]`` (unshifted
    for a zero velocity, bit for bit). Writes ``stage_a``, ``stage_b`` (N+1, n, 2).
    """
    for k in range(stage_a.shape[0]):
        t = t0 + k * dt
        for o in range(obs_a.shape[0]):
            m = path_count[o]
            if m > 0:
                first = path_start[o]
                last = first + m - 1
                if t <= path_times[first]:
                    x, y = path_points[first, 0], path_points[first, 1]
                elif t >= path_times[last]:
                    x, y = path_points[last, 0], path_points[last, 1]
                else:
                    i = first
                    while t >= path_times[i + 1]:
                        i += 1
                    frac = (t - path_times[i]) / (path_times[i + 1] - path_times[i])
                    x = path_points[i, 0] + frac * (path_points[i + 1, 0] - path_points[i, 0])
                    y = path_points[i, 1] + frac * (path_points[i + 1, 1] - path_points[i, 1])
                stage_a[k, o, 0] = x
                stage_a[k, o, 1] = y
                stage_b[k, o, 0] = x
                stage_b[k, o, 1] = y
            elif velocity[o, 0] == 0.0 and velocity[o, 1] == 0.0:
                stage_a[k, o, 0] = obs_a[o, 0]
                stage_a[k, o, 1] = obs_a[o, 1]
                stage_b[k, o, 0] = obs_b[o, 0]
                stage_b[k, o, 1] = obs_b[o, 1]
            else:
                tau = t - origin[o]
                sx, sy = tau * velocity[o, 0], tau * velocity[o, 1]
                stage_a[k, o, 0] = obs_a[o, 0] + sx
                stage_a[k, o, 1] = obs_a[o, 1] + sy
                stage_b[k, o, 0] = obs_b[o, 0] + sx
                stage_b[k, o, 1] = obs_b[o, 1] + sy
