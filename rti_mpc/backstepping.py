"""The classic kinematic backstepping tracker the paper compares against."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .geometry import Obstacle, Reference
from .model import wrap_angle
from .replanner import Replanner
from .rti import StepInfo
from .settings import BacksteppingSettings, ReplannerSettings
from .validation import read_state, read_time

__all__ = ["Backstepping"]


class Backstepping:
    """Kinematic backstepping on the re-planned trajectory, deliberately unbounded.

    The law is the kinematic (first) step of a backstepping design for the model
    ``eta_dot = J(psi) nu``: with the tracking error ``z = eta - eta_d`` and the
    Lyapunov function ``V = z'z / 2``, the virtual control

        nu = J(psi)' (eta_d_dot - K z),   K = diag(k1, k1, k2),

    gives ``V_dot = -z'Kz``; heading errors are wrapped. This is the kinematic
    loop of the backstepping controllers in T. I. Fossen, *Handbook of Marine Craft
    Hydrodynamics and Motion Control* (Wiley, 2011), and of the filtered
    backstepping of B. Sun, D. Zhu and S. X. Yang, IEEE Trans. Ind. Electron. 61
    (2014) 3682-3693, cited by the paper; the paper itself does not print its law.
    Its input is *not* bounded: that is the paper's point (sharp speed jumps at
    a large initial error).

    The desired trajectory is the paper's arrangement (its Figs. 12 and 13): the
    same MPC re-planner, run on the desired state rather than the vehicle's, which
    starts at the reference's start pose and advances along its own plan. Both
    controllers therefore face the same initial error the paper describes, while
    :class:`~rti_mpc.Controller` re-plans from the vehicle's measured state.

    Parameters
    ----------
    reference : Reference
        Global reference.
    obstacles : sequence of Obstacle
        Obstacles the re-planner avoids.
    replanner : ReplannerSettings
        Settings of the re-planner generating the desired trajectory.
    gains : BacksteppingSettings
        k1 (position) and k2 (heading) gains [1/s].
    vehicle_radius : float
        Hull radius [m] inflating every obstacle.
    """

    def __init__(
        self,
        reference: Reference,
        obstacles: Sequence[Obstacle] = (),
        *,
        replanner: ReplannerSettings | None = None,
        gains: BacksteppingSettings | None = None,
        vehicle_radius: float = 0.0,
    ) -> None:
        self.gains = BacksteppingSettings() if gains is None else gains
        if not isinstance(self.gains, BacksteppingSettings):
            raise ValueError(f"gains: expected BacksteppingSettings, got {type(gains).__name__}")
        replanner = ReplannerSettings() if replanner is None else replanner
        self.replanner = Replanner(replanner, reference, obstacles, vehicle_radius)
        self.reference = reference
        self.dt = replanner.dt
        self._eta = np.zeros(3)
        self._desired = np.zeros(3)
        self._plan_input = np.zeros(3)
        self._nu = np.zeros(3)
        self._nu_view = self._nu.view()
        self._nu_view.flags.writeable = False
        self._desired_view = self._desired.view()
        self._desired_view.flags.writeable = False
        self._started = False
        self._last_t = -math.inf

    @classmethod
    def from_scenario(cls, scenario) -> "Backstepping":
        """Build the baseline a scenario describes."""
        return cls(scenario.reference, scenario.obstacles, replanner=scenario.replanner,
                   gains=scenario.backstepping, vehicle_radius=scenario.vehicle_radius)

    @property
    def info(self) -> StepInfo:
        """The re-planner's step information."""
        return self.replanner.info

    @property
    def plan(self) -> np.ndarray:
        """The desired trajectory of the last step, shape (Np+1, 3)."""
        return self.replanner.plan

    @property
    def desired(self) -> np.ndarray:
        """The desired pose eta_d for the next step, shape (3,) [m, m, rad], read-only."""
        return self._desired_view

    def reset(self) -> None:
        """Start again from the reference's start pose."""
        self.replanner.reset()
        self._started = False
        self._plan_input[:] = 0.0
        self._last_t = -math.inf

    def step(self, eta: Sequence[float] | np.ndarray, t: float) -> np.ndarray:
        """Re-plan the desired trajectory one sample on and return the backstepping input.

        Parameters
        ----------
        eta : array_like, shape (3,)
            Measured state [x, y, psi] [m, m, rad].
        t : float
            Time since the scenario's start [s]; never decreasing between calls.
            Call once per sample: the desired state advances one sample per call.

        Returns
        -------
        ndarray, shape (3,)
            [u, v, r] [m/s, m/s, rad/s], finite but deliberately unbounded. A
            read-only view of a buffer the next call overwrites: copy it to keep it.

        Raises
        ------
        ValueError
            If ``eta`` is not three finite numbers or ``t`` is not finite or decreases.
        """
        read_state(eta, self._eta)
        t = read_time(t, self._last_t)
        self._last_t = t
        if not self._started:
            self._desired[:] = self.reference.evaluate(t)
            self._started = True
        plan = self.replanner.step(self._desired, t, self._plan_input)
        self._plan_input[:] = self.replanner.core.w_solution[0]
        k1, k2 = self.gains.k1, self.gains.k2
        psi = self._eta[2]
        c, s = math.cos(psi), math.sin(psi)
        # world-frame command: feed-forward along the plan plus error feedback
        wx = (plan[1, 0] - plan[0, 0]) / self.dt + k1 * (plan[0, 0] - self._eta[0])
        wy = (plan[1, 1] - plan[0, 1]) / self.dt + k1 * (plan[0, 1] - self._eta[1])
        wr = (plan[1, 2] - plan[0, 2]) / self.dt + k2 * wrap_angle(plan[0, 2] - psi)
        self._nu[0] = c * wx + s * wy
        self._nu[1] = -s * wx + c * wy
        self._nu[2] = wr
        self._desired[:] = plan[1]
        return self._nu_view
