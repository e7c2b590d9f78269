"""The model description shared by every layer and backend."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba.core.registry import CPUDispatcher

from .functions import (
    DYNAMICS_SIGNATURE,
    JACOBIANS_SIGNATURE,
    LINEARISATION_SIGNATURE,
    add_linearisation,
    entry_points,
)

__all__ = ["Model", "check_jacobians", "DYNAMICS_SIGNATURE", "JACOBIANS_SIGNATURE",
           "LINEARISATION_SIGNATURE"]


def _compiled(function: Any, signature: Any, name: str) -> Any:
    """``function`` compiled for ``signature``: its compile result, which owns the code.

    A ``ValueError`` names the Model field whose function is no njit function or does
    not compile for the signature.
    """
    if not isinstance(function, CPUDispatcher):
        raise ValueError(f"Model.{name}: expected a numba.njit function, got {type(function).__name__}")
    try:
        if tuple(signature.args) not in function.overloads:
            function.compile(signature.args)
        result = function.overloads[tuple(signature.args)]
    except Exception as error:  # numba raises many types; report which function failed
        raise ValueError(
            f"Model.{name}: cannot compile for the signature {signature} ({error}); "
            "write it without a signature, or with exactly this one"
        ) from error
    if result.signature.return_type != signature.return_type:
        # the kernels call it as returning nothing: it must write its outputs in place
        raise ValueError(
            f"Model.{name}: expected a function that returns nothing (it writes into its "
            f"output arrays), got one returning {result.signature.return_type}"
        )
    return result


def _names(owner: str, value: Any, count: int) -> tuple[str, ...]:
    if not isinstance(value, (tuple, list)) or not all(isinstance(v, str) for v in value):
        raise ValueError(f"Model.{owner}: expected a sequence of strings, got {value!r}")
    if len(value) != count:
        raise ValueError(f"Model.{owner}: expected {count} names, got {len(value)}")
    return tuple(value)


def _bounds(owner: str, value: Any, count: int) -> tuple[float, ...]:
    array = np.asarray(value, dtype=float) if not isinstance(value, str) else None
    if array is None or array.shape != (count,) or np.isnan(array).any():
        raise ValueError(f"Model.{owner}: expected {count} numbers, got {value!r}")
    return tuple(float(v) for v in array)


def _pattern(owner: str, value: Any, shape: tuple[int, int]) -> np.ndarray:
    if value is None:
        pattern = np.ones(shape, dtype=np.bool_)
    else:
        pattern = np.asarray(value, dtype=np.bool_)
        if pattern.shape != shape:
            raise ValueError(f"Model.{owner}: expected shape {shape}, got {pattern.shape}")
    pattern.flags.writeable = False
    return pattern


@dataclass(frozen=True, eq=False)
class Model:
    """A discrete-time vehicle model: sizes, names, bounds and two (or three) numba functions.

    Parameters
    ----------
    name : str
        Short name, e.g. ``"kinematic"``.
    state_names, state_units : sequence of str, length nx
        Names and units of the states, e.g. ``("x", "y", "psi")``, ``("m", "m", "rad")``.
    input_names, input_units : sequence of str, length nu
        Names and units of the inputs.
    input_lower, input_upper : sequence of float, length nu
        Box on the inputs (asymmetric allowed; ``-inf``/``inf`` for none), lower <= upper.
    dynamics : numba function
        ``dynamics(x, u, dt, x_next)`` with x (nx,), u (nu,) float64 arrays and dt [s]:
        writes the state one sample later into ``x_next`` (nx,). Compiled for
        :data:`DYNAMICS_SIGNATURE`.
    jacobians : numba function
        ``jacobians(x, u, dt, A, B)``: writes ``d x_next / d x`` into A (nx, nx) and
        ``d x_next / d u`` into B (nx, nu). Every entry must be written (the arrays are
        not cleared in between). Compiled for :data:`JACOBIANS_SIGNATURE`.
    linearisation : numba function, optional
        ``linearisation(x, u, dt, x_next, A, B)``: what ``dynamics`` and ``jacobians``
        write, in one call (the same numbers: :func:`check_jacobians` counts any
        difference). For a model whose Jacobians compute the step on the way, as an RK4
        step's chain rule does: the kernels then call it at every stage instead of the
        two (the built-in Fossen models' saves a fifth of each stage's linearisation).
        Compiled for :data:`LINEARISATION_SIGNATURE`.
    position_indices : tuple of 2 int
        Which states are the inertial position (x, y) [m]: obstacles act on them.
    heading_index : int or None
        Which state is the heading [rad] (errors to it are wrapped; the core keeps it
        on the branch nearest zero), ``None`` if the model has none.
    speed_indices : tuple of 2 int
        The body-frame surge and sway speeds [m/s] the obstacle potential taxes, as
        indices into a stage's local vector ``[x_k, u_{k-1}]`` (nx + nu entries): an
        input ``i`` is ``nx + i``, a state ``i`` is ``i``; ``None`` for a speed the model
        does not have (a unicycle has no sway).
    a_pattern, b_pattern : array_like of bool, shapes (nx, nx), (nx, nu), optional
        Where the Jacobians can be non-zero (default: everywhere). The sparse backend
        keeps only these entries; :func:`check_jacobians` checks the rest stay zero.

    Notes
    -----
    Write the functions with ``@numba.njit(cache=True)``, with their signature
    (:data:`DYNAMICS_SIGNATURE` ...) or none (the Model compiles them for it);
    ``examples/custom_model.py`` is a complete example. Check
    them with :func:`check_jacobians` before use. A Model cannot be pickled (its
    ``kernel_functions`` are addresses in this process) and copies as itself.
    """

    name: str
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    input_names: tuple[str, ...]
    input_units: tuple[str, ...]
    input_lower: tuple[float, ...]
    input_upper: tuple[float, ...]
    dynamics: Any
    jacobians: Any
    position_indices: tuple[int, int] = (0, 1)
    heading_index: int | None = 2
    speed_indices: tuple[int | None, int | None] = (3, 4)
    a_pattern: Any = None
    b_pattern: Any = None
    linearisation: Any = None
    _kernel_functions: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Model.name: expected a non-empty string, got {self.name!r}")
        if not isinstance(self.state_names, (tuple, list)) or not self.state_names:
            raise ValueError(f"Model.state_names: expected state names, got {self.state_names!r}")
        nx = len(self.state_names)
        if not isinstance(self.input_names, (tuple, list)) or not self.input_names:
            raise ValueError(f"Model.input_names: expected input names, got {self.input_names!r}")
        nu = len(self.input_names)
        set_ = object.__setattr__
        set_(self, "state_names", _names("state_names", self.state_names, nx))
        set_(self, "state_units", _names("state_units", self.state_units, nx))
        set_(self, "input_names", _names("input_names", self.input_names, nu))
        set_(self, "input_units", _names("input_units", self.input_units, nu))
        set_(self, "input_lower", _bounds("input_lower", self.input_lower, nu))
        set_(self, "input_upper", _bounds("input_upper", self.input_upper, nu))
        for i, (lo, hi) in enumerate(zip(self.input_lower, self.input_upper)):
            if lo > hi or lo == math.inf or hi == -math.inf:
                raise ValueError(
                    f"Model.input_lower: expected input_lower <= input_upper for "
                    f"{self.input_names[i]}, got [{lo}, {hi}]"
                )
        set_(self, "position_indices", self._indices("position_indices", self.position_indices, nx))
        if self.heading_index is not None:
            self._indices("heading_index", (self.heading_index,), nx)
            set_(self, "heading_index", int(self.heading_index))
        speeds = self.speed_indices
        if not isinstance(speeds, (tuple, list)) or len(speeds) != 2:
            raise ValueError(f"Model.speed_indices: expected two indices, got {speeds!r}")
        given = tuple(v for v in speeds if v is not None)
        self._indices("speed_indices", given, nx + nu)
        set_(self, "speed_indices", tuple(-1 if v is None else int(v) for v in speeds))
        set_(self, "a_pattern", _pattern("a_pattern", self.a_pattern, (nx, nx)))
        set_(self, "b_pattern", _pattern("b_pattern", self.b_pattern, (nx, nu)))
        compiled = [_compiled(self.dynamics, DYNAMICS_SIGNATURE, "dynamics"),
                    _compiled(self.jacobians, JACOBIANS_SIGNATURE, "jacobians")]
        if self.linearisation is not None:
            compiled.append(_compiled(self.linearisation, LINEARISATION_SIGNATURE, "linearisation"))
        # the kernels call into this code by address: the model keeps it (an attribute,
        # not a field: dataclasses.asdict would try to copy it)
        set_(self, "_compiled", tuple(compiled))
        points = entry_points(self.dynamics, self.jacobians)
        if self.linearisation is not None:
            add_linearisation(points, self.linearisation)
        points.flags.writeable = False
        set_(self, "_kernel_functions", points)

    @staticmethod
    def _indices(owner: str, value: Any, limit: int) -> tuple[int, ...]:
        if not isinstance(value, (tuple, list)) or not all(
            isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in value
        ):
            raise ValueError(f"Model.{owner}: expected integer indices, got {value!r}")
        if not all(0 <= v < limit for v in value):
            raise ValueError(f"Model.{owner}: expected indices in [0, {limit}), got {value!r}")
        return tuple(int(v) for v in value)

    @property
    def nx(self) -> int:
        """Number of states."""
        return len(self.state_names)

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return len(self.input_names)

    @property
    def lower(self) -> np.ndarray:
        """Input lower bounds, shape (nu,) (a new array)."""
        return np.array(self.input_lower)

    @property
    def upper(self) -> np.ndarray:
        """Input upper bounds, shape (nu,) (a new array)."""
        return np.array(self.input_upper)

    @property
    def kernel_functions(self) -> np.ndarray:
        """The model's functions as the kernels take them, int64 (6,), read-only.

        Their compiled entry points (:mod:`rti_mpc.models.functions`): the dynamics',
        the Jacobians' and the linearisation's (zeros without one), valid in this
        process while this model lives. Read-only is part of the kernels' compiled
        signature: a writeable copy would compile every kernel once more.
        """
        return self._kernel_functions

    def __reduce__(self) -> Any:
        raise TypeError(
            f"Model {self.name!r} cannot be pickled: its kernel_functions are addresses in "
            "this process; build the model where it runs (from the scenario file, or "
            "rti_mpc.models.preset)"
        )

    def __copy__(self) -> "Model":
        return self  # immutable, and its code is shared anyway

    def __deepcopy__(self, memo: dict) -> "Model":
        return self

    def _point(self, x: Any, u: Any) -> tuple[np.ndarray, np.ndarray]:
        # writable contiguous float64 copies, as the compiled signatures need
        x = np.array(x, dtype=float)
        u = np.array(u, dtype=float)
        if x.shape != (self.nx,) or u.shape != (self.nu,):
            raise ValueError(
                f"x, u: expected shapes ({self.nx},) and ({self.nu},), got {x.shape} and {u.shape}"
            )
        return x, u

    def step(self, x: Any, u: Any, dt: float) -> np.ndarray:
        """The state one sample after ``x`` under input ``u``.

        Parameters
        ----------
        x : array_like, shape (nx,)
            State.
        u : array_like, shape (nu,)
            Input.
        dt : float
            Sample time [s].

        Returns
        -------
        ndarray, shape (nx,)
            A new array.
        """
        x, u = self._point(x, u)
        out = np.empty(self.nx)
        self.dynamics(x, u, float(dt), out)
        return out

    def linearise(self, x: Any, u: Any, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The Jacobians of :meth:`step` at ``x``, ``u``.

        Parameters
        ----------
        x : array_like, shape (nx,)
            State.
        u : array_like, shape (nu,)
            Input.
        dt : float
            Sample time [s].

        Returns
        -------
        A : ndarray, shape (nx, nx)
            d x_next / d x (a new array).
        B : ndarray, shape (nx, nu)
            d x_next / d u (a new array).
        """
        x, u = self._point(x, u)
        A = np.full((self.nx, self.nx), np.nan)
        B = np.full((self.nx, self.nu), np.nan)
        self.jacobians(x, u, float(dt), A, B)
        return A, B


