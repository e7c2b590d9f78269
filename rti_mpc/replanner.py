"""The MPC re-planner (paper eq. 12) as a second cost on the RTI core."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from . import _kernels as K
from .geometry import (
    CircleReference,
    Obstacle,
    PackedObstacles,
    Reference,
    TrackedObstacle,
    WaypointReference,
    pack_obstacles,
)
from .model import read_state, read_time, read_vector
from .models import Model
from .rti import RtiCore, StepInfo
from .settings import ReplannerSettings
from .tracker import pose_weights

__all__ = ["Replanner", "ReplanningCost"]


_FREE = object()  # the id of an unused obstacle slot (None may be a user's id)

HEAD_ON_ANGLE = math.radians(22.5)
"""A moving obstacle whose velocity lies within this angle [rad] of the reverse of our
course meets us head-on (the encounter rule of ``ReplannerSettings.pass_side``): the
arc of a masthead light's sector on either side of dead ahead."""


class ReplanningCost:
    """Deviation from the global reference, input weights and the obstacle potential.

    Stage k = 1..N costs ``||eta_k - eta_ref,k||^2_Q + ||u_{k-1}||^2_R`` (eta the
    model's pose) plus, for every active obstacle within ``obstacle_range`` of the
    stage's position, eq. 11's ``S_obs (u^2 + v^2) g(d)^2`` with u, v the model's
    speeds (see ``_kernels.potential_shape``). With ``hard_clearance`` it also writes
    one linearised clearance half-plane per stage and obstacle into the core.

    Parameters
    ----------
    settings : ReplannerSettings
        Weights, obstacle terms and horizon.
    reference : Reference
        The global reference.
    obstacles : sequence of Obstacle
        Obstacles (inflated by ``vehicle_radius``).
    vehicle_radius : float
        Hull radius [m] added to every obstacle.
    model : Model
        The prediction model.
    max_obstacles : int, optional
        Obstacle slots (default: as many as ``obstacles``); slots past the given
        obstacles start switched off, for :meth:`update_tracked`.

    Notes
    -----
    Every obstacle is evaluated at each stage's time ``t + k dt``: ``stage_a``,
    ``stage_b`` (N+1, n, 2) hold its predicted segment ends, filled by
    :meth:`set_time` in the preparation phase. Static scenes fill them once, here.
    """

    def __init__(
        self,
        settings: ReplannerSettings,
        reference: Reference,
        obstacles: Sequence[Obstacle],
        vehicle_radius: float,
        model: Model,
        max_obstacles: int | None = None,
    ) -> None:
        N = settings.horizon
        self.settings = settings
        self.model = model
        if not isinstance(reference, (CircleReference, WaypointReference)):
            raise ValueError(
                "reference: expected a CircleReference or WaypointReference, "
                f"got {type(reference).__name__}"
            )
        self.packed_reference = reference.pack()
        self.path_mode = settings.reference == "path"
        """Whether the reference point is the path's nearest to the vehicle (not timed)."""
        goal = reference.goal
        if self.path_mode and goal is None:
            raise ValueError("reference.goal: ReplannerSettings.reference='path' needs a goal")
        self.goal = np.zeros(3) if goal is None else np.asarray(goal, dtype=float)
        packed = pack_obstacles(obstacles, vehicle_radius)
        capacity = packed.count
        if max_obstacles is not None:
            if (isinstance(max_obstacles, (bool, np.bool_))
                    or not isinstance(max_obstacles, (int, np.integer))
                    or max_obstacles < packed.count):
                raise ValueError(
                    f"max_obstacles: expected an integer >= the {packed.count} obstacles given, "
                    f"got {max_obstacles!r}"
                )
            capacity = int(max_obstacles)
        if capacity > packed.count:
            # spare slots for obstacles a sensor reports later: static, off until filled
            extra = capacity - packed.count
            packed = PackedObstacles(
                np.vstack([packed.a, np.zeros((extra, 2))]),
                np.vstack([packed.b, np.zeros((extra, 2))]),
                np.concatenate([packed.radius, np.zeros(extra)]),
                np.vstack([packed.velocity, np.zeros((extra, 2))]),
                np.zeros(capacity),
                np.concatenate([packed.path_start, np.zeros(extra, dtype=np.int64)]),
                np.concatenate([packed.path_count, np.zeros(extra, dtype=np.int64)]),
                packed.path_points, packed.path_times,
            )
        self.obstacles = packed
        self.vehicle_radius = float(vehicle_radius)
        self.obstacle_active = np.zeros(capacity, dtype=np.bool_)
        self.obstacle_active[: len(obstacles)] = True
        self.stage_a = np.zeros((N + 1, capacity, 2))
        self.stage_b = np.zeros((N + 1, capacity, 2))
        """Each obstacle's segment ends [m] predicted at stage k's time, shape (N+1, n, 2)."""
        self._now_a, self._now_b = self.stage_a[0], self.stage_b[0]
        self._moving = packed.moving
        self._origin_pending = False
        self._fill_stages(0.0)
        # per-call buffers of update_tracked (no allocation per call)
        self._capacity = capacity
        # per slot: x, y, vx, vy, own radius (one spare row: a memoryview of an empty
        # array cannot be cast to bytes)
        self._table_rows = np.zeros((max(capacity, 1), 5))
        self._table = self._table_rows[:capacity]
        self._table_bytes = memoryview(self._table_rows).cast("B")
        self._active_flags = memoryview(self.obstacle_active)
        self._table_pending = False
        self._slot_ids: list[object] = [_FREE] * capacity
        self._slot_of: dict[object, int] = {}
        self._assign = [0] * capacity
        self._taken = [False] * capacity
        self._none_taken = [False] * capacity
        self.pose_reference = np.zeros((N + 1, 3))
        self._pose_cols = np.array(
            list(model.position_indices)
            + ([model.heading_index] if model.heading_index is not None else []), dtype=np.int64
        )
        # the reference in the model's state layout (the pose filled, the rest unweighted)
        self.reference = np.zeros((N + 1, model.nx))
        self.state_weight = np.tile(pose_weights(model, settings.Q), (N + 1, 1))
        self.state_weight[0] = 0.0
        self.input_weight = np.asarray(settings.R, dtype=float)
        self.hard_clearance = settings.hard_clearance and capacity > 0
        self.sin_tilt = math.sin(settings.symmetry_angle)
        self.side_memory = np.zeros(packed.count if settings.side_hysteresis else 0)
        self.side_chosen = np.zeros_like(self.side_memory)
        # an obstacle with no side chosen yet takes the preferred one (0: by the plan's lean)
        self.preferred_side = {"auto": 0.0, "port": 1.0, "starboard": -1.0}[settings.pass_side]
        self.seed_sides()
        """The side (+1 left, -1 right, 0 none) each obstacle is being passed on while it
        lies dead ahead; kept between steps so the choice does not flip."""
        # the encounter rule of pass_side "port"/"starboard" (moving obstacles met head-on or
        # crossing from that side); "auto" has none, and the kernels then get empty arrays
        rule = self.hard_clearance and self.preferred_side != 0.0 and self.sin_tilt > 0.0
        self.encounter_side = np.zeros(capacity if rule else 0)
        """The side the encounter rule enforces per obstacle (+1 left, -1 right, 0 none),
        latched from sample to sample until the obstacle is abeam."""
        self._encounter_next = np.zeros_like(self.encounter_side)
        self._cos_head_on = math.cos(HEAD_ON_ANGLE)
        self._heading = -1 if model.heading_index is None else model.heading_index
        self._px, self._py = model.position_indices
        self._speed_u, self._speed_v = model.speed_indices
        self._kinematic_layout = model.nx == 3 and tuple(self._pose_cols) == (0, 1, 2)
        self._bound_core: RtiCore | None = None  # the core the buffer tables are of

    def seed_sides(self) -> None:
        """Give every obstacle with no side chosen the preferred passing side."""
        if self.preferred_side != 0.0:
            np.copyto(self.side_memory, self.preferred_side, where=self.side_memory == 0.0)

    @property
    def n_halfspaces(self) -> int:
        """Clearance constraints per stage."""
        return self.obstacles.count if self.hard_clearance else 0

    def _fill_stages(self, t: float) -> None:
        obs = self.obstacles
        K.obstacle_stage_positions(
            t, self.settings.dt, obs.a, obs.b, obs.velocity, obs.origin, obs.path_start,
            obs.path_count, obs.path_points, obs.path_times, self.stage_a, self.stage_b,
        )

    def set_time(self, t: float) -> None:
        """Predict the obstacles at the stage times ``t + k dt`` [s] (moving ones only).

        A static scene's stage positions never change: nothing is done for it.
        """
        if self._table_pending:
            self._take_table()
        if self._origin_pending:
            # tracked positions are "now": now is this step's time
            self.obstacles.origin[:] = t
            self._origin_pending = False
        if self._moving:
            self._fill_stages(t)

    def update_tracked(self, obstacles: Sequence[TrackedObstacle]) -> None:
        """Replace the obstacle set by ``obstacles`` (see :meth:`Controller.update_obstacles`).

        Everything is checked before anything changes: on an error the previous set
        stays. The call only copies each track's packed bytes into a table and sets
        the active flags; :meth:`set_time` (the next preparation) moves the table
        into the kernels' arrays, so the sensor's thread spends microseconds here.
        """
        capacity = self._capacity
        kind = type(obstacles)
        if kind is not list and kind is not tuple and (  # the common types skip the ABC check
            isinstance(obstacles, (str, bytes)) or not isinstance(obstacles, Sequence)
        ):
            raise ValueError(f"obstacles: expected a sequence of TrackedObstacle, got {obstacles!r}")
        m = len(obstacles)
        if m > capacity:
            raise ValueError(
                f"obstacles: {m} obstacles exceed max_obstacles = {capacity} (fixed when the "
                "controller is built: pass max_obstacles=... to the Controller)"
            )
        slot_of, taken, assign = self._slot_of, self._taken, self._assign
        taken[:] = self._none_taken
        new = 0
        # pass 1: check the entries; known ids keep their slot (and their passing side)
        for i in range(m):
            ob = obstacles[i]
            if type(ob) is not TrackedObstacle:
                raise ValueError(f"obstacles[{i}]: expected a TrackedObstacle, got {type(ob).__name__}")
            s = slot_of.get(ob.id, -1)
            if s >= 0:
                if taken[s]:
                    raise ValueError(f"obstacles[{i}].id: duplicate id {ob.id!r}")
                taken[s] = True
            else:
                new += 1
            assign[i] = s
        if new > 1 and len({ob.id for ob in obstacles}) != m:  # a new id given twice
            seen: set[object] = set()
            for i, ob in enumerate(obstacles):
                if ob.id in seen:
                    raise ValueError(f"obstacles[{i}].id: duplicate id {ob.id!r}")
                seen.add(ob.id)
        # pass 2 (nothing can fail now): new ids take free slots, rows go into the table
        ids, rows, memory = self._slot_ids, self._table_bytes, self.side_memory
        free = 0
        for i in range(m):
            ob = obstacles[i]
            s = assign[i]
            if s < 0:
                while taken[free]:
                    free += 1
                s = free
                taken[s] = True
                if ids[s] is not _FREE:
                    del slot_of[ids[s]]
                ids[s] = ob.id
                slot_of[ob.id] = s
                # a new track: no side chosen yet, nor an encounter (the sides decided for
                # the slot's old track in a preparation under way are cleared too, or the
                # feedback would latch them onto the new one)
                if memory.shape[0]:
                    memory[s] = self.preferred_side
                    self.side_chosen[s] = 0.0
                if self.encounter_side.shape[0]:
                    self.encounter_side[s] = 0.0
                    self._encounter_next[s] = 0.0
            # byte copy of the packed row: a tenth of a numpy row assignment's time
            rows[40 * s : 40 * s + 40] = ob._bytes  # type: ignore[attr-defined]
        active = self._active_flags
        for s in range(capacity):
            active[s] = taken[s]
            if not taken[s] and ids[s] is not _FREE:
                del slot_of[ids[s]]
                ids[s] = _FREE
        self._table_pending = True
        self._origin_pending = True

    def _take_table(self) -> None:
        """Move the tracked obstacles' table into the kernels' arrays (in the preparation)."""
        table, obs = self._table, self.obstacles
        obs.a[:] = table[:, 0:2]
        obs.b[:] = table[:, 0:2]
        obs.velocity[:] = table[:, 2:4]
        np.add(table[:, 4], self.vehicle_radius, out=obs.radius)
        obs.path_count[:] = 0
        self._table_pending = False
        self._moving = True  # the stage positions must be refilled, moving or not

    def set_reference(self, position: np.ndarray, t: float) -> None:
        """Fill the horizon's reference poses for a step at time ``t``.

        ``position`` (2,) is where the vehicle is taken to be; only the path-mode
        reference point depends on it.
        """
        ref = self.packed_reference
        start = t
        if self.path_mode:
            start = K.path_reference_time(
                ref.kind, ref.circle, ref.points, ref.times, position[0], position[1],
                self.goal[0], self.goal[1], t,
            )
        if self._kinematic_layout:
            K.reference_fill(ref.kind, ref.circle, ref.points, ref.times, start,
                             self.settings.dt, self.reference)
        else:
            K.reference_fill(ref.kind, ref.circle, ref.points, ref.times, start,
                             self.settings.dt, self.pose_reference)
            for i, col in enumerate(self._pose_cols):
                self.reference[:, col] = self.pose_reference[:, i]

    def linearise(self, core: RtiCore) -> float:
        """Fill the core's Gauss-Newton stage terms and clearance rows; return the cost."""
        s, obs = self.settings, self.obstacles
        if self._bound_core is not core:
            self._bind(core)
        if self.hard_clearance:
            if self.encounter_side.shape[0]:
                K.encounter_sides(
                    core.x_lin, self.reference, self._px, self._py, self.stage_a, self.stage_b,
                    obs.radius, self.obstacle_active, s.dt, s.clearance_margin, s.obstacle_range,
                    self.preferred_side, self._cos_head_on, self.encounter_side,
                    self._encounter_next,
                )
            K.clearance_halfspaces_bound(
                self._clearance_buffers.addresses, self._px, self._py, self._heading,
                s.clearance_margin, self.sin_tilt,
            )
        return K.stage_gauss_newton_bound(
            self._stage_buffers.addresses, self._heading, self._px, self._py, self._speed_u,
            self._speed_v, s.S_obs, s.zeta, s.obstacle_range,
        )

    def _bind(self, core: RtiCore) -> None:
        """The kernels' buffer tables for the core this cost linearises for."""
        obs = self.obstacles
        self._stage_buffers = K.BufferTable(
            K.STAGE_GAUSS_NEWTON_BUFFERS, core.x_lin, core.w_lin, self.reference,
            self.state_weight, self.input_weight, self.stage_a, self.stage_b, obs.radius,
            self.obstacle_active, core.stage_hessian, core.stage_gradient,
        )
        self._clearance_buffers = K.BufferTable(
            K.CLEARANCE_HALFSPACES_BUFFERS, core.x_lin, self.reference, self.stage_a,
            self.stage_b, obs.radius, self.obstacle_active, self.side_memory, self.side_chosen,
            self._encounter_next, core.hs_normals, core.hs_rhs,
        )
        self._bound_core = core


