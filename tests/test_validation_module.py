"""rti_mpc.validation on its own: what counts as a number, and the hot-path readers."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rti_mpc import model, validation
from rti_mpc.validation import (
    count,
    flag,
    integer,
    is_finite,
    is_real,
    non_negative,
    number_problem,
    positive,
    read_state,
    read_time,
    read_vector,
    real,
    real_items,
    vector,
)

REALS = [0, -3, 2.5, np.float32(1.5), np.float64(-2.0), np.int8(4), np.uint64(7), 10**400]
NOT_REALS = [True, False, np.bool_(True), "1", b"1", 1j, np.complex128(1), None, [1.0], (1.0,),
             Fraction(1, 2), object()]


@pytest.mark.parametrize("value", REALS, ids=repr)
def test_is_real_accepts_ints_floats_and_numpy_scalars(value):
    assert is_real(value)


@pytest.mark.parametrize("value", NOT_REALS, ids=repr)
def test_is_real_refuses_bools_strings_complex_and_containers(value):
    assert not is_real(value)


@pytest.mark.parametrize("value, finite", [(1.0, True), (0, True), (math.inf, False),
                                           (-math.inf, False), (math.nan, False),
                                           (10**400, False), (10**300, True)])
def test_is_finite(value, finite):
    assert is_finite(value) is finite


@pytest.mark.parametrize("value, expected", [
    ([1, 2.5], (1.0, 2.5)),
    ((np.float32(0.5), -1), (0.5, -1.0)),
    (np.array([1, 2, 3]), (1.0, 2.0, 3.0)),
    (np.array([math.nan]), (math.nan,)),
    ([], ()),
    ([1.0, "2"], None),
    ([1.0, True], None),
    (np.array([True, False]), None),
    (np.array([[1.0, 2.0]]), None),
    (np.array([1j]), None),
    ("12", None),
    (1.0, None),
    ({1.0: 2.0}, None),
    ([10**400], None),
], ids=repr)
def test_real_items(value, expected):
    got = real_items(value)
    if expected is None:
        assert got is None
    else:
        np.testing.assert_array_equal(got, expected)
        assert isinstance(got, tuple) and all(type(v) is float for v in got)


def test_real_items_checks_the_length_only_when_asked():
    assert real_items([1.0, 2.0], 2) == (1.0, 2.0)
    assert real_items([1.0, 2.0], 3) is None
    assert real_items([1.0, 2.0]) == (1.0, 2.0)


@pytest.mark.parametrize("value, low, strict, problem", [
    (1.0, None, False, None),
    (0.0, 0.0, False, None),
    (0.0, 0.0, True, "expected a number > 0, got 0.0"),
    (-1, 0.0, False, "expected a number >= 0, got -1"),
    (math.inf, None, False, "expected a finite number, got inf"),
    (10**400, 0.0, True, "expected a finite number, got " + repr(10**400)),
    (True, None, False, "expected a number, got True"),
    ("1", None, False, "expected a number, got '1'"),
])
def test_number_problem(value, low, strict, problem):
    assert number_problem(value, low, strict) == problem


def test_number_problem_spells_the_value_as_asked():
    assert number_problem(True, show=lambda v: "true") == "expected a number, got true"


RAISING = [
    (lambda v: real("A.x", v), [1.0, 0, -2], [("nan", math.nan, "expected a finite number"),
                                               ("str", "1", "expected a number"),
                                               ("bool", True, "expected a number")]),
    (lambda v: positive("A.x", v), [1e-300, 3], [("zero", 0.0, "expected a positive finite number"),
                                                  ("neg", -1, "expected a positive finite number"),
                                                  ("inf", math.inf, "expected a positive finite"),
                                                  ("huge", 10**400, "expected a positive finite"),
                                                  ("nan", math.nan, "expected a positive finite"),
                                                  ("None", None, "expected a number")]),
    (lambda v: non_negative("A.x", v), [0.0, 2], [("neg", -1e-300, "expected a non-negative finite"),
                                                  ("inf", math.inf, "expected a non-negative finite"),
                                                  ("str", "0", "expected a number")]),
    (lambda v: integer("A.x", v), [0, -5, np.int32(3)], [("float", 1.0, "expected an integer"),
                                                        ("bool", True, "expected an integer"),
                                                        ("str", "1", "expected an integer")]),
    (lambda v: count("A.x", v, 1), [1, 10**6], [("zero", 0, "expected an integer >= 1, got 0"),
                                               ("float", 2.0, "expected an integer, got 2.0")]),
    (lambda v: flag("A.x", v), [True, False], [("int", 1, "expected a bool"),
                                              ("numpy-bool", np.bool_(True), "expected a bool"),
                                              ("str", "yes", "expected a bool")]),
    (lambda v: vector("A.x", v, 3), [(0, 1, 2.5), [0.0] * 3, np.ones(3)],
     [("two", (1.0, 1.0), "expected three numbers, got 2"),
      ("scalar", 1.0, "expected three numbers, got 1.0"),
      ("str-item", (1.0, "1", 1.0), "expected three numbers"),
      ("nan", (1.0, math.nan, 1.0), "expected finite numbers"),
      ("negative", (1.0, -1.0, 1.0), "expected non-negative numbers")]),
    (lambda v: vector("A.x", v, 2, positive=True), [(1, 2)],
     [("zero", (1.0, 0.0), "expected positive numbers")]),
]


@pytest.mark.parametrize("check, value", [pytest.param(c, v, id=f"{i}-{v!r}")
                                          for i, (c, good, _) in enumerate(RAISING) for v in good])
def test_raising_checks_accept(check, value):
    check(value)


@pytest.mark.parametrize("check, value, message", [
    pytest.param(c, v, m, id=f"{i}-{label}") for i, (c, _, bad) in enumerate(RAISING)
    for label, v, m in bad])
def test_raising_checks_refuse_naming_the_field(check, value, message):
    with pytest.raises(ValueError) as error:
        check(value)
    assert str(error.value).startswith("A.x: " + message), str(error.value)


def test_checks_return_plain_python_values():
    assert type(real("a", np.float32(1.5))) is float
    assert type(positive("a", 3)) is float
    assert type(count("a", np.int64(3), 1)) is int
    assert positive("a", math.inf, allow_inf=True) == math.inf


def test_model_reexports_the_readers():
    # code written against rti_mpc.model keeps working
    assert model.read_vector is validation.read_vector
    assert model.read_state is validation.read_state
    assert model.read_time is validation.read_time


# --------------------------------------------------------------------------- the readers

FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)


@pytest.mark.parametrize("size, name, what", [
    (3, "nu", "[u, v, r]"),               # the unrolled branch
    (6, "x", "[x, y, psi, u, v, r]"),     # the general one: a dynamic model's state
])
@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_read_vector_accepts_exactly_its_size_of_finite_numbers(size, name, what, data):
    values = data.draw(st.lists(FLOATS, min_size=0, max_size=size + 2), label="values")
    kind = data.draw(st.sampled_from(["list", "tuple", "array"]), label="kind")
    given_value = {"list": list, "tuple": tuple, "array": np.array}[kind](values)
    out = np.full(size, -7.0)
    ok = len(values) == size and all(math.isfinite(v) for v in values)
    if ok:
        assert read_vector(given_value, out, name, what) is out
        np.testing.assert_array_equal(out, values)
    else:
        with pytest.raises(ValueError, match=rf"^{name}: expected "):
            read_vector(given_value, out, name, what)


@pytest.mark.parametrize("size", [3, 6])
@pytest.mark.parametrize("huge", [10**400, -10**400], ids=["plus", "minus"])
@pytest.mark.parametrize("kind", [list, tuple])
def test_read_vector_refuses_an_integer_too_large_for_a_float_as_not_finite(size, huge, kind):
    """Python's integers have no bound: one beyond float range is refused as a ValueError
    naming the value, as inf is, not numpy's OverflowError."""
    values = [1.0] * size
    values[size // 2] = huge
    with pytest.raises(ValueError, match=r"^eta: expected finite numbers"):
        read_vector(kind(values), np.zeros(size), "eta", "state")


@settings(max_examples=100, deadline=None)
@given(st.lists(st.one_of(st.booleans(), st.text(max_size=2), st.complex_numbers()),
                min_size=1, max_size=3), st.integers(0, 2))
def test_read_state_refuses_any_non_real_entry(bad, position):
    values: list[object] = [1.0, 2.0, 3.0]
    values[position] = bad[0]
    with pytest.raises(ValueError, match=r"^eta: expected three real numbers \[x, y, psi\]"):
        read_state(values, np.zeros(3))


@settings(max_examples=200, deadline=None)
@given(FLOATS, st.one_of(st.just(-math.inf), st.floats(allow_nan=False, allow_infinity=False)))
def test_read_time_accepts_finite_times_not_before_the_previous(t, previous):
    if math.isfinite(t) and t >= previous:
        value = read_time(t, previous)
        assert value == t and type(value) is float
    else:
        with pytest.raises(ValueError, match=r"^t: "):
            read_time(t, previous)


@pytest.mark.parametrize("t", [10**400, -10**400], ids=["plus", "minus"])
def test_read_time_refuses_an_integer_too_large_for_a_float(t):
    with pytest.raises(ValueError, match=r"^t: expected a finite time, got an integer too large"):
        read_time(t)


@pytest.mark.parametrize("t", ["1", True, 1j, None, [0.0]], ids=repr)
def test_read_time_refuses_non_numbers(t):
    with pytest.raises(ValueError, match=r"^t: expected a number of seconds"):
        read_time(t)
