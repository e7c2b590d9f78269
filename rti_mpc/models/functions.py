"""A model's compiled functions as the kernels take them: their entry points in one array.

A first-class function (numba's ``FunctionType``) passed from Python into a kernel
is unboxed through Python calls each time: about 1.5 us as a one-element typed list,
tens of microseconds as a bare ``njit`` function. Its value inside compiled code is
a small struct of entry points, though, and those are plain integers: an int64 array
of them crosses into a kernel as any array does (tens of nanoseconds), and the
kernels rebuild the very same function values from it (``rti_mpc._kernels.dynamics``).

The array, ``Model.kernel_functions`` (6,): slots 0 and 1 hold the dynamics' C wrapper
and numba entry point, 2 and 3 the Jacobians', 4 and 5 the optional linearisation's
(zeros without one). Its decoding lives in the kernels' own file on purpose: numba's
cache checks a kernel against its own source file only, so a change of this layout, or
of the signatures below (the kernels' function types), must edit both files, which
renews both caches. The addresses belong to this process
and to the compiled code the Model holds (``Model`` refuses to be pickled); they are
read at run time, never written into numba's cache.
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
ENTRY_POINTS = 6
"""Length of ``Model.kernel_functions``."""


@intrinsic
def _entry_points(typingctx, function):
    """(C wrapper address, numba entry address) of a first-class function value."""
    if not isinstance(function, types.FunctionType):
        return None

    def codegen(context, builder, signature, args):
        value = cgutils.create_struct_proxy(function)(context, builder, value=args[0])
        integer = context.get_value_type(types.int64)
        return context.make_tuple(builder, signature.return_type, (
            builder.ptrtoint(value.c_addr, integer), builder.ptrtoint(value.jit_addr, integer)))

    return types.UniTuple(types.int64, 2)(function), codegen


# numba casts an njit function passed for a FunctionType parameter to that type's value
@njit(types.int64[::1](DYNAMICS_TYPE, JACOBIANS_TYPE), cache=True)
def entry_points(dynamics, jacobians):  # pragma: no cover - compiled
    """The entry points of a model's dynamics and Jacobians, int64 (ENTRY_POINTS,).

    The linearisation's slots are zeros (:func:`add_linearisation` fills them).
    """
    out = np.zeros(ENTRY_POINTS, dtype=np.int64)
    out[0], out[1] = _entry_points(dynamics)
    out[2], out[3] = _entry_points(jacobians)
    return out


@njit(types.void(types.int64[::1], LINEARISATION_TYPE), cache=True)
def add_linearisation(points, linearisation):  # pragma: no cover - compiled
    """Write the entry points of a model's ``linearisation`` into ``points``."""
    points[4], points[5] = _entry_points(linearisation)
