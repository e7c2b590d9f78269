"""Checks of user input: numbers, finiteness, positivity, counts, bools and vectors.

One definition of "a real number" for the whole package: ``int``, ``float`` and
numpy's integer and floating scalars, never a ``bool`` (an ``int`` in Python), a
string (``float("1")`` converts silently) or a complex number. The settings, the
geometry, the simulation's disturbances and the scenario loader check their
values here; the hot-path readers :func:`read_vector`, :func:`read_state` and
:func:`read_time` check what every ``step`` call is given.

The raising helpers take the full name of what they check (``"Limits.u"``,
``"eta"``) and raise ``ValueError("<name>: expected ..., got ...")``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

__all__ = [
    "is_real",
    "is_finite",
    "real_items",
    "number_problem",
    "real",
    "positive",
    "non_negative",
    "count",
    "integer",
    "flag",
    "vector",
    "read_vector",
    "read_state",
    "read_time",
]

_REAL_TYPES = (int, float, np.integer, np.floating)
_BOOL_TYPES = (bool, np.bool_)
_NUMBER_WORDS = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five", 6: "six"}


def is_real(value: object) -> bool:
    """Whether ``value`` is a real number (int, float or a numpy one; not a bool)."""
    # A plain tuple isinstance, not numbers.Real: it is on the hot path of every step.
    return isinstance(value, _REAL_TYPES) and not isinstance(value, _BOOL_TYPES)


def is_finite(value: float) -> bool:
    """Whether the real number ``value`` is finite; an int too large for a float is not."""
    try:
        return math.isfinite(value)
    except OverflowError:  # e.g. a 400-digit TOML integer
        return False


def real_items(value: object, n: int | None = None) -> tuple[float, ...] | None:
    """``value`` as a tuple of floats if it is a list, tuple or 1-D array of real numbers.

    Parameters
    ----------
    value : object
        What to read.
    n : int, optional
        The length it must have.

    Returns
    -------
    tuple of float or None
        None if ``value`` is not such a sequence (or not of length ``n``). Finiteness
        is not checked; an int too large for a float is refused.
    """
    if isinstance(value, np.ndarray):
        if value.ndim != 1 or value.dtype.kind not in "fiu":
            return None
        items = value.tolist()
    elif isinstance(value, (list, tuple)):
        items = value
        if not all(is_real(v) for v in items):
            return None
    else:
        return None
    if n is not None and len(items) != n:
        return None
    try:
        return tuple(float(v) for v in items)
    except OverflowError:
        return None


def number_problem(value: object, low: float | None = None, strict: bool = False,
                   show: Callable[[object], str] = repr) -> str | None:
    """Why ``value`` is not a finite number ``> low`` (strict) or ``>= low``; None if it is.

    Parameters
    ----------
    value : object
        What to check.
    low : float, optional
        Lower bound.
    strict : bool
        Whether the bound is strict.
    show : callable
        Spells the value in the message (the scenario loader writes TOML's spelling).

    Returns
    -------
    str or None
        ``"expected a number, got ..."``, ``"expected a finite number, got ..."`` or
        ``"expected a number >= low, got ..."`` (``>`` when strict).
    """
    if not is_real(value):
        return f"expected a number, got {show(value)}"
    if not is_finite(value):  # type: ignore[arg-type]
        return f"expected a finite number, got {show(value)}"
    if low is not None and (value <= low if strict else value < low):  # type: ignore[operator]
        return f"expected a number {'>' if strict else '>='} {low:g}, got {show(value)}"
    return None


def real(name: str, value: object) -> float:
    """``value`` as a finite float, else ``ValueError`` naming ``name``."""
    if not is_real(value):
        raise ValueError(f"{name}: expected a number, got {value!r}")
    if not is_finite(value):  # type: ignore[arg-type]
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return float(value)  # type: ignore[arg-type]


def positive(name: str, value: object, *, allow_inf: bool = False) -> float:
    """``value`` as a positive finite float (``inf`` too with ``allow_inf``), else raise."""
    if not is_real(value):
        raise ValueError(f"{name}: expected a number, got {value!r}")
    try:
        number = float(value)  # type: ignore[arg-type]
    except OverflowError:  # an int too large for a float: refused below as infinite
        number = math.inf
    if math.isnan(number) or number <= 0 or (math.isinf(number) and not allow_inf):
        raise ValueError(f"{name}: expected a positive finite number, got {value!r}")
    return number


def non_negative(name: str, value: object) -> float:
    """``value`` as a finite float ``>= 0``, else ``ValueError`` naming ``name``."""
    if not is_real(value):
        raise ValueError(f"{name}: expected a number, got {value!r}")
    if not is_finite(value) or value < 0:  # type: ignore[arg-type,operator]
        raise ValueError(f"{name}: expected a non-negative finite number, got {value!r}")
    return float(value)  # type: ignore[arg-type]


def integer(name: str, value: object) -> int:
    """``value`` as an int (a Python or numpy integer, not a bool or a float), else raise."""
    if isinstance(value, _BOOL_TYPES) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name}: expected an integer, got {value!r}")
    return int(value)


def count(name: str, value: object, minimum: int) -> int:
    """``value`` as an int ``>= minimum``, else ``ValueError`` naming ``name``."""
    number = integer(name, value)
    if number < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {number}")
    return number


def flag(name: str, value: object) -> bool:
    """``value`` if it is a bool (``1`` and ``"yes"`` are not), else raise."""
    if not isinstance(value, bool):
        raise ValueError(f"{name}: expected a bool, got {value!r}")
    return value


def vector(name: str, value: object, n: int, *, positive: bool = False) -> tuple[float, ...]:
    """``value`` as a tuple of ``n`` finite non-negative floats (positive ones if asked).

    Raises
    ------
    ValueError
        ``"<name>: expected three numbers, got ..."`` (the number spelt out), then
        ``expected finite numbers`` or ``expected non-negative (positive) numbers``.
    """
    words = f"{_NUMBER_WORDS.get(n, n)} numbers"
    items = real_items(value)
    if items is None:
        raise ValueError(f"{name}: expected {words}, got {value!r}")
    if len(items) != n:
        raise ValueError(f"{name}: expected {words}, got {len(items)}")
    if not all(math.isfinite(v) for v in items):
        raise ValueError(f"{name}: expected finite numbers, got {value!r}")
    if any(v < 0 or (positive and v == 0) for v in items):
        word = "positive" if positive else "non-negative"
        raise ValueError(f"{name}: expected {word} numbers, got {value!r}")
    return items


# --------------------------------------------------------------------------- hot path


def read_vector(eta: object, out: np.ndarray, name: str = "eta",
                what: str = "[x, y, psi]") -> np.ndarray:
    """Copy ``len(out)`` finite real numbers into ``out`` after checking them; return ``out``.

    Cheap enough for the hot path: no array is created for a float64 ndarray input.

    Parameters
    ----------
    eta : array_like, shape (n,)
        The values, in the units of what they are.
    out : ndarray, shape (n,)
        Where to copy them (float64); its length is the expected count.
    name : str
        Their name in the error message.
    what : str
        What the values are, for the message, e.g. ``"[u, v, r]"``.

    Returns
    -------
    ndarray
        ``out``.

    Raises
    ------
    ValueError
        Naming ``name``, if the value is not ``len(out)`` finite real numbers of shape (n,).
    """
    n = out.shape[0]
    if isinstance(eta, np.ndarray):
        shape = eta.shape
        real_values = eta.dtype.kind in "fiu"
    else:
        shape = np.shape(eta)
        real_values = shape != (n,) or all(is_real(v) for v in eta)  # type: ignore[attr-defined]
    if shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},) {what}, got shape {shape}")
    if not real_values:
        raise ValueError(f"{name}: expected {_COUNT_WORDS.get(n, n)} real numbers {what}, got {eta!r}")
    try:
        if n == 3:
            # the hot path's measurement as Python floats: a numpy element read costs 0.1 us
            a, b, c = eta.tolist() if isinstance(eta, np.ndarray) else eta  # type: ignore[misc]
            out[0] = a
            out[1] = b
            out[2] = c
            finite = math.isfinite(a) and math.isfinite(b) and math.isfinite(c)
        else:
            out[:] = eta  # type: ignore[index]
            finite = all(map(math.isfinite, out.tolist()))  # a fifth of np.isfinite's cost here
    except OverflowError:  # an integer too large for a float (10**400): not finite either
        raise ValueError(f"{name}: expected finite numbers, got {eta!r}") from None
    if not finite:
        raise ValueError(f"{name}: expected finite numbers, got {out.tolist()}")
    return out


_COUNT_WORDS = {2: "two", 3: "three", 4: "four", 6: "six"}


def read_state(eta: object, out: np.ndarray, name: str = "eta") -> np.ndarray:
    """Copy a state [x, y, psi] [m, m, rad] into ``out`` (3,) after checking it; return ``out``.

    Parameters
    ----------
    eta : array_like, shape (3,)
        The state.
    out : ndarray, shape (3,)
        Where to copy it.
    name : str
        Its name in the error message.

    Returns
    -------
    ndarray
        ``out``; see :func:`read_vector`.
    """
    return read_vector(eta, out, name, "[x, y, psi]" if out.shape[0] == 3 else "state")


def read_time(t: object, previous: float = -math.inf) -> float:
    """Return ``t`` [s] as a float after checking it is finite and not before ``previous``.

    Parameters
    ----------
    t : float
        Time [s].
    previous : float
        The time of the previous call [s]; ``-inf`` for none.

    Returns
    -------
    float
        ``t``.

    Raises
    ------
    ValueError
        Naming ``t``, if it is not a real number, not finite, or earlier than ``previous``.
    """
    if not is_real(t):
        raise ValueError(f"t: expected a number of seconds, got {t!r}")
    try:
        value = float(t)  # type: ignore[arg-type]
    except OverflowError:  # an integer too large for a float (10**400): not finite either
        raise ValueError("t: expected a finite time, got an integer too large for a float") from None
    if not math.isfinite(value):
        raise ValueError(f"t: expected a finite time, got {value}")
    if value < previous:
        raise ValueError(f"t: time went backwards ({value} after {previous})")
    return value
