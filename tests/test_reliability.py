"""Reliability of the control loop: bad input, solver faults and hard geometric cases.

An embedded control loop must never crash, never emit NaN and never command more
than the thrusters can give. Every test here drives :class:`rti_mpc.Controller`
(or one layer alone) and checks, after *every* step, that the returned input is
three finite float64 numbers inside the input box; on top of that each test
checks its own outcome.

Faults are injected through the solver's public settings: ``max_iter=1`` (OSQP
stops after one iteration, MAX_ITER_REACHED) or ``time_limit=1e-6`` (TIME_LIMIT_
REACHED), each with tolerances out of reach (``UNREACHABLE``), either at
construction (``dataclasses.replace`` on a built-in scenario's layer settings) or for
chosen steps only, through OSQP's public ``update_settings`` on the OSQP instance of the
layer core's backend.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

import rti_mpc
from rti_mpc import (
    CircleObstacle,
    Controller,
    Limits,
    PointObstacle,
    ReplannerSettings,
    SegmentObstacle,
    SolverSettings,
    SolverStatus,
    Tracker,
    TrackerSettings,
    pack_obstacles,
)
from rti_mpc.model import euler_step

SCENARIOS = ("circle", "polyline")
DEFAULT_MAX_ITER = SolverSettings().max_iter

# --------------------------------------------------------------------------- helpers


def assert_bounded(nu: np.ndarray, limits: Limits) -> None:
    """The returned input is three finite float64 numbers inside the box."""
    nu = np.asarray(nu)
    assert nu.shape == (3,), nu.shape
    assert nu.dtype == np.float64, nu.dtype
    assert np.all(np.isfinite(nu)), f"non-finite input {nu}"
    upper = limits.upper
    assert np.all(np.abs(nu) <= upper), f"input {nu} outside the bounds +-{upper}"


def with_solver(scenario: rti_mpc.Scenario, layer: str, **changes) -> rti_mpc.Scenario:
    """``scenario`` with ``changes`` applied to the solver settings of ``layer`` (or "both")."""
    return scenario.with_solver(("replanner", "tracker") if layer == "both" else (layer,), **changes)


def closed_loop(scenario: rti_mpc.Scenario, steps: int, *, controller: Controller | None = None,
                eta0=None, before_step=None, heading_offset=None) -> dict[str, np.ndarray]:
    """Run the controller against the Euler plant, checking the bounds after every step.

    ``before_step(n, controller)`` runs before step n (fault injection);
    ``heading_offset(n)`` is added to the measured heading of step n.
    """
    ctrl = Controller.from_scenario(scenario) if controller is None else controller
    packed = pack_obstacles(scenario.obstacles, scenario.vehicle_radius)
    eta = np.array(scenario.initial_state if eta0 is None else eta0, dtype=float)
    rec: dict[str, list] = {k: [] for k in (
        "inputs", "states", "plans", "clearance", "measured_clearance", "rp_status",
        "tk_status", "rp_fallback", "tk_fallback", "rp_count", "tk_count", "rp_consec",
        "tk_consec", "rp_qp", "tk_qp", "rp_cold", "tk_cold", "inside")}
    rec["states"].append(eta.copy())
    for n in range(steps):
        if before_step is not None:
            before_step(n, ctrl)
        measured = eta.copy()
        if heading_offset is not None:
            measured[2] += heading_offset(n)
        nu = ctrl.step(measured, n * scenario.dt)
        assert_bounded(nu, scenario.limits)
        assert np.all(np.isfinite(ctrl.plan)), f"non-finite plan at step {n}"
        nu = nu.copy()
        info = ctrl.info
        rec["inputs"].append(nu)
        rec["plans"].append(ctrl.plan.copy())
        rec["measured_clearance"].append(info.clearance)
        rec["inside"].append(info.inside_obstacle)
        for tag, layer in (("rp", info.replanner), ("tk", info.tracker)):
            rec[f"{tag}_status"].append(layer.status)
            rec[f"{tag}_fallback"].append(layer.fallback)
            rec[f"{tag}_count"].append(layer.fallback_count)
            rec[f"{tag}_consec"].append(layer.consecutive_failures)
            rec[f"{tag}_qp"].append(layer.qp_count)
        rec["rp_cold"].append(ctrl.replanner.core._cold)
        rec["tk_cold"].append(ctrl.tracker.core._cold)
        eta = euler_step(eta, nu, scenario.dt)
        rec["states"].append(eta.copy())
        rec["clearance"].append(packed.nearest(eta)[1] if packed.count else np.zeros(0))
    out = {k: np.asarray(v) if k not in ("rp_status", "tk_status") else v
           for k, v in rec.items()}
    out["controller"] = ctrl
    return out


def step_ok(controller: Controller, eta, t, limits: Limits) -> np.ndarray:
    nu = controller.step(eta, t)
    assert_bounded(nu, limits)
    return nu.copy()


# ===================================================================== bad input

BAD_ETA = [
    pytest.param([1.0, 2.0], id="shape-2"),
    pytest.param([1.0, 2.0, 3.0, 4.0], id="shape-4"),
    pytest.param(np.zeros((3, 1)), id="shape-3x1"),
    pytest.param(np.zeros((1, 3)), id="shape-1x3"),
    pytest.param(np.zeros(0), id="empty"),
    pytest.param(1.0, id="scalar-float"),
    pytest.param(3, id="scalar-int"),
    pytest.param(np.float64(0.5), id="numpy-scalar"),
    pytest.param("abc", id="string-3-chars"),
    pytest.param("0.0, 1.0, 2.0", id="string"),
    pytest.param(None, id="None"),
    pytest.param(["a", "b", "c"], id="strings"),
    pytest.param([None, 0.0, 0.0], id="None-entry"),
    pytest.param([1j, 0.0, 0.0], id="complex-entry"),
    pytest.param({"x": 0.0, "y": 0.0, "psi": 0.0}, id="dict"),
    *[pytest.param(v, id=f"{name}-at-{i}")
      for name, bad in (("nan", math.nan), ("inf", math.inf), ("-inf", -math.inf))
      for i, v in enumerate([[bad, 0.0, 0.0], [0.0, bad, 0.0], [0.0, 0.0, bad]])],
    pytest.param(np.array([0.0, np.nan, 0.0], dtype=np.float32), id="nan-float32"),
]

BAD_T = [
    pytest.param(math.nan, id="nan"),
    pytest.param(math.inf, id="inf"),
    pytest.param(-math.inf, id="-inf"),
    pytest.param(np.float64("nan"), id="numpy-nan"),
    pytest.param("abc", id="string"),
    pytest.param(None, id="None"),
    pytest.param([0.1], id="list"),
    pytest.param(1j, id="complex"),
]


@pytest.fixture(scope="module")
def circle() -> rti_mpc.Scenario:
    return rti_mpc.load_scenario("circle")


def _reference_run(scenario, states_times):
    ctrl = Controller.from_scenario(scenario)
    return [ctrl.step(eta, t).copy() for eta, t in states_times]


@pytest.mark.parametrize("eta", BAD_ETA)
def test_step_refuses_bad_eta_then_keeps_working(circle, eta):
    ctrl = Controller.from_scenario(circle)
    good = [(np.array(circle.initial_state), 0.0), (np.array([0.1, -4.9, 0.8]), 0.05),
            (np.array([0.2, -4.8, 0.82]), 0.1)]
    expected = _reference_run(circle, good)
    out = [step_ok(ctrl, *good[0], circle.limits)]
    with pytest.raises(ValueError, match=r"^eta\b"):
        ctrl.step(eta, 0.05)
    # refused at once too when it is the very first call of a fresh controller
    with pytest.raises(ValueError, match=r"^eta\b"):
        Controller.from_scenario(circle).step(eta, 0.0)
    out += [step_ok(ctrl, e, t, circle.limits) for e, t in good[1:]]
    # the refused call left no trace: same inputs as a controller that never saw it
    for got, want in zip(out, expected):
        assert np.array_equal(got, want)
    assert ctrl.info.steps == 3


@pytest.mark.parametrize("t", BAD_T)
def test_step_refuses_bad_t_then_keeps_working(circle, t):
    ctrl = Controller.from_scenario(circle)
    eta = np.array(circle.initial_state)
    first = step_ok(ctrl, eta, 0.0, circle.limits)
    with pytest.raises(ValueError, match=r"^t\b"):
        ctrl.step(eta, t)
    with pytest.raises(ValueError, match=r"^t\b"):
        Controller.from_scenario(circle).step(eta, t)
    second = step_ok(ctrl, eta, 0.05, circle.limits)
    ref = _reference_run(circle, [(eta, 0.0), (eta, 0.05)])
    assert np.array_equal(first, ref[0]) and np.array_equal(second, ref[1])


def test_step_refuses_time_going_backwards(circle):
    ctrl = Controller.from_scenario(circle)
    eta = np.array(circle.initial_state)
    step_ok(ctrl, eta, 1.0, circle.limits)
    with pytest.raises(ValueError, match=r"^t\b.*backwards"):
        ctrl.step(eta, 0.95)
    with pytest.raises(ValueError, match=r"^t\b"):
        ctrl.step(eta, math.nextafter(1.0, 0.0))
    step_ok(ctrl, eta, 1.0, circle.limits)  # the same time again is allowed
    step_ok(ctrl, eta, 1.05, circle.limits)
    with pytest.raises(ValueError, match=r"^t\b"):
        ctrl.step(eta, 1.0)
    # reset forgets the last time
    ctrl.reset()
    step_ok(ctrl, eta, 0.0, circle.limits)


def test_refused_calls_interleaved_with_a_closed_loop(circle):
    """Every third call is garbage; the loop itself runs exactly as without them."""
    clean = closed_loop(circle, 60)
    ctrl = Controller.from_scenario(circle)
    bad_calls = [([np.nan, 0, 0], 0.0), ([0, 0], 0.0), (None, 0.0), ("x", 0.0)]
    eta = np.array(circle.initial_state)
    for n in range(60):
        eta_bad, _ = bad_calls[n % len(bad_calls)]
        with pytest.raises(ValueError, match=r"^eta\b"):
            ctrl.step(eta_bad, n * circle.dt)
        if n:
            with pytest.raises(ValueError, match=r"^t\b"):
                ctrl.step(eta, (n - 1) * circle.dt - 1e-3)
        nu = step_ok(ctrl, eta, n * circle.dt, circle.limits)
        assert np.array_equal(nu, clean["inputs"][n])
        eta = euler_step(eta, nu, circle.dt)


def test_extreme_but_finite_input_gives_bounded_output(circle):
    ctrl = Controller.from_scenario(circle)
    for eta, t in [([1e6, 1e6, 0.0], 0.0), ([1e6, -1e6, 1e4], 1e7), ([-1e9, 0.0, 1e9], 1e9),
                   ([0.0, 0.0, 0.0], 1e15), ([1e-300, -1e-300, 5e-324], 1e15)]:
        step_ok(ctrl, eta, t, circle.limits)
        assert np.all(np.isfinite(ctrl.plan))


# ------------------------------------------------------------ settings refuse bad values

_NUMBER_WRONG_TYPES = [("string", "fast"), ("numeric-string", "1.0"), ("list", [1.0]),
                       ("bool", True)]
_POSITIVE_BAD = [("negative", -1.0), ("zero", 0.0), ("nan", math.nan), ("inf", math.inf),
                 ("-inf", -math.inf), *_NUMBER_WRONG_TYPES]
_NON_NEGATIVE_BAD = [("negative", -1.0), ("tiny-negative", -1e-300), ("nan", math.nan),
                     ("inf", math.inf), ("-inf", -math.inf), ("None", None),
                     *_NUMBER_WRONG_TYPES]
_COUNT_BAD = [("zero", 0), ("negative", -1), ("fraction", 1.5), ("integral-float", 2.0),
              ("nan", math.nan), ("inf", math.inf), ("string", "3"), ("None", None),
              ("bool", True)]
_BOOL_BAD = [("int-1", 1), ("int-0", 0), ("string", "yes"), ("None", None)]
_TRIPLE_BAD = [("two", (1.0, 1.0)), ("four", (1.0, 1.0, 1.0, 1.0)), ("negative", (-1.0, 1.0, 1.0)),
               ("nan", (1.0, math.nan, 1.0)), ("inf", (1.0, 1.0, math.inf)), ("None", None),
               ("scalar", 1.0), ("string", "abc"), ("digit-string", "123"),
               ("string-entry", (1.0, "x", 1.0))]

_BASE = {
    "Limits": (Limits, dict(u=1.0, v=1.0, r=1.0)),
    "SolverSettings": (SolverSettings, {}),
    "TrackerSettings": (TrackerSettings, {}),
    "ReplannerSettings": (ReplannerSettings, {}),
}


def _cases():
    spec = []
    for f in ("u", "v", "r"):
        spec.append(("Limits", f, _POSITIVE_BAD + [("None", None)]))
    for f in ("du", "dv", "dr"):  # None means "no rate bound" and is valid
        spec.append(("Limits", f, _POSITIVE_BAD))
    for f in ("sqp_iterations", "first_step_iterations", "max_iter", "max_consecutive_failures"):
        spec.append(("SolverSettings", f, _COUNT_BAD))
    for f in ("eps_abs", "eps_rel", "input_regularization", "slack_weight",
              "slack_weight_linear"):
        spec.append(("SolverSettings", f, _NON_NEGATIVE_BAD))
    spec.append(("SolverSettings", "rho", _POSITIVE_BAD + [("None", None)]))
    spec.append(("SolverSettings", "relaxation",
                 _POSITIVE_BAD + [("None", None), ("two", 2.0), ("above-two", 2.5)]))
    spec.append(("SolverSettings", "linearisation_tolerance", _POSITIVE_BAD + [("None", None)]))
    # inf switches the check off: valid
    spec.append(("SolverSettings", "bound_tolerance",
                 [c for c in _POSITIVE_BAD if c[0] != "inf"] + [("None", None)]))
    # 0 extra QPs is valid (a fixed number of QPs per sample)
    spec.append(("SolverSettings", "extra_iterations", [c for c in _COUNT_BAD if c[0] != "zero"]))
    spec.append(("SolverSettings", "stall_iterations", [c for c in _COUNT_BAD if c[0] != "zero"]))
    # a share: above 1 would call a plan at the reference's own pace stalled
    spec.append(("SolverSettings", "stall_share",
                 _POSITIVE_BAD + [("None", None), ("above-one", 1.5)]))
    spec.append(("SolverSettings", "time_limit", _POSITIVE_BAD))  # None: no limit, valid
    for f in ("polishing", "warm_start", "advanced_step"):
        spec.append(("SolverSettings", f, _BOOL_BAD))
    spec.append(("SolverSettings", "backend", [
        ("unknown", "gurobi"), ("upper-case", "OSQP"), ("empty", ""), ("prefix-only", "qpsolvers:"),
        ("prefix-without-colon", "qpsolvers"), ("padded", " osqp"), ("None", None), ("int", 1),
        ("bytes", b"osqp")]))
    for owner in ("TrackerSettings", "ReplannerSettings"):
        for f in ("horizon", "control_horizon"):
            spec.append((owner, f, _COUNT_BAD))
        spec.append((owner, "dt", _POSITIVE_BAD + [("None", None)]))
        spec.append((owner, "limits", [("None", None), ("tuple", (8.0, 8.0, 1.0)),
                                       ("string", "fast")]))
        spec.append((owner, "solver", [("None", None), ("dict", {}), ("string", "osqp")]))
        triples = ("Q", "R", "R_delta") + (("Q_terminal",) if owner == "TrackerSettings" else ())
        for f in triples:
            spec.append((owner, f, _TRIPLE_BAD))
    rep = "ReplannerSettings"
    spec.append((rep, "S_obs", _NON_NEGATIVE_BAD))
    spec.append((rep, "clearance_margin", _NON_NEGATIVE_BAD))
    spec.append((rep, "zeta", _POSITIVE_BAD + [("None", None)]))
    spec.append((rep, "obstacle_range", [c for c in _POSITIVE_BAD if c[0] != "inf"]
                 + [("None", None)]))  # inf is the paper's literal potential: valid
    spec.append((rep, "symmetry_angle", _NON_NEGATIVE_BAD + [("half-pi", math.pi / 2),
                                                            ("two", 2.0)]))
    spec.append((rep, "reference", [("unknown", "timed"), ("None", None), ("int", 0)]))
    spec.append((rep, "hard_clearance", _BOOL_BAD))
    for owner, f, bads in spec:
        for label, value in bads:
            yield pytest.param(owner, f, value, id=f"{owner}.{f}={label}")


@pytest.mark.parametrize("owner, field, value", list(_cases()))
def test_settings_refuse_bad_value_naming_the_field(owner, field, value):
    cls, base = _BASE[owner]
    kwargs = dict(base, **{field: value})
    with pytest.raises(ValueError) as err:
        cls(**kwargs)
    assert str(err.value).startswith(f"{owner}.{field}:"), str(err.value)


@pytest.mark.parametrize("owner, kwargs, field", [
    ("SolverSettings", dict(eps_abs=0.0, eps_rel=0.0), "eps_abs"),
    ("SolverSettings", dict(slack_weight=0.0, slack_weight_linear=0.0), "slack_weight"),
    ("TrackerSettings", dict(horizon=3, control_horizon=4), "control_horizon"),
    ("ReplannerSettings", dict(horizon=3, control_horizon=4), "control_horizon"),
])
def test_settings_refuse_bad_combinations(owner, kwargs, field):
    cls, base = _BASE[owner]
    with pytest.raises(ValueError) as err:
        cls(**dict(base, **kwargs))
    assert str(err.value).startswith(f"{owner}.{field}:"), str(err.value)


@pytest.mark.parametrize("backend", ["osqp", "daqp", "qpsolvers:clarabel", "qpsolvers:x"])
def test_solver_backend_accepts_the_documented_spellings(backend):
    # A qpsolvers NAME is not looked up here (no import of qpsolvers): any non-empty name passes.
    assert SolverSettings(backend=backend).backend == backend


def test_solver_backend_defaults_to_osqp():
    assert SolverSettings().backend == "osqp"


def test_settings_accept_the_edge_values():
    Limits(1e-9, 1e-9, 1e-9, du=1e-9)
    SolverSettings(eps_abs=0.0, eps_rel=1e-6, slack_weight=0.0, time_limit=1e-9,
                   input_regularization=0.0, max_iter=1, bound_tolerance=math.inf,
                   extra_iterations=0, linearisation_tolerance=1e-12)
    ReplannerSettings(S_obs=0.0, obstacle_range=math.inf, symmetry_angle=0.0,
                      clearance_margin=0.0, horizon=1, control_horizon=1)
    TrackerSettings(Q=(0.0, 0.0, 0.0), R=(0.0, 0.0, 0.0), horizon=1, control_horizon=1)


def test_controller_refuses_mismatched_layers(circle):
    # the re-planner's dt is the tracker's or a multiple of it (tests/test_multirate.py)
    with pytest.raises(ValueError, match=r"^replanner\.dt:"):
        Controller(circle.reference, replanner=ReplannerSettings(dt=0.05),
                   tracker=TrackerSettings(dt=0.1))
    with pytest.raises(ValueError, match=r"^tracker:"):
        Controller(circle.reference, tracker=ReplannerSettings())
    with pytest.raises(ValueError, match=r"^replanner:"):
        Controller(circle.reference, replanner=TrackerSettings())


# ================================================================ fault injection

# OSQP stopped after one iteration. Its tolerances are put out of reach too: a warm start
# one iteration from the solution can land in OSQP's "inaccurate" band (10x the
# tolerances), which it reports as SOLVED_INACCURATE instead
UNREACHABLE = dict(eps_abs=1e-12, eps_rel=1e-12)
MAX_ITER_FAULT = dict(max_iter=1, **UNREACHABLE)

# the faults hit OSQP and its rescue alike (rescue=None): the fallback is under test here;
# test_the_rescue_backend_solves_what_osqp_fails_on covers the rescue
FAULTS = [
    pytest.param(dict(MAX_ITER_FAULT, rescue=None), SolverStatus.MAX_ITER_REACHED,
                 id="max_iter=1"),
    pytest.param(dict(time_limit=1e-6, **UNREACHABLE, rescue=None),
                 SolverStatus.TIME_LIMIT_REACHED, id="time_limit=1e-6"),
]


@pytest.mark.parametrize("name", SCENARIOS)
@pytest.mark.parametrize("layer", ["replanner", "tracker"])
@pytest.mark.parametrize("fault, status", FAULTS)
def test_permanent_fault_on_one_layer(name, layer, fault, status):
    """Every QP of one layer fails: 100 steps of fallbacks, bounded, counted, restarted cold."""
    scenario = with_solver(rti_mpc.load_scenario(name), layer, **fault)
    limit = getattr(scenario, layer).solver.max_consecutive_failures
    run = closed_loop(scenario, 100)
    tag, other = ("rp", "tk") if layer == "replanner" else ("tk", "rp")
    steps = np.arange(1, 101)
    assert all(s is status for s in run[f"{tag}_status"]), set(run[f"{tag}_status"])
    assert run[f"{tag}_fallback"].all()
    assert np.array_equal(run[f"{tag}_count"], steps)
    # no QP ever succeeds, so the run of failures never ends ...
    assert np.array_equal(run[f"{tag}_consec"], steps)
    # ... and every max_consecutive_failures-th failure restarts the core cold (a new
    # OSQP instance): once per streak of that length, not on every failing step
    assert np.array_equal(run[f"{tag}_cold"], steps % limit == 0)
    # the untouched layer keeps solving
    assert all(s is SolverStatus.SOLVED for s in run[f"{other}_status"])
    assert not run[f"{other}_fallback"].any()
    assert run[f"{other}_count"][-1] == 0
    # a failing layer that never had a solution holds the vehicle still: its shifted
    # "previous solution" is the cold zero input (a failing tracker commands exactly
    # zero; a failing re-planner plans a standstill that the tracker follows)
    if layer == "tracker":
        assert np.array_equal(run["inputs"], np.zeros((100, 3)))
    else:
        assert np.abs(run["inputs"]).max() < 1e-5
    start = np.asarray(scenario.initial_state)
    assert np.abs(run["states"] - start).max() < 1e-5


@pytest.mark.parametrize("name", SCENARIOS)
@pytest.mark.parametrize("fault, status", FAULTS)
def test_permanent_fault_on_both_layers(name, fault, status):
    scenario = with_solver(rti_mpc.load_scenario(name), "both", **fault)
    run = closed_loop(scenario, 100)
    assert all(s is status for s in run["rp_status"])
    assert run["rp_fallback"].all()
    assert np.array_equal(run["rp_count"], np.arange(1, 101))
    for tag in ("rp", "tk"):
        fb = run[f"{tag}_fallback"]
        assert np.array_equal(fb, [s is not SolverStatus.SOLVED for s in run[f"{tag}_status"]])
        assert np.array_equal(run[f"{tag}_count"], np.cumsum(fb))
    assert np.abs(run["inputs"]).max() < 1e-5


def _set_fault(ctrl: Controller, layer: str, fault: dict | None) -> None:
    """Switch a fault on (``fault``) or off (None) through OSQP's public update_settings.

    The OSQP instance is the layer core's backend's (``core.backend._solver``). The
    backend's settings (which it sets a new OSQP instance up from) and the core's
    get the fault too, so it persists when the backend rebuilds its OSQP instance (a
    cold restart after ``max_consecutive_failures``), as a real persistent fault would.
    """
    layers = ("replanner", "tracker") if layer == "both" else (layer,)
    for name in layers:
        core = getattr(ctrl, name).core
        backend = core.backend
        assert backend.name == "osqp"
        if not hasattr(core, "_healthy_settings"):
            core._healthy_settings = core.solver_settings
            assert backend.settings is core.solver_settings
        # the fallback is what these tests exercise: the rescue backend (which would
        # solve the QP OSQP fails on) is off while the fault is on
        if not hasattr(core, "_healthy_rescue"):
            core._healthy_rescue = core.rescue
        core.rescue = core._healthy_rescue if fault is None else None
        if fault is None:
            settings = core._healthy_settings
            backend._solver.update_settings(max_iter=DEFAULT_MAX_ITER, time_limit=1e10,
                                            eps_abs=settings.eps_abs, eps_rel=settings.eps_rel)
        else:
            settings = dataclasses.replace(core._healthy_settings, **fault)
            backend._solver.update_settings(**{k: v for k, v in fault.items() if k != "rescue"})
        core.solver_settings = settings
        backend.settings = settings


@pytest.mark.parametrize("name", SCENARIOS)
@pytest.mark.parametrize("layer", ["replanner", "tracker"])
@pytest.mark.parametrize("fault, status", FAULTS)
def test_single_faulty_step_recovers_warm(name, layer, fault, status):
    """One failed QP: the shifted solution is used, and the next step solves warm."""
    scenario = rti_mpc.load_scenario(name)
    k = 40

    def inject(n, ctrl):
        if n == k:
            _set_fault(ctrl, layer, fault)
        elif n == k + 1:
            _set_fault(ctrl, layer, None)

    run = closed_loop(scenario, 100, before_step=inject)
    tag = "rp" if layer == "replanner" else "tk"
    assert run[f"{tag}_status"][k] is status
    assert run[f"{tag}_fallback"][k]
    assert run[f"{tag}_consec"][k] == 1
    # the next step: warm (one QP, no cold restart), solved, failures reset
    assert run[f"{tag}_status"][k + 1] is SolverStatus.SOLVED
    assert not run[f"{tag}_fallback"][k + 1]
    assert run[f"{tag}_qp"][k + 1] == scenario.replanner.solver.sqp_iterations
    assert run[f"{tag}_consec"][k + 1] == 0
    assert not run[f"{tag}_cold"][k:].any()
    assert np.array_equal(run[f"{tag}_count"], (np.arange(100) >= k).astype(int))
    # every other step of both layers solved
    for t in ("rp", "tk"):
        others = [s for n, s in enumerate(run[f"{t}_status"]) if not (t == tag and n == k)]
        assert all(s is SolverStatus.SOLVED for s in others)


@pytest.mark.parametrize("name", SCENARIOS)
def test_tracker_fallback_is_the_shifted_previous_input(name):
    """The fallback input is the previous solution's second free input, clipped; held."""
    scenario = rti_mpc.load_scenario(name)
    ctrl = Controller.from_scenario(scenario)
    limit = scenario.tracker.solver.max_consecutive_failures
    eta = np.array(scenario.initial_state)
    for n in range(40):
        eta = euler_step(eta, step_ok(ctrl, eta, n * scenario.dt, scenario.limits), scenario.dt)
    held = np.clip(ctrl.tracker.core.w_solution[1], -scenario.limits.upper, scenario.limits.upper)
    assert np.any(held != 0.0)
    _set_fault(ctrl, "tracker", MAX_ITER_FAULT)
    for f in range(1, limit + 4):
        n = 40 + f - 1
        nu = step_ok(ctrl, eta, n * scenario.dt, scenario.limits)
        info = ctrl.info.tracker
        assert info.fallback and info.status is SolverStatus.MAX_ITER_REACHED
        assert info.consecutive_failures == f
        # also after the cold restart at max_consecutive_failures: the cold start holds
        # the last applied input, so the command never jumps to zero
        assert np.array_equal(nu, held), (f, nu, held)
        eta = euler_step(eta, nu, scenario.dt)


