"""A simulated vehicle separate from the MPC's prediction model.

:class:`DynamicPlant` steps the full nonlinear 3-DOF maneuvering model of
:mod:`rti_mpc.models.fossen` (the same one copy of the equations) with RK4 at a
finer step than the controller's, through what the prediction model leaves out:
saturation of the commands at the actuators' limits, first-order actuator lags, and
a constant ocean current acting on the velocity relative to the water (Fossen's
``nu_r = nu - nu_c``: damping, lift, Coriolis and the rudder see the relative
velocity, the position moves with the velocity over ground). The rigid-body Coriolis
term also takes the relative velocity and the current's rotation in the body frame is
left out, as in Fossen's otter.py: exact with no current or no yaw rate, close otherwise.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .models.base import Model
from .models.fossen import FossenParameters, fossen_parameters, integrate, pack_parameters
from .validation import count, non_negative, positive, real, real_items, vector

__all__ = ["DynamicPlant"]


class DynamicPlant:
    """The nonlinear 3-DOF vehicle with actuator saturation, lags and a current.

    Parameters
    ----------
    model : str, FossenParameters or Model
        A preset name (``rti_mpc.models.PRESETS``), parameters, or a model made by
        ``rti_mpc.models.preset`` / ``fossen3dof_model`` (its vehicle is simulated,
        its actuator lags too unless ``lags`` is given).
    substeps : int
        RK4 steps per :meth:`step` call (>= 1); the plant's step is ``dt / substeps``.
    lags : sequence of float, length nf, optional
        First-order time constants [s] of the actuators, ``>= 0`` (0: that input acts
        at once). Default: the model's own lags, else none.
    current : tuple of 2 float
        ``(speed, direction)``: a constant ocean current [m/s] flowing towards the
        inertial direction [rad] (0 along +x, pi/2 along +y), speed >= 0.

    Notes
    -----
    The plant's state is the vehicle's ``[x, y, psi, u, v, r]``; the actuators'
    states live in the plant (:attr:`actuators`, set by :meth:`reset`). Commands
    outside ``[input_lower, input_upper]`` are clipped before the lag, so the actual
    forces stay inside the box too.
    """

    def __init__(self, model: Any, substeps: int = 10, lags: Any = None,
                 current: Any = (0.0, 0.0)) -> None:
        if not isinstance(model, (str, FossenParameters, Model)):
            raise ValueError("DynamicPlant.model: expected a preset name, FossenParameters "
                             f"or a Model, got {model!r}")
        try:
            params, model_lags = fossen_parameters(model)
        except ValueError as error:
            raise ValueError(f"DynamicPlant.model: {error}") from None
        self.params: FossenParameters = params
        self.substeps = count("DynamicPlant.substeps", substeps, 1)
        if lags is None:
            lags = model_lags if model_lags is not None else (0.0,) * params.nf
        self.lags: tuple[float, ...] = vector("DynamicPlant.lags", lags, params.nf)
        items = real_items(current, 2)
        if items is None:
            raise ValueError(f"DynamicPlant.current: expected (speed, direction), got {current!r}")
        speed = non_negative("DynamicPlant.current", items[0])
        direction = real("DynamicPlant.current", items[1])
        self.current: tuple[float, float] = (speed, direction)
        self._current_xy = (speed * math.cos(direction), speed * math.sin(direction))
        # always the lagged form: a zero time constant makes that input act at once
        self._p = pack_parameters(params, self.lags)
        self._lower = np.array(params.input_lower)
        self._upper = np.array(params.input_upper)
        self._augmented = np.zeros(6 + params.nf)
        self._out = np.zeros(6 + params.nf)
        self.applied = np.zeros(params.nf)
        """The last command after saturation, shape (nf,)."""
        self.reset()

    @property
    def nf(self) -> int:
        """Number of inputs."""
        return self.params.nf

    @property
    def actuators(self) -> np.ndarray:
        """The forces the actuators deliver now, shape (nf,) (a new array)."""
        return self._augmented[6:].copy()

    def reset(self, actuators: Any = None) -> None:
        """Set the actuators' states (default: zero, clipped into the input box).

        Parameters
        ----------
        actuators : array_like, shape (nf,), optional
            The actuators' initial outputs, in the model's input units.
        """
        if actuators is None:
            value = np.clip(np.zeros(self.nf), self._lower, self._upper)
        else:
            items = real_items(actuators, self.nf)
            if items is None or not all(math.isfinite(v) for v in items):
                raise ValueError(f"DynamicPlant.reset: expected {self.nf} finite numbers, "
                                 f"got {actuators!r}")
            value = np.clip(np.array(items), self._lower, self._upper)
        self._augmented[6:] = value
        self.applied = value.copy()

    def step(self, x: Any, f: Any, dt: float) -> np.ndarray:
        """The vehicle's state ``dt`` after ``x`` under the command ``f`` (held over dt).

        Parameters
        ----------
        x : array_like, shape (6,)
            ``[x, y, psi, u, v, r]`` [m, m, rad, m/s, m/s, rad/s].
        f : array_like, shape (nf,)
            The commanded inputs, in the model's units; clipped to its bounds.
        dt : float
            Duration [s], > 0.

        Returns
        -------
        ndarray, shape (6,)
            A new array; :attr:`actuators` then holds the actuators' outputs at its end.
        """
        state = real_items(x, 6)
        if state is None or not all(math.isfinite(v) for v in state):
            raise ValueError(f"DynamicPlant.step: x: expected 6 finite numbers, got {x!r}")
        command = real_items(f, self.nf)
        if command is None or not all(math.isfinite(v) for v in command):
            raise ValueError(f"DynamicPlant.step: f: expected {self.nf} finite numbers, got {f!r}")
        dt = positive("DynamicPlant.step: dt", dt)
        applied = np.clip(np.array(command), self._lower, self._upper)
        self._augmented[:6] = state
        integrate(self._p, self._augmented, applied, dt, self.substeps,
                  self._current_xy[0], self._current_xy[1], self._out)
        self._augmented[:] = self._out
        # an input without lag acts at once: its actuator state is the command
        for j, tau in enumerate(self.lags):
            if tau == 0.0:
                self._augmented[6 + j] = applied[j]
        self.applied = applied
        return self._out[:6].copy()
