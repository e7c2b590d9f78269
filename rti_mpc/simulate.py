"""Closed-loop simulation of a scenario, with optional disturbances."""

from __future__ import annotations

import csv
import math
import os
from dataclasses import MISSING, dataclass, field, fields
from typing import Callable, Literal

import numpy as np

from .backstepping import Backstepping
from .controller import Controller
from .geometry import WaypointReference, pack_obstacles
from .model import eta_dot, euler_step
from .plant import DynamicPlant
from .scenario import Scenario
from .validation import count, integer, is_finite, is_real, real_items

__all__ = ["Disturbances", "SimResult", "simulate", "obstacles_containing_start"]


def _numbers(name: str, value: object, count: int, non_negative: bool) -> tuple[float, ...]:
    word = "finite numbers >= 0" if non_negative else "finite numbers"
    items = real_items(value, count)
    if items is None or not all(math.isfinite(v) and (v >= 0 or not non_negative) for v in items):
        raise ValueError(f"Disturbances.{name}: expected {count} {word}, got {value!r}")
    return items


@dataclass(frozen=True)
class Disturbances:
    """What the simulated world does that the controller's model does not know.

    Parameters
    ----------
    noise_std : tuple of 3 float
        Standard deviation of white measurement noise on [x, y, psi] [m, m, rad].
    seed : int
        Seed of the noise generator (runs are reproducible).
    current : tuple of 2 float
        A constant water current [m/s] in the inertial frame, added to the plant
        (for a dynamic vehicle: the water's velocity, which its damping, lift and
        rudder see, :class:`~rti_mpc.plant.DynamicPlant`).
    plant : {"euler", "rk4"}
        The kinematic plant's integrator: the controller's own Euler step, or RK4
        with ``substeps`` sub-steps per sample (a model mismatch). A dynamic vehicle
        is always simulated by :class:`~rti_mpc.plant.DynamicPlant` (RK4).
    substeps : int
        RK4 sub-steps per sample (also the dynamic plant's).
    obstacle_appear_times : tuple of float or None
        Per obstacle, the time [s] from which the controller knows it (``0`` or
        ``None`` for known from the start); before that it is switched off.
    """

    noise_std: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = 0
    current: tuple[float, float] = (0.0, 0.0)
    plant: Literal["euler", "rk4"] = "euler"
    substeps: int = 4
    obstacle_appear_times: tuple[float | None, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "noise_std", _numbers("noise_std", self.noise_std, 3, True))
        object.__setattr__(self, "current", _numbers("current", self.current, 2, False))
        if self.plant not in ("euler", "rk4"):
            raise ValueError(f"Disturbances.plant: expected 'euler' or 'rk4', got {self.plant!r}")
        object.__setattr__(self, "substeps", count("Disturbances.substeps", self.substeps, 1))
        object.__setattr__(self, "seed", integer("Disturbances.seed", self.seed))
        if self.obstacle_appear_times is not None:
            appear = self.obstacle_appear_times
            if not isinstance(appear, (list, tuple, np.ndarray)) or not all(
                    v is None or is_real(v) for v in appear):
                raise ValueError("Disturbances.obstacle_appear_times: expected times >= 0 "
                                 f"or None, got {appear!r}")
            if not all(v is None or (is_finite(v) and v >= 0) for v in appear):
                raise ValueError("Disturbances.obstacle_appear_times: expected times >= 0 or None")
            object.__setattr__(self, "obstacle_appear_times",
                               tuple(None if v is None else float(v) for v in appear))