def check_jacobians(
    model: Model, x: Any, u: Any, dt: float, step: float = 1e-6
) -> float:
    """Largest difference between a model's Jacobians and central differences of its dynamics.

    Parameters
    ----------
    model : Model
        The model to check.
    x : array_like, shape (nx,)
        State to linearise at.
    u : array_like, shape (nu,)
        Input to linearise at.
    dt : float
        Sample time [s].
    step : float, optional
        Finite-difference step, relative to ``max(1, |value|)`` of each entry.

    Returns
    -------
    float
        ``max |J - J_fd|`` over every entry of A and B, also counting any non-zero
        outside the model's ``a_pattern``/``b_pattern`` and any NaN (as ``inf``), and,
        for a model with a ``linearisation``, its largest difference from what
        ``dynamics`` and ``jacobians`` write.
        With smooth dynamics expect about ``step**2`` times the third derivative;
        ``1e-6`` or less means the Jacobians match.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    A, B = model.linearise(x, u, dt)
    if not (np.isfinite(A).all() and np.isfinite(B).all()):
        return math.inf
    worst = 0.0
    if model.linearisation is not None:
        xc, uc = model._point(x, u)
        fused = (np.full(model.nx, np.nan), np.full_like(A, np.nan), np.full_like(B, np.nan))
        model.linearisation(xc, uc, float(dt), *fused)
        for got, expected in zip(fused, (model.step(x, u, dt), A, B)):
            difference = np.abs(got - expected)
            worst = max(worst, float(difference.max()) if np.isfinite(difference).all()
                        else math.inf)
    for matrix, pattern, base, wrt_state in ((A, model.a_pattern, x, True),
                                             (B, model.b_pattern, u, False)):
        for i in range(base.shape[0]):
            h = step * max(1.0, abs(base[i]))
            plus, minus = base.copy(), base.copy()
            plus[i] += h
            minus[i] -= h
            if wrt_state:
                column = (model.step(plus, u, dt) - model.step(minus, u, dt)) / (2.0 * h)
            else:
                column = (model.step(x, plus, dt) - model.step(x, minus, dt)) / (2.0 * h)
            worst = max(worst, float(np.max(np.abs(matrix[:, i] - column))))
        outside = np.abs(matrix[~pattern])
        if outside.size:
            worst = max(worst, float(outside.max()) * math.inf if outside.max() > 0 else 0.0)
    return worst