@pytest.mark.parametrize("name", SCENARIOS)
def test_replanner_fallback_plan_is_the_rollout_of_the_shifted_inputs(name):
    scenario = rti_mpc.load_scenario(name)
    ctrl = Controller.from_scenario(scenario)
    eta = np.array(scenario.initial_state)
    for n in range(30):
        eta = euler_step(eta, step_ok(ctrl, eta, n * scenario.dt, scenario.limits), scenario.dt)
    w = ctrl.replanner.core.w_solution.copy()
    _set_fault(ctrl, "replanner", MAX_ITER_FAULT)
    step_ok(ctrl, eta, 30 * scenario.dt, scenario.limits)
    assert ctrl.info.replanner.fallback
    shifted = np.vstack([w[1:], w[-1:]])
    assert np.array_equal(ctrl.replanner.core.w_solution, shifted)
    plan = ctrl.plan
    assert np.array_equal(plan[0], eta)
    for k in range(plan.shape[0] - 1):
        nu = shifted[min(k, shifted.shape[0] - 1)]
        np.testing.assert_allclose(plan[k + 1], euler_step(plan[k], nu, scenario.dt),
                                   rtol=0, atol=1e-12)


@pytest.mark.parametrize("layer", ["replanner", "tracker"])
@pytest.mark.parametrize("failures, cold", [(2, False), (3, True), (4, False), (6, True)])
def test_cold_restart_after_max_consecutive_failures(layer, failures, cold):
    """``failures`` failed QPs in a row (limit 3), then the fault is removed.

    Every third failure in a row restarts the core cold (``first_step_iterations`` QPs,
    from zero, a new OSQP instance); after any other failure the next step is warm
    (one QP) from the fallback. Either way the step after the fault solves.
    """
    scenario = with_solver(rti_mpc.load_scenario("circle"), "both", max_consecutive_failures=3)
    k = 30

    def inject(n, ctrl):
        if n == k:
            _set_fault(ctrl, layer, MAX_ITER_FAULT)
        elif n == k + failures:
            _set_fault(ctrl, layer, None)

    run = closed_loop(scenario, 60, before_step=inject)
    tag = "rp" if layer == "replanner" else "tk"
    solver = getattr(scenario, layer).solver
    assert run[f"{tag}_fallback"][k : k + failures].all()
    assert list(run[f"{tag}_consec"][k : k + failures]) == list(range(1, failures + 1))
    assert run[f"{tag}_cold"][k + failures - 1] == cold
    after = k + failures
    assert run[f"{tag}_status"][after] is SolverStatus.SOLVED
    assert not run[f"{tag}_fallback"][after]
    assert run[f"{tag}_consec"][after] == 0
    expected_qps = solver.first_step_iterations if cold else solver.sqp_iterations
    assert run[f"{tag}_qp"][after] == expected_qps
    assert run[f"{tag}_count"][-1] == failures
    assert not run[f"{tag}_fallback"][after:].any()


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("where", [(5, 0), (3, 1), (9, 2)], ids=["x", "y", "psi"])
def test_tracker_refuses_a_non_finite_plan_and_carries_on(bad, where):
    """A non-finite entry in ``eta_plan`` is refused before it reaches the QP.

    (Let through, it spoilt OSQP's adapted rho and the next, valid QP failed too.)
    The next step with a valid plan warm-starts and solves normally.
    """
    settings = TrackerSettings()
    tracker = Tracker(settings)
    plan = np.zeros((settings.horizon + 1, 3))
    plan[:, 0] = np.linspace(0.0, 0.45, settings.horizon + 1)
    for _ in range(3):
        assert_bounded(tracker.step(np.zeros(3), plan), settings.limits)
    poisoned = plan.copy()
    poisoned[where] = bad
    with pytest.raises(ValueError, match=r"^eta_plan: expected finite numbers"):
        tracker.step(np.zeros(3), poisoned)
    nu = tracker.step(np.zeros(3), plan)
    assert_bounded(nu, settings.limits)
    assert tracker.info.status is SolverStatus.SOLVED, tracker.info.status
    assert not tracker.info.fallback
    assert tracker.info.qp_count == settings.solver.sqp_iterations


