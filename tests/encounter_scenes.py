"""Issue 12's encounter scenes, each run three ways on the same kinematic Euler plant.

* ``"library"``: :class:`rti_mpc.Controller` (re-planner and tracker, one QP each per
  sample), told every sample what its sensor sees with each obstacle's velocity
  (:meth:`~rti_mpc.Controller.update_obstacles`);
* ``"static"``: the same controller told the same positions with velocity zero: what a
  library without prediction does, each obstacle frozen where it is now;
* ``"nmpc"``: the re-planner's NLP solved to convergence by SciPy SLSQP every sample,
  its first input applied: the cost, its gradient, the rollout and the clearance
  constraints from ``reference_nlp`` (written from the problem statement, no rti_mpc
  code), the same obstacle predictions (constant velocity from the same sensor
  report) and the encounter rule of ``pass_side = "starboard"`` written here again
  from its documentation (``ReplannerSettings``): a side latched per obstacle and, at
  the stages of the warm start that are abeam of the obstacle, the constraint to be on
  that side of it by its inflated radius and the margin. The hard clearance is exact
  here (no slack); where SLSQP finds no feasible point the shifted previous inputs
  are applied (counted in ``failures``).

Only the library's public settings and :func:`rti_mpc.model.euler_step` (the plant)
are shared. ``run(scene, loop)`` returns a :class:`Run`; ``summary`` the table row.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass

import numpy as np
from reference_nlp import (
    ReplannerProblem,
    box_bounds,
    clearance_constraints,
    clearance_constraints_jacobian,
    gradient,
    replanner_cost,
    rollout_sensitivity,
)
from scipy.optimize import minimize

import rti_mpc
from rti_mpc import Controller, Limits, ReplannerSettings, TrackedObstacle, TrackerSettings
from rti_mpc.model import euler_step

__all__ = ["LOOPS", "SCENES", "Mover", "Run", "Scene", "Vehicle", "run", "summary"]

DT = 0.1
HORIZON = 20
CONTROL_HORIZON = 3
HULL = 0.3
LIMITS = Limits(2.0, 2.0, 1.0)
# the library's default damping (the Levenberg-Marquardt terms vanish at a converged
# plan, so the NLP below is the same with any damping)
REPLANNER = ReplannerSettings(horizon=HORIZON, control_horizon=CONTROL_HORIZON, dt=DT,
                              obstacle_range=1.0, limits=LIMITS, pass_side="starboard")
TRACKER = TrackerSettings(horizon=HORIZON, control_horizon=CONTROL_HORIZON, dt=DT,
                          limits=LIMITS)
HEAD_ON = math.radians(22.5)  # the documented rule's head-on sector
LOOPS = ("library", "static", "nmpc")


@dataclass(frozen=True)
class Mover:
    """A disc of ``radius`` [m] at ``start`` [m] at t = 0, moving at ``velocity`` [m/s]."""

    start: tuple[float, float]
    velocity: tuple[float, float]
    radius: float

    def at(self, t: float) -> np.ndarray:
        return np.asarray(self.start, float) + t * np.asarray(self.velocity, float)


@dataclass(frozen=True)
class Vehicle:
    """A controlled vehicle: its waypoint reference (straight legs, point i at times[i])."""

    points: tuple[tuple[float, float], ...]
    times: tuple[float, ...]

    def reference(self, t: np.ndarray) -> np.ndarray:
        """Poses [x, y, psi] at times ``t`` (m,), shape (m, 3): the format's definition."""
        pts, times = np.asarray(self.points, float), np.asarray(self.times, float)
        t = np.atleast_1d(np.asarray(t, float))
        seg = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
        frac = np.clip((t - times[seg]) / (times[seg + 1] - times[seg]), 0.0, 1.0)
        d = pts[seg + 1] - pts[seg]
        xy = pts[seg] + frac[:, None] * d
        return np.column_stack([xy, np.arctan2(d[:, 1], d[:, 0])])

    def start(self) -> np.ndarray:
        return self.reference(np.zeros(1))[0]


@dataclass(frozen=True)
class Scene:
    """One encounter: vehicles (one, or two that see each other), discs, a sensor range."""

    name: str
    description: str
    vehicles: tuple[Vehicle, ...]
    movers: tuple[Mover, ...] = ()
    duration: float = 16.0
    sensor_range: float = math.inf

    @property
    def steps(self) -> int:
        return int(round(self.duration / DT))