@dataclass
class SimResult:
    """Everything a closed-loop run recorded; n samples.

    Attributes
    ----------
    scenario, controller : str
        Scenario name and ``"mpc"`` or ``"backstepping"``.
    dt : float
        Sample time [s].
    time : ndarray, shape (n+1,)
        Sample times [s].
    states : ndarray, shape (n+1, 3) or (n+1, 6)
        True plant states [x, y, psi], or [x, y, psi, u, v, r] for a dynamic vehicle
        (the pose is always the first three columns: metrics and plots use those).
    measurements : ndarray, shape (n, 3) or (n, 6)
        What the controller was given (states plus noise on the pose).
    inputs : ndarray, shape (n, 3)
        Applied inputs [u, v, r]; for a dynamic vehicle the velocities it actually
        had at each sample (what the kinematic layer's bounds ``limits`` apply to).
    references : ndarray, shape (n+1, 3)
        Global reference eta_ref(t).
    plans : ndarray, shape (n, Np+1, 3)
        The plan the tracker followed at every step, its stages the re-planner's dt
        apart (with a slower re-planner, the last re-plan's).
    step_time, replanner_time, tracker_time : ndarray, shape (n,)
        Seconds per step, whole and per layer (tracker time 0 for backstepping;
        re-planner time 0 at a sample without a re-plan).
    replanner_status, tracker_status : ndarray of int, shape (n,)
        :class:`~rti_mpc.SolverStatus` codes (tracker 0 for backstepping; re-planner 0,
        ``NOT_RUN``, at a sample without a re-plan).
    iterations : ndarray of int, shape (n, 2)
        OSQP iterations of the re-planner and the tracker.
    fallback : ndarray of bool, shape (n,)
        Whether any layer fell back.
    rescued : ndarray of bool, shape (n, 2)
        Whether the re-planner's and the tracker's QP was solved by the rescue backend
        (``SolverSettings.rescue``) after the layer's own backend failed on it or gave
        inputs outside their bounds (empty in a result from before this field).
    clearance : ndarray, shape (n+1, n_obs)
        Clearance of the true state to each inflated obstacle [m] (< 0 inside).
    limits : ndarray, shape (3,)
        Input bounds [u, v, r].
    turning_times : ndarray, shape (m,)
        Times of the reference's interior waypoints (empty for a circle).
    obstacle_a, obstacle_b : ndarray, shape (n_obs, 2)
        Obstacle cores (segments; a point has a == b) [m].
    obstacle_radius, obstacle_own_radius : ndarray, shape (n_obs,)
        Inflated radius and the obstacle's own radius (0 for points and segments).
    planned_velocities : ndarray, shape (n, 3)
        Dynamic vehicle: the re-planner's first planned velocity [u, v, r] [m/s, m/s,
        rad/s] each step (what the tracker is asked to make the vehicle do); else the
        inputs.
    forces, forces_applied : ndarray, shape (n, nf)
        Dynamic vehicle: the tracker's commands and what the actuators delivered at
        the end of the sample (after saturation and lags), in the model's input units
        (see ``input_names``); shape (n, 0) for the kinematic model.
    force_lower, force_upper : ndarray, shape (nf,)
        The dynamic model's input bounds, in its input units.
    input_names : ndarray of str, shape (nf,)
        The dynamic model's inputs as ``"name [unit]"``.
    obstacle_track : ndarray, shape (n+1, n_obs, 2)
        Each obstacle's first segment end [m] at every sample (its centre for a point
        or a circle): where moving obstacles were.
    obstacle_first_seen : ndarray, shape (n_obs,)
        Time [s] each obstacle was first given to the controller (NaN: never), under
        the scenario's ``appears_at`` and ``[sensor] range``.
    """

    scenario: str
    controller: str
    dt: float
    time: np.ndarray
    states: np.ndarray
    measurements: np.ndarray
    inputs: np.ndarray
    references: np.ndarray
    plans: np.ndarray
    step_time: np.ndarray
    replanner_time: np.ndarray
    tracker_time: np.ndarray
    replanner_status: np.ndarray
    tracker_status: np.ndarray
    iterations: np.ndarray
    fallback: np.ndarray
    clearance: np.ndarray
    limits: np.ndarray
    turning_times: np.ndarray
    obstacle_a: np.ndarray
    obstacle_b: np.ndarray
    obstacle_radius: np.ndarray
    obstacle_own_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    planned_velocities: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    forces: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    forces_applied: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    force_lower: np.ndarray = field(default_factory=lambda: np.zeros(0))
    force_upper: np.ndarray = field(default_factory=lambda: np.zeros(0))
    input_names: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=str))
    obstacle_first_seen: np.ndarray = field(default_factory=lambda: np.zeros(0))
    obstacle_track: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2)))
    rescued: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=bool))

    @property
    def dynamic(self) -> bool:
        """Whether the run simulated a dynamic (force-driven) vehicle."""
        return self.forces.size > 0

    @property
    def steps(self) -> int:
        """Number of samples n."""
        return int(self.inputs.shape[0])

    def save_npz(self, path: str | os.PathLike) -> None:
        """Write every field to the compressed ``.npz`` file ``path``.

        Parameters
        ----------
        path : str or os.PathLike
            The file to write.
        """
        arrays = {f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}
        np.savez_compressed(path, **arrays)

    @classmethod
    def load_npz(cls, path: str | os.PathLike) -> "SimResult":
        """Read a file written by :meth:`save_npz`."""
        with np.load(path, allow_pickle=False) as data:
            # a file from before a field with a default existed takes the default
            values = {f.name: data[f.name] for f in fields(cls) if f.name in data.files
                      or f.default_factory is MISSING}
        for name in ("scenario", "controller"):
            values[name] = str(values[name])
        values["dt"] = float(values["dt"])
        return cls(**values)

    def save_csv(self, path: str | os.PathLike) -> None:
        """Write ``path`` as CSV, one row per sample.

        Columns: time, state, input, reference, step time, statuses, fallback and
        the clearance to each obstacle.

        Parameters
        ----------
        path : str or os.PathLike
            The file to write.
        """
        header = ["t", "x", "y", "psi", "u", "v", "r", "x_ref", "y_ref", "psi_ref",
                  "step_time_s", "replanner_status", "tracker_status", "fallback"]
        header += [f"clearance_{i}" for i in range(self.clearance.shape[1])]
        with open(path, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(header)
            for n in range(self.steps):
                writer.writerow(
                    [f"{self.time[n]:.6g}", *self.states[n, :3], *self.inputs[n],
                     *self.references[n],
                     self.step_time[n], int(self.replanner_status[n]),
                     int(self.tracker_status[n]), int(self.fallback[n]), *self.clearance[n]]
                )


def _rk4(eta: np.ndarray, nu: np.ndarray, dt: float, substeps: int,
         current: np.ndarray) -> np.ndarray:
    def f(state: np.ndarray) -> np.ndarray:
        d = eta_dot(state, nu)
        d[:2] += current
        return d

    h = dt / substeps
    x = np.array(eta, dtype=float)
    for _ in range(substeps):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def obstacles_containing_start(scenario: Scenario) -> tuple[tuple[int, float], ...]:
    """The obstacles whose inflated shape holds the scenario's initial state.

    Parameters
    ----------
    scenario : Scenario
        The run to check.

    Returns
    -------
    tuple of (int, float)
        ``(index, clearance)`` per such obstacle: its index in ``scenario.obstacles``
        and the (negative) clearance [m] of the initial position to it, inflated by
        the vehicle radius. Empty when the start is clear (a start on the boundary,
        clearance 0, is clear).
    """
    packed = pack_obstacles(scenario.obstacles, scenario.vehicle_radius)
    if not packed.count:
        return ()
    clearance = packed.nearest(scenario.initial_state)[1]
    return tuple((i, float(c)) for i, c in enumerate(clearance) if c < 0)


def simulate(
    scenario: Scenario,
    controller: Literal["mpc", "backstepping"] = "mpc",
    *,
    steps: int | None = None,
    disturbances: Disturbances | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SimResult:
    """Run the closed loop of ``scenario`` and record it.

    Parameters
    ----------
    scenario : Scenario
        What to run (see :func:`~rti_mpc.load_scenario`).
    controller : {"mpc", "backstepping"}
        The two-layer MPC :class:`~rti_mpc.Controller` or the backstepping baseline.
    steps : int, optional
        Samples to run; defaults to ``scenario.steps``. Past the reference's end
        the reference holds its last point.
    disturbances : Disturbances, optional
        Measurement noise, current, plant mismatch, late obstacles.
    progress : callable, optional
        Called as ``progress(done, total)`` after every step.

    Returns
    -------
    SimResult
    """
    if controller not in ("mpc", "backstepping"):
        raise ValueError(f"controller: expected 'mpc' or 'backstepping', got {controller!r}")
    if controller == "backstepping" and scenario.dynamic:
        raise ValueError("controller: 'backstepping' commands velocities and cannot drive the "
                         f"dynamic vehicle {scenario.vehicle_model.name!r}: expected 'mpc'")
    n = scenario.steps if steps is None else int(steps)
    if n < 1:
        raise ValueError(f"steps: expected an integer >= 1, got {steps!r}")
    world = Disturbances() if disturbances is None else disturbances
    dt = scenario.dt
    if controller == "mpc":
        ctrl: Controller | Backstepping = Controller.from_scenario(scenario)
    else:
        ctrl = Backstepping.from_scenario(scenario)
    layered = isinstance(ctrl, Controller)
    appear = world.obstacle_appear_times
    if appear is not None and len(appear) != len(scenario.obstacles):
        raise ValueError(
            f"Disturbances.obstacle_appear_times: expected {len(scenario.obstacles)} entries, "
            f"got {len(appear)}"
        )
    packed = pack_obstacles(scenario.obstacles, scenario.vehicle_radius)
    rng = np.random.default_rng(world.seed)
    noise = np.asarray(world.noise_std)
    current = np.asarray(world.current)
    n_plan = scenario.replanner.horizon + 1

    dynamic = scenario.dynamic
    nx = len(scenario.initial_state)
    plant = None
    if dynamic:
        # the full nonlinear vehicle at a finer RK4 step than the prediction model's one
        # step per sample, with the preset's actuator lags (if any) and the current
        speed = math.hypot(current[0], current[1])
        plant = DynamicPlant(scenario.vehicle_model, substeps=world.substeps,
                             current=(speed, math.atan2(current[1], current[0])))
    nf = plant.nf if plant is not None else 0
    time_s = dt * np.arange(n + 1)
    states = np.zeros((n + 1, nx))
    measurements = np.zeros((n, nx))
    inputs = np.zeros((n, 3))
    planned = np.zeros((n, 3))
    forces = np.zeros((n, nf))
    forces_applied = np.zeros((n, nf))
    plans = np.zeros((n, n_plan, 3))
    timing = np.zeros((n, 3))
    status = np.zeros((n, 2), dtype=np.int64)
    iterations = np.zeros((n, 2), dtype=np.int64)
    fallback = np.zeros(n, dtype=bool)
    rescued = np.zeros((n, 2), dtype=bool)
    clearance = np.zeros((n + 1, packed.count))
    states[0] = scenario.initial_state
    # obstacles that appear late do not exist before (no clearance: inf); with a sensor
    # range the controller is given an obstacle once it is within range, and keeps it
    exists_from = (np.asarray(scenario.appears_at, dtype=float) if scenario.appears_at
                   else np.zeros(packed.count))
    sensor_range = scenario.sensor_range
    gated = bool(scenario.appears_at) or sensor_range is not None
    first_seen = np.full(packed.count, np.nan)
    if packed.count:
        clearance[0] = packed.nearest(states[0])[1]
        clearance[0][exists_from > 0.0] = np.inf

    for k in range(n):
        t = time_s[k]
        for i in range(packed.count):
            if np.isnan(first_seen[i]) and t >= exists_from[i] and (
                sensor_range is None or clearance[k, i] <= sensor_range
            ):
                first_seen[i] = t
        if appear is not None or gated:
            for i in range(packed.count):
                on = not np.isnan(first_seen[i])
                if appear is not None:
                    on = on and (appear[i] is None or t >= appear[i])
                ctrl.replanner.set_obstacle_active(i, on)
        measured = states[k].copy()
        if noise.any():  # noise on the pose (a position fix and a compass)
            measured[:3] += rng.normal(0.0, 1.0, 3) * noise
        measurements[k] = measured
        command = ctrl.step(measured, t)
        plans[k] = ctrl.plan
        rp = ctrl.replanner.info
        if layered:
            tk = ctrl.info.tracker
            # between re-plans (replan_every > 1) the re-planner did not run: its info is
            # the last re-plan's, recorded as not run (status 0, no time, no iterations)
            ran = ctrl.info.replanned
            timing[k] = (ctrl.info.total_time, rp.total_time if ran else 0.0, tk.total_time)
            status[k] = (int(rp.status) if ran else 0, int(tk.status))
            iterations[k] = (rp.iterations if ran else 0, tk.iterations)
            fallback[k] = ctrl.info.fallback
            rescued[k] = (ran and rp.rescued, tk.rescued)
        else:
            timing[k] = (rp.total_time, rp.total_time, 0.0)
            status[k] = (int(rp.status), 0)
            iterations[k] = (rp.iterations, 0)
            fallback[k] = rp.fallback
            rescued[k] = (rp.rescued, False)
        if plant is not None:
            inputs[k] = states[k, 3:6]
            planned[k] = ctrl.replanner.core.w_solution[0]
            forces[k] = command
            states[k + 1] = plant.step(states[k], command, dt)
            forces_applied[k] = plant.actuators
        else:
            inputs[k] = command
            planned[k] = command
            if world.plant == "rk4":
                states[k + 1] = _rk4(states[k], inputs[k], dt, world.substeps, current)
            else:
                states[k + 1] = euler_step(states[k], inputs[k], dt)
                states[k + 1, :2] += dt * current
        if packed.count:
            # against where the obstacles are then (moving ones have moved)
            clearance[k + 1] = packed.nearest(states[k + 1], time_s[k + 1])[1]
            clearance[k + 1][exists_from > time_s[k + 1]] = np.inf
        if progress is not None:
            progress(k + 1, n)

    reference = scenario.reference
    turning = (np.asarray(reference.times[1:-1], dtype=float)
               if isinstance(reference, WaypointReference) else np.zeros(0))
    own = np.array([getattr(o, "radius", 0.0) for o in scenario.obstacles], dtype=float)
    return SimResult(
        scenario=scenario.name, controller=controller, dt=dt, time=time_s, states=states,
        measurements=measurements, inputs=inputs, references=reference.evaluate(time_s),
        plans=plans, step_time=timing[:, 0], replanner_time=timing[:, 1],
        tracker_time=timing[:, 2], replanner_status=status[:, 0], tracker_status=status[:, 1],
        iterations=iterations, fallback=fallback, rescued=rescued, clearance=clearance,
        limits=scenario.limits.upper, turning_times=turning, obstacle_a=packed.a,
        obstacle_b=packed.b, obstacle_radius=packed.radius, obstacle_own_radius=own,
        planned_velocities=planned, forces=forces, forces_applied=forces_applied,
        force_lower=np.array(plant.params.input_lower if plant else (), dtype=float),
        force_upper=np.array(plant.params.input_upper if plant else (), dtype=float),
        input_names=np.array([f"{a} [{b}]" for a, b in zip(plant.params.input_names,
                                                            plant.params.input_units)]
                             if plant else [], dtype=str),
        obstacle_first_seen=first_seen,
        obstacle_track=(np.stack([packed.at(t)[0] for t in time_s]) if packed.moving
                        else np.broadcast_to(packed.a, (n + 1, packed.count, 2)).copy()),
    )
