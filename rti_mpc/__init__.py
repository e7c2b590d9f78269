"""rti_mpc: real-time-iteration MPC re-planning and tracking for marine vehicles.

One warm-started QP per layer per sample (OSQP by default, DAQP or any qpsolvers
solver on request): an MPC re-planner bends a global reference around obstacles
(Hu, Zhu, Cui, Sun, eq. 12) and an MPC tracker follows the re-planned trajectory
within the vehicle's limits (eqs. 6-10), for the kinematic model or any
:class:`Model`.
"""

from importlib.metadata import PackageNotFoundError, version

# first: numba's cache renewed before the package compiles anything (_jit_cache.py)
from . import _jit_cache, metrics  # noqa: F401
from .backstepping import Backstepping
from .controller import Controller, ControllerInfo
from .errors import RtiMpcError, RtiMpcWarning, ScenarioError
from .geometry import (
    CircleObstacle,
    CircleReference,
    PointObstacle,
    SegmentObstacle,
    TrackedObstacle,
    WaypointReference,
    pack_obstacles,
)
from .models import Model, check_jacobians, kinematic_model
from .replanner import Replanner
from .rti import RtiCore, SolverStatus, StepInfo
from .scenario import Scenario, list_builtin_scenarios, load_scenario, scenario_from_dict
from .settings import (
    BacksteppingSettings,
    Limits,
    ReplannerSettings,
    SolverSettings,
    TrackerSettings,
)
from .simulate import Disturbances, SimResult, simulate
from .stage_qp import StageQp
from .tracker import Tracker

try:
    __version__ = version("rti_mpc")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0+unknown"

__all__ = [
    "Backstepping",
    "BacksteppingSettings",
    "CircleObstacle",
    "CircleReference",
    "Controller",
    "Disturbances",
    "ControllerInfo",
    "Limits",
    "Model",
    "PointObstacle",
    "Replanner",
    "ReplannerSettings",
    "RtiCore",
    "RtiMpcError",
    "RtiMpcWarning",
    "Scenario",
    "ScenarioError",
    "SegmentObstacle",
    "SimResult",
    "SolverSettings",
    "SolverStatus",
    "StageQp",
    "StepInfo",
    "TrackedObstacle",
    "Tracker",
    "TrackerSettings",
    "WaypointReference",
    "__version__",
    "check_jacobians",
    "kinematic_model",
    "list_builtin_scenarios",
    "load_scenario",
    "metrics",
    "pack_obstacles",
    "scenario_from_dict",
    "simulate",
]