_LINE = Vehicle(((0.0, 0.0), (24.0, 0.0)), (0.0, 24.0))  # 1 m/s along +x
SCENES = (
    Scene("crossing", "a vessel crossing from starboard, on a collision course at x = 10 m",
          (_LINE,), (Mover((10.0, -10.0), (0.0, 1.0), 0.5),)),
    Scene("head-on", "a vessel on a reciprocal course, 0.3 m to port of the path",
          (_LINE,), (Mover((22.0, 0.3), (-1.0, 0.0), 0.5),)),
    Scene("overtaking", "a slower vessel (0.4 m/s) ahead on the path, 0.15 m to port",
          (_LINE,), (Mover((4.0, 0.15), (0.4, 0.0), 0.5),)),
    Scene("diver", "a diver (0.2 m) drifting across from port at 0.2 m/s",
          (_LINE,), (Mover((8.0, 1.2), (0.0, -0.2), 0.2),)),
    Scene("corner", "a vessel coming down the second leg of a corner, seen 3 m off",
          (Vehicle(((0.0, 0.0), (8.0, 0.0), (8.0, 8.0)), (0.0, 8.0, 16.0)),),
          (Mover((8.2, 9.0), (0.0, -0.5), 0.5),), duration=18.0, sensor_range=3.0),
    Scene("two-vehicles", "two controlled vehicles exactly head-on, 1 m/s each",
          (Vehicle(((0.0, 0.0), (20.0, 0.0)), (0.0, 20.0)),
           Vehicle(((20.0, 0.0), (0.0, 0.0)), (0.0, 20.0))), duration=24.0),
)


@dataclass
class Run:
    """A closed loop: ``states`` (vehicles, n+1, 3); for the NMPC ``failures`` (samples
    where SLSQP found no feasible point: the shifted previous inputs were applied) and
    ``stalled`` (its line search stopped at a feasible point, which was applied)."""

    scene: Scene
    loop: str
    states: np.ndarray
    failures: int = 0
    stalled: int = 0
    seconds: float = 0.0

    @property
    def centres(self) -> np.ndarray:
        """Every obstacle's centre [m] at every sample as each vehicle meets it, shape
        (vehicles, n+1, n_movers + vehicles, 2): the discs, then the vehicles (NaN for
        the vehicle itself)."""
        m, n1 = self.states.shape[:2]
        t = DT * np.arange(n1)
        out = np.full((m, n1, len(self.scene.movers) + m, 2), np.nan)
        for i, mover in enumerate(self.scene.movers):
            out[:, :, i] = np.asarray(mover.start) + t[:, None] * np.asarray(mover.velocity)
        for v in range(m):
            for w in range(m):
                if w != v:
                    out[v, :, len(self.scene.movers) + w] = self.states[w, :, :2]
        return out

    @property
    def radii(self) -> np.ndarray:
        """The obstacles' inflated radii [m], as :attr:`centres` orders them."""
        return np.array([mv.radius + HULL for mv in self.scene.movers]
                        + [2 * HULL] * len(self.scene.vehicles))


def _obstacles(scene: Scene, states: np.ndarray, v: int, t: float, velocities: np.ndarray
               ) -> list[tuple[int, np.ndarray, float, np.ndarray]]:
    """What vehicle v's sensor reports at time t: (id, position, own radius, velocity)."""
    out = [(i, m.at(t), m.radius, np.asarray(m.velocity, float))
           for i, m in enumerate(scene.movers)]
    for w in range(len(scene.vehicles)):
        if w != v:  # the other vehicle: where it is, at the velocity it has now
            out.append((len(scene.movers) + w, states[w, :2].copy(), HULL, velocities[w]))
    return out


