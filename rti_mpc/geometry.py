"""Global references and obstacles, with plain-numpy evaluation.

The classes here are what users build and what tests use as the reference
implementation; :meth:`pack` turns each into the flat arrays the numba kernels
read (kernels never see these objects).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from typing import Sequence, Union

import numpy as np

from .validation import number_problem, real, real_items

__all__ = [
    "CircleReference",
    "WaypointReference",
    "Reference",
    "PointObstacle",
    "TrackedObstacle",
    "SegmentObstacle",
    "CircleObstacle",
    "Obstacle",
    "PackedObstacles",
    "PackedReference",
    "pack_obstacles",
    "path_reference_time",
]

REFERENCE_CIRCLE = 0
REFERENCE_WAYPOINTS = 1


def _point(owner: str, name: str, value: object) -> tuple[float, float]:
    items = real_items(value, 2)
    if items is None:
        raise ValueError(f"{owner}.{name}: expected [x, y], got {value!r}")
    if not all(math.isfinite(v) for v in items):
        raise ValueError(f"{owner}.{name}: expected finite coordinates, got {value!r}")
    return items  # type: ignore[return-value]


def _motion(owner: str, velocity: object, path: object, times: object) -> tuple[
    tuple[float, float] | None, tuple[tuple[float, float], ...] | None, tuple[float, ...] | None
]:
    """Checked motion of a point or circle obstacle: a velocity, a timed path or neither."""
    if velocity is not None and path is not None:
        raise ValueError(f"{owner}.path: give either a velocity or a path, not both")
    if velocity is not None:
        velocity = _point(owner, "velocity", velocity)
    if path is None:
        if times is not None:
            raise ValueError(f"{owner}.times: only meaningful with a path")
        return velocity, None, None
    if isinstance(path, (str, bytes)) or not isinstance(path, (Sequence, np.ndarray)):
        raise ValueError(f"{owner}.path: expected a list of [x, y] points, got {path!r}")
    pts = tuple(_point(owner, f"path[{i}]", q) for i, q in enumerate(path))
    if len(pts) < 2:
        raise ValueError(f"{owner}.path: expected at least two points, got {len(pts)}")
    if times is None:
        raise ValueError(f"{owner}.times: a path needs one time per point")
    items = real_items(times)
    if items is None:
        raise ValueError(f"{owner}.times: expected numbers, got {times!r}")
    if len(items) != len(pts):
        raise ValueError(f"{owner}.times: expected {len(pts)} times (one per point), got {len(items)}")
    if not all(math.isfinite(v) for v in items):
        raise ValueError(f"{owner}.times: expected finite numbers, got {times!r}")
    if any(b <= a for a, b in zip(items, items[1:])):
        raise ValueError(f"{owner}.times: expected strictly increasing times, got {times!r}")
    return None, pts, items


def _path_point(path: tuple[tuple[float, float], ...], times: tuple[float, ...],
                t: np.ndarray) -> np.ndarray:
    """Positions (len(t), 2) [m] on a timed path: first point before, last point after."""
    pts = np.asarray(path, dtype=float)
    x = np.interp(t, times, pts[:, 0])  # np.interp holds the end values outside
    y = np.interp(t, times, pts[:, 1])
    return np.stack([x, y], axis=-1)


def _moving_position(base: tuple[float, float], velocity: tuple[float, float] | None,
                     path: tuple[tuple[float, float], ...] | None, times: tuple[float, ...] | None,
                     t: float | np.ndarray) -> np.ndarray:
    """Where a (possibly moving) point is at time(s) t [s]: shape (2,) or (len(t), 2)."""
    t_arr = np.atleast_1d(np.asarray(t, dtype=float))
    if path is not None:
        out = _path_point(path, times, t_arr)
    else:
        v = np.zeros(2) if velocity is None else np.asarray(velocity, dtype=float)
        out = np.asarray(base, dtype=float) + t_arr[:, None] * v
    return out[0] if np.ndim(t) == 0 else out


def _check_path_start(owner: str, name: str, base: tuple[float, float],
                      path: tuple[tuple[float, float], ...] | None,
                      times: tuple[float, ...] | None) -> None:
    """A path's obstacle must be given where the path puts it at t = 0 (no silent choice)."""
    if path is None:
        return
    start = _path_point(path, times, np.zeros(1))[0]
    if abs(start[0] - base[0]) > 1e-9 * (1 + abs(start[0])) or abs(start[1] - base[1]) > 1e-9 * (
        1 + abs(start[1])
    ):
        raise ValueError(
            f"{owner}.{name}: expected the path's point at t = 0, "
            f"[{start[0]:g}, {start[1]:g}], got {list(base)!r}"
        )


