"""The MPC tracker (paper eqs. 6-10) as a cost on the RTI core."""

from __future__ import annotations

import math

import numpy as np

from . import _kernels as K
from .model import read_state, read_vector
from .models import Model
from .rti import RtiCore, StepInfo
from .settings import TrackerSettings

__all__ = ["Tracker", "TrackingCost", "pose_weights"]

_NO_OBSTACLES = (np.zeros((1, 0, 2)), np.zeros((1, 0, 2)), np.zeros(0), np.zeros(0, dtype=np.bool_))


def pose_weights(model: Model, pose: tuple[float, float, float]) -> np.ndarray:
    """Weights over a model's states from weights on its pose [x, y, psi], shape (nx,).

    The other states get no weight; a model without a heading ignores ``pose[2]``.
    """
    weights = np.zeros(model.nx)
    weights[model.position_indices[0]] = pose[0]
    weights[model.position_indices[1]] = pose[1]
    if model.heading_index is not None:
        weights[model.heading_index] = pose[2]
    return weights


class TrackingCost:
    """Weighted tracking error to a given trajectory, plus input weights.

    Stage k = 1..N-1 weighs the pose error with Q, the last stage with Q0 (eq. 7);
    heading errors are wrapped to (-pi, pi]. The residuals are linear in the
    reference (the wrap has slope 1), so its Gauss-Newton Hessian does not depend on
    the reference: a new reference changes only the gradient
    (:meth:`~rti_mpc.RtiCore.refresh_gradient`).

    Parameters
    ----------
    settings : TrackerSettings
        Weights and horizon.
    model : Model
        The prediction model (where the pose sits in its state).
    """

    def __init__(self, settings: TrackerSettings, model: Model) -> None:
        N = settings.horizon
        self.model = model
        self.reference = np.zeros((N + 1, model.nx))
        self.state_weight = np.tile(pose_weights(model, settings.Q), (N + 1, 1))
        self.state_weight[N] = pose_weights(model, settings.Q_terminal)
        self.state_weight[0] = 0.0
        self.input_weight = np.asarray(settings.R, dtype=float)
        self._heading = -1 if model.heading_index is None else model.heading_index
        self._px, self._py = model.position_indices
        self._speed_u, self._speed_v = model.speed_indices
        self._bound_core: RtiCore | None = None  # the core the buffer table is of

    def linearise(self, core: RtiCore) -> float:
        """Fill the core's Gauss-Newton stage terms; return the cost at the linearisation."""
        if self._bound_core is not core:
            self._bind(core)
        return K.stage_gauss_newton_bound(
            self._stage_buffers.addresses, self._heading, self._px, self._py, self._speed_u,
            self._speed_v, 0.0, 1.0, math.inf,
        )

    def linearise_gradient(self, core: RtiCore) -> float:
        """:meth:`linearise` after new reference data: the gradients and the cost, the Hessians kept.

        The reference enters the residuals linearly, so the Hessians (the weights) are the
        ones the last :meth:`linearise` wrote; only the stage gradients are rewritten, to the
        bit what :meth:`linearise` would write.
        """
        if self._bound_core is not core:  # no linearise for this core yet: it binds
            return self.linearise(core)
        return K.stage_gradient_bound(self._stage_buffers.addresses, self._heading)

    def _bind(self, core: RtiCore) -> None:
        """The kernel's buffer table for the core this cost linearises for."""
        self._stage_buffers = K.BufferTable(
            K.STAGE_GAUSS_NEWTON_BUFFERS, core.x_lin, core.w_lin, self.reference,
            self.state_weight, self.input_weight, *_NO_OBSTACLES, core.stage_hessian,
            core.stage_gradient,
        )
        self._bound_core = core


