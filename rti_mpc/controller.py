"""The two-layer controller users drive: re-planner, then tracker, every sample."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from .geometry import Obstacle, Reference
from .model import read_state, read_time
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
        Seconds spent in the last :meth:`Controller.step`.
    steps : int
        Steps since construction or reset.
    clearance : float
        Clearance [m] of the last measured state to the nearest active inflated
        obstacle: negative when the vehicle is inside one (the clearance
        constraints then push it out); ``inf`` without obstacles.
    """

    replanner: StepInfo
    tracker: StepInfo
    total_time: float = 0.0
    steps: int = 0
    clearance: float = math.inf

    @property
    def inside_obstacle(self) -> bool:
        """Whether the last measured state was inside an inflated obstacle."""
        return self.clearance < 0.0

    @property
    def fallback(self) -> bool:
        """Whether either layer fell back in the last step."""
        return self.replanner.fallback or self.tracker.fallback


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
        Tracker settings; its ``dt`` must equal the re-planner's.
    vehicle_radius : float
        Hull radius [m] that inflates every obstacle.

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
    ) -> None:
        replanner = ReplannerSettings() if replanner is None else replanner
        tracker = TrackerSettings() if tracker is None else tracker
        if not isinstance(tracker, TrackerSettings):
            raise ValueError(f"tracker: expected TrackerSettings, got {type(tracker).__name__}")
        if not isinstance(replanner, ReplannerSettings):
            raise ValueError(
                f"replanner: expected ReplannerSettings, got {type(replanner).__name__}"
            )
        if tracker.dt != replanner.dt:
            raise ValueError(
                f"tracker.dt: expected the re-planner's dt ({replanner.dt}), got {tracker.dt}"
            )
        self.dt = replanner.dt
        self.replanner = Replanner(replanner, reference, obstacles, vehicle_radius)
        self.tracker = Tracker(tracker)
        self.limits = tracker.limits
        n_plan = replanner.horizon
        # the tracker follows the plan stage by stage, holding its end if it looks further
        self._plan_rows = np.minimum(np.arange(tracker.horizon + 1), n_plan)
        self._eta = np.zeros(3)
        self._nu = np.zeros(3)
        self._nu_view = self._nu.view()
        self._nu_view.flags.writeable = False
        self._last_t = -math.inf
        self.info = ControllerInfo(self.replanner.info, self.tracker.info)

    @classmethod
    def from_scenario(cls, scenario: "Scenario") -> "Controller":
        """Build the controller a scenario describes."""
        return cls(
            scenario.reference,
            scenario.obstacles,
            replanner=scenario.replanner,
            tracker=scenario.tracker,
            vehicle_radius=scenario.vehicle_radius,
        )

    @property
    def plan(self) -> np.ndarray:
        """The latest re-planned trajectory eta_plan, shape (Np+1, 3), read-only.

        The next step overwrites it: copy it to keep it.
        """
        return self.replanner.plan

    @property
    def last_input(self) -> np.ndarray:
        """The last returned input [u, v, r], read-only."""
        return self._nu_view

    def reset(self) -> None:
        """Forget every previous solution, the last input and the last time."""
        self.replanner.reset()
        self.tracker.reset()
        self._nu[:] = 0.0
        self._last_t = -math.inf
        self.info.steps = 0

    def set_obstacle_active(self, index: int, active: bool) -> None:
        """Switch obstacle ``index`` on or off (``active``), e.g. when it comes into sensor view."""
        self.replanner.set_obstacle_active(index, active)

    def step(self, eta: Sequence[float] | np.ndarray, t: float) -> np.ndarray:
        """Re-plan, track, and return the input to apply now.

        Parameters
        ----------
        eta : array_like, shape (3,)
            Measured state [x, y, psi] [m, m, rad]; psi on any branch.
        t : float
            Time since the scenario's start [s]; never decreasing between calls.
            Call once per sample ``dt``: each call shifts the warm start by one
            sample whatever ``t`` says (after a pause, :meth:`reset` first).

        Returns
        -------
        ndarray, shape (3,)
            [u, v, r] [m/s, m/s, rad/s] as float64, always inside the box (and rate)
            bounds and finite. A read-only view of a buffer the next call
            overwrites. Check ``info.fallback``: a failed QP is reported there (and by
            one :class:`~rti_mpc.RtiMpcWarning` per streak of failures), not raised.

        Raises
        ------
        ValueError
            If ``eta`` is not three finite numbers, or ``t`` is not finite or is
            earlier than the previous call's.
        """
        t_start = time.perf_counter_ns()
        t = self._check(eta, t)
        # the layers' own step() would check eta and the plan again: checked once here,
        # and the plan (finite by construction) goes straight into the tracker's target
        plan = self.replanner._advance(self._eta, t, self._nu)
        np.take(plan, self._plan_rows, axis=0, out=self.tracker.cost.reference)
        nu = self.tracker._advance(self._eta, self._nu)
        self._nu[:] = nu
        self._last_t = t
        self.info.clearance = self.replanner.clearance
        self.info.steps += 1
        self.info.total_time = (time.perf_counter_ns() - t_start) * 1e-9
        return self._nu_view

    def _check(self, eta: Sequence[float] | np.ndarray, t: float) -> float:
        read_state(eta, self._eta)
        return read_time(t, self._last_t)