@dataclass(frozen=True)
class PackedReference:
    """A reference as flat arrays for the kernels.

    Attributes
    ----------
    kind : int
        0 circle, 1 waypoints.
    circle : ndarray, shape (5,)
        ``[cx, cy, radius, omega, psi0]`` (zeros for waypoints).
    points : ndarray, shape (m, 2)
        Waypoints [m] (one dummy row for a circle).
    times : ndarray, shape (m,)
        Waypoint times [s].
    """

    kind: int
    circle: np.ndarray
    points: np.ndarray
    times: np.ndarray


@dataclass(frozen=True)
class CircleReference:
    """Circle ``x = cx + R sin(w t)``, ``y = cy - R cos(w t)``, ``psi = psi0 + w t``.

    Parameters
    ----------
    radius : float
        Radius R [m], > 0.
    omega : float
        Angular rate w [rad/s], non-zero; counter-clockwise when positive.
    center : tuple of 2 float
        Centre [m].
    psi0 : float
        Heading at t = 0 [rad].
    goal : tuple of 3 float or None
        Optional goal [x, y, psi] for the path-reference rule.
    """

    radius: float
    omega: float
    center: tuple[float, float] = (0.0, 0.0)
    psi0: float = 0.0
    goal: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        owner = "CircleReference"
        object.__setattr__(self, "radius", real(f"{owner}.radius", self.radius))
        if self.radius <= 0:
            raise ValueError(f"{owner}.radius: expected a positive number, got {self.radius}")
        object.__setattr__(self, "omega", real(f"{owner}.omega", self.omega))
        if self.omega == 0:
            raise ValueError(f"{owner}.omega: expected a non-zero number, got {self.omega}")
        object.__setattr__(self, "center", _point(owner, "center", self.center))
        object.__setattr__(self, "psi0", real(f"{owner}.psi0", self.psi0))
        object.__setattr__(self, "goal", _check_goal(owner, self.goal))

    def evaluate(self, t: float | np.ndarray) -> np.ndarray:
        """Reference pose [x, y, psi] at time(s) t [s]; shape (3,) or (len(t), 3).

        Parameters
        ----------
        t : float or array_like
            Time or times [s].
        """
        t = np.asarray(t, dtype=float)
        wt = self.omega * t
        out = np.stack(
            [
                self.center[0] + self.radius * np.sin(wt),
                self.center[1] - self.radius * np.cos(wt),
                self.psi0 + wt,
            ],
            axis=-1,
        )
        return out

    def pack(self) -> PackedReference:
        """Flat arrays for the kernels."""
        circle = np.array([self.center[0], self.center[1], self.radius, self.omega, self.psi0])
        return PackedReference(REFERENCE_CIRCLE, circle, np.zeros((1, 2)), np.zeros(1))