@pytest.mark.parametrize("bad, why", [(10**400, "int too large"), ("1.0x", "could not convert"),
                                      (1j, "complex")], ids=["huge-int", "string", "complex"])
def test_tracker_refuses_a_plan_entry_that_is_no_real_number_and_carries_on(bad, why):
    """A plan given as nested lists with an entry no float can hold is refused as a
    ValueError naming ``eta_plan`` (not numpy's OverflowError or TypeError); the tracker
    then steps on with a valid plan."""
    settings = TrackerSettings()
    tracker = Tracker(settings)
    plan = np.zeros((settings.horizon + 1, 3))
    plan[:, 0] = np.linspace(0.0, 0.45, settings.horizon + 1)
    tracker.step(np.zeros(3), plan)
    poisoned: list[list[object]] = plan.tolist()
    poisoned[2][1] = bad
    with pytest.raises(ValueError, match=rf"^eta_plan: expected real numbers \(.*{why}"):
        tracker.step(np.zeros(3), poisoned)
    assert_bounded(tracker.step(np.zeros(3), plan), settings.limits)
    assert tracker.info.status is SolverStatus.SOLVED and not tracker.info.fallback


@pytest.mark.parametrize("rate", [False, True], ids=["box", "box+rate"])
@pytest.mark.parametrize("nu_prev", [[5.0, 5.0, 5.0], [1e300, 0, 0]], ids=["outside-box", "huge"])
def test_tracker_with_a_wild_previous_input_stays_bounded(rate, nu_prev):
    """A finite ``nu_prev`` far outside the bounds: the output stays in the box."""
    limits = Limits(1.0, 1.0, 1.0, du=1.0, dv=1.0, dr=1.0) if rate else Limits(1.0, 1.0, 1.0)
    settings = TrackerSettings(limits=limits)
    tracker = Tracker(settings)
    plan = np.zeros((settings.horizon + 1, 3))
    plan[:, 0] = np.linspace(0.0, 0.45, settings.horizon + 1)
    for _ in range(2):
        assert_bounded(tracker.step(np.zeros(3), plan, np.asarray(nu_prev, float)), limits)
        assert_bounded(tracker.step(np.zeros(3), plan), limits)


