"""A model's compiled functions as the kernels take them: their entry points in one array.

A first-class function (numba's ``FunctionType``) passed from Python into a kernel
is unboxed through Python calls each time: about 1.5 us as a one-element typed list,
tens of microseconds as a bare ``njit`` function. Its value inside compiled code is
a small struct of entry points, though, and those are plain integers: an int64 array
of them crosses into a kernel as any array does (tens of nanoseconds), and
:func:`dynamics_of` / :func:`jacobians_of` rebuild the very same function values
from it inside the kernel. The addresses are read from the typed lists
:class:`~rti_mpc.models.base.Model` makes, once, and stay valid while the model (which
holds those lists and the functions) lives; they point at code, so they are never
written into numba's cache (kernels read them at run time).
"""

from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

_VECTOR = types.float64[::1]
_MATRIX = types.float64[:, ::1]
DYNAMICS_SIGNATURE = types.void(_VECTOR, _VECTOR, types.float64, _VECTOR)
"""``dynamics(x, u, dt, x_next)``: writes the state after one sample into ``x_next``."""
JACOBIANS_SIGNATURE = types.void(_VECTOR, _VECTOR, types.float64, _MATRIX, _MATRIX)
"""``jacobians(x, u, dt, A, B)``: writes d x_next / d x into ``A`` and d x_next / d u into ``B``."""
LINEARISATION_SIGNATURE = types.void(_VECTOR, _VECTOR, types.float64, _VECTOR, _MATRIX, _MATRIX)
"""``linearisation(x, u, dt, x_next, A, B)``: both of the above in one call."""
DYNAMICS_TYPE = types.FunctionType(DYNAMICS_SIGNATURE)
JACOBIANS_TYPE = types.FunctionType(JACOBIANS_SIGNATURE)
LINEARISATION_TYPE = types.FunctionType(LINEARISATION_SIGNATURE)
_ADDRESS = types.int64


@intrinsic
def _entry_points(typingctx, function):
    """(C wrapper address, numba entry address) of a first-class function value."""
    if not isinstance(function, types.FunctionType):
        return None

    def codegen(context, builder, signature, args):
        value = cgutils.create_struct_proxy(function)(context, builder, value=args[0])
        integer = context.get_value_type(_ADDRESS)
        return context.make_tuple(builder, signature.return_type, (
            builder.ptrtoint(value.c_addr, integer), builder.ptrtoint(value.jit_addr, integer)))

    return types.UniTuple(_ADDRESS, 2)(function), codegen


def _function_from(function_type):
    @intrinsic
    def build(typingctx, c_address, jit_address):
        """The first-class function value with these entry points (no Python object)."""
        def codegen(context, builder, signature, args):
            value = cgutils.create_struct_proxy(function_type)(context, builder)
            pointer = context.get_value_type(types.voidptr)
            value.c_addr = builder.inttoptr(args[0], pointer)
            # calls go through the numba entry point, which is never null here, so the
            # Python object (used only without one, or to box the value) is not needed
            value.py_addr = cgutils.get_null_value(pointer)
            value.jit_addr = builder.inttoptr(args[1], pointer)
            return value._getvalue()

        return function_type(_ADDRESS, _ADDRESS), codegen

    return build


_dynamics_from = _function_from(DYNAMICS_TYPE)
_jacobians_from = _function_from(JACOBIANS_TYPE)
_linearisation_from = _function_from(LINEARISATION_TYPE)


@njit(cache=True, inline="always")
def dynamics_of(functions):  # pragma: no cover - compiled
    """The model's ``dynamics`` from its kernel functions array (see :func:`entry_points`)."""
    return _dynamics_from(functions[0], functions[1])


@njit(cache=True, inline="always")
def jacobians_of(functions):  # pragma: no cover - compiled
    """The model's ``jacobians`` from its kernel functions array (see :func:`entry_points`)."""
    return _jacobians_from(functions[2], functions[3])


@njit(cache=True, inline="always")
def linearisation_of(functions):  # pragma: no cover - compiled
    """The model's ``linearisation``: call it only where :func:`has_linearisation` says so."""
    return _linearisation_from(functions[4], functions[5])


@njit(cache=True, inline="always")
def has_linearisation(functions):  # pragma: no cover - compiled
    """Whether the model has a ``linearisation`` (else its entry points are zeros)."""
    return functions[5] != 0


@njit(types.int64[::1](types.ListType(DYNAMICS_TYPE), types.ListType(JACOBIANS_TYPE)),
      cache=True)
def entry_points(dynamics, jacobians):  # pragma: no cover - compiled
    """The entry points of both functions, int64 (6,): dynamics' two, then the Jacobians'.

    ``dynamics`` and ``jacobians`` are one-element typed lists of the model's functions.
    The last two, a ``linearisation``'s (:func:`add_linearisation`), are zeros.
    """
    out = np.zeros(6, dtype=np.int64)
    out[0], out[1] = _entry_points(dynamics[0])
    out[2], out[3] = _entry_points(jacobians[0])
    return out


@njit(types.void(types.int64[::1], types.ListType(LINEARISATION_TYPE)), cache=True)
def add_linearisation(points, linearisation):  # pragma: no cover - compiled
    """Write the entry points of a one-element typed list's ``linearisation`` into ``points``."""
    points[4], points[5] = _entry_points(linearisation[0])