@dataclass(frozen=True)
class WaypointReference:
    """Straight segments between waypoints, point i reached at ``times[i]``.

    The heading is that of the current segment; before the first time the first
    point is held, after the last time the last point (with the last heading).

    Parameters
    ----------
    points : sequence of [x, y]
        At least two waypoints [m]; consecutive points must differ.
    times : sequence of float
        Strictly increasing arrival times [s], one per point.
    goal : tuple of 3 float or None
        Optional goal [x, y, psi] for the path-reference rule.
    """

    points: tuple[tuple[float, float], ...]
    times: tuple[float, ...]
    goal: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        pts = tuple(_point("WaypointReference", f"points[{i}]", p) for i, p in enumerate(self.points))
        if len(pts) < 2:
            raise ValueError("WaypointReference.points: expected at least two points")
        times = real_items(self.times)
        if times is None:
            raise ValueError(f"WaypointReference.times: expected numbers, got {self.times!r}")
        if len(times) != len(pts):
            raise ValueError(
                f"WaypointReference.times: expected {len(pts)} times (one per point), got {len(times)}"
            )
        if not all(math.isfinite(t) for t in times):
            raise ValueError("WaypointReference.times: expected finite numbers")
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError("WaypointReference.times: expected strictly increasing times")
        if any(p == q for p, q in zip(pts, pts[1:])):
            raise ValueError("WaypointReference.points: consecutive points must differ")
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "goal", _check_goal("WaypointReference", self.goal))

    def evaluate(self, t: float | np.ndarray) -> np.ndarray:
        """Reference pose [x, y, psi] at time(s) t [s]; shape (3,) or (len(t), 3).

        Parameters
        ----------
        t : float or array_like
            Time or times [s].
        """
        pts = np.asarray(self.points)
        times = np.asarray(self.times)
        t_arr = np.atleast_1d(np.asarray(t, dtype=float))
        seg = np.clip(np.searchsorted(times, t_arr, side="right") - 1, 0, len(times) - 2)
        frac = np.clip((t_arr - times[seg]) / (times[seg + 1] - times[seg]), 0.0, 1.0)
        start, end = pts[seg], pts[seg + 1]
        xy = start + frac[:, None] * (end - start)
        psi = np.arctan2(end[:, 1] - start[:, 1], end[:, 0] - start[:, 0])
        out = np.column_stack([xy, psi])
        return out[0] if np.ndim(t) == 0 else out

    def pack(self) -> PackedReference:
        """Flat arrays for the kernels."""
        return PackedReference(
            REFERENCE_WAYPOINTS, np.zeros(5), np.asarray(self.points, dtype=float),
            np.asarray(self.times, dtype=float),
        )


Reference = Union[CircleReference, WaypointReference]


def _check_goal(owner: str, goal: object) -> tuple[float, float, float] | None:
    if goal is None:
        return None
    if not isinstance(goal, (tuple, list, np.ndarray)) or len(goal) != 3:
        raise ValueError(f"{owner}.goal: expected [x, y, psi] of finite numbers, got {goal!r}")
    x, y, psi = (real(f"{owner}.goal", v) for v in goal)
    return (x, y, psi)


def path_reference_time(reference: Reference, position: Sequence[float], t: float) -> float:
    """The paper's section 3.3.1 reference-point rule, as a reference time [s].

    Lines through ``position`` parallel to the X and Y axes cut the reference
    path; of the cuts, the one nearest the goal is the reference start. Returns
    the reference time at that cut (for a circle, the lap nearest ``t``), or
    ``t`` when no line cuts the path. Needs ``reference.goal``.
    """
    if reference.goal is None:
        raise ValueError("reference.goal: the path-reference rule needs a goal")
    px, py = float(position[0]), float(position[1])
    gx, gy = float(reference.goal[0]), float(reference.goal[1])
    candidates: list[tuple[float, float, float]] = []  # (x, y, time)
    if isinstance(reference, CircleReference):
        cx, cy = reference.center
        R, w = reference.radius, reference.omega
        for along_x in (True, False):
            offset = (py - cy) if along_x else (px - cx)
            if abs(offset) > R:
                continue
            half = math.sqrt(R * R - offset * offset)
            for sign in (-1.0, 1.0):
                x, y = (cx + sign * half, py) if along_x else (px, cy + sign * half)
                phase = math.atan2(x - cx, -(y - cy))
                tau = (phase - w * t) / w
                period = 2 * math.pi / abs(w)
                tau = t + (tau - round(tau / period) * period)
                candidates.append((x, y, tau))
    else:
        pts, times = reference.points, reference.times
        for i in range(len(pts) - 1):
            (ax, ay), (bx, by) = pts[i], pts[i + 1]
            for axis in (0, 1):
                a, b, p = (ay, by, py) if axis == 0 else (ax, bx, px)
                if a == b:
                    continue
                s = (p - a) / (b - a)
                if 0.0 <= s <= 1.0:
                    x, y = ax + s * (bx - ax), ay + s * (by - ay)
                    candidates.append((x, y, times[i] + s * (times[i + 1] - times[i])))
    if not candidates:
        return float(t)
    best = min(candidates, key=lambda c: ((c[0] - gx) ** 2 + (c[1] - gy) ** 2, c[2]))
    return float(best[2])