class _Nmpc:
    """The converged re-planner of one vehicle (see the module docstring)."""

    def __init__(self, vehicle: Vehicle) -> None:
        self.vehicle = vehicle
        self.W = np.zeros((CONTROL_HORIZON, 3))
        self.nu_prev = np.zeros(3)
        self.latched: dict[int, float] = {}
        self.failures = 0
        self.stalled = 0

    def _rule(self, eta, ref, seen, rho) -> dict[int, float]:
        """The side (-1: keep it to port) enforced per obstacle id, latched until abeam."""
        course = ref[1, :2] - ref[0, :2]
        step = float(np.hypot(*course))
        if step == 0.0:
            return {}
        t, left = course / step, np.array([-course[1], course[0]]) / step
        sides = {}
        for (ident, c, _, vel), r in zip(seen, rho):
            rel = c - eta[:2]
            if rel @ t <= 0.0:
                continue  # abeam or behind
            if ident in self.latched:
                sides[ident] = self.latched[ident]
                continue
            speed = float(np.hypot(*vel))
            if speed <= 0.01 * step / DT:
                continue
            course_way = eta[:2] + ref[:, :2] - ref[0, :2]
            predicted = c + DT * np.arange(HORIZON + 1)[:, None] * vel
            gap = r + REPLANNER.clearance_margin + min(REPLANNER.obstacle_range, r)
            if np.min(np.hypot(*(course_way - predicted).T)) >= gap:
                continue
            head_on = -(vel @ t) >= math.cos(HEAD_ON) * speed
            crossing = rel @ left < 0.0 and vel @ left > 0.0  # from starboard, to port
            if head_on or crossing:
                sides[ident] = -1.0
        self.latched = sides
        return sides

    def step(self, eta: np.ndarray, t: float, seen) -> np.ndarray:
        ref = self.vehicle.reference(t + DT * np.arange(HORIZON + 1))
        # the NLP wraps the heading error; the reference's heading on the state's branch
        ref[:, 2] = eta[2] + np.angle(np.exp(1j * (ref[:, 2] - eta[2])))
        k = np.arange(HORIZON + 1)[:, None, None] * DT
        centres = np.array([c for _, c, _, _ in seen]).reshape(1, -1, 2)
        velocities = np.array([v for _, _, _, v in seen]).reshape(1, -1, 2)
        predicted = centres + k * velocities
        rho = np.array([r + HULL for _, _, r, _ in seen])
        s = REPLANNER
        problem = ReplannerProblem(
            eta0=eta, ref=ref, N=HORIZON, Nc=CONTROL_HORIZON, dt=DT, Q=s.Q, R=s.R,
            Rd=s.R_delta, nu_prev=self.nu_prev, ubound=LIMITS.upper, S=s.S_obs, zeta=s.zeta,
            rng=s.obstacle_range, a=predicted, b=predicted, rho=rho, clearance=True,
            margin=s.clearance_margin)
        lower, upper = box_bounds(problem)
        w0 = np.clip(np.vstack([self.W[1:], self.W[-1:]]).reshape(-1), lower, upper)
        constraints = []
        if rho.size:
            constraints.append({"type": "ineq", "fun": clearance_constraints,
                                "jac": clearance_constraints_jacobian, "args": (problem,)})
        sides = self._rule(eta, ref, seen, rho)
        side_rows = self._side_constraint(problem, w0, ref, seen, rho, sides)
        if side_rows is not None:
            constraints.append(side_rows)
        result = minimize(lambda w: (replanner_cost(w, problem), gradient(replanner_cost, w,
                                                                          problem)),
                          w0, jac=True, method="SLSQP", bounds=list(zip(lower, upper)),
                          constraints=constraints, options={"ftol": 1e-10, "maxiter": 300})
        feasible = all(np.min(c["fun"](result.x, *c.get("args", ())), initial=0.0) >= -1e-6
                       for c in constraints)
        if feasible and result.status in (0, 8):
            # 8: the line search stalled at a feasible point, SLSQP's precision limit near
            # an active nonlinear constraint (counted: ``stalled``)
            self.stalled += result.status == 8
            self.W = result.x.reshape(CONTROL_HORIZON, 3)
        else:
            self.failures += 1
            self.W = w0.reshape(CONTROL_HORIZON, 3)
        self.nu_prev = self.W[0].copy()
        return self.W[0]

    @staticmethod
    def _side_constraint(problem, w0, ref, seen, rho, sides) -> dict | None:
        """At the warm start's stages abeam of a ruled obstacle: on its side by rho + margin."""
        if not sides:
            return None
        course = ref[1, :2] - ref[0, :2]
        t = course / np.hypot(*course)
        left = np.array([-t[1], t[0]])
        X0, _ = rollout_sensitivity(problem.eta0, w0, problem.N, problem.dt)
        rows = []  # (stage, obstacle index, side, required distance)
        for o, (ident, _, _, _) in enumerate(seen):
            if ident not in sides:
                continue
            need = rho[o] + problem.margin
            for k in range(1, problem.N + 1):
                if abs((X0[k, :2] - problem.a[k, o]) @ t) < need:
                    rows.append((k, o, sides[ident], need))
        if not rows:
            return None

        def fun(w):
            X, _ = rollout_sensitivity(problem.eta0, w, problem.N, problem.dt)
            return np.array([side * ((X[k, :2] - problem.a[k, o]) @ left) - need
                             for k, o, side, need in rows]).reshape(-1)

        def jac(w):
            _, dX = rollout_sensitivity(problem.eta0, w, problem.N, problem.dt)
            return np.array([side * (left @ dX[k, :2, :]) for k, o, side, _ in rows])

        return {"type": "ineq", "fun": fun, "jac": jac}


