"""The two-layer controller users drive: re-planner, then tracker, every sample."""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from . import _kernels as K
from .errors import RtiMpcWarning
from .fused_feedback import (
    DONE,
    LAYERS,
    PLANNER_FAILED,
    PLANNER_STALLED,
    TRACKER_FAILED,
    FusedFeedback,
)
from .geometry import Obstacle, Reference, TrackedObstacle
from .model import read_state, read_time
from .multirate import PlanSampler, replan_every
from .replanner import Replanner
from .rti import StepInfo
from .settings import ReplannerSettings, TrackerSettings
from .tracker import Tracker

if TYPE_CHECKING:  # pragma: no cover
    from .scenario import Scenario

__all__ = ["Controller", "ControllerInfo"]


@dataclass(slots=True)
class ControllerInfo:
    """Both layers' step information and the whole step's time.

    Attributes
    ----------
    replanner, tracker : StepInfo
        Each layer's information (the same objects every step).
    total_time : float
        Seconds spent in the last sample's :meth:`Controller.prepare` and
        :meth:`Controller.feedback` (what :meth:`Controller.step` takes).
    feedback_time : float
        Seconds spent in the last :meth:`Controller.feedback`: the latency from the
        measurement to the command.
    steps : int
        Steps since construction or reset.
    clearance : float
        Clearance [m] of the last measured state to the nearest active inflated
        obstacle: negative when the vehicle is inside one (the clearance
        constraints then push it out); ``inf`` without obstacles.
    stalled : bool
        Whether the vehicle has made almost no progress over the last
        ``STALL_WINDOW`` seconds while its reference moved on (see
        :class:`Controller`); one :class:`~rti_mpc.RtiMpcWarning` per stall says why.
        Judged at each re-plan (every sample with ``replan_every`` = 1), where the
        global reference is evaluated; it stands in between.
    replanned : bool
        Whether the last sample re-planned: always with ``Controller.replan_every``
        = 1, every k-th sample otherwise (``replanner`` then holds the last re-plan's
        information).
    """

    replanner: StepInfo
    tracker: StepInfo
    total_time: float = 0.0
    feedback_time: float = 0.0
    steps: int = 0
    clearance: float = math.inf
    stalled: bool = False
    replanned: bool = False

    @property
    def inside_obstacle(self) -> bool:
        """Whether the last measured state was inside an inflated obstacle."""
        return self.clearance < 0.0

    @property
    def fallback(self) -> bool:
        """Whether either layer fell back in the last step (the re-planner only if it ran)."""
        return (self.replanner.fallback and self.replanned) or self.tracker.fallback


STALL_WINDOW = 2.0
"""Seconds over which the stall detector compares the vehicle's and the reference's progress."""
_STALL_RATIO = 0.1  # stalled: the vehicle covered under a tenth of the reference's way ...
_STALL_MIN_REFERENCE = 0.2  # ... while the reference moved at least this far [m] ...
_STALL_MIN_LAG = 0.5  # ... and the vehicle is at least this far behind it [m]