class _MovingObstacle:
    """What a point and a circle share once they can move (a mixin of the dataclasses)."""

    @property
    def moving(self) -> bool:
        """Whether it has a non-zero velocity or a path."""
        return self.path is not None or (self.velocity is not None and any(self.velocity))

    def position_at(self, t: float | np.ndarray) -> np.ndarray:
        """Where it is [m] at time(s) ``t`` (a point's position, a circle's centre).

        Parameters
        ----------
        t : float or array_like
            Time or times [s].

        Returns
        -------
        ndarray, shape (2,) or (len(t), 2)
        """
        return _moving_position(self._anchor, self.velocity, self.path, self.times, t)


@dataclass(frozen=True)
class PointObstacle(_MovingObstacle):
    """A point obstacle at ``position`` [m] (inflated by the hull radius), possibly moving.

    Parameters
    ----------
    position : tuple of 2 float
        Where it is at t = 0, [x, y] [m].
    velocity : tuple of 2 float, optional
        Constant velocity [vx, vy] [m/s]: at time t it is at ``position + t velocity``.
    path : sequence of [x, y], optional
        Instead of a velocity: timed waypoints [m] (at least two), reached at ``times``;
        the obstacle sits at the first point before the first time, moves in straight
        lines at constant speed between them and stays at the last point after the last
        time. ``position`` must then be the path's point at t = 0.
    times : sequence of float, optional
        Strictly increasing times [s], one per path point.
    """

    position: tuple[float, float]
    velocity: tuple[float, float] | None = None
    path: tuple[tuple[float, float], ...] | None = None
    times: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        owner = "PointObstacle"
        object.__setattr__(self, "position", _point(owner, "position", self.position))
        velocity, path, times = _motion(owner, self.velocity, self.path, self.times)
        object.__setattr__(self, "velocity", velocity)
        object.__setattr__(self, "path", path)
        object.__setattr__(self, "times", times)
        _check_path_start(owner, "position", self.position, path, times)

    @property
    def _anchor(self) -> tuple[float, float]:
        return self.position

    def core(self) -> tuple[tuple[float, float], tuple[float, float], float]:
        """The segment ``(a, b)`` and own radius the obstacle reduces to (at t = 0)."""
        return self.position, self.position, 0.0


@dataclass(frozen=True)
class SegmentObstacle:
    """A line obstacle from ``start`` to ``end`` [m]; a zero-length one acts as a point.

    Parameters
    ----------
    start, end : tuple of 2 float
        Its ends, [x, y] [m].
    """

    start: tuple[float, float]
    end: tuple[float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "start", _point("SegmentObstacle", "start", self.start))
        object.__setattr__(self, "end", _point("SegmentObstacle", "end", self.end))

    def core(self) -> tuple[tuple[float, float], tuple[float, float], float]:
        """The segment ``(a, b)`` and own radius the obstacle reduces to."""
        return self.start, self.end, 0.0


@dataclass(frozen=True)
class CircleObstacle(_MovingObstacle):
    """A disc obstacle of ``radius`` [m] > 0 around ``center`` [m], possibly moving.

    Parameters
    ----------
    center : tuple of 2 float
        Its centre at t = 0, [x, y] [m].
    radius : float
        Its own radius [m], > 0 (the hull radius is added when packed).
    velocity : tuple of 2 float, optional
        Constant velocity of the centre [vx, vy] [m/s].
    path : sequence of [x, y], optional
        Instead of a velocity: the centre's timed waypoints [m], as in
        :class:`PointObstacle`; ``center`` must be the path's point at t = 0.
    times : sequence of float, optional
        Strictly increasing times [s], one per path point.
    """

    center: tuple[float, float]
    radius: float
    velocity: tuple[float, float] | None = None
    path: tuple[tuple[float, float], ...] | None = None
    times: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        owner = "CircleObstacle"
        object.__setattr__(self, "center", _point(owner, "center", self.center))
        object.__setattr__(self, "radius", real("CircleObstacle.radius", self.radius))
        if self.radius <= 0:
            raise ValueError(f"CircleObstacle.radius: expected a positive number, got {self.radius}")
        velocity, path, times = _motion(owner, self.velocity, self.path, self.times)
        object.__setattr__(self, "velocity", velocity)
        object.__setattr__(self, "path", path)
        object.__setattr__(self, "times", times)
        _check_path_start(owner, "center", self.center, path, times)

    @property
    def _anchor(self) -> tuple[float, float]:
        return self.center

    def core(self) -> tuple[tuple[float, float], tuple[float, float], float]:
        """The segment ``(a, b)`` and own radius the obstacle reduces to (at t = 0)."""
        return self.center, self.center, float(self.radius)


