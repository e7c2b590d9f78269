"""Every numba kernel of rti_mpc that is not a model's own, in one bounded package.

Kernels take arrays and scalars only (never settings objects) and write into
preallocated buffers, so the hot path allocates nothing. All are compiled with
``cache=True`` so a second process starts warm. ``geometry`` holds angles,
references and obstacles; ``costs`` the Gauss-Newton stage terms; ``encounters``
the passing-side rule; ``dynamics`` the model over the horizon and the iterate's
shift; ``sparse`` and ``condense`` write the stage QP into each backend's form;
``box_qp`` and ``soft_qp`` solve the dense backend's condensed QPs of bounds only and of
bounds and soft rows; ``fused`` makes a controller's whole feedback phase in one call of
the others (``rti_mpc/fused_feedback.py``).
The hot path calls the kernels of many buffers through their bound entry points
(``*_bound``): the buffers cross as one table of addresses (``buffers``), which
costs a fraction of unboxing each array.
"""

from .buffers import BufferTable
from .condense import condense, condensed_feedback, expand_condensed, guess_active_set
from .costs import (
    CLEARANCE_HALFSPACES_BUFFERS,
    STAGE_GAUSS_NEWTON_BUFFERS,
    adapt_damping,
    clearance_halfspaces,
    clearance_halfspaces_bound,
    gauss_newton_value,
    stage_gauss_newton,
    stage_gauss_newton_bound,
    stage_gradient,
    stage_gradient_bound,
)
from .dynamics import (
    SHIFT_AND_LINEARISE_BUFFERS,
    add_disturbance,
    all_finite,
    clip_inputs,
    estimate_disturbance,
    linear_rollout,
    linearise_dynamics,
    plan_stalls,
    position_defect,
    rollout,
    shift_and_linearise,
    shift_and_linearise_bound,
    shift_duals,
)
from .encounters import encounter_sides
from .geometry import (
    INF,
    min_active_clearance,
    nearest_on_segment,
    obstacle_clearances,
    obstacle_stage_positions,
    path_reference_time,
    potential_shape,
    reference_fill,
    reference_point,
    wrap_angle,
)
from .phases import (
    ACCEPT_SOLUTION_BUFFERS,
    FIRST_INPUT_BUFFERS,
    PLACE_ROWS_BUFFERS,
    PLAN_STALL_BUFFERS,
    PUBLISH_PLAN_BUFFERS,
    RECORD_PROGRESS_BUFFERS,
    accept_solution,
    accept_solution_bound,
    first_input,
    first_input_bound,
    pin_measurement,
    place_rows,
    place_rows_bound,
    plan_stalls_bound,
    publish_plan,
    publish_plan_bound,
    record_progress,
    record_progress_bound,
    sample_plan,
)
from .sparse import fill_sparse

__all__ = [
    "BufferTable", "CLEARANCE_HALFSPACES_BUFFERS", "STAGE_GAUSS_NEWTON_BUFFERS",
    "clearance_halfspaces_bound", "stage_gauss_newton_bound", "stage_gradient_bound",
    "ACCEPT_SOLUTION_BUFFERS",
    "accept_solution_bound", "SHIFT_AND_LINEARISE_BUFFERS", "shift_and_linearise_bound",
    "PUBLISH_PLAN_BUFFERS", "publish_plan_bound", "FIRST_INPUT_BUFFERS", "first_input_bound",
    "PLACE_ROWS_BUFFERS", "place_rows_bound", "PLAN_STALL_BUFFERS", "plan_stalls_bound",
    "RECORD_PROGRESS_BUFFERS", "record_progress_bound",
    "INF", "accept_solution", "adapt_damping", "add_disturbance", "all_finite",
    "clearance_halfspaces", "clip_inputs", "condense", "condensed_feedback",
    "encounter_sides", "estimate_disturbance",
    "expand_condensed", "fill_sparse", "gauss_newton_value",
    "guess_active_set", "linear_rollout", "plan_stalls", "position_defect",
    "linearise_dynamics", "min_active_clearance", "nearest_on_segment", "obstacle_clearances",
    "obstacle_stage_positions", "path_reference_time", "first_input", "pin_measurement",
    "place_rows", "publish_plan", "record_progress", "sample_plan", "potential_shape", "reference_fill",
    "reference_point", "rollout",
    "shift_and_linearise", "shift_duals", "stage_gauss_newton", "stage_gradient", "wrap_angle",
]
