"""A call site's fixed buffers as one int64 table: a kernel call unboxes one array, not thirty.

Numba unboxes every array argument of a call from Python on its own (40-190 ns each,
depending on the machine's sitting): a kernel of 20-36 buffers spends most of its call
there, far more than it computes on the kinematic model's horizon. The buffers of the
hot path are preallocated and never replaced, so their addresses and shapes are fixed:
a :class:`BufferTable` writes them once into an int64 array, and the kernels' bound
entry points (``*_bound`` beside each kernel) rebuild the very same arrays from it
(:func:`floats1` .. :func:`flags1`: no copy, writes land in the caller's buffers).

What keeps this safe: the table holds a reference to every array (none can be freed
while a kernel may read it), accepts only writable, C-contiguous arrays of the declared
dtype and dimension (the views are rebuilt C-ordered and writable), checks each against
the layout its kernel declares beside it (a string such as ``"f2 f2 f3 b1"``), and
carries the layout's fingerprint, which each bound entry point checks before it reads a
row (a table of another layout raises ``ValueError``). Rebinding an attribute
that a table holds (``obj.buffer = np.zeros(...)``) would leave the kernel writing to
the old array: the hot path's buffers are written in place only (``buffer[:] = ...``).

A bound entry point never returns a view: the views' memory is the table's arrays', which
nothing in compiled code keeps alive. The decoding below is inlined into each bound entry
point; numba's cache checks a function against its own source file only, so a change here
must also touch the files of the bound entry points (``costs``, ``condense``,
``dynamics``, ``phases``, ``box_qp``, ``soft_qp``, ``sparse``) to renew their caches.
"""

from __future__ import annotations

import zlib
from typing import Any

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic
from numba.np.arrayobj import populate_array

__all__ = ["BufferTable", "check_layout", "layout_id", "floats1", "floats2", "floats3", "flags1",
           "integers1", "integers2", "integers3", "int32s1"]

# kind code -> (dtype, ndim)
_KINDS = {
    "f1": (np.float64, 1), "f2": (np.float64, 2), "f3": (np.float64, 3),
    "b1": (np.bool_, 1), "i1": (np.int64, 1), "i2": (np.int64, 2), "i3": (np.int64, 3),
    "j1": (np.int32, 1),
}


class BufferTable:
    """Addresses and shapes of a kernel's buffers, checked against the kernel's layout.

    Parameters
    ----------
    layout : str
        One kind per buffer, separated by spaces: ``f1``/``f2``/``f3`` float64 of 1-3
        dimensions, ``b1`` bool vectors, ``i1``/``i2``/``i3`` int64 of 1-3 dimensions,
        ``j1`` int32 vectors (the kernel's ``*_BUFFERS`` constant).
    *arrays : ndarray
        The buffers, in the layout's order; each writable, C-contiguous, of its kind's
        dtype and dimension, and kept alive by the table.

    Attributes
    ----------
    addresses : ndarray, int64 (n + 1, 4), read-only
        Per buffer: its data address and its shape (unused dimensions 1); the last row
        holds the layout's :func:`layout_id` and ``n``, which each bound entry point
        checks (:func:`check_layout`). What the bound entry points take.

    Raises
    ------
    ValueError
        If the count, a dtype, a dimension or the memory order does not match the layout,
        or an array is read-only (the kernels' views of it would be writable).

    Notes
    -----
    A table cannot be copied or pickled (``TypeError``): a copy's addresses would still
    be the original arrays'.
    """

    __slots__ = ("addresses", "arrays")

    def __init__(self, layout: str, *arrays: np.ndarray) -> None:
        kinds = layout.split()
        if len(kinds) != len(arrays):
            raise ValueError(f"BufferTable: the layout names {len(kinds)} buffers, "
                             f"got {len(arrays)}")
        table = np.ones((len(arrays) + 1, 4), dtype=np.int64)
        for i, (kind, array) in enumerate(zip(kinds, arrays)):
            if kind not in _KINDS:
                raise ValueError(f"BufferTable: unknown kind {kind!r} (slot {i})")
            dtype, ndim = _KINDS[kind]
            if not isinstance(array, np.ndarray) or array.dtype != dtype or array.ndim != ndim:
                described = (f"{array.dtype} of {array.ndim} dimensions"
                             if isinstance(array, np.ndarray) else type(array).__name__)
                raise ValueError(f"BufferTable: slot {i} expected {np.dtype(dtype)} of {ndim} "
                                 f"dimensions ({kind}), got {described}")
            if not array.flags.c_contiguous:
                raise ValueError(f"BufferTable: slot {i} is not C-contiguous")
            if not array.flags.writeable:
                # the kernels' views are writable: a read-only array's guard would not hold
                raise ValueError(f"BufferTable: slot {i} is read-only")
            table[i, 0] = array.ctypes.data
            table[i, 1 : 1 + ndim] = array.shape
        table[-1, 0] = layout_id(layout)
        table[-1, 1] = len(arrays)
        table.flags.writeable = False
        self.addresses = table
        self.arrays = arrays

    def __reduce__(self) -> Any:
        # a copy's addresses would be the original arrays': its kernels would write there
        raise TypeError("BufferTable cannot be copied or pickled: its addresses are those "
                        "of its arrays in this process; build one for the copies instead")