@dataclass(frozen=True)
class TrackedObstacle:
    """An obstacle a sensor sees now, for :meth:`rti_mpc.Controller.update_obstacles`.

    Predicted at constant velocity over the horizon from where it is at the next step.

    Parameters
    ----------
    id : hashable
        The track's identity: an obstacle keeps its slot (and its passing-side memory)
        across updates while its id stays.
    position : tuple of 2 float
        Its centre now, [x, y] [m], finite.
    radius : float
        Its own radius [m], >= 0 (the hull radius is added).
    velocity : tuple of 2 float
        Its velocity [vx, vy] [m/s], finite.

    Raises
    ------
    ValueError
        Naming the field, for a non-finite position or velocity or a negative radius.
    """

    id: object
    position: tuple[float, float]
    radius: float = 0.0
    velocity: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        owner = "TrackedObstacle"
        position = _point(owner, "position", self.position)
        velocity = _point(owner, "velocity", self.velocity)
        radius = real(f"{owner}.radius", self.radius)
        if radius < 0:
            raise ValueError(f"{owner}.radius: expected a number >= 0, got {self.radius!r}")
        try:
            hash(self.id)
        except TypeError:
            raise ValueError(f"{owner}.id: expected a hashable id, got {self.id!r}") from None
        object.__setattr__(self, "position", position)
        object.__setattr__(self, "velocity", velocity)
        object.__setattr__(self, "radius", radius)
        # the packed row as float64 bytes, built once here so the per-step update only
        # copies 40 bytes per obstacle
        object.__setattr__(self, "_bytes", struct.pack(
            "=5d", position[0], position[1], velocity[0], velocity[1], radius))


Obstacle = Union[PointObstacle, SegmentObstacle, CircleObstacle]


@dataclass(frozen=True)
class PackedObstacles:
    """Obstacles as segments with an inflated radius, and their motion, for the kernels.

    Every obstacle is the set of points within ``radius[i]`` of the segment
    ``a[i]``-``b[i]`` (a point has ``a == b``), where it is at t = ``origin[i]``.

    Attributes
    ----------
    a, b : ndarray, shape (n, 2)
        Segment ends [m] at ``origin``.
    radius : ndarray, shape (n,)
        Own radius plus the hull radius [m].
    velocity : ndarray, shape (n, 2)
        Constant velocity [m/s] (zero for static obstacles): at time t the segment is
        shifted by ``(t - origin) velocity``.
    origin : ndarray, shape (n,)
        Time [s] at which ``a`` and ``b`` hold (0 for scenario obstacles).
    path_start, path_count : ndarray of int64, shape (n,)
        Rows of ``path_points`` / ``path_times`` an obstacle with a timed path uses
        (count 0: no path, the velocity applies).
    path_points : ndarray, shape (m, 2)
        Concatenated path points [m] (one dummy row when no obstacle has a path).
    path_times : ndarray, shape (m,)
        Their times [s].
    """

    a: np.ndarray
    b: np.ndarray
    radius: np.ndarray = field(repr=False)
    velocity: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    origin: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    path_start: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    path_count: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    path_points: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    path_times: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        n = self.radius.shape[0]
        # static by default, so code that builds these from a, b, radius alone still works
        defaults = {
            "velocity": lambda: np.zeros((n, 2)), "origin": lambda: np.zeros(n),
            "path_start": lambda: np.zeros(n, dtype=np.int64),
            "path_count": lambda: np.zeros(n, dtype=np.int64),
            "path_points": lambda: np.zeros((1, 2)), "path_times": lambda: np.zeros(1),
        }
        for name, make in defaults.items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, make())

    @property
    def count(self) -> int:
        """Number of obstacles."""
        return int(self.radius.shape[0])

    @property
    def moving(self) -> bool:
        """Whether any obstacle has a velocity or a path."""
        return bool(np.any(self.velocity != 0.0) or np.any(self.path_count > 0))

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Segment ends ``(a, b)`` (n, 2) [m] at time ``t`` (plain numpy).

        Parameters
        ----------
        t : float
            Time [s].
        """
        shift = (t - self.origin)[:, None] * self.velocity
        a, b = self.a + shift, self.b + shift
        for o in np.flatnonzero(self.path_count > 0):
            rows = slice(self.path_start[o], self.path_start[o] + self.path_count[o])
            pts, times = self.path_points[rows], self.path_times[rows]
            a[o] = b[o] = (np.interp(t, times, pts[:, 0]), np.interp(t, times, pts[:, 1]))
        return a, b

    def nearest(self, position: Sequence[float], t: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Nearest core points (n, 2) and clearances (n,) [m] from ``position`` at time ``t``.

        The clearance is the distance to the core minus the inflated radius:
        negative inside an inflated obstacle.

        Parameters
        ----------
        position : array_like
            [x, y] [m] (further entries ignored).
        t : float
            Time [s] at which the obstacles are taken (moving ones move).
        """
        p = np.asarray(position, dtype=float)[:2]
        a, b = (self.a, self.b) if t == 0.0 or not self.moving else self.at(t)
        d = b - a
        length2 = np.einsum("ij,ij->i", d, d)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(length2 > 0, np.einsum("ij,ij->i", p - a, d) / length2, 0.0)
        s = np.clip(s, 0.0, 1.0)
        nearest = a + s[:, None] * d
        return nearest, np.linalg.norm(p - nearest, axis=1) - self.radius


