"""The MPC tracker (paper eqs. 6-10) as a cost on the RTI core."""

from __future__ import annotations

import math

import numpy as np

from . import _kernels as K
from .model import read_state, read_vector
from .rti import RtiCore, StepInfo
from .settings import TrackerSettings

__all__ = ["Tracker", "TrackingCost"]

_NO_OBSTACLES = (np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0, dtype=np.bool_))


class TrackingCost:
    """Weighted tracking error to a given trajectory, plus input weights.

    Stage k = 1..N-1 weighs the error with Q, the last stage with Q0 (eq. 7);
    heading errors are wrapped to (-pi, pi].

    Parameters
    ----------
    settings : TrackerSettings
        Weights and horizon.
    """

    def __init__(self, settings: TrackerSettings) -> None:
        N = settings.horizon
        self.reference = np.zeros((N + 1, 3))
        self.state_weight = np.tile(np.asarray(settings.Q, dtype=float), (N + 1, 1))
        self.state_weight[N] = settings.Q_terminal
        self.state_weight[0] = 0.0
        self.input_weight = np.asarray(settings.R, dtype=float)

    def linearise(self, core: RtiCore) -> float:
        """Fill the core's Gauss-Newton stage terms; return the cost at the linearisation."""
        return K.stage_gauss_newton(
            core.x_lin, core.w_lin, self.reference, self.state_weight, self.input_weight,
            *_NO_OBSTACLES, 0.0, 1.0, math.inf, core.stage_hessian, core.stage_gradient,
        )


class Tracker:
    """MPC trajectory tracker: follows a given trajectory under input bounds.

    Parameters
    ----------
    settings : TrackerSettings
        Horizon, weights, bounds and solver settings.

    Examples
    --------
    >>> import numpy as np
    >>> from rti_mpc import Tracker, TrackerSettings
    >>> tracker = Tracker(TrackerSettings())
    >>> plan = np.zeros((10, 3)); plan[:, 0] = np.linspace(0.0, 0.45, 10)
    >>> nu = tracker.step(np.zeros(3), plan)
    >>> bool(abs(nu[0] - 1.0) < 0.1)
    True
    """

    def __init__(self, settings: TrackerSettings) -> None:
        if not isinstance(settings, TrackerSettings):
            raise ValueError(f"settings: expected TrackerSettings, got {type(settings).__name__}")
        self.settings = settings
        self.cost = TrackingCost(settings)
        self.core = RtiCore(
            settings.horizon, settings.control_horizon, settings.dt, settings.limits,
            settings.solver, settings.R_delta,
        )
        self._eta = np.zeros(3)
        self._nu_prev = np.zeros(3)
        self._first = np.zeros((1, 3))
        self._output = np.zeros(3)
        self._output_view = self._output.view()
        self._output_view.flags.writeable = False

    @property
    def info(self) -> StepInfo:
        """Step information of the last step (updated in place)."""
        return self.core.info

    @property
    def prediction(self) -> np.ndarray:
        """Predicted states of the last step, shape (N+1, 3).

        Headings are on the branch nearest zero: add ``core.heading_offset`` for the
        caller's.
        """
        return self.core.x_solution

    def reset(self) -> None:
        """Forget the previous solution and the last input."""
        self.core.reset()
        self._output[:] = 0.0

    def step(
        self, eta: np.ndarray, eta_plan: np.ndarray, nu_prev: np.ndarray | None = None
    ) -> np.ndarray:
        """Track ``eta_plan`` from state ``eta``; return the input to apply.

        Parameters
        ----------
        eta : ndarray, shape (3,)
            Measured state [x, y, psi] [m, m, rad].
        eta_plan : ndarray, shape (N+1, 3)
            Trajectory to follow; row k is the target at t + k dt (row 0 is ignored).
        nu_prev : ndarray, shape (3,), optional
            Input applied in the previous sample; defaults to this tracker's last output.

        Returns
        -------
        ndarray, shape (3,)
            [u, v, r] [m/s, m/s, rad/s], inside the box and the rate bounds (from
            ``nu_prev``). A read-only view of a
            buffer the next call overwrites: copy it to keep it.

        Raises
        ------
        ValueError
            If ``eta`` or ``nu_prev`` is not three finite numbers, or ``eta_plan`` has
            the wrong shape or a non-finite entry.
        """
        read_state(eta, self._eta)
        if np.shape(eta_plan) != self.cost.reference.shape:
            raise ValueError(
                f"eta_plan: expected shape {self.cost.reference.shape}, got {np.shape(eta_plan)}"
            )
        self.cost.reference[:] = eta_plan
        if not K.all_finite(self.cost.reference.reshape(-1)):
            raise ValueError("eta_plan: expected finite numbers")
        if nu_prev is None:
            self._nu_prev[:] = self._output
        else:
            read_vector(nu_prev, self._nu_prev, "nu_prev", "[u, v, r]")
        return self._advance(self._eta, self._nu_prev)

    def _advance(self, eta: np.ndarray, nu_prev: np.ndarray) -> np.ndarray:
        """:meth:`step` on inputs already checked and ``cost.reference`` already filled."""
        core = self.core
        core.step(eta, nu_prev, self.cost)
        # OSQP meets bounds only to its tolerance: clip into the rate band and the box
        self._first[0] = core.w_solution[0]
        K.clip_inputs(self._first, core.input_lower, core.input_upper, nu_prev,
                      core.rate_step)
        self._output[:] = self._first[0]
        return self._output_view
