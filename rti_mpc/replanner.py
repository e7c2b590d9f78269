"""The MPC re-planner (paper eq. 12) as a second cost on the RTI core."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from . import _kernels as K
from .geometry import CircleReference, Obstacle, Reference, WaypointReference, pack_obstacles
from .model import read_state, read_time, read_vector
from .rti import RtiCore, StepInfo
from .settings import ReplannerSettings

__all__ = ["Replanner", "ReplanningCost"]


class ReplanningCost:
    """Deviation from the global reference, input weights and the obstacle potential.

    Stage k = 1..N costs ``||eta_k - eta_ref,k||^2_Q + ||nu_{k-1}||^2_R`` plus, for
    every active obstacle within ``obstacle_range`` of the stage's position,
    eq. 11's ``S_obs (u^2 + v^2) g(d)^2`` (see ``_kernels.potential_shape``). With
    ``hard_clearance`` it also writes one linearised clearance half-plane per stage
    and obstacle into the core.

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
    """

    def __init__(
        self,
        settings: ReplannerSettings,
        reference: Reference,
        obstacles: Sequence[Obstacle],
        vehicle_radius: float,
    ) -> None:
        N = settings.horizon
        self.settings = settings
        if not isinstance(reference, (CircleReference, WaypointReference)):
            raise ValueError(
                "reference: expected a CircleReference or WaypointReference, "
                f"got {type(reference).__name__}"
            )
        self.packed_reference = reference.pack()
        goal = reference.goal
        if settings.reference == "path" and goal is None:
            raise ValueError("reference.goal: ReplannerSettings.reference='path' needs a goal")
        self.goal = np.zeros(3) if goal is None else np.asarray(goal, dtype=float)
        packed = pack_obstacles(obstacles, vehicle_radius)
        self.obstacles = packed
        self.obstacle_active = np.ones(packed.count, dtype=np.bool_)
        self.reference = np.zeros((N + 1, 3))
        self.state_weight = np.tile(np.asarray(settings.Q, dtype=float), (N + 1, 1))
        self.state_weight[0] = 0.0
        self.input_weight = np.asarray(settings.R, dtype=float)
        self.hard_clearance = settings.hard_clearance and packed.count > 0
        self.sin_tilt = math.sin(settings.symmetry_angle)

    @property
    def n_halfspaces(self) -> int:
        """Clearance constraints per stage."""
        return self.obstacles.count if self.hard_clearance else 0

    def set_reference(self, eta: np.ndarray, t: float) -> None:
        """Fill the horizon's reference poses for a step at time ``t`` from ``eta``."""
        ref = self.packed_reference
        start = t
        if self.settings.reference == "path":
            start = K.path_reference_time(
                ref.kind, ref.circle, ref.points, ref.times, eta[0], eta[1],
                self.goal[0], self.goal[1], t,
            )
        K.reference_fill(ref.kind, ref.circle, ref.points, ref.times, start,
                         self.settings.dt, self.reference)

    def linearise(self, core: RtiCore) -> float:
        """Fill the core's Gauss-Newton stage terms and clearance rows; return the cost."""
        s, obs = self.settings, self.obstacles
        if self.hard_clearance:
            K.clearance_halfspaces(
                core.x_lin, self.reference, obs.a, obs.b, obs.radius, self.obstacle_active,
                s.clearance_margin, self.sin_tilt, core.hs_normals, core.hs_rhs,
            )
        return K.stage_gauss_newton(
            core.x_lin, core.w_lin, self.reference, self.state_weight, self.input_weight,
            obs.a, obs.b, obs.radius, self.obstacle_active, s.S_obs, s.zeta, s.obstacle_range,
            core.stage_hessian, core.stage_gradient,
        )


