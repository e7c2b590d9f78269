"""QP backends behind one small interface (:class:`~rti_mpc.backends.base.Backend`).

``osqp`` (default): the fixed-pattern sparse QP and OSQP's ADMM; ``daqp``: the
QP condensed onto the free inputs and solved exactly by DAQP's active-set
method; ``qpsolvers:NAME``: any solver qpsolvers knows, on the sparse form (the
slow path, for research and cross-checks). Each solver is imported only by its
own module, and only when chosen.
"""

from __future__ import annotations

from ..settings import SolverSettings
from ..stage_qp import StageQp
from .base import Backend, SolverStatus

__all__ = ["Backend", "SolverStatus", "make_backend"]


def make_backend(qp: StageQp, settings: SolverSettings) -> Backend:
    """The backend ``settings.backend`` names, set up on the stage QP ``qp``.

    Raises
    ------
    ValueError
        If the backend name is unknown or its solver is not installed.
    """
    name = getattr(settings, "backend", "osqp")
    if name == "osqp":
        from .osqp_backend import OsqpBackend

        return OsqpBackend(qp, settings)
    if name == "daqp":
        from .daqp_backend import DaqpBackend

        return DaqpBackend(qp, settings)
    if name.startswith("qpsolvers:") and len(name) > len("qpsolvers:"):
        from .qpsolvers_backend import QpsolversBackend

        return QpsolversBackend(qp, settings, name.split(":", 1)[1])
    raise ValueError(
        f"SolverSettings.backend: expected 'osqp', 'daqp' or 'qpsolvers:NAME', got {name!r}"
    )