class Controller:
    """MPC re-planner feeding an MPC tracker (the paper's Fig. 2), one QP each per step.

    Parameters
    ----------
    reference : Reference
        Global reference trajectory.
    obstacles : sequence of Obstacle
        Obstacles to avoid.
    replanner : ReplannerSettings
        Re-planner settings.
    tracker : TrackerSettings
        Tracker settings; its ``dt`` is the controller's sample time. The re-planner's
        ``dt`` is that or an integer multiple k of it: the re-planner then runs at every
        k-th sample (:attr:`replan_every`), from the first on, and the tracker follows
        the last plan in between, sampled at its own times (linear interpolation, the
        heading on the shortest arc). A re-planner k times slower looks k times further
        ahead with the same stages, at a k-th of the average cost; on a sample without a
        re-plan, :meth:`feedback` is the tracker's feedback alone, and ``info.replanner``
        still describes the last re-plan (``info.replanned`` says whether this sample
        made one).
    vehicle_radius : float
        Hull radius [m] that inflates every obstacle.
    max_obstacles : int, optional
        Most obstacles :meth:`update_obstacles` may pass (default: as many as
        ``obstacles``); fixed here, as every buffer is sized for it.

    Examples
    --------
    >>> import rti_mpc
    >>> controller = rti_mpc.Controller.from_scenario(rti_mpc.load_scenario("circle"))
    >>> nu = controller.step([0.0, -5.0, 0.785], 0.0)
    >>> nu.shape
    (3,)
    """

    def __init__(
        self,
        reference: Reference,
        obstacles: Sequence[Obstacle] = (),
        *,
        replanner: ReplannerSettings | None = None,
        tracker: TrackerSettings | None = None,
        vehicle_radius: float = 0.0,
        max_obstacles: int | None = None,
    ) -> None:
        replanner = ReplannerSettings() if replanner is None else replanner
        tracker = TrackerSettings() if tracker is None else tracker
        if not isinstance(tracker, TrackerSettings):
            raise ValueError(f"tracker: expected TrackerSettings, got {type(tracker).__name__}")
        if not isinstance(replanner, ReplannerSettings):
            raise ValueError(
                f"replanner: expected ReplannerSettings, got {type(replanner).__name__}"
            )
        every = replan_every(replanner.dt, tracker.dt)
        if every is None:
            raise ValueError(
                f"replanner.dt: expected the tracker's dt ({tracker.dt}) or an integer "
                f"multiple of it, got {replanner.dt}"
            )
        self.dt = tracker.dt
        """The sample time [s] (the tracker's)."""
        self.replan_every = every
        """k: the re-planner runs at every k-th sample (its dt over the tracker's)."""
        self.replanner = Replanner(replanner, reference, obstacles, vehicle_radius, max_obstacles)
        self.tracker = Tracker(tracker)
        plan_model, track_model = self.replanner.model, self.tracker.model
        self._same_models = (plan_model.state_names == track_model.state_names
                             and plan_model.input_names == track_model.input_names)
        self._plan_state_cols = np.arange(plan_model.nx, dtype=np.int64)  # a table's i1 slot
        if not self._same_models:
            # e.g. a kinematic re-planner ([x, y, psi], inputs [u, v, r]) over a dynamic
            # tracker ([x, y, psi, u, v, r], forces): the planner's states are tracker
            # states by name, and its inputs (velocities) are measured tracker states
            names = track_model.state_names
            missing = [n for n in plan_model.state_names + plan_model.input_names if n not in names]
            if missing:
                raise ValueError(
                    f"replanner.model: its states and inputs must be states of the tracker's "
                    f"model {list(names)} (matched by name), missing {missing}"
                )
            self._plan_state_cols = np.array([names.index(n) for n in plan_model.state_names],
                                             dtype=np.int64)
            self._plan_input_cols = np.array([names.index(n) for n in plan_model.input_names])
            self._plan_x = np.zeros(plan_model.nx)
            self._plan_u = np.zeros(plan_model.nu)
        self.limits = tracker.limits
        n_plan = replanner.horizon
        # the tracker follows the plan stage by stage, holding its end if it looks further
        self._plan_rows = np.minimum(np.arange(tracker.horizon + 1, dtype=np.int64), n_plan)
        self._x = np.zeros(track_model.nx)
        self._fused: FusedFeedback | None = None
        self._fused_tried = False
        self._nu = np.zeros(track_model.nu)
        self._nu_view = self._nu.view()
        self._nu_view.flags.writeable = False
        self._last_t = -math.inf
        self._t = 0.0
        self._prepared = False
        self._t_prepare = 0
        self.info = ControllerInfo(self.replanner.info, self.tracker.info)
        # the stall detector's ring of (vehicle x, y, reference x, y), one row per sample
        # (written at every re-plan: the global reference is evaluated only then)
        self._window = max(2, int(round(STALL_WINDOW / (self.dt * every))) + 1)
        self._history = np.zeros((self._window, 4))
        self._recorded = 0
        self._px, self._py = plan_model.position_indices
        self._progress_buffers = K.BufferTable(
            # the reference's row 0: a view, the reference is filled in place
            K.RECORD_PROGRESS_BUFFERS, self._history, self._x, self.replanner.cost.reference[0],
        )
        # the re-planner's feedback writes its plan there (the tracker's reference columns)
        self._place_buffers = K.BufferTable(
            K.PLACE_ROWS_BUFFERS, self.replanner._plan, self._plan_rows, self._plan_state_cols,
            self.tracker.cost.reference,
        )
        self._phase = 0  # samples since the last re-plan (always 0 with replan_every = 1)
        self._sampler: PlanSampler | None = None
        if every > 1:
            self._sampler = PlanSampler(every, self.replanner, tracker.horizon, self._plan_state_cols,
                                        (self._px, self._py))

    @classmethod
    def from_scenario(cls, scenario: "Scenario") -> "Controller":
        """Build the controller a scenario describes.

        With a dynamic vehicle (``scenario.vehicle_model``) the tracker predicts with
        that model and commands its inputs (forces, a rudder angle), while the
        re-planner stays kinematic, bounded by ``[limits]``: the mixed layers of the
        class docstring. :meth:`step` then takes the full state [x, y, psi, u, v, r].
        """
        tracker = scenario.tracker
        if scenario.vehicle_model is not None and tracker.model is not scenario.vehicle_model:
            tracker = dataclasses.replace(tracker, model=scenario.vehicle_model)
        return cls(
            scenario.reference,
            scenario.obstacles,
            replanner=scenario.replanner,
            tracker=tracker,
            vehicle_radius=scenario.vehicle_radius,
        )

    @property
    def plan(self) -> np.ndarray:
        """The latest re-planned trajectory eta_plan, shape (Np+1, nx), read-only.

        Its stages are the re-planner's dt apart, from the last re-plan's time (with
        :attr:`replan_every` > 1, up to k - 1 samples ago). The next re-plan overwrites
        it: copy it to keep it.
        """
        return self.replanner.plan

    @property
    def last_input(self) -> np.ndarray:
        """The last returned input, shape (nu,), read-only."""
        return self._nu_view

    def reset(self) -> None:
        """Forget every previous solution, the last input and the last time."""
        self.replanner.reset()
        self.tracker.reset()
        self._nu[:] = 0.0
        self._last_t = -math.inf
        self._prepared = False
        self._phase = 0
        self.info.stalled = False
        self.info.steps = 0
        self._recorded = 0

    def set_obstacle_active(self, index: int, active: bool) -> None:
        """Switch an obstacle on or off, e.g. when it comes into sensor view.

        Parameters
        ----------
        index : int
            Index into the constructor's obstacle list.
        active : bool
            Whether the obstacle counts from the next step on.
        """
        self.replanner.set_obstacle_active(index, active)

    def update_obstacles(self, obstacles: Sequence[TrackedObstacle]) -> None:
        """Replace every obstacle by those a sensor sees now; call before :meth:`step` or :meth:`prepare`.

        Each is a disc of its radius (plus the hull radius) around its position,
        predicted at constant velocity over the horizon from the next step's time
        (its position is taken to be where it is then). An id seen in the previous
        update keeps its slot and the side it is being passed on; slots not filled
        are switched off. Copies numbers into buffers sized at construction: nothing
        is allocated for the re-planner.

        Parameters
        ----------
        obstacles : sequence of TrackedObstacle
            At most ``max_obstacles`` of them, with distinct ids (may be empty).

        Raises
        ------
        ValueError
            For more than ``max_obstacles`` obstacles, an entry that is not a
            :class:`~rti_mpc.TrackedObstacle` or a repeated id; the previous obstacle
            set is then kept. (NaN or inf positions or velocities and negative radii
            are refused when the :class:`~rti_mpc.TrackedObstacle` is built.)

        Examples
        --------
        >>> import rti_mpc
        >>> c = rti_mpc.Controller(rti_mpc.CircleReference(10.0, 0.5), max_obstacles=4)
        >>> c.update_obstacles([rti_mpc.TrackedObstacle(7, (3.0, -9.0), 0.5, (0.0, 1.0))])
        >>> nu = c.step([0.0, -10.0, 0.0], 0.0)
        """
        self.replanner.update_obstacles(obstacles)

    def step(self, eta: Sequence[float] | np.ndarray, t: float) -> np.ndarray:
        """Re-plan, track, and return the input to apply now: :meth:`prepare` then :meth:`feedback`.

        Parameters
        ----------
        eta : array_like, shape (nx,)
            Measured state ([x, y, psi] [m, m, rad] for the kinematic model); psi on
            any branch.
        t : float
            Time since the scenario's start [s]; never decreasing between calls.
            Call once per sample ``dt``: each call advances the layers by one sample
            (the tracker's warm start by one sample, the re-planner's by one of its own
            at each re-plan) whatever ``t`` says (after a pause, :meth:`reset` first).

        Returns
        -------
        ndarray, shape (nu,)
            The input ([u, v, r] [m/s, m/s, rad/s] for the kinematic model) as
            float64, always inside the box (and rate) bounds and finite. A read-only
            view of a buffer the next call overwrites. Check ``info.fallback``: a
            failed QP is reported there (and by one :class:`~rti_mpc.RtiMpcWarning`
            per streak of failures), not raised.

        Raises
        ------
        ValueError
            If ``eta`` has the wrong size or a non-finite entry, or ``t`` is not
            finite or is earlier than the previous call's.
        """
        # refuse a bad measurement before the preparation changes any state
        read_state(eta, self._x)
        self.prepare(t)
        return self._feedback_checked()

    def prepare(self, t: float) -> None:
        """The preparation phase for the sample at time ``t`` [s]: no measurement needed.

        Shifts the re-planner's previous solution, fills its reference for ``t`` and
        linearises it where the previous plan put the vehicle now, and prepares the
        tracker the same way (its QP's matrices do not depend on the plan it follows:
        the new plan enters in :meth:`feedback` through its linear term alone); call it
        while waiting for the measurement, then :meth:`feedback`. At a sample without a
        re-plan (``replan_every`` > 1) only the tracker is prepared, on the last plan
        sampled at this sample's stages. A layer's advanced step
        (``SolverSettings.advanced_step``) is made here, but the tracker's at a re-plan
        sample only once its plan is in, in :meth:`feedback` (its latency).

        Parameters
        ----------
        t : float
            Time since the scenario's start [s]; never decreasing between calls.

        Raises
        ------
        ValueError
            If ``t`` is not finite or is earlier than the previous call's.
        """
        t_start = time.perf_counter_ns()
        t = read_time(t, self._last_t)
        if self._phase > 0:
            self._prepare_between_plans(t)
        else:
            if self._same_models:
                self.replanner._prepare_checked(t, self._nu)
            else:
                # the planner's last input is the velocity last measured
                self._x.take(self._plan_input_cols, out=self._plan_u)  # np.take: 3x the cost
                self.replanner._prepare_checked(t, self._plan_u)
            # with the last plan: the new one changes only the gradient, which the
            # feedback's refresh computes (so the preparation leaves it out)
            self.tracker._prepare_checked(self._nu, plan_follows=True)
        self._t = t
        self._last_t = t
        self._prepared = True
        self._t_prepare = time.perf_counter_ns() - t_start

    def feedback(self, eta: Sequence[float] | np.ndarray) -> np.ndarray:
        """The feedback phase: re-plan and track from the measured state ``eta``.

        Parameters
        ----------
        eta : array_like, shape (nx,)
            Measured state, as in :meth:`step`.

        Returns
        -------
        ndarray, shape (nu,)
            As :meth:`step`. ``info.feedback_time`` is this call's latency.

        Raises
        ------
        ValueError
            If ``eta`` has the wrong size or a non-finite entry.
        RuntimeError
            If :meth:`prepare` was not called since the last feedback.
        """
        if not self._prepared:
            raise RuntimeError("Controller.feedback: call prepare(t) first (once per sample)")
        read_state(eta, self._x)
        return self._feedback_checked()

    def _feedback_checked(self) -> np.ndarray:
        """:meth:`feedback` on the measurement already checked into ``self._x``."""
        t_start = time.perf_counter_ns()
        self._prepared = False
        info = self.info
        fused = self._fused
        stop = LAYERS if fused is None else fused.run(t_start)
        if stop == LAYERS:
            if self._sampler is not None:
                self._feedback_multirate(info)
            else:
                self._replan()
                self._track_plan(info)
        elif PLANNER_FAILED <= stop <= PLANNER_STALLED:
            self._track_plan(info)  # the re-planner's feedback ended on the layers' path
        else:
            info.clearance = self.replanner.clearance
            info.replanned = True
        if stop == DONE:
            self._judge_progress(info, *fused.progress, stacklevel=4)
        else:
            # its own copy: a tracker reset alone must not forget the input the vehicle has
            self._nu[:] = (self.tracker._clip() if stop >= TRACKER_FAILED
                           else self.tracker._feedback_checked(self._x))
            self._watch_progress(info)
            if not self._fused_tried:
                self._build_fused()
        info.steps += 1
        info.feedback_time = (time.perf_counter_ns() - t_start) * 1e-9
        info.total_time = info.feedback_time + self._t_prepare * 1e-9
        return self._nu_view

    def _build_fused(self) -> None:
        """The fused feedback, once both layers are warm (their buffer tables bound).

        At the end of the first (cold) sample's feedback, whose time already carries the
        cold start and the JIT: the build compiles (or loads) the compiled call too.
        """
        if self.replanner.core._cold or self.tracker.core._cold:
            return
        self._fused_tried = True
        self._fused = FusedFeedback.build(self)

    def _track_plan(self, info: ControllerInfo) -> None:
        """The re-planner's new plan into the tracker's prepared QP (one re-plan a sample)."""
        # the plan's states into their columns of the tracker's reference (the rest unweighted)
        K.place_rows_bound(self._place_buffers.addresses)
        self.tracker._refresh_plan()
        info.clearance = self.replanner.clearance
        info.replanned = True

    def _replan(self) -> np.ndarray:
        """The re-planner's feedback on the measurement (its states, for mixed layers)."""
        if self._same_models:
            return self.replanner._feedback_checked(self._x)
        self._x.take(self._plan_state_cols, out=self._plan_x)
        return self.replanner._feedback_checked(self._plan_x)

    def _prepare_between_plans(self, t: float) -> None:
        """:meth:`prepare` at a sample without a re-plan (``replan_every`` > 1).

        Everything but the tracker's feedback: the last plan sampled at this sample's
        stages into the tracker's reference and the tracker's preparation (it needs no
        measurement), and the obstacles predicted for now (tracked ones reported since the
        last sample are taken in with this time as their "now", and :meth:`feedback`
        measures the clearance against them).
        """
        self.replanner.cost.set_time(t)
        assert self._sampler is not None
        self._sampler.fill(self.replanner.plan, self._phase, self.tracker.cost.reference)
        self.tracker._prepare_checked(self._nu)

    def _feedback_multirate(self, info: ControllerInfo) -> None:
        """:meth:`feedback` up to the tracker's feedback with ``replan_every`` > 1."""
        sampler = self._sampler
        assert sampler is not None
        if self._phase == 0:
            sampler.fill(self._replan(), 0, self.tracker.cost.reference)
            self.tracker._refresh_plan()
            info.clearance = self.replanner.clearance
        else:
            info.clearance = sampler.clearance(self._x)
        info.replanned = self._phase == 0
        self._phase = (self._phase + 1) % self.replan_every

    def _watch_progress(self, info: ControllerInfo) -> None:
        """Flag a stall: the vehicle stays put while the reference moves away from it."""
        if not info.replanned:
            return  # the flag stands until the next re-plan's reference (replan_every > 1)
        recorded = self._recorded
        moved, reference_moved, lag = K.record_progress_bound(
            self._progress_buffers.addresses, recorded % self._window, recorded > self._window,
            self._px, self._py,
        )
        self._judge_progress(info, moved, reference_moved, lag)

    def _judge_progress(self, info: ControllerInfo, moved: float, reference_moved: float,
                        lag: float, stacklevel: int = 5) -> None:
        """The stall flag from a sample's progress [m] (``record_progress``'s three numbers)."""
        recorded = self._recorded
        self._recorded += 1
        if recorded <= self._window:
            return
        stalled = (reference_moved >= _STALL_MIN_REFERENCE and lag >= _STALL_MIN_LAG
                   and moved < _STALL_RATIO * reference_moved)
        if stalled and not info.stalled:
            warnings.warn(
                f"the vehicle moved {moved:.2f} m in the last {STALL_WINDOW:g} s while its "
                f"reference moved {reference_moved:.2f} m and is {lag:.2f} m ahead: it is "
                "stalled, typically in front of an obstacle (a wall square across the path "
                "has no way round: draw it oblique; a small zeta makes the potential a "
                "barrier: raise it) or pinned by bounds the reference cannot be followed "
                "within (see ControllerInfo.stalled)", RtiMpcWarning, stacklevel=stacklevel,
            )
        info.stalled = stalled