class Tracker:
    """MPC trajectory tracker: follows a given trajectory under input bounds.

    Parameters
    ----------
    settings : TrackerSettings
        Horizon, weights, bounds, model and solver settings.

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
        model = settings.prediction_model
        self.model = model
        self.cost = TrackingCost(settings, model)
        self._gain = settings.disturbance_gain
        self.core = RtiCore(
            model, settings.horizon, settings.control_horizon, settings.dt, settings.solver,
            settings.R_delta, 0, settings.rate_limits, settings.damping, settings.adaptive_damping,
            settings.length_scale, disturbance=self._gain > 0.0,
            stage_reference=self.cost.reference,
        )
        # the disturbance estimate (TrackerSettings.disturbance_time_constant): updated at
        # each measurement, handed to the core at the next preparation, so a sample's QP,
        # its fallback and its cold start all predict with the same d
        self._estimate = np.zeros(model.nx)
        self._estimate_view = self._estimate.view()
        self._estimate_view.flags.writeable = False
        self._x_last = np.zeros(model.nx)
        self._has_last = False
        self._predicted = np.zeros(model.nx)
        self._heading = -1 if model.heading_index is None else model.heading_index
        self._x = np.zeros(model.nx)
        self._u_prev = self.core.qp.u_prev  # the core's: its preparation copies nothing
        self._u_read = np.zeros(model.nu)
        self._output = np.zeros(model.nu)
        self._output_view = self._output.view()
        self._output_view.flags.writeable = False
        self._first_input_buffers = K.BufferTable(
            K.FIRST_INPUT_BUFFERS, self.core.qp.w, self.core.input_lower, self.core.input_upper,
            self._u_prev, self.core.rate_step, self._output,
        )

    @property
    def info(self) -> StepInfo:
        """Step information of the last step (updated in place)."""
        return self.core.info

    @property
    def prediction(self) -> np.ndarray:
        """Predicted states of the last step, shape (N+1, nx).

        Headings are on the branch nearest zero: add ``core.heading_offset`` for the
        caller's.
        """
        return self.core.x_solution

    @property
    def disturbance(self) -> np.ndarray:
        """The disturbance estimate d, shape (nx,) [state units per sample], read-only.

        The filtered one-step prediction error ``x_k - f(x_{k-1}, u_{k-1})`` (see
        ``TrackerSettings.disturbance_time_constant``) after the last :meth:`feedback`;
        the next preparation predicts with ``f(x, u) + d``. Zeros without an estimate.
        """
        return self._estimate_view

    def reset(self) -> None:
        """Forget the previous solution, the last input and the disturbance estimate."""
        self.core.reset()
        self._output[:] = 0.0
        self._estimate[:] = 0.0
        self.core.disturbance[:] = 0.0
        self._has_last = False

    def step(
        self, eta: np.ndarray, eta_plan: np.ndarray, nu_prev: np.ndarray | None = None
    ) -> np.ndarray:
        """Track ``eta_plan`` from state ``eta``; return the input to apply.

        :meth:`prepare` then :meth:`feedback`.

        Parameters
        ----------
        eta : ndarray, shape (nx,)
            Measured state ([x, y, psi] [m, m, rad] for the kinematic model).
        eta_plan : ndarray, shape (N+1, nx)
            Trajectory to follow in the model's state layout; row k is the target at
            t + k dt (row 0 is ignored; only the pose entries are weighted).
        nu_prev : ndarray, shape (nu,), optional
            Input applied in the previous sample; defaults to this tracker's last output.

        Returns
        -------
        ndarray, shape (nu,)
            The input ([u, v, r] [m/s, m/s, rad/s] for the kinematic model), inside
            the box and the rate bounds (from ``nu_prev``). A read-only view of a
            buffer the next call overwrites: copy it to keep it.

        Raises
        ------
        ValueError
            If ``eta`` or ``nu_prev`` has the wrong size or a non-finite entry, or
            ``eta_plan`` has the wrong shape or a non-finite entry.
        """
        read_state(eta, self._x)  # refused before the preparation changes any state
        self.prepare(eta_plan, nu_prev)
        return self._feedback_checked(self._x)

    def prepare(self, eta_plan: np.ndarray, nu_prev: np.ndarray | None = None,
                plan_follows: bool = False) -> None:
        """The preparation phase: set the trajectory and linearise (no measurement needed).

        Assumes the vehicle is near the state the previous step predicted for now.

        Parameters
        ----------
        eta_plan : ndarray, shape (N+1, nx)
            Trajectory to follow (see :meth:`step`).
        nu_prev : ndarray, shape (nu,), optional
            Input applied in the previous sample; defaults to this tracker's last output.
        plan_follows : bool, optional
            :meth:`update_plan` will be called before :meth:`feedback`: the QP's linear
            term, which the new plan rewrites, is then left to it rather than computed
            twice (the QP is the same to the bit). :meth:`feedback` raises
            ``RuntimeError`` until it has been called.

        Raises
        ------
        ValueError
            If ``eta_plan`` has the wrong shape or a non-finite entry, or ``nu_prev``
            the wrong size or a non-finite entry.
        """
        if nu_prev is None:
            u_prev = self._output
        else:
            # checked aside: a refused input must not reach the core's (the last feedback's)
            u_prev = read_vector(nu_prev, self._u_read, "nu_prev", str(list(self.model.input_names)))
        self._read_plan(eta_plan)
        self._prepare_checked(u_prev, plan_follows)

    def update_plan(self, eta_plan: np.ndarray) -> None:
        """Replace the trajectory to follow between :meth:`prepare` and :meth:`feedback`.

        The trajectory enters the tracker's QP through its linear term alone (the
        tracking residuals are linear in it), so a plan that arrives after the
        preparation costs a gradient refresh, not a second preparation; the QP is the
        one :meth:`prepare` with this plan would have made, to the last bit. Prepare
        with the last plan while waiting, then call this and :meth:`feedback`. With
        ``SolverSettings.advanced_step`` the advanced step is made here with the new
        plan (after ``plan_follows=True``), or made anew: then this call prepares the
        whole QP again, as :meth:`prepare` would.

        Parameters
        ----------
        eta_plan : ndarray, shape (N+1, nx)
            Trajectory to follow (see :meth:`step`).

        Raises
        ------
        ValueError
            If ``eta_plan`` has the wrong shape or a non-finite entry.
        """
        self._read_plan(eta_plan)
        self._refresh_plan()

    def feedback(self, eta: np.ndarray) -> np.ndarray:
        """The feedback phase: solve from the measured state.

        Parameters
        ----------
        eta : ndarray, shape (nx,)
            Measured state.

        Returns
        -------
        ndarray, shape (nu,)
            As :meth:`step`.

        Raises
        ------
        ValueError
            If ``eta`` has the wrong size or a non-finite entry.
        RuntimeError
            If :meth:`prepare` was not called since the last feedback, or was called
            with ``plan_follows`` and :meth:`update_plan` was not.
        """
        read_state(eta, self._x)
        return self._feedback_checked(self._x)

    def _read_plan(self, eta_plan: np.ndarray) -> None:
        """Check ``eta_plan`` into ``cost.reference`` (left unchanged if it is refused)."""
        if np.shape(eta_plan) != self.cost.reference.shape:
            raise ValueError(
                f"eta_plan: expected shape {self.cost.reference.shape}, got {np.shape(eta_plan)}"
            )
        try:
            values = np.asarray(eta_plan, dtype=float).reshape(-1)
        except (TypeError, ValueError, OverflowError) as error:  # a string, a complex, 10**400
            raise ValueError(f"eta_plan: expected real numbers ({error})") from None
        if not K.all_finite(values):
            raise ValueError("eta_plan: expected finite numbers")
        self.cost.reference[:] = eta_plan

    def _refresh_plan(self) -> None:
        """Take ``cost.reference``, changed since the preparation, into the prepared QP."""
        self.core.refresh_gradient(self.cost)

    def _prepare_checked(self, u_prev: np.ndarray, plan_follows: bool = False) -> None:
        """:meth:`prepare` with ``cost.reference`` filled and ``u_prev`` checked."""
        if u_prev is not self._u_prev:
            self._u_prev[:] = u_prev
        if self._gain > 0.0:
            self.core.disturbance[:] = self._estimate
        self.core.prepare(self.cost, self._u_prev, plan_follows)

    def _feedback_checked(self, x: np.ndarray) -> np.ndarray:
        """:meth:`feedback` on a checked state."""
        core = self.core
        if self._gain > 0.0:
            # the input prepared with is the one applied since the last measurement
            if self._has_last:
                K.estimate_disturbance(self.model.kernel_functions, self._x_last,
                                       self._u_prev, core.dt, x, self._heading, self._gain,
                                       self._estimate, self._predicted)
            self._x_last[:] = x
            self._has_last = True
        core.feedback(x, self.cost)
        return self._clip()

    def _clip(self) -> np.ndarray:
        """The input out of the core's solution (after its feedback)."""
        # iterative solvers meet bounds only to their tolerance: clip into the rate band and the box
        K.first_input_bound(self._first_input_buffers.addresses)
        return self._output_view