def run(scene: Scene, loop: str, steps: int | None = None) -> Run:
    """Run ``scene`` in closed loop with ``loop`` (one of :data:`LOOPS`) for ``steps``
    samples (default: the scene's)."""
    if loop not in LOOPS:
        raise ValueError(f"loop: expected one of {LOOPS}, got {loop!r}")
    n, m = scene.steps if steps is None else steps, len(scene.vehicles)
    n_obs = len(scene.movers) + m - 1
    states = np.zeros((m, n + 1, 3))
    states[:, 0] = [v.start() for v in scene.vehicles]
    velocities = np.zeros((m, 2))
    seen_ids: list[set[int]] = [set() for _ in range(m)]
    if loop == "nmpc":
        drivers = [_Nmpc(v) for v in scene.vehicles]
    else:
        drivers = [Controller(rti_mpc.WaypointReference(v.points, v.times),
                              replanner=REPLANNER, tracker=TRACKER, vehicle_radius=HULL,
                              max_obstacles=max(n_obs, 1)) for v in scene.vehicles]
    began = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rti_mpc.RtiMpcWarning)
        for step in range(n):
            t = step * DT
            now = states[:, step]
            inputs = np.zeros((m, 3))
            for v in range(m):
                reports = _obstacles(scene, now, v, t, velocities)
                for ident, c, r, _ in reports:
                    if np.hypot(*(c - now[v, :2])) - r - HULL <= scene.sensor_range:
                        seen_ids[v].add(ident)  # once seen, kept
                seen = [rep for rep in reports if rep[0] in seen_ids[v]]
                if loop == "nmpc":
                    inputs[v] = drivers[v].step(now[v], t, seen)
                    continue
                drivers[v].update_obstacles([
                    TrackedObstacle(ident, tuple(c), r,
                                    (0.0, 0.0) if loop == "static" else tuple(vel))
                    for ident, c, r, vel in seen])
                inputs[v] = drivers[v].step(now[v], t)
            for v in range(m):
                states[v, step + 1] = euler_step(now[v], inputs[v], DT)
                velocities[v] = (states[v, step + 1, :2] - now[v, :2]) / DT
    failures = sum(d.failures for d in drivers) if loop == "nmpc" else 0
    stalled = sum(d.stalled for d in drivers) if loop == "nmpc" else 0
    return Run(scene, loop, states, failures, stalled, time.perf_counter() - began)


def clearances(result: Run) -> np.ndarray:
    """Each vehicle's clearance [m] to each obstacle at every sample, (vehicles, n+1, n_obs)."""
    d = np.hypot(*(result.states[:, :, None, :2] - result.centres).transpose(3, 0, 1, 2))
    return d - result.radii  # NaN where a vehicle is its own entry


def passing_sides(result: Run) -> list[str]:
    """Per vehicle, on which of its sides the nearest obstacle was at the closest approach:
    ``"port"`` or ``"starboard"`` of the reference's course there."""
    clear = clearances(result)
    sides = []
    for v, vehicle in enumerate(result.scene.vehicles):
        k, o = np.unravel_index(np.nanargmin(clear[v]), clear[v].shape)
        psi = vehicle.reference(np.array([k * DT]))[0, 2]
        rel = result.centres[v, k, o] - result.states[v, k, :2]
        sides.append("port" if -math.sin(psi) * rel[0] + math.cos(psi) * rel[1] > 0 else
                     "starboard")
    return sides


def summary(results: dict[str, Run]) -> dict[str, dict]:
    """Per loop: smallest clearance [m], passing sides, RMS distance [m] from the NMPC loop."""
    reference = results["nmpc"].states[:, :, :2]
    rows = {}
    for loop, result in results.items():
        gap = result.states[:, :, :2] - reference
        rows[loop] = dict(
            min_clearance=float(np.nanmin(clearances(result))),
            sides=passing_sides(result),
            rms_vs_nmpc=float(np.sqrt(np.mean(np.sum(gap * gap, axis=-1)))),
            failures=result.failures, stalled=result.stalled, seconds=result.seconds)
    return rows