@pytest.mark.parametrize("nu_prev", [[math.nan, 0, 0], [0, math.inf, 0], [0, 0, -math.inf],
                                     [1.0, 2.0], 5.0, ["1", "2", "3"]],
                         ids=["nan", "inf", "-inf", "short", "scalar", "strings"])
def test_tracker_refuses_a_bad_previous_input(nu_prev):
    tracker = Tracker(TrackerSettings())
    plan = np.zeros((10, 3))
    with pytest.raises(ValueError, match=r"^nu_prev: "):
        tracker.step(np.zeros(3), plan, nu_prev)
    assert_bounded(tracker.step(np.zeros(3), plan), TrackerSettings().limits)


def test_tracker_refuses_bad_eta_and_plan_shape():
    tracker = Tracker(TrackerSettings())
    plan = np.zeros((10, 3))
    with pytest.raises(ValueError, match=r"^eta\b"):
        tracker.step([0.0, math.nan, 0.0], plan)
    with pytest.raises(ValueError, match=r"^eta_plan\b"):
        tracker.step(np.zeros(3), np.zeros((9, 3)))
    assert_bounded(tracker.step(np.zeros(3), plan), TrackerSettings().limits)


# ====================================================================== hard cases


def test_vehicle_starting_inside_an_obstacle_gets_out():
    """Polyline, start 0.05 m from the point obstacle's centre (inflated radius 0.2 m)."""
    scenario = rti_mpc.load_scenario("polyline")
    centre = np.asarray(scenario.obstacles[0].position)
    start = (centre[0] + 0.05, centre[1], math.pi / 4)
    scenario = dataclasses.replace(scenario, initial_state=start)
    ctrl = Controller.from_scenario(scenario)
    step_ok(ctrl, start, 0.0, scenario.limits)
    assert ctrl.info.inside_obstacle
    assert ctrl.info.clearance < 0.0
    assert ctrl.info.clearance == pytest.approx(0.05 - scenario.vehicle_radius, abs=1e-12)
    run = closed_loop(scenario, 300)
    assert run["inside"][0] and run["measured_clearance"][0] < 0.0
    clearance = run["clearance"].min(axis=1)  # of the state after each step
    out = int(np.argmax(clearance > 0.0))
    assert clearance[out] > 0.0 and out < 20, f"still inside after {out} steps"
    assert np.all(clearance[out:] > 0.0), clearance[out:].min()
    assert np.all(run["measured_clearance"][out + 1 :] > 0.0)
    assert not run["inside"][out + 1 :].any()