def layout_id(layout: str) -> int:
    """A fingerprint of a layout string: a table's last row carries it, a kernel checks it."""
    return zlib.crc32(" ".join(layout.split()).encode()) & 0x7FFFFFFF


@njit(cache=True)
def check_layout(table, expected):  # pragma: no cover - compiled
    """Refuse a table of another layout (its rows would be read as this kernel's buffers)."""
    if table[table.shape[0] - 1, 0] != expected:
        raise ValueError("a buffer table of another layout")


def _view(dtype, ndim):
    """An intrinsic ``view(table, i)``: buffer ``i`` of ``table`` as a C-ordered ``ndim``-D array.

    Lowered straight to the array's structure (data pointer, shape, strides, no memory
    manager: the table's arrays own the memory), which compiles in a fraction of the time
    of ``numba.carray`` through an inlined helper at each of the many call sites.
    """
    array_type = types.Array(dtype, ndim, "C")

    @intrinsic
    def view(typingctx, table, index):
        if not (isinstance(table, types.Array) and table.dtype == types.int64
                and table.ndim == 2 and isinstance(index, types.Integer)):
            return None

        def codegen(context, builder, signature, args):
            table_type, index_type = signature.args
            rows = context.make_array(table_type)(context, builder, args[0])
            row = context.cast(builder, args[1], index_type, types.intp)
            shape = cgutils.unpack_tuple(builder, rows.shape)
            strides = cgutils.unpack_tuple(builder, rows.strides)

            def entry(column):
                pointer = cgutils.get_item_pointer2(
                    context, builder, data=rows.data, shape=shape, strides=strides,
                    layout=table_type.layout, inds=[row, context.get_constant(types.intp, column)])
                return builder.load(pointer)

            element = context.get_data_type(array_type.dtype)
            itemsize = context.get_constant(types.intp, context.get_abi_sizeof(element))
            dims = [entry(1 + k) for k in range(ndim)]
            steps, step = [], itemsize
            for dim in reversed(dims):  # C order
                steps.append(step)
                step = builder.mul(step, dim)
            steps.reverse()
            out = context.make_array(array_type)(context, builder)
            populate_array(out, data=builder.inttoptr(entry(0), element.as_pointer()), shape=dims,
                           strides=steps, itemsize=itemsize, meminfo=None)
            return out._getvalue()

        return array_type(table, index), codegen

    return view


floats1, floats2, floats3 = (_view(types.float64, ndim) for ndim in (1, 2, 3))
flags1 = _view(types.boolean, 1)
integers1, integers2, integers3 = (_view(types.int64, ndim) for ndim in (1, 2, 3))
int32s1 = _view(types.int32, 1)
