"""The re-planner at its own, slower rate: every k-th sample, the tracker between.

A long look-ahead at the tracker's sample time makes the re-planner's QP long (its cost
grows with the horizon); at ``k`` times the sample time the same number of stages looks
``k`` times further ahead, and the QP is solved at every ``k``-th sample only. In
between, the tracker follows the last plan sampled at its own times: the plan's poses
(and any other planned state) linearly interpolated between its stages, the heading on
the shortest arc, the plan's last stage held beyond its end. With ``k = 1`` the
:class:`~rti_mpc.Controller` does exactly what it did before (this module is not used).

Its kernel is :func:`rti_mpc._kernels.phases.sample_plan`.
"""

from __future__ import annotations

import numpy as np

from ._kernels import min_active_clearance, sample_plan
from .replanner import Replanner

__all__ = ["replan_every", "PlanSampler", "plan_sample_times"]

_RATIO_TOLERANCE = 1e-9  # relative: 0.3 / 0.1 is 2.9999999999999996 in floating point


def replan_every(replanner_dt: float, tracker_dt: float) -> int | None:
    """The integer k with ``replanner_dt = k tracker_dt`` (k >= 1), or None if there is none.

    Parameters
    ----------
    replanner_dt, tracker_dt : float
        The layers' sample times [s], > 0.
    """
    ratio = replanner_dt / tracker_dt
    k = round(ratio)
    if k < 1 or abs(ratio - k) > _RATIO_TOLERANCE * k:
        return None
    return int(k)


def plan_sample_times(every: int, plan_horizon: int, tracker_horizon: int
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each tracker stage falls in the plan, for each phase since the re-plan.

    At ``phase`` samples after the re-plan, tracker stage ``j`` is at plan stage
    ``s = (phase + j) / every``: between the plan's rows ``lo = floor(s)`` and
    ``hi = lo + 1`` with weight ``w = s - lo`` on ``hi``; beyond the plan's last stage
    ``plan_horizon`` it holds that stage (``lo = hi = plan_horizon``, ``w = 0``).

    Returns
    -------
    lo, hi : ndarray of int64, shape (every, tracker_horizon + 1)
    w : ndarray of float, shape (every, tracker_horizon + 1)
    """
    lo = np.zeros((every, tracker_horizon + 1), dtype=np.int64)
    hi = np.zeros_like(lo)
    w = np.zeros((every, tracker_horizon + 1))
    for phase in range(every):
        for j in range(tracker_horizon + 1):
            stage, rest = divmod(phase + j, every)
            if stage >= plan_horizon:
                lo[phase, j] = hi[phase, j] = plan_horizon
            else:
                lo[phase, j], hi[phase, j] = stage, stage + 1
                w[phase, j] = rest / every
    return lo, hi, w


class PlanSampler:
    """The tracker's reference from a plan made every ``every`` samples (preallocated).

    Parameters
    ----------
    every : int
        k >= 2: the re-planner's sample time over the tracker's.
    replanner : Replanner
        The re-planner whose plan is followed (its model gives the plan's columns and
        heading; its cost the obstacles for :meth:`clearance`).
    tracker_horizon : int
        The tracker's stages.
    columns : ndarray of int, shape (plan nx,)
        The tracker's state column of each plan column (matched by name).
    position_indices : tuple of 2 int
        The measured state's x and y columns.
    """

    def __init__(self, every: int, replanner: Replanner, tracker_horizon: int,
                 columns: np.ndarray, position_indices: tuple[int, int]) -> None:
        self.every = every
        self.lo, self.hi, self.w = plan_sample_times(every, replanner.settings.horizon,
                                                     tracker_horizon)
        heading = replanner.model.heading_index
        self._heading = -1 if heading is None else int(heading)
        self._columns = np.asarray(columns, dtype=np.int64)
        self._cost = replanner.cost
        # views made once: the buffers are filled in place, never replaced
        self._rows = [(self.lo[m], self.hi[m], self.w[m]) for m in range(every)]
        self._now_a, self._now_b = self._cost.stage_a[0], self._cost.stage_b[0]
        self._px, self._py = position_indices

    def fill(self, plan: np.ndarray, phase: int, reference: np.ndarray) -> None:
        """Write the plan sampled at the tracker's stages ``phase`` samples after it into ``reference``.

        Parameters
        ----------
        plan : ndarray, shape (plan horizon + 1, plan nx)
            The last plan (its stages ``every`` samples apart).
        phase : int
            Samples since the plan was made, ``0 <= phase < every``.
        reference : ndarray, shape (tracker horizon + 1, tracker nx)
            The tracker's reference; only the plan's columns are written.
        """
        lo, hi, w = self._rows[phase]
        sample_plan(plan, lo, hi, w, self._heading, self._columns, reference)

    def clearance(self, x: np.ndarray) -> float:
        """Clearance [m] of the measured state to the nearest active inflated obstacle, now.

        Valid after the re-planner's ``cost.set_time`` at this sample's time (stage 0 of
        its obstacle predictions is then now).
        """
        cost = self._cost
        return min_active_clearance(x[self._px], x[self._py], self._now_a, self._now_b,
                                    cost.obstacles.radius, cost.obstacle_active)
