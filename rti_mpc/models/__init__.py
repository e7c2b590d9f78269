"""Vehicle models the RTI core predicts with.

A :class:`Model` is data (sizes, names, units, which states are the position and
the heading, input bounds) plus two numba functions: the discrete dynamics and
its Jacobians (and optionally a third giving both in one pass).
:func:`kinematic_model` is the paper's 3-DOF kinematics; a user
writes their own with two ``@numba.njit`` functions (see
``examples/custom_model.py``) and checks them with :func:`check_jacobians`.
"""

from .base import (
    DYNAMICS_SIGNATURE,
    JACOBIANS_SIGNATURE,
    LINEARISATION_SIGNATURE,
    Model,
    check_jacobians,
)
from .fossen import PRESETS, FossenParameters, fossen3dof_model, preset
from .kinematic import kinematic_model

__all__ = ["Model", "check_jacobians", "kinematic_model", "DYNAMICS_SIGNATURE",
           "JACOBIANS_SIGNATURE", "LINEARISATION_SIGNATURE", "preset", "PRESETS",
           "FossenParameters", "fossen3dof_model"]