def test_obstacle_on_the_goal():
    """A point obstacle on the reference's end point: no crash, never touched, stops near."""
    scenario = rti_mpc.load_scenario("polyline")
    goal = np.asarray(scenario.reference.points[-1])
    scenario = dataclasses.replace(
        scenario, obstacles=scenario.obstacles + (PointObstacle(tuple(goal)),))
    run = closed_loop(scenario, 500)
    assert np.all(run["clearance"] > 0.0), run["clearance"].min(axis=0)
    # it stops near it: parked on the inflated obstacle's margin, at most creeping
    final = run["states"][-1, :2]
    assert np.hypot(*(final - goal)) < 0.5
    last = run["states"][-101:, :2]
    travelled = np.hypot(*np.diff(last, axis=0).T).sum()
    assert travelled < 0.05, f"moved {travelled:.3g} m over the last 100 steps"


def test_zero_length_segment_acts_as_a_point():
    base = rti_mpc.load_scenario("polyline")
    position = base.obstacles[0].position
    as_point = dataclasses.replace(base, obstacles=(PointObstacle(position),) + base.obstacles[1:])
    as_segment = dataclasses.replace(
        base, obstacles=(SegmentObstacle(position, position),) + base.obstacles[1:])
    a = closed_loop(as_point, 300)
    b = closed_loop(as_segment, 300)
    np.testing.assert_allclose(b["states"], a["states"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(b["inputs"], a["inputs"], rtol=0, atol=1e-9)
    assert np.all(a["clearance"] > 0.0)


@pytest.mark.parametrize("name", SCENARIOS)
def test_two_overlapping_obstacles_on_the_path(name):
    base = rti_mpc.load_scenario(name)
    if name == "polyline":
        # the first leg runs through (5, 2) at 45 degrees
        discs = (CircleObstacle((5.0, 2.0), 0.4), CircleObstacle((5.4, 2.3), 0.4))
        goal, steps = np.asarray(base.reference.points[-1]), 400
    else:
        # on the circle of radius 10 at its quarter turn (t = pi, at (10, 0))
        discs = (CircleObstacle((10.0, 0.0), 0.4), CircleObstacle((9.8, 0.5), 0.4))
        goal, steps = None, 300
    assert np.hypot(*np.subtract(discs[0].center, discs[1].center)) < 0.8  # they overlap
    scenario = dataclasses.replace(base, obstacles=discs)
    run = closed_loop(scenario, steps)
    assert np.all(run["clearance"] > 0.0), run["clearance"].min(axis=0)
    if goal is not None:
        assert np.hypot(*(run["states"][-1, :2] - goal)) < 0.05
    else:
        # passed them: back on the reference afterwards
        ref = scenario.reference.evaluate(scenario.dt * np.arange(steps + 1))
        err = np.hypot(*(run["states"][-20:, :2] - ref[-20:, :2]).T)
        assert err.max() < 0.2, err.max()


# The closed loop itself amplifies an ulp of the measured heading: one 1e-15 rad
# perturbation at step 1 moves the circle's inputs by 8e-7 within 50 steps (measured
# after the core redesign, which rounds in a different order: 1.05e-6 here, where the
# first release happened to stay under 1e-6). So the comparison with the plain run
# allows 1e-5, still five orders below the 0.2-0.8 of a core that lets the branch
# matter; the rounding itself is pinned down by comparing with a run that measures
# exactly ``(psi + 2 pi k) - 2 pi k`` (observed <= 1.1e-9 on both scenarios at OSQP's own
# relaxation, 1.6). At 1.5, the default since, that comparison is looser on the polyline:
# 1e-11 over 40 samples, then growing to 1.1e-8 over the last ten, as the closed loop
# amplifies it (the plain comparison reads 8e-9 there); 1.9e-10 on the circle.
BRANCH_TOL = 1e-5
ROUNDING_TOL = 1e-7


@pytest.mark.parametrize("name", SCENARIOS)
def test_heading_branch_does_not_matter(name):
    """psi + 2 pi k, k = 0..50 on successive steps: the same inputs as without.

    The core moves the heading to the branch nearest zero before OSQP sees it, so
    the QPs are the same up to the rounding of ``psi + 2 pi k - 2 pi k`` (an ulp of
    2 pi 50, about 1e-13), which the closed loop carries along (see BRANCH_TOL).
    """
    scenario = rti_mpc.load_scenario(name)
    plain = closed_loop(scenario, 51)
    turned = closed_loop(scenario, 51, heading_offset=lambda n: 2.0 * math.pi * n)
    # the plain run, but measuring the heading after the round trip through branch k
    rounded = _rounded_heading_loop(scenario, 51)
    diff = np.abs(turned["inputs"] - plain["inputs"]).max(axis=1)
    first = int(np.argmax(diff > BRANCH_TOL))
    assert diff.max() <= BRANCH_TOL, (
        f"inputs differ by up to {diff.max():.3g} (first at step {first}: "
        f"{turned['inputs'][first]} vs {plain['inputs'][first]})")
    rounding = np.abs(turned["inputs"] - rounded).max()
    assert rounding <= ROUNDING_TOL, f"differs from the rounded-heading run by {rounding:.3g}"


def _rounded_heading_loop(scenario: rti_mpc.Scenario, steps: int) -> np.ndarray:
    """Inputs of a closed loop measuring ``(psi + 2 pi n) - 2 pi n`` at step n."""
    ctrl = Controller.from_scenario(scenario)
    eta = np.array(scenario.initial_state, dtype=float)
    inputs = []
    for n in range(steps):
        measured = eta.copy()
        measured[2] = (measured[2] + 2.0 * math.pi * n) - 2.0 * math.pi * n
        nu = step_ok(ctrl, measured, n * scenario.dt, scenario.limits)
        inputs.append(nu)
        eta = euler_step(eta, nu, scenario.dt)
    return np.asarray(inputs)


def test_steps_beyond_the_reference_end():
    """Polyline for 500 steps (the reference ends at 15 s = 300 steps): it holds its end."""
    scenario = rti_mpc.load_scenario("polyline")
    end = np.asarray(scenario.reference.points[-1])
    run = closed_loop(scenario, 500)
    ctrl = run["controller"]
    held = scenario.reference.evaluate(np.array([15.0, 20.0, 25.0, 1e6]))
    assert np.array_equal(held[:, :2], np.tile(end, (4, 1)))
    # the re-planner's reference horizon at the last step is the held end point
    assert np.array_equal(ctrl.replanner.reference[:, :2], np.tile(end, (ctrl.plan.shape[0], 1)))
    final = run["states"][-1, :2]
    assert np.hypot(*(final - end)) < 0.05
    dist = np.hypot(*(run["states"][400:, :2] - end).T)
    assert dist.max() < 0.05  # settled, not just passing through


# ============================================================ reset and determinism


@pytest.mark.parametrize("name", SCENARIOS)
def test_two_fresh_controllers_are_bit_identical(name):
    scenario = rti_mpc.load_scenario(name)
    a = closed_loop(scenario, 120)
    b = closed_loop(scenario, 120)
    assert np.array_equal(a["inputs"], b["inputs"])
    assert np.array_equal(a["plans"], b["plans"])


@pytest.mark.parametrize("name", SCENARIOS)
def test_reset_controller_repeats_a_fresh_run(name):
    """``reset()`` forgets every previous solution: a rerun equals a fresh controller's run."""
    scenario = rti_mpc.load_scenario(name)
    fresh = closed_loop(scenario, 60)
    ctrl = Controller.from_scenario(scenario)
    closed_loop(scenario, 60, controller=ctrl)
    ctrl.reset()
    again = closed_loop(scenario, 60, controller=ctrl)
    diff = np.abs(again["inputs"] - fresh["inputs"]).max(axis=1)
    assert diff.max() == 0.0, (
        f"after reset() inputs differ from a fresh controller's by up to {diff.max():.3g} "
        f"(first at step {int(np.argmax(diff > 0))})")


def test_a_failure_streak_warns_once():
    """A fallback warns (RtiMpcWarning) at the start of each streak of failures, not every step."""
    scenario = rti_mpc.load_scenario("circle")
    ctrl = Controller.from_scenario(scenario)
    eta = np.array(scenario.initial_state)
    for n in range(20):
        eta = euler_step(eta, step_ok(ctrl, eta, n * scenario.dt, scenario.limits), scenario.dt)
    _set_fault(ctrl, "tracker", MAX_ITER_FAULT)
    with pytest.warns(rti_mpc.RtiMpcWarning, match="fell back to the shifted previous") as caught:
        for n in range(20, 24):
            eta = euler_step(eta, step_ok(ctrl, eta, n * scenario.dt, scenario.limits),
                             scenario.dt)
    assert len(caught) == 1
    _set_fault(ctrl, "tracker", None)
    import warnings as _w
    with _w.catch_warnings():
        _w.simplefilter("error", rti_mpc.RtiMpcWarning)
        step_ok(ctrl, eta, 24 * scenario.dt, scenario.limits)
    assert ctrl.info.tracker.status is SolverStatus.SOLVED


@pytest.mark.parametrize("name", ["circle", "polyline"])
def test_the_rescue_backend_solves_what_osqp_fails_on(name):
    """A permanent OSQP fault on the re-planner is rescued by DAQP: no fallback at all,
    and the plans are those of a re-planner that runs on DAQP from the start."""
    scenario = rti_mpc.load_scenario(name)
    faulty = Controller.from_scenario(scenario)
    daqp_replanner = dataclasses.replace(
        scenario.replanner, solver=dataclasses.replace(scenario.replanner.solver, backend="daqp"))
    reference = Controller.from_scenario(dataclasses.replace(scenario, replanner=daqp_replanner))
    faulty.replanner.core.backend._solver.update_settings(**MAX_ITER_FAULT)
    eta = np.array(scenario.initial_state, dtype=float)
    qps = []
    for n in range(120):
        t = n * scenario.dt
        nu = faulty.step(eta, t).copy()
        reference.step(eta, t)
        info = faulty.info.replanner
        assert info.rescued and not info.fallback and info.status is SolverStatus.SOLVED
        np.testing.assert_allclose(faulty.plan, reference.plan, rtol=0, atol=1e-9)
        qps.append(info.qp_count)
        eta = euler_step(eta, nu, scenario.dt)
    # every QP rescued: the first, cold step's first_step_iterations, one a sample after
    # it, two where a plan stalls
    first = scenario.replanner.solver.first_step_iterations
    assert qps[0] == first and set(qps[1:]) <= {1, 2}
    assert faulty.info.replanner.rescue_count == sum(qps)
    assert faulty.info.replanner.fallback_count == 0


def test_a_streak_of_rescued_steps_warns_once():
    scenario = rti_mpc.load_scenario("circle")
    controller = Controller.from_scenario(scenario)
    controller.replanner.core.backend._solver.update_settings(**MAX_ITER_FAULT)
    eta = np.array(scenario.initial_state, dtype=float)
    with pytest.warns(rti_mpc.RtiMpcWarning) as caught:
        for n in range(30):
            eta = euler_step(eta, controller.step(eta, n * scenario.dt), scenario.dt)
    rescued = [w for w in caught if "rescue backend" in str(w.message)]
    assert len(rescued) == 1
    assert controller.info.replanner.rescue_count >= 30


@pytest.mark.parametrize("layer", ["replanner", "tracker", "tracker-estimating"])
@pytest.mark.parametrize("bad", [math.nan, math.inf], ids=["nan", "inf"])
def test_a_refused_nu_prev_changes_nothing(circle, layer, bad):
    """``prepare`` refusing ``nu_prev`` leaves the layer as the last preparation left it.

    Twins run the same steps; one of them is also handed a bad input between a
    preparation and its feedback, finite but for its last entry (the check comes after
    the copy): both feedbacks agree to the bit. The estimating tracker reads its last
    input in the feedback too (the disturbance estimate).
    """
    tracker_settings = circle.tracker
    if layer == "tracker-estimating":
        tracker_settings = dataclasses.replace(tracker_settings, disturbance_time_constant=0.5)
    twins = []
    for _ in range(2):
        if layer == "replanner":
            twins.append(rti_mpc.Replanner(circle.replanner, circle.reference, circle.obstacles,
                                           circle.vehicle_radius))
        else:
            twins.append(Tracker(tracker_settings))
    plan = np.zeros((circle.tracker.horizon + 1, 3))
    plan[:, 0] = np.linspace(0.0, 0.5, plan.shape[0])
    eta, nu = np.array(circle.initial_state, float), np.array([0.4, 0.0, 0.1])
    outputs = []
    for n, twin in enumerate(twins):
        x = eta.copy()
        for k in range(6):
            prepare = ((lambda v, tw=twin, k=k: tw.prepare(k * circle.dt, v))
                       if layer == "replanner" else (lambda v, tw=twin: tw.prepare(plan, v)))
            prepare(nu)
            if n == 1 and k >= 3:
                with pytest.raises(ValueError, match="nu_prev"):
                    prepare([0.5, 0.1, bad])
            out = twin.feedback(x)
            x = x + 0.01 * (k + 1)
        outputs.append((np.array(out, copy=True), twin.info.status, twin.info.fallback))
    assert np.array_equal(outputs[0][0], outputs[1][0])
    assert outputs[0][1:] == outputs[1][1:] == (SolverStatus.SOLVED, False)


def test_a_tracker_reset_alone_keeps_the_controller_s_last_input(circle):
    """The controller rate-limits its next command from the input the vehicle has.

    A tracker reset on its own (after a fault, say) forgets the tracker's last output,
    not the controller's: the next command keeps the rate band around the last one.
    """
    limits = Limits(circle.limits.u, circle.limits.v, circle.limits.r, du=1.0, dv=1.0, dr=1.0)
    controller = Controller(
        circle.reference, circle.obstacles, vehicle_radius=circle.vehicle_radius,
        replanner=dataclasses.replace(circle.replanner, limits=limits),
        tracker=dataclasses.replace(circle.tracker, limits=limits))
    eta = np.array(circle.initial_state, float)
    for n in range(40):
        nu = controller.step(eta, n * circle.dt).copy()
        eta = euler_step(eta, nu, circle.dt)
    assert np.abs(nu).max() > 0.5  # under way, far from rest
    controller.tracker.reset()
    assert np.array_equal(controller.last_input, nu)
    following = controller.step(eta, 40 * circle.dt)
    step = np.asarray(limits.rate_upper) * circle.dt
    assert np.all(np.abs(following - nu) <= step * (1 + 1e-9)), (following, nu, step)


def test_inspecting_the_qp_keeps_the_last_input(circle):
    """``RtiCore.qp_matrices`` between a preparation and its feedback changes no command.

    It builds the QP for the ``u_prev`` it is given; the layer's own last input (its rate
    band, its disturbance estimate) stays the preparation's.
    """
    settings = dataclasses.replace(circle.tracker, disturbance_time_constant=0.5)
    plan = np.zeros((settings.horizon + 1, 3))
    plan[:, 0] = np.linspace(0.0, 0.5, plan.shape[0])
    outputs = []
    for inspect in (False, True):
        tracker, x = Tracker(settings), np.array(circle.initial_state, float)
        for k in range(6):
            tracker.prepare(plan, [0.4, 0.0, 0.1])
            if inspect and k >= 2:
                tracker.core.qp_matrices(tracker.cost, x, np.array([-1.0, 0.5, 0.3]))
            out = tracker.feedback(x)
            x = x + 0.01 * (k + 1)
        outputs.append(np.array(out, copy=True))
    assert np.array_equal(outputs[0], outputs[1])


# the one-QP sample's short path against the loop it shortens: solved, refused
# ("solved" outside the bounds), rescued and fallen-back QPs, cold restarts, the advanced
# step, a re-planner at every second sample, a kinematic re-planner over a dynamic
# tracker, the tracker's disturbance estimate
def _multirate(scenario):
    return dataclasses.replace(scenario, replanner=dataclasses.replace(
        scenario.replanner, dt=2 * scenario.dt, horizon=5, control_horizon=2))


def _estimating(scenario):
    return dataclasses.replace(scenario, tracker=dataclasses.replace(
        scenario.tracker, disturbance_time_constant=0.5))


SHORT_PATH_CASES = [
    pytest.param("circle", None, "osqp", {}, id="circle-osqp"),
    pytest.param("polyline", None, "daqp", {}, id="polyline-daqp"),
    # capped OSQP: some QPs fail, DAQP rescues them
    pytest.param("polyline", None, "osqp", dict(max_iter=25), id="osqp-capped-rescued"),
    # capped OSQP without a rescue: solved QPs among refused and failed ones, which fall
    # back, every second failure in a row a cold restart
    # (the cap is tuned to the relaxation: at 1.5, 200 is never reached, and at 1.6 150
    # fails every QP; the case asserts that it meets solved QPs, fallbacks and restarts)
    pytest.param("circle", None, "osqp", dict(max_iter=150, rescue=None, relaxation=1.5,
                                              max_consecutive_failures=2),
                 id="osqp-capped-fallback-cold"),
    # a bound tolerance no iterative solution meets: solved QPs refused, then rescued
    pytest.param("circle", None, "osqp", dict(bound_tolerance=1e-12), id="osqp-refused"),
    pytest.param("circle", None, "daqp", dict(advanced_step=True), id="advanced-step"),
    pytest.param("circle", _multirate, "osqp", {}, id="multirate"),
    pytest.param("otter-circle", None, "daqp", {}, id="kinematic-over-dynamic"),
    pytest.param("polyline", _estimating, "osqp", {}, id="disturbance-estimate"),
]


def _step_recording_warnings(controller: Controller, eta: np.ndarray, t: float):
    """``controller.step`` and the warnings it gave: message, file and line of each."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        nu = controller.step(eta, t).copy()
    return nu, [(str(w.message), w.filename, w.lineno) for w in caught]


@pytest.mark.parametrize("name, adapt, backend, changes", SHORT_PATH_CASES)
def test_the_one_qp_feedback_is_the_loop_s_one_qp_case(name, adapt, backend, changes):
    """A sample of one QP (the default) takes a short path through ``RtiCore.feedback``.

    Switched off (``_single_qp``), the same core runs its general SQP loop with one
    iteration: over a run (on a plant that drifts, for the disturbance estimate) the
    commands, plans, warnings (where they point included) and every field of the step
    information are the same, also where QPs fail, are refused, rescued or fall back.
    """
    scenario = rti_mpc.load_scenario(name).with_solver(backend=backend, **changes)
    if adapt is not None:
        scenario = adapt(scenario)
    short, loop = Controller.from_scenario(scenario), Controller.from_scenario(scenario)
    for layer in (loop.replanner, loop.tracker):
        assert layer.core._single_qp  # the default takes the short path ...
        layer.core._single_qp = False  # ... which this one does not
    fields = [f.name for f in dataclasses.fields(rti_mpc.StepInfo) if not f.name.endswith("time")]
    plant = short.tracker.model
    drift = np.zeros(plant.nx)
    drift[:2] = 0.002  # m per sample: a current the models do not know
    eta = np.array(scenario.initial_state, dtype=float)
    branches = set()
    restarts = 0  # samples whose failures made the re-planner restart cold at the next
    for n in range(min(scenario.steps, 300)):
        nu, said = _step_recording_warnings(short, eta, n * scenario.dt)
        nu_loop, said_loop = _step_recording_warnings(loop, eta, n * scenario.dt)
        assert np.array_equal(nu, nu_loop) and said == said_loop, (n, nu, nu_loop, said, said_loop)
        assert np.array_equal(short.plan, loop.plan)
        for a, b in ((short.info.replanner, loop.info.replanner),
                     (short.info.tracker, loop.info.tracker)):
            for f in fields:
                x, y = getattr(a, f), getattr(b, f)
                assert x == y or (x != x and y != y), (n, f, x, y)  # NaN: a fallback's objective
            branches.add((a.fallback, a.rescued, a.qp_count))
        restarts += short.replanner.core._cold
        eta = plant.step(eta, nu, scenario.dt) + drift
    assert np.array_equal(short.tracker._estimate, loop.tracker._estimate)
    # each case reaches what it is there for
    if changes.get("max_iter") or "bound_tolerance" in changes:
        assert any(fallback or rescued for fallback, rescued, _ in branches), branches
    if changes.get("rescue", "daqp") is None:
        assert any(fallback for fallback, _, _ in branches), branches
        assert any(not fallback and not rescued for fallback, rescued, _ in branches), branches
    if changes.get("max_consecutive_failures"):
        assert restarts > 0
    if changes.get("advanced_step"):  # the preparation's QP counts in the step's
        assert any(count == 2 for _, _, count in branches), branches
    if adapt is _multirate:
        assert short.replan_every == 2
    assert short._same_models == (name != "otter-circle")
    assert np.any(short.tracker._estimate != 0.0) == (adapt is _estimating)
