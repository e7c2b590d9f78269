"""Global references and obstacles, with plain-numpy evaluation.

The classes here are what users build and what tests use as the reference
implementation; :meth:`pack` turns each into the flat arrays the numba kernels
read (kernels never see these objects).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence, Union

import numpy as np

from .validation import number_problem, real, real_items

__all__ = [
    "CircleReference",
    "WaypointReference",
    "Reference",
    "PointObstacle",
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


@dataclass(frozen=True)
class PointObstacle:
    """A point obstacle at ``position`` [m] (inflated by the hull radius).

    Parameters
    ----------
    position : tuple of 2 float
        Where it is, [x, y] [m].
    """

    position: tuple[float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _point("PointObstacle", "position", self.position))

    def core(self) -> tuple[tuple[float, float], tuple[float, float], float]:
        """The segment ``(a, b)`` and own radius the obstacle reduces to."""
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
class CircleObstacle:
    """A disc obstacle of ``radius`` [m] > 0 around ``center`` [m].

    Parameters
    ----------
    center : tuple of 2 float
        Its centre, [x, y] [m].
    radius : float
        Its own radius [m], > 0 (the hull radius is added when packed).
    """

    center: tuple[float, float]
    radius: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _point("CircleObstacle", "center", self.center))
        object.__setattr__(self, "radius", real("CircleObstacle.radius", self.radius))
        if self.radius <= 0:
            raise ValueError(f"CircleObstacle.radius: expected a positive number, got {self.radius}")

    def core(self) -> tuple[tuple[float, float], tuple[float, float], float]:
        """The segment ``(a, b)`` and own radius the obstacle reduces to."""
        return self.center, self.center, float(self.radius)


Obstacle = Union[PointObstacle, SegmentObstacle, CircleObstacle]


@dataclass(frozen=True)
class PackedObstacles:
    """Obstacles as segments with an inflated radius, for the kernels.

    Every obstacle is the set of points within ``radius[i]`` of the segment
    ``a[i]``-``b[i]`` (a point has ``a == b``).

    Attributes
    ----------
    a, b : ndarray, shape (n, 2)
        Segment ends [m].
    radius : ndarray, shape (n,)
        Own radius plus the hull radius [m].
    """

    a: np.ndarray
    b: np.ndarray
    radius: np.ndarray = field(repr=False)

    @property
    def count(self) -> int:
        """Number of obstacles."""
        return int(self.radius.shape[0])

    def nearest(self, position: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """Nearest core points (n, 2) and clearances (n,) [m] from ``position``.

        The clearance is the distance to the core minus the inflated radius:
        negative inside an inflated obstacle.
        """
        p = np.asarray(position, dtype=float)[:2]
        d = self.b - self.a
        length2 = np.einsum("ij,ij->i", d, d)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(length2 > 0, np.einsum("ij,ij->i", p - self.a, d) / length2, 0.0)
        s = np.clip(s, 0.0, 1.0)
        nearest = self.a + s[:, None] * d
        return nearest, np.linalg.norm(p - nearest, axis=1) - self.radius


def pack_obstacles(obstacles: Sequence[Obstacle], hull_radius: float = 0.0) -> PackedObstacles:
    """Pack ``obstacles`` for the kernels, inflated by the vehicle's ``hull_radius`` [m].

    Parameters
    ----------
    obstacles : sequence of Obstacle
        Point, segment and circle obstacles.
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
    for i, obstacle in enumerate(obstacles):
        if not isinstance(obstacle, (PointObstacle, SegmentObstacle, CircleObstacle)):
            raise ValueError(f"obstacles[{i}]: expected an obstacle, got {type(obstacle).__name__}")
        start, end, own = obstacle.core()
        a[i], b[i], radius[i] = start, end, own + hull_radius
    return PackedObstacles(a, b, radius)