class Replanner:
    """MPC re-planner: bends the global reference around obstacles.

    Parameters
    ----------
    settings : ReplannerSettings
        Horizon, weights, obstacle terms, bounds, model and solver settings.
    reference : Reference
        Global reference (:class:`~rti_mpc.CircleReference` or
        :class:`~rti_mpc.WaypointReference`).
    obstacles : sequence of Obstacle, optional
        Point, segment and circle obstacles.
    vehicle_radius : float, optional
        Hull radius [m] that inflates every obstacle.
    max_obstacles : int, optional
        Obstacle slots for :meth:`update_obstacles` (default: as many as ``obstacles``).
    """

    def __init__(
        self,
        settings: ReplannerSettings,
        reference: Reference,
        obstacles: Sequence[Obstacle] = (),
        vehicle_radius: float = 0.0,
        max_obstacles: int | None = None,
    ) -> None:
        if not isinstance(settings, ReplannerSettings):
            raise ValueError(f"settings: expected ReplannerSettings, got {type(settings).__name__}")
        self.settings = settings
        model = settings.prediction_model
        self.model = model
        self.cost = ReplanningCost(settings, reference, obstacles, vehicle_radius, model,
                                   max_obstacles)
        self.core = RtiCore(
            model, settings.horizon, settings.control_horizon, settings.dt, settings.solver,
            settings.R_delta, self.cost.n_halfspaces, settings.rate_limits, settings.damping,
            settings.adaptive_damping,
            settings.length_scale, stage_reference=self.cost.reference,
        )
        self._x = np.zeros(model.nx)
        self._u_prev = self.core.qp.u_prev  # the core's: its preparation copies nothing
        self._u_read = np.zeros(model.nu)
        self._position = np.zeros(2)
        self._position_indices = model.position_indices
        self._t = 0.0
        self.clearance = math.inf
        """Clearance [m] of the last measured state to the nearest active inflated obstacle
        (negative inside one; ``inf`` without obstacles)."""
        self._plan = np.zeros((settings.horizon + 1, model.nx))
        self._heading_index = -1 if model.heading_index is None else model.heading_index
        self._plan_view = self._plan.view()
        self._plan_view.flags.writeable = False
        self._reference_view = self.cost.reference.view()
        self._reference_view.flags.writeable = False
        cost = self.cost
        self._publish_buffers = K.BufferTable(
            K.PUBLISH_PLAN_BUFFERS, self.core.qp.x, self._plan, cost.side_memory,
            cost.side_chosen, cost.encounter_side, cost._encounter_next, cost._now_a,
            cost._now_b, cost.obstacles.radius, cost.obstacle_active,
        )

    @property
    def info(self) -> StepInfo:
        """Step information of the last step (updated in place)."""
        return self.core.info

    @property
    def plan(self) -> np.ndarray:
        """The last re-planned trajectory, shape (N+1, nx), read-only.

        The next step overwrites it: copy it to keep it.
        """
        return self._plan_view

    @property
    def reference(self) -> np.ndarray:
        """The global reference of the last step's horizon, shape (N+1, nx), read-only.

        The pose entries hold the reference; other states are zero (unweighted).
        """
        return self._reference_view

    def reset(self) -> None:
        """Forget the previous solution."""
        self.core.reset()
        self.cost.side_memory[:] = 0.0
        self.cost.seed_sides()
        self.cost.side_chosen[:] = 0.0
        self.cost.encounter_side[:] = 0.0
        self.cost._encounter_next[:] = 0.0
        self._plan[:] = 0.0

    def set_obstacle_active(self, index: int, active: bool) -> None:
        """Switch an obstacle on or off.

        Parameters
        ----------
        index : int
            Index into the constructor's obstacle list.
        active : bool
            Whether the obstacle counts from the next step on.
        """
        count = self.cost.obstacle_active.shape[0]
        if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)) or not (
            0 <= index < count
        ):
            raise ValueError(f"index: expected an obstacle index in [0, {count}), got {index!r}")
        self.cost.obstacle_active[index] = bool(active)

    def update_obstacles(self, obstacles: Sequence[TrackedObstacle]) -> None:
        """Replace the obstacles by those a sensor sees now.

        Parameters
        ----------
        obstacles : sequence of TrackedObstacle
            As in :meth:`rti_mpc.Controller.update_obstacles`.

        Raises
        ------
        ValueError
            As there; the previous obstacle set is then kept.
        """
        self.cost.update_tracked(obstacles)

    def step(self, eta: np.ndarray, t: float, nu_prev: np.ndarray) -> np.ndarray:
        """Re-plan from state ``eta`` at time ``t``: :meth:`prepare` then :meth:`feedback`.

        Parameters
        ----------
        eta : ndarray, shape (nx,)
            Measured state ([x, y, psi] [m, m, rad] for the kinematic model).
        t : float
            Time since the reference's start [s].
        nu_prev : ndarray, shape (nu,)
            Input applied in the previous sample.

        Returns
        -------
        ndarray, shape (N+1, nx)
            eta_plan, row 0 equal to ``eta``; read-only, overwritten by the next call.

        Raises
        ------
        ValueError
            If ``eta`` or ``nu_prev`` has the wrong size or a non-finite entry, or ``t``
            is not a finite number.
        """
        read_state(eta, self._x)  # refused before the preparation changes any state
        self.prepare(t, nu_prev)
        return self._feedback_checked(self._x)

    def prepare(self, t: float, nu_prev: np.ndarray) -> None:
        """The preparation phase at time ``t`` [s]: everything that needs no measurement.

        Assumes the vehicle is near the state the previous step predicted for now:
        the linearisation and, with ``reference = "path"``, the reference point use
        that prediction (at the very first step they wait for the measurement).

        Parameters
        ----------
        t : float
            Time since the reference's start [s].
        nu_prev : ndarray, shape (nu,)
            Input applied in the previous sample.

        Raises
        ------
        ValueError
            If ``t`` is not a finite number or ``nu_prev`` has the wrong size or a
            non-finite entry.
        """
        t = read_time(t)
        # checked aside: a refused input must not reach the core's (the last feedback's)
        read_vector(nu_prev, self._u_read, "nu_prev", str(list(self.model.input_names)))
        self._prepare_checked(t, self._u_read)

    def feedback(self, eta: np.ndarray) -> np.ndarray:
        """The feedback phase: re-plan from the measured state.

        Parameters
        ----------
        eta : ndarray, shape (nx,)
            Measured state.

        Returns
        -------
        ndarray, shape (N+1, nx)
            As :meth:`step`.

        Raises
        ------
        ValueError
            If ``eta`` has the wrong size or a non-finite entry.
        RuntimeError
            If :meth:`prepare` was not called since the last feedback.
        """
        read_state(eta, self._x)
        return self._feedback_checked(self._x)

    def _prepare_checked(self, t: float, u_prev: np.ndarray) -> None:
        """:meth:`prepare` on checked inputs."""
        if u_prev is not self._u_prev:
            self._u_prev[:] = u_prev
        self._t = t
        self.cost.set_time(t)  # the obstacles at the stage times, before any linearisation
        core = self.core
        cold = core._cold
        if not cold:
            if self.cost.path_mode:  # the timed reference does not read the position
                px, py = self._position_indices
                # where the previous plan puts the vehicle now: its row 1, or row 0 once shifted
                row = 0 if core._prepared else 1
                self._position[0] = core.x_solution[row, px]
                self._position[1] = core.x_solution[row, py]
            self.cost.set_reference(self._position, t)
        core.prepare(self.cost, self._u_prev)

    def _feedback_checked(self, x: np.ndarray) -> np.ndarray:
        """:meth:`feedback` on a checked state."""
        core = self.core
        px, py = self._position_indices
        if core._cold:
            # nothing was predicted: the reference waits for the measurement
            self._position[0] = x[px]
            self._position[1] = x[py]
            self.cost.set_reference(self._position, self._t)
        core.feedback(x, self.cost)
        return self._publish(x)

    def _publish(self, x: np.ndarray) -> np.ndarray:
        """The solved plan out, from the measurement ``x`` (after the core's feedback)."""
        px, py = self._position_indices
        # the sides chosen this sample (and the encounter sides) are remembered once per
        # sample (see the kernels); the clearance is of stage 0 of the prediction: where
        # the obstacles are now
        self.clearance = K.publish_plan_bound(
            self._publish_buffers.addresses, x, self._heading_index, self.core.heading_offset,
            self.cost.preferred_side, px, py,
        )
        return self._plan_view
