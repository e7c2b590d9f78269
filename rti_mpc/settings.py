"""Frozen, validated settings of every layer.

Each dataclass checks its fields in ``__post_init__`` and raises ``ValueError``
naming the field, so a typo or an out-of-range value fails at construction and
never deep inside a solve.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .models import Model, kinematic_model
from .validation import count, flag, non_negative, positive, real, vector

__all__ = [
    "Limits",
    "SolverSettings",
    "TrackerSettings",
    "ReplannerSettings",
    "BacksteppingSettings",
]

Triple = tuple[float, float, float]


BACKENDS = ("osqp", "daqp")
"""The QP backends named by a plain word; ``"qpsolvers:NAME"`` names any other."""
QPSOLVERS_PREFIX = "qpsolvers:"


def _check_backend(owner: str, value: object, field_name: str = "backend") -> None:
    # Only the spelling is checked: importing qpsolvers here would make settings heavy.
    if not isinstance(value, str) or not (
        value in BACKENDS or (value.startswith(QPSOLVERS_PREFIX) and value[len(QPSOLVERS_PREFIX):])
    ):
        raise ValueError(f"{owner}.{field_name}: expected 'osqp', 'daqp' or 'qpsolvers:NAME', "
                         f"got {value!r}")


@dataclass(frozen=True)
class Limits:
    """Box bounds on the body-frame velocity input nu = [u, v, r].

    Parameters
    ----------
    u, v : float
        Surge and sway speed bounds [m/s]: ``|u| <= u``, ``|v| <= v``.
    r : float
        Yaw-rate bound [rad/s].
    du, dv : float or None
        Optional bounds on the surge and sway rate of change [m/s^2].
    dr : float or None
        Optional bound on the yaw-rate rate of change [rad/s^2].
    """

    u: float
    v: float
    r: float
    du: float | None = None
    dv: float | None = None
    dr: float | None = None

    def __post_init__(self) -> None:
        for name in ("u", "v", "r"):
            object.__setattr__(self, name, positive(f"Limits.{name}", getattr(self, name)))
        for name in ("du", "dv", "dr"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, positive(f"Limits.{name}", value))

    @property
    def upper(self) -> np.ndarray:
        """Input upper bounds [u, v, r], shape (3,) [m/s, m/s, rad/s]."""
        return np.array([self.u, self.v, self.r])

    @property
    def has_rate_limits(self) -> bool:
        """Whether any rate bound is set."""
        return any(x is not None for x in (self.du, self.dv, self.dr))

    @property
    def rate_upper(self) -> np.ndarray:
        """Rate bounds [du, dv, dr], shape (3,); ``inf`` where unset."""
        return np.array([math.inf if x is None else x for x in (self.du, self.dv, self.dr)])


@dataclass(frozen=True)
class SolverSettings:
    """How the one QP per sample is solved.

    Parameters
    ----------
    backend : str
        Which QP solver the core uses: ``"osqp"``: sparse fixed-pattern ADMM
        (default); ``"daqp"``: condensed dense active-set, exact (a QP with only
        bounds, a layer's without rate limits and clearance rows, and one with bounds
        and soft clearance rows only, a layer's without rate limits, by its own exact
        active-set kernels, see :class:`~rti_mpc.backends.daqp_backend.DaqpBackend`);
        ``"qpsolvers:NAME"``: any solver qpsolvers knows, the slow path for research
        and cross-checks (``NAME`` non-empty, e.g. ``"qpsolvers:clarabel"``; whether
        qpsolvers has it is checked when the core is built, not here).
    sqp_iterations : int
        Linearise-and-solve repetitions per sample. 1 is the real-time iteration;
        more converge toward the full NLP solution (used by tests and baselines)
        where full Gauss-Newton steps converge. With large residuals (a reference
        the bounds cannot follow) undamped steps can cycle between two points:
        ``input_regularization`` > 0 damps them (tests show both).
    first_step_iterations : int
        Repetitions at the very first sample, when there is no previous solution to
        shift: a cold first step otherwise makes the first speed jump.
    eps_abs, eps_rel : float
        OSQP's absolute and relative tolerances.
    max_iter : int
        OSQP's iteration cap per QP; DAQP's too (the dense backend's box kernel stops
        after ``min(max_iter, 5 n + 10)`` for n variables, its soft kernel after
        ``min(max_iter, 5 (n + m) + 10)`` with m soft rows, and hands the QP to DAQP).
    time_limit : float or None
        Per-QP wall-time budget [s] passed to OSQP; ``None`` for no limit.
    polishing : bool
        OSQP solution polishing (slower, more accurate active set).
    rho : float
        OSQP's initial ADMM step size.
    relaxation : float
        OSQP's relaxation parameter (its ``alpha``), in (0, 2), for ``backend = "osqp"``
        and an OSQP rescue (not ``"qpsolvers:osqp"``): 1.5, below OSQP's own
        1.6, because the warm-started QPs of consecutive samples then meet OSQP's
        termination check (every 5th iteration) sooner. Measured on the 2-core VM
        (2026-12-21, closed loops of both values stepped alternately in one process, 20
        rounds): the OSQP circle's step 0.86x (the re-planner's mean iterations 11.5 ->
        8.8, the tracker's 8.5 -> 6.4), the polyline's 0.93x, the feedback latency 0.77x
        and 0.89x; the accuracy against the exactly solved QP as before
        (``tests/test_accuracy.py``); every stress criterion held on OSQP
        (``bench/results/stress.md``; the numbers in ``docs/performance-notes.md``).
        1.4 was as fast on the circle and 0.94x of 1.5's step on the polyline (another
        run, 8 rounds), but rescued twice as many tracker QPs on the stress scenes
        dense_field and long_horizon (25 % of their samples on the Euler plant, against
        11-14 %); 1.8 took 2-3 times the iterations.
    input_regularization : float
        Levenberg-Marquardt weight on the change of the free inputs from their
        linearisation point; it vanishes at a converged solution, so it damps the
        step without moving the answer.
    slack_weight, slack_weight_linear : float
        Quadratic and linear (exact-penalty) weights on the clearance slacks.
    max_consecutive_failures : int
        After this many failed QPs in a row the core drops its warm start and
        restarts cold.
    warm_start : bool
        Warm-start OSQP's primal and dual from the shifted previous solution;
        ``False`` starts every QP from zero (for comparisons).
    scaling : int
        OSQP's Ruiz equilibration passes (0, the default, for none). They are redone at
        every update of the matrices, which was most of OSQP's preparation time; with
        ``unit_scaling`` the QP is already in units near one, and on the stress scenes
        no passes held every criterion where 1, 4 and 10 passes each missed one or two,
        at 0.73-0.75x the step time of 10 on the built-ins (the latency unchanged);
        the re-planner is somewhat less accurate, the tracker as accurate (see
        ``docs/performance-notes.md``).
    unit_scaling : bool
        Solve in scaled variables instead of SI units. OSQP gets positions (and
        clearance slacks) measured in the layer's length scale (the way covered over the
        horizon at the speed bound), inputs in their bounds, headings in radians and each
        row in the unit of what it constrains: the same problem in other units is then
        the same numbers to OSQP. DAQP (whose condensed QP has no positions) solves for
        the inputs in their bounds where some bound lies outside [0.01, 100] (forces in
        newtons; the kinematic model's speeds and rates are left as they are): its
        tolerances are absolute, and forces in newtons made it cycle (the supply
        vessel's tracker: the cap of 1000 iterations reached at 7 to 96 of 400 samples;
        scaled, a median of 1 iteration and none capped). On by default; ``False`` (with
        ``scaling = 10``) gives the first release's SI-unit QP: on the stress scenes
        OSQP's x25 copies then end 1-4 % of the scene off (0.00-0.4 % scaled), while on
        the built-ins (with 10 equilibration passes) its inputs are somewhat closer to
        the exact QP's (98th percentile 1-10 % of the bound against 7-12 %,
        ``tests/test_accuracy.py``; on the hairpin stress scene the tracker's 5 % against
        45 %). Where accuracy matters, DAQP is exact.
    bound_tolerance : float
        How far a solved QP's free inputs may lie outside their box or rate band and
        still be acted on, as a share of each input's larger bound magnitude (in the
        input's own unit where it has no finite, non-zero bound; the same share for the
        rate band; ``inf`` for no check, which a scenario file cannot write: it allows
        only finite numbers, so a large value stands for it). Farther out the QP counts as
        ``SOLVED_INACCURATE``: the rescue backend solves it, or the step falls back.
        An iterative solver's tolerances are relative to its largest rows, so a
        measurement far from the prediction can let a "solved" input miss its bound by
        a tenth of it (measured on OSQP at eps 1e-4: 14 % with a reference 50 m away
        and 0.1 m/s bounds). The default, 0.1 %, also catches some of OSQP's ordinary
        inaccuracy, which the rescue then solves exactly: on the stress scenes
        dense_field and long_horizon OSQP's QPs are rescued at up to 14 % of the samples
        in a layer (``bench/results/stress.md``: dense_field's re-planner 11 %, the
        trackers 6-14 %, long_horizon's re-planner under 1 %); measured earlier, at 1 %
        the trackers were never rescued and dense_field's re-planner at under 1 %
        (long_horizon's stayed at 8-12 %, its iteration cap), with the criteria alike
        but for lawnmower's yaw flips on OSQP (8 against the converged loop's 6).
    extra_iterations : int
        QPs a sample may add after its ``sqp_iterations`` when the last solution strays
        from the model: the layer is linearised again at that solution and the QP solved
        once more (a second Gauss-Newton step where the first one's linear model was
        poor, as in a turn sharper than the yaw-rate bound allows). 0 (the default)
        solves exactly ``sqp_iterations`` QPs every sample. Measured on the stress
        scenes (``bench/stress``) with 1: the hairpin takes the extra QP at 5 of 320
        samples and its RMS error falls from 1.52 to 1.35 times the converged loop's;
        but where the re-planner can never catch up (a reference faster than the
        bounds) the extra QPs come and go with rounding, so the closed loop depends on
        it (the x25 copy ended 2-6 % of the scene off instead of 0.2 %) and the yaw
        rate flipped more (18 times against the converged loop's 9). (Measured before
        ``stall_iterations``, whose default now takes the hairpin to 1.18 times.)
    stall_iterations : int
        QPs a sample may add after its last planned one when that solution's plan
        stalls (``stall_share``): the layer is linearised again at that solution and the
        QP solved once more. A plan halted in front of an obstacle is a poor point to
        linearise at: at low speed the model's positions barely depend on the heading,
        so one Gauss-Newton step from there sees little of what turning buys at speed,
        and the real-time plan creeps along a clearance row for many samples where the
        converged one swings past. Measured on the stress scenes (``bench/stress``,
        DAQP, 1 against 0): the hairpin's RMS error 1.52 -> 1.18 times the converged
        loop's (0.573 -> 0.448 m; with the current 0.911 -> 0.770 m against 0.704 m),
        with a second QP at 17 of its 320 samples; with its two obstacles moved by up to
        5 cm (12 scenes) a median of 1.52 -> 1.22 times, none above 1.5 (before: 7); at
        horizons of 16, 20 and 24 stages 3.31 -> 2.01, 1.62 -> 1.17 and 1.13 -> 1.04
        times. The other stress scenes move by under 0.02 m, the built-ins' RMS errors
        by under 1e-4 m. An extra QP that fails (on the rescue backend too) is dropped:
        the sample keeps the solution it had. The judgement comes with every sample's
        solution (one kernel call); where a second QP is taken the sample's feedback
        costs a linearisation and a QP more (about twice its latency; no time budget
        cuts it short). 0 solves exactly
        ``sqp_iterations`` QPs every sample (as does the paper's profile, which
        iterates to convergence anyway). Not :attr:`ControllerInfo.stalled
        <rti_mpc.controller.ControllerInfo.stalled>`, which watches the vehicle's
        progress, not the plan's.
    stall_share : float
        What counts as stalled, in (0, 1]: a stage of the plan whose reference moves
        at least this share of the way at the speed bound (the layer's
        ``length_scale`` over its horizon), and whose plan advances less than this
        share of the reference's way, or of the way at the speed bound where that is
        shorter. So a plan that trails a reference faster than the bounds near full
        speed is not stalled, nor is one settling onto a reference that creeps or
        stands. Default 0.4: on the hairpin (DAQP) 0.2 gives 1.51 times the converged
        loop's RMS error, 0.3-0.7 1.18-1.19 times, 1.0 1.52 (its reference, at 2.4 m/s
        against a 2.5 m/s bound, is never judged); under OSQP the hairpin's yaw-rate
        sign flips read 2 at 0.3 and 0.5 and 1 at 0.4 and 0.7 (the converged loop's 1).
    advanced_step : bool
        The advanced-step real-time iteration (AS-RTI, as in acados): the preparation
        solves the prepared QP once at the predicted state, the shifted previous
        solution's first (where the previous sample's solution puts the system now),
        and linearises the layer again at that QP's solution; the feedback then solves
        its one QP from there. The latency from the measurement to the command is that
        of one QP, as without it; the preparation does a QP and a linearisation more. It
        helps where one Gauss-Newton step per sample is too short, a plan that must
        change its mind within a few samples. Measured with the re-planner's on
        (``bench/results/stress_advanced.md``): the hairpin's RMS error 1.52 -> 1.20
        times the converged loop's (DAQP; OSQP 1.31 -> 1.08), long_horizon's yaw sign
        flips under OSQP 5 -> 4 (the converged loop's 4), every RMS criterion of the
        stress set met; but on the hairpin with a 0.2 m/s current the loop settles 8-10
        cm further off the way back and its yaw rate weaves slowly about zero (4-5 sign
        flips against the converged loop's 2, |r| under 0.2 rad/s), so it is not the
        default (measured before ``stall_iterations``, whose default now takes the
        hairpin to 1.18 times without this option). The built-ins barely move
        (DAQP: circle RMS 0.6017 -> 0.6021 m, polyline 0.344 -> 0.337 m; OSQP 0.6018 ->
        0.6022 and 0.340 -> 0.335 m); alternating closed loops: step 1.4-1.5x, feedback
        latency 0.84-1.05x.
        A QP of the preparation that fails (on the rescue backend too) is dropped: the
        feedback starts from the shifted solution and its duals, as without the option
        (OSQP's rho reset, as after any failure; ``StepInfo.advanced_status`` says what
        it was). In a
        :class:`~rti_mpc.controller.Controller` the tracker's plan arrives with the
        measurement at a re-plan sample, so its advanced step (after the plan is known)
        counts into the feedback latency there: the option suits the re-planner. New
        data after the preparation (a second ``prepare``, ``Tracker.update_plan``) make
        the advanced step anew. Off by default.
    linearisation_tolerance : float
        What counts as straying: the largest one-step gap between the position the model
        predicts from a solution's state and input and the solution's own next position,
        as a share of the way covered in one sample at the speed bound.
    rescue : str or None
        Backend that solves the same QP when ``backend`` fails (iteration cap, time
        limit, inaccurate or non-finite result) before the core falls back: default
        ``"daqp"``, exact (for inputs far from unit size, with ``unit_scaling``), so an
        ADMM failure never becomes the vehicle's behaviour while the QP is solvable.
        ``None``, or the same name as ``backend``, falls back at once (the first
        release's behaviour).
    """

    sqp_iterations: int = 1
    first_step_iterations: int = 10
    eps_abs: float = 1e-4
    eps_rel: float = 1e-4
    max_iter: int = 1000
    time_limit: float | None = None
    polishing: bool = False
    rho: float = 0.1
    input_regularization: float = 0.0
    slack_weight: float = 1e4
    slack_weight_linear: float = 1e3
    max_consecutive_failures: int = 5
    warm_start: bool = True
    backend: str = "osqp"
    rescue: str | None = "daqp"
    scaling: int = 0
    unit_scaling: bool = True
    bound_tolerance: float = 1e-3
    extra_iterations: int = 0
    linearisation_tolerance: float = 0.01
    stall_iterations: int = 1
    stall_share: float = 0.4
    advanced_step: bool = False
    relaxation: float = 1.5

    def __post_init__(self) -> None:
        owner = "SolverSettings"
        _check_backend(owner, self.backend)
        count(f"{owner}.scaling", self.scaling, 0)
        flag(f"{owner}.unit_scaling", self.unit_scaling)
        if self.rescue is not None:
            _check_backend(owner, self.rescue, "rescue")
        flag(f"{owner}.warm_start", self.warm_start)
        count(f"{owner}.sqp_iterations", self.sqp_iterations, 1)
        count(f"{owner}.first_step_iterations", self.first_step_iterations, 1)
        count(f"{owner}.max_iter", self.max_iter, 1)
        count(f"{owner}.extra_iterations", self.extra_iterations, 0)
        count(f"{owner}.stall_iterations", self.stall_iterations, 0)
        share = positive(f"{owner}.stall_share", self.stall_share)
        if share > 1.0:
            raise ValueError(f"{owner}.stall_share: expected a share in (0, 1], got {share!r}")
        object.__setattr__(self, "stall_share", share)
        flag(f"{owner}.advanced_step", self.advanced_step)
        object.__setattr__(self, "linearisation_tolerance", positive(
            f"{owner}.linearisation_tolerance", self.linearisation_tolerance))
        count(f"{owner}.max_consecutive_failures", self.max_consecutive_failures, 1)
        for name in ("eps_abs", "eps_rel"):
            object.__setattr__(self, name, non_negative(f"{owner}.{name}", getattr(self, name)))
        if self.eps_abs == 0 and self.eps_rel == 0:
            raise ValueError(f"{owner}.eps_abs: eps_abs and eps_rel cannot both be 0")
        if self.time_limit is not None:
            object.__setattr__(self, "time_limit", positive(f"{owner}.time_limit", self.time_limit))
        flag(f"{owner}.polishing", self.polishing)
        object.__setattr__(self, "bound_tolerance", positive(
            f"{owner}.bound_tolerance", self.bound_tolerance, allow_inf=True))
        object.__setattr__(self, "rho", positive(f"{owner}.rho", self.rho))
        relaxation = real(f"{owner}.relaxation", self.relaxation)
        if not 0.0 < relaxation < 2.0:  # ADMM's relaxation converges for 0 < alpha < 2 only
            raise ValueError(f"{owner}.relaxation: expected a number in (0, 2), got "
                             f"{self.relaxation!r}")
        object.__setattr__(self, "relaxation", relaxation)
        for name in ("input_regularization", "slack_weight", "slack_weight_linear"):
            object.__setattr__(self, name, non_negative(f"{owner}.{name}", getattr(self, name)))
        if self.slack_weight == 0 and self.slack_weight_linear == 0:
            raise ValueError(f"{owner}.slack_weight: a slack needs a positive weight")


@functools.lru_cache(maxsize=64)
def _kinematic(upper: tuple[float, ...]) -> Model:
    # building a model compiles nothing but wraps its functions: share one per bound set
    return kinematic_model(upper)


@dataclass(frozen=True)
class _LayerSettings:
    horizon: int = 9
    control_horizon: int = 2
    dt: float = 0.05
    limits: Limits = field(default_factory=lambda: Limits(8.0, 8.0, 1.0))
    R: Triple = (0.01, 0.01, 0.01)
    R_delta: Triple = (0.0, 0.0, 0.0)
    solver: SolverSettings = field(default_factory=SolverSettings)
    model: Model | None = None
    damping: Triple = (0.0, 0.0, 10.0)
    adaptive_damping: bool = True

    @property
    def prediction_model(self) -> Model:
        """The model the layer predicts with: ``model``, or the kinematic model bounded by ``limits``."""
        if self.model is not None:
            return self.model
        return _kinematic(tuple(float(v) for v in self.limits.upper))

    @property
    def length_scale(self) -> float:
        """The way [m] covered over the horizon at the planned speed bound (``limits``).

        The OSQP backend measures positions in it, so the same problem in other units
        is the same problem to OSQP; the horizon's way rather than one sample's keeps
        OSQP's relative tolerance on the inputs tight when the measurement jumps far
        from the prediction.
        """
        return max(self.limits.u, self.limits.v) * self.dt * self.horizon

    @property
    def rate_limits(self) -> np.ndarray:
        """Input rate bounds, shape (nu,): the kinematic ``limits``' rates, or none for a given model."""
        if self.model is not None:
            return np.full(self.model.nu, math.inf)
        return self.limits.rate_upper

    def _validate_common(self, owner: str) -> None:
        count(f"{owner}.horizon", self.horizon, 1)
        count(f"{owner}.control_horizon", self.control_horizon, 1)
        if self.control_horizon > self.horizon:
            raise ValueError(
                f"{owner}.control_horizon: expected 1 <= control_horizon <= horizon "
                f"({self.horizon}), got {self.control_horizon}"
            )
        object.__setattr__(self, "dt", positive(f"{owner}.dt", self.dt))
        if not isinstance(self.limits, Limits):
            raise ValueError(f"{owner}.limits: expected a Limits, got {type(self.limits).__name__}")
        if not isinstance(self.solver, SolverSettings):
            raise ValueError(
                f"{owner}.solver: expected a SolverSettings, got {type(self.solver).__name__}"
            )
        if self.model is not None and not isinstance(self.model, Model):
            raise ValueError(f"{owner}.model: expected a Model, got {type(self.model).__name__}")
        n_inputs = 3 if self.model is None else self.model.nu
        for name in ("R", "R_delta"):
            value = getattr(self, name)
            # the defaults are uniform triples: spread them over a given model's inputs
            if n_inputs != 3 and value == getattr(type(self), name) and len(set(value)) == 1:
                object.__setattr__(self, name, (value[0],) * n_inputs)
            object.__setattr__(self, name, vector(f"{owner}.{name}", getattr(self, name), n_inputs))
        damping = self.damping
        if self.model is not None and damping == type(self).damping:
            # which input is a turn rate, and in what unit, is the model's business: the
            # default's 10 on a yaw rate [rad/s] would be 10 per (N m)^2 on a yaw moment,
            # a million times the supply vessel's tracking cost, freezing the moment
            damping = (0.0,) * n_inputs
        object.__setattr__(self, "damping", vector(f"{owner}.damping", damping, n_inputs))
        flag(f"{owner}.adaptive_damping", self.adaptive_damping)


@dataclass(frozen=True)
class TrackerSettings(_LayerSettings):
    """The MPC tracker (paper eqs. 6-10).

    Parameters
    ----------
    horizon : int
        Prediction horizon Np (stages).
    control_horizon : int
        Free inputs Nc; inputs after Nc are held at the last free one.
    dt : float
        Sample time T [s].
    limits : Limits
        Input bounds (and optional rate bounds).
    Q : tuple of 3 float
        Running weights on [x, y, psi] errors [1/m^2, 1/m^2, 1/rad^2].
    Q_terminal : tuple of 3 float
        Terminal weights Q0 on the last stage's error.
    R : tuple of 3 float
        Input weights on [u, v, r].
    R_delta : tuple of 3 float
        Weights on input increments (including from the last applied input).
    solver : SolverSettings
        QP and iteration settings.
    model : Model or None
        Prediction model; ``None`` (default) is the kinematic model with the box
        ``limits`` (and its rate bounds). A given model brings its own input bounds;
        ``R`` and ``R_delta`` then have one entry per input and ``Q`` weighs its
        position and heading.
    damping : tuple of float, one per input
        Levenberg-Marquardt weights on the change of each free input from its
        linearisation point (added to ``solver.input_regularization``): they vanish at a
        converged plan, so they damp the real-time iteration's step without moving its
        fixed point; a yaw-rate weight stops the period-2 chatter of a plan far behind
        its reference. Default: 10 on the yaw rate, adaptive (measured on the stress
        scenes, Euler plant: yaw sign flips 35 -> 0 behind a reference faster than the
        bounds, 9 -> 0 on a hairpin at the same RMS; circle RMS 0.6024 -> 0.6032 m,
        clearance 0.486 -> 0.485 m; polyline unchanged). A given ``model`` gets no
        damping by default, whatever its input count: the default triple is then read
        as unset (a 3-input model that wants exactly ``(0, 0, 10)`` cannot ask for it;
        ``(0, 0, 10.000001)`` can).
    adaptive_damping : bool
        Apply ``damping`` only to an input whose planned first value alternates: in full
        once its change from the last sample reverses the previous one with a product
        of the two of a hundredth of its range squared (in proportion below), decaying
        by half each calm sample (default); ``False`` keeps it always on.
    disturbance_time_constant : float or None
        Offset-free tracking: the time constant tau [s] of a first-order filter of the
        tracker's one-step prediction error, ``x_k - f(x_{k-1}, u_{k-1})`` on every
        state (the heading's wrapped), updated at each measurement (gain
        ``1 - exp(-dt / tau)`` per sample). The estimate d is taken as constant over the
        horizon: the tracker predicts with ``f(x, u) + d`` from the next sample on, so an
        unmodelled steady force (a water current, a wrong damping) leaves no steady
        tracking error. ``None`` (default) estimates nothing and predicts with the model
        alone. A tau of a few samples follows a disturbance that changes with the
        heading; below one sample the estimate passes measurement noise on (it is then
        mostly the last error). Off by default, from the built-in dynamic scenarios at a
        0.2 m/s current from four directions (tau 2, 10, 30 s): the Otter's RMS 0.17-0.19 ->
        0.15-0.18 m, the supply vessel's 0.84-0.93 -> 0.85-0.89 m (its error at the end
        0.06 -> 0.01 m), but the REMUS, whose model reads the current's cross-flow as its
        own sway and answers with large lift forces, gets an error that changes with every
        turn, which a constant d mispredicts: with the current from the north 0.88 ->
        13.4 / 10.2 / 1.40 m. A model that takes the current itself would suit it.
    """

    Q: Triple = (10.0, 10.0, 1.0)
    Q_terminal: Triple = (10.0, 10.0, 1.0)
    disturbance_time_constant: float | None = None

    def __post_init__(self) -> None:
        self._validate_common("TrackerSettings")
        object.__setattr__(self, "Q", vector("TrackerSettings.Q", self.Q, 3))
        object.__setattr__(
            self, "Q_terminal", vector("TrackerSettings.Q_terminal", self.Q_terminal, 3)
        )
        if self.disturbance_time_constant is not None:
            object.__setattr__(self, "disturbance_time_constant", positive(
                "TrackerSettings.disturbance_time_constant", self.disturbance_time_constant))

    @property
    def disturbance_gain(self) -> float:
        """The estimate's filter gain per sample, ``1 - exp(-dt / tau)`` (0 without an estimate)."""
        tau = self.disturbance_time_constant
        return 0.0 if tau is None else -math.expm1(-self.dt / tau)


@dataclass(frozen=True)
class ReplannerSettings(_LayerSettings):
    """The MPC re-planner (paper eq. 12) and its obstacle terms.

    Parameters
    ----------
    horizon, control_horizon, limits, R, R_delta, solver, model, damping, adaptive_damping
        As in :class:`TrackerSettings`.
    dt : float
        The re-planner's sample time [s], the spacing of its stages: the tracker's dt,
        or an integer multiple k of it, with which the :class:`~rti_mpc.Controller`
        re-plans at every k-th sample (``horizon`` stages then look ``horizon * dt``
        ahead) and the tracker follows the last plan in between.
    Q : tuple of 3 float
        Weights on the plan's deviation from the global reference.
    S_obs : float
        Obstacle potential weight (eq. 11), >= 0; 0 switches the potential off.
    zeta : float
        Positive regulariser in eq. 11's denominator [m^2].
    obstacle_range : float
        Range [m], checked at every stage of the horizon: an obstacle whose inflated
        distance from the stage's predicted position exceeds it adds no potential
        at that stage. The potential is shifted so it falls continuously (with zero
        slope) to zero at the range. Default 0.5 m, what works (see the README);
        ``math.inf`` is the paper's literal potential, which taxes speed everywhere.
        (A scenario file that omits the key gets this default too; ``inf`` with
        ``profile = "paper"``.) The
        clearance rows below ignore the range: they bind only near an obstacle.
    reference : {"time", "path"}
        ``"time"`` (default) plans against eta_ref(t + i dt), the reference every
        metric is measured against; ``"path"`` uses the paper's section 3.3.1 rule
        (axis-parallel cuts through the vehicle, the cut nearest the goal), advanced
        at the path's nominal speed. ``"path"`` is for goal-directed open paths: on
        a closed path (a circle) the cut nearest a fixed goal parks the vehicle there.
    hard_clearance : bool
        Linearised clearance constraints with penalised slack (beyond the paper);
        ``False`` is the paper's pure potential.
    clearance_margin : float
        Extra distance [m] the clearance constraint keeps beyond the inflated radius.
    symmetry_angle : float
        When an obstacle lies dead ahead (the normal from its nearest point to the
        predicted position within this angle [rad] of the reverse direction of
        travel), the constraint normal is tilted to this angle toward the side the
        plan already leans to (left when exactly centred), so the plan passes on one
        side instead of stalling in front of it. This applies where the nearest
        point is a point, a circle's centre or a segment's end, but not at the end of
        a segment that runs on across the way toward that side (the tilted half-plane
        would admit its far part: the tangent one stays there); a segment lying
        square across the path (nearest point inside it) is not tilted, since that
        would cut into it: it is a local minimum even for the converged NLP, and
        the vehicle stops in front of it, clear of it. With the tilt active the
        converged plan differs from the NLP optimum (it keeps the chosen side).
    pass_side : {"auto", "port", "starboard"}
        The side to pass an obstacle that lies dead ahead on: ``"auto"`` (default) the
        side the plan leans to; ``"starboard"`` alters course to starboard (the vehicle
        passes to the right of it, the obstacle on its port side, as seafarers' rules
        ask in head-on encounters); ``"port"`` the other way. Needs ``side_hysteresis``.
        With ``"starboard"`` a moving point or circle obstacle also falls under an
        encounter rule, after the collision regulations' rules 14 and 15: when it is
        ahead, a risk (kept on our reference course from where we are, it would come
        within its inflated radius + ``clearance_margin`` + ``min(obstacle_range``, its
        inflated radius``)`` within the horizon) and either meets us head-on (its velocity
        within 22.5 degrees of the reverse of our course) or crosses from our starboard
        side toward port, the side is fixed to pass it on our port side (behind a
        crossing one) and latched until it is abeam: every stage that has it ahead on
        the wrong side or inside the tilt cone is tilted to that side, so the plan is led
        around to it rather than kept on the side the other vessel's predicted sway put
        it on. Overtaking, being overtaken, crossing from port (we stand on) and static
        obstacles keep the dead-ahead tilt alone. ``"port"`` is the mirror image. Two
        vehicles running the same settings toward each other then pass port to port
        (tested: exactly head-on, offsets to either side, unequal speeds, horizons 9 to
        60). Two such vehicles, each predicting the other from its current velocity, can
        drive each other into period-2 chatter of the speeds close up; ``damping`` on
        every input (e.g. ``(10, 10, 10)``) stops it. Needs ``symmetry_angle > 0``.
    side_hysteresis : bool
        Keep the side chosen for a dead-ahead obstacle from step to step while the
        tilt acts on it (default); ``False`` chooses afresh at every stage and step
        (the first release), which can flip sides and kick sideways while parked.
    """

    Q: Triple = (10.0, 10.0, 0.1)
    S_obs: float = 200.0
    zeta: float = 1.0
    obstacle_range: float = 0.5
    reference: Literal["time", "path"] = "time"
    hard_clearance: bool = True
    clearance_margin: float = 0.1
    symmetry_angle: float = 0.35
    side_hysteresis: bool = True
    pass_side: Literal["auto", "port", "starboard"] = "auto"

    def __post_init__(self) -> None:
        owner = "ReplannerSettings"
        self._validate_common(owner)
        object.__setattr__(self, "Q", vector(f"{owner}.Q", self.Q, 3))
        object.__setattr__(self, "S_obs", non_negative(f"{owner}.S_obs", self.S_obs))
        object.__setattr__(self, "zeta", positive(f"{owner}.zeta", self.zeta))
        object.__setattr__(
            self, "obstacle_range",
            positive(f"{owner}.obstacle_range", self.obstacle_range, allow_inf=True),
        )
        if self.reference not in ("time", "path"):
            raise ValueError(f"{owner}.reference: expected 'time' or 'path', got {self.reference!r}")
        flag(f"{owner}.hard_clearance", self.hard_clearance)
        object.__setattr__(
            self, "clearance_margin", non_negative(f"{owner}.clearance_margin", self.clearance_margin)
        )
        angle = non_negative(f"{owner}.symmetry_angle", self.symmetry_angle)
        if angle >= math.pi / 2:
            raise ValueError(f"{owner}.symmetry_angle: expected an angle in [0, pi/2), got {angle}")
        object.__setattr__(self, "symmetry_angle", angle)
        flag(f"{owner}.side_hysteresis", self.side_hysteresis)
        if self.pass_side not in ("auto", "port", "starboard"):
            raise ValueError(
                f"{owner}.pass_side: expected 'auto', 'port' or 'starboard', got {self.pass_side!r}")
        if self.pass_side != "auto" and not self.side_hysteresis:
            raise ValueError(f"{owner}.pass_side: a preferred side needs side_hysteresis = True")


@dataclass(frozen=True)
class BacksteppingSettings:
    """Gains of the kinematic backstepping baseline.

    Parameters
    ----------
    k1, k2 : float
        Positive gains [1/s] (12 and 12 in the paper).
    """

    k1: float = 12.0
    k2: float = 12.0

    def __post_init__(self) -> None:
        for name in ("k1", "k2"):
            object.__setattr__(self, name, positive(f"BacksteppingSettings.{name}", getattr(self, name)))