def pack_obstacles(obstacles: Sequence[Obstacle], hull_radius: float = 0.0) -> PackedObstacles:
    """Pack ``obstacles`` for the kernels, inflated by the vehicle's ``hull_radius`` [m].

    Parameters
    ----------
    obstacles : sequence of Obstacle
        Point, segment and circle obstacles (points and circles possibly moving).
    hull_radius : float
        The vehicle's radius [m], >= 0, added to every obstacle's own radius.

    Returns
    -------
    PackedObstacles

    Raises
    ------
    ValueError
        If ``obstacles`` is not a sequence of obstacles or ``hull_radius`` (the
        vehicle radius) is not a non-negative number.
    """
    if number_problem(hull_radius, low=0.0) is not None:
        raise ValueError(f"vehicle_radius: expected a non-negative number, got {hull_radius!r}")
    if isinstance(obstacles, (str, bytes)) or not isinstance(obstacles, Sequence):
        raise ValueError(f"obstacles: expected a sequence of obstacles, got {obstacles!r}")
    n = len(obstacles)
    a = np.zeros((n, 2))
    b = np.zeros((n, 2))
    radius = np.zeros(n)
    velocity = np.zeros((n, 2))
    path_start = np.zeros(n, dtype=np.int64)
    path_count = np.zeros(n, dtype=np.int64)
    points: list[tuple[float, float]] = []
    times: list[float] = []
    for i, obstacle in enumerate(obstacles):
        if not isinstance(obstacle, (PointObstacle, SegmentObstacle, CircleObstacle)):
            raise ValueError(f"obstacles[{i}]: expected an obstacle, got {type(obstacle).__name__}")
        start, end, own = obstacle.core()
        a[i], b[i], radius[i] = start, end, own + hull_radius
        if isinstance(obstacle, SegmentObstacle):
            continue
        if obstacle.velocity is not None:
            velocity[i] = obstacle.velocity
        if obstacle.path is not None:
            path_start[i], path_count[i] = len(points), len(obstacle.path)
            points.extend(obstacle.path)
            times.extend(obstacle.times)
    path_points = np.asarray(points, dtype=float) if points else np.zeros((1, 2))
    path_times = np.asarray(times, dtype=float) if times else np.zeros(1)
    return PackedObstacles(a, b, radius, velocity, np.zeros(n), path_start, path_count,
                           path_points, path_times)