class Replanner:
    """MPC re-planner: bends the global reference around obstacles.

    Parameters
    ----------
    settings : ReplannerSettings
        Horizon, weights, obstacle terms, bounds and solver settings.
    reference : Reference
        Global reference (:class:`~rti_mpc.CircleReference` or
        :class:`~rti_mpc.WaypointReference`).
    obstacles : sequence of Obstacle, optional
        Point, segment and circle obstacles.
    vehicle_radius : float, optional
        Hull radius [m] that inflates every obstacle.
    """

    def __init__(
        self,
        settings: ReplannerSettings,
        reference: Reference,
        obstacles: Sequence[Obstacle] = (),
        vehicle_radius: float = 0.0,
    ) -> None:
        if not isinstance(settings, ReplannerSettings):
            raise ValueError(f"settings: expected ReplannerSettings, got {type(settings).__name__}")
        self.settings = settings
        self.cost = ReplanningCost(settings, reference, obstacles, vehicle_radius)
        self.core = RtiCore(
            settings.horizon, settings.control_horizon, settings.dt, settings.limits,
            settings.solver, settings.R_delta, self.cost.n_halfspaces,
        )
        self._eta = np.zeros(3)
        self._nu_prev = np.zeros(3)
        self.clearance = math.inf
        """Clearance [m] of the last measured state to the nearest active inflated obstacle
        (negative inside one; ``inf`` without obstacles)."""
        self._plan = np.zeros((settings.horizon + 1, 3))
        self._plan_view = self._plan.view()
        self._plan_view.flags.writeable = False
        self._reference_view = self.cost.reference.view()
        self._reference_view.flags.writeable = False

    @property
    def info(self) -> StepInfo:
        """Step information of the last step (updated in place)."""
        return self.core.info

    @property
    def plan(self) -> np.ndarray:
        """The last re-planned trajectory, shape (N+1, 3), read-only.

        The next step overwrites it: copy it to keep it.
        """
        return self._plan_view

    @property
    def reference(self) -> np.ndarray:
        """The global reference poses of the last step's horizon, shape (N+1, 3), read-only."""
        return self._reference_view

    def reset(self) -> None:
        """Forget the previous solution."""
        self.core.reset()
        self._plan[:] = 0.0

    def set_obstacle_active(self, index: int, active: bool) -> None:
        """Switch obstacle ``index`` (into the constructor's list) on or off (``active``)."""
        count = self.cost.obstacle_active.shape[0]
        if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)) or not (
            0 <= index < count
        ):
            raise ValueError(f"index: expected an obstacle index in [0, {count}), got {index!r}")
        self.cost.obstacle_active[index] = bool(active)

    def step(self, eta: np.ndarray, t: float, nu_prev: np.ndarray) -> np.ndarray:
        """Re-plan from state ``eta`` at time ``t``.

        Parameters
        ----------
        eta : ndarray, shape (3,)
            Measured state [x, y, psi] [m, m, rad].
        t : float
            Time since the reference's start [s].
        nu_prev : ndarray, shape (3,)
            Input applied in the previous sample.

        Returns
        -------
        ndarray, shape (N+1, 3)
            eta_plan, row 0 equal to ``eta``; read-only, overwritten by the next call.

        Raises
        ------
        ValueError
            If ``eta`` or ``nu_prev`` is not three finite numbers or ``t`` is not a
            finite number.
        """
        read_state(eta, self._eta)
        t = read_time(t)
        read_vector(nu_prev, self._nu_prev, "nu_prev", "[u, v, r]")
        return self._advance(self._eta, t, self._nu_prev)

    def _advance(self, eta: np.ndarray, t: float, nu_prev: np.ndarray) -> np.ndarray:
        """:meth:`step` on inputs already checked (float64 arrays of shape (3,))."""
        obs = self.cost.obstacles
        self.clearance = K.min_active_clearance(
            eta[0], eta[1], obs.a, obs.b, obs.radius, self.cost.obstacle_active
        )
        self.cost.set_reference(eta, t)
        self.core.step(eta, nu_prev, self.cost)
        self._plan[:] = self.core.x_solution
        self._plan[:, 2] += self.core.heading_offset
        self._plan[0] = eta
        return self._plan_view
