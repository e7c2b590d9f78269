"""Cost kernels: the Gauss-Newton stage terms and the clearance rows of any model.

Stage ``k = 1..N`` owns the local vector ``[x_k, u_{k-1}]`` (nx + nu numbers); its
Gauss-Newton terms are an (nx+nu)-square Hessian and gradient at the
linearisation point. Positions, heading and the speeds the potential taxes are
found through the model's indices, so nothing here knows a vehicle.
"""

from __future__ import annotations

import math

from numba import njit

from .buffers import check_layout, flags1, floats1, floats2, floats3, layout_id
from .geometry import _TINY, INF, nearest_on_segment, potential_shape, wrap_angle


@njit(cache=True, inline="always")
def _local(x_lin, u, k, index):
    """Entry ``index`` of stage k's local vector [x_k, u_{k-1}]."""
    nx = x_lin.shape[1]
    return x_lin[k, index] if index < nx else u[index - nx]


@njit(cache=True, inline="always")
def _add_upper(H, a, b, value):
    if a <= b:
        H[a, b] += value
    else:
        H[b, a] += value


@njit(cache=True, inline="always")
def _tracking_terms(x_lin, u, ref, state_weight, input_weight, heading_index, k, H, g, cost,
                    hessian):
    """Stage k's tracking terms added into ``g`` (and ``H`` if ``hessian``); ``cost`` plus theirs."""
    nx = x_lin.shape[1]
    for i in range(nx):
        e = x_lin[k, i] - ref[k, i]
        if i == heading_index:
            e = wrap_angle(e)
        wx = state_weight[k, i]
        if hessian:
            H[i, i] += 2.0 * wx
        g[i] += 2.0 * wx * e
        cost += wx * e * e
    for i in range(u.shape[0]):
        wu = input_weight[i]
        if hessian:
            H[nx + i, nx + i] += 2.0 * wu
        g[nx + i] += 2.0 * wu * u[i]
        cost += wu * u[i] * u[i]
    return cost


@njit(cache=True)
def stage_gauss_newton(
    x_lin, w_lin, ref, state_weight, input_weight, heading_index, position_x, position_y,
    speed_u, speed_v, obs_a, obs_b, obs_radius, obs_active, s_obs, zeta, obstacle_range,
    stage_hessian, stage_gradient,
):
    """Gauss-Newton terms of the stage costs at the linearisation point.

    Stage ``k = 1..N`` costs ``||x_k - ref_k||^2_Wx[k] + ||u_{k-1}||^2_Wu`` (the error
    of state ``heading_index`` wrapped; -1 for none) plus, per active obstacle, the
    eq.-11 potential written as two squared residuals ``sqrt(S) s_i g(d)`` with s_i
    the local entries ``speed_u`` and ``speed_v`` (-1: none) and d the clearance of the position
    (``position_x``, ``position_y``). ``obs_a``, ``obs_b`` (N+1, n_obs, 2) are the
    obstacles' segment ends per stage (stage k's row where the obstacle is predicted
    at stage k's time; row 0 unused here).

    Writes ``stage_hessian[k-1]`` = 2 J'J and ``stage_gradient[k-1]`` = 2 J'r over the
    local variables; returns the cost sum r'r.
    """
    n_stages = x_lin.shape[0] - 1
    nx = x_lin.shape[1]
    nu = w_lin.shape[1]
    nz = nx + nu
    last = w_lin.shape[0] - 1
    sqrt_s = math.sqrt(s_obs)
    use_obstacles = s_obs > 0.0
    cost = 0.0
    for k in range(1, n_stages + 1):
        H = stage_hessian[k - 1]
        g = stage_gradient[k - 1]
        H[:, :] = 0.0
        g[:] = 0.0
        u = w_lin[min(k - 1, last)]
        cost = _tracking_terms(x_lin, u, ref, state_weight, input_weight, heading_index, k, H, g,
                               cost, True)
        if use_obstacles:
            px, py = x_lin[k, position_x], x_lin[k, position_y]
            for o in range(obs_radius.shape[0]):
                if not obs_active[o]:
                    continue
                cx, cy, _ = nearest_on_segment(
                    px, py, obs_a[k, o, 0], obs_a[k, o, 1], obs_b[k, o, 0], obs_b[k, o, 1]
                )
                dx, dy = px - cx, py - cy
                dist = math.hypot(dx, dy)
                factor, dfactor = potential_shape(dist - obs_radius[o], zeta, obstacle_range)
                if factor == 0.0 and dfactor == 0.0:
                    continue
                nxo, nyo = 0.0, 0.0
                if dist > _TINY:
                    nxo, nyo = dx / dist, dy / dist
                for axis in range(2):
                    index = speed_u if axis == 0 else speed_v
                    if index < 0:
                        continue
                    speed = _local(x_lin, u, k, index)
                    r = sqrt_s * speed * factor
                    jx = sqrt_s * speed * dfactor * nxo
                    jy = sqrt_s * speed * dfactor * nyo
                    jv = sqrt_s * factor
                    cost += r * r
                    g[position_x] += 2.0 * jx * r
                    g[position_y] += 2.0 * jy * r
                    g[index] += 2.0 * jv * r
                    _add_upper(H, position_x, position_x, 2.0 * jx * jx)
                    _add_upper(H, position_x, position_y, 2.0 * jx * jy)
                    _add_upper(H, position_y, position_y, 2.0 * jy * jy)
                    _add_upper(H, position_x, index, 2.0 * jx * jv)
                    _add_upper(H, position_y, index, 2.0 * jy * jv)
                    _add_upper(H, index, index, 2.0 * jv * jv)
        # only the upper triangle was accumulated above; mirror it
        for a in range(nz):
            for b in range(a + 1, nz):
                H[b, a] = H[a, b]
    return cost


@njit(cache=True)
def stage_gradient(x_lin, w_lin, ref, state_weight, input_weight, heading_index, stage_hessian,
                   stage_gradient):
    """:func:`stage_gauss_newton`'s gradients and cost without obstacles, its Hessians not written.

    For a refresh after new reference data, which leave the tracking terms' Hessians (the
    weights) as the last :func:`stage_gauss_newton` wrote them: the same gradients and
    cost to the bit, without the Hessians' writes, which cost most of that kernel's time
    (``stage_hessian`` is neither read nor written: the shared body's Hessian argument).
    """
    n_stages = x_lin.shape[0] - 1
    last = w_lin.shape[0] - 1
    cost = 0.0
    for k in range(1, n_stages + 1):
        g = stage_gradient[k - 1]
        g[:] = 0.0
        cost = _tracking_terms(x_lin, w_lin[min(k - 1, last)], ref, state_weight, input_weight,
                               heading_index, k, stage_hessian[k - 1], g, cost, False)
    return cost


@njit(cache=True, inline="always")
def _keeps_segment_out(nx, ny, s, ax, ay, bx, by):
    """Whether segment ``a b`` lies behind the plane with normal ``n`` through its nearest end.

    The nearest end is ``s`` (0: a, 1: b); behind: the other end on the obstacle's side.
    Then no point of the segment, inflated by its radius plus the margin, is feasible for
    the row. Taken from the ends themselves, not from the nearest point (``a + s (b - a)``
    is ``b`` only up to rounding); a point or a circle's centre (``a == b``) passes.
    """
    if s <= 0.0:
        return nx * (bx - ax) + ny * (by - ay) <= 0.0
    return nx * (ax - bx) + ny * (ay - by) <= 0.0


@njit(cache=True)
def clearance_halfspaces(
    x_lin, ref, position_x, position_y, heading_index, obs_a, obs_b, obs_radius, obs_active,
    margin, sin_tilt, side_memory, side_chosen, side_rule, normals, rhs,
):
    """Linearised clearance constraints ``n . p_k + slack >= rhs`` per stage and obstacle.

    ``p_k`` is stage k's position (states ``position_x``, ``position_y``); ``n`` the
    unit normal from the obstacle's nearest core point to it: the tangent half-plane,
    which never contains a convex obstacle. When the obstacle lies dead ahead (the
    normal within ``asin(sin_tilt)`` of the reverse travel direction) and the nearest
    point is a point or a segment end, the normal is tilted to that angle toward the
    side the plan already leans to (left when exactly centred), so the plan slides
    past on one side instead of stopping in front; not where the reference has stopped
    (a goal: nothing to pass), and not where the tilted half-plane would hold part of a
    segment (one running on across the way toward that side from its end). The travel
    direction is the reference's, else the plan's, else the heading (state
    ``heading_index``, -1 for none: then +x). Inactive obstacles get a zero row with
    ``rhs = -INF``. ``obs_a``, ``obs_b`` (N+1, n_obs, 2) are the segment ends per stage
    (stage k reads row k).

    ``side_memory`` (n_obs,) is the side each obstacle was passed on in the previous
    call (+1 left, -1 right, 0 none); a stage where the tilt acts takes that side
    rather than its own lean, so the choice has hysteresis: a plan that drifts across
    the centre line does not flip sides (a parked vehicle would kick sideways at every
    flip). ``side_chosen`` (same shape) receives the side of the first stage that tilts
    per obstacle (0 where none does): the caller commits it to ``side_memory`` once per
    sample, so repeated linearisations within a sample see the same memory. An empty
    ``side_memory`` (shape (0,)) gives the memoryless rule of the first release.
    ``side_rule`` (n_obs,) is the side an encounter rule enforces per obstacle (see
    ``encounters.encounter_sides``; 0 none, shape (0,) for no rule): such an obstacle's
    normal is tilted to that side wherever the obstacle is ahead and the normal lies
    inside the cone or on the other side (but for the segment rule above), so a plan
    that has drifted to the wrong side is led back around rather than kept there by the
    plain tangent row. Writes ``normals`` (N, n_obs, 2) and ``rhs`` (N, n_obs); returns
    how many (stage, obstacle) pairs were tilted.
    """
    n_stages = x_lin.shape[0] - 1
    tilted_any = 0
    chosen = side_chosen
    chosen[:] = 0.0

    for k in range(1, n_stages + 1):
        px, py = x_lin[k, position_x], x_lin[k, position_y]
        tx, ty = ref[k, position_x] - ref[k - 1, position_x], ref[k, position_y] - ref[k - 1, position_y]
        tnorm = math.hypot(tx, ty)
        # a reference that has stopped has nothing to pass: the goal is where it is
        # (tilting there kicks a vehicle parked against an obstacle sideways)
        reference_moves = tnorm > _TINY
        if tnorm <= _TINY:
            tx, ty = px - x_lin[k - 1, position_x], py - x_lin[k - 1, position_y]
            tnorm = math.hypot(tx, ty)
        if tnorm <= _TINY:
            if heading_index >= 0:
                tx, ty = math.cos(x_lin[k, heading_index]), math.sin(x_lin[k, heading_index])
            else:
                tx, ty = 1.0, 0.0
            tnorm = 1.0
        tx, ty = tx / tnorm, ty / tnorm
        lx, ly = -ty, tx
        for o in range(obs_radius.shape[0]):
            if not obs_active[o]:
                normals[k - 1, o, 0] = 0.0
                normals[k - 1, o, 1] = 0.0
                rhs[k - 1, o] = -INF
                continue
            cx, cy, s = nearest_on_segment(
                px, py, obs_a[k, o, 0], obs_a[k, o, 1], obs_b[k, o, 0], obs_b[k, o, 1]
            )
            dx, dy = px - cx, py - cy
            dist = math.hypot(dx, dy)
            if dist > _TINY:
                nx, ny = dx / dist, dy / dist
            else:
                nx, ny = -tx, -ty
            at_end = s <= 0.0 or s >= 1.0
            if sin_tilt > 0.0 and at_end and reference_moves:
                along = nx * tx + ny * ty
                lateral = nx * lx + ny * ly
                rule = side_rule[o] if side_rule.shape[0] else 0.0
                if along < 0.0 and (abs(lateral) < sin_tilt or lateral * rule < 0.0):
                    remembered = side_memory[o] if side_memory.shape[0] else 0.0
                    if rule != 0.0:
                        side = rule
                    elif remembered != 0.0:
                        side = remembered
                    else:
                        side = 1.0 if lateral >= 0.0 else -1.0
                    lateral = side * sin_tilt
                    along = -math.sqrt(1.0 - lateral * lateral)
                    tilt_x = along * tx + lateral * lx
                    tilt_y = along * ty + lateral * ly
                    # a segment running on across the way toward that side would lie partly
                    # on the tilted row's feasible side: there the tangent row stays
                    if _keeps_segment_out(tilt_x, tilt_y, s, obs_a[k, o, 0], obs_a[k, o, 1],
                                          obs_b[k, o, 0], obs_b[k, o, 1]):
                        if chosen.shape[0] and chosen[o] == 0.0:
                            chosen[o] = side
                        tilted_any += 1
                        nx, ny = tilt_x, tilt_y
            normals[k - 1, o, 0] = nx
            normals[k - 1, o, 1] = ny
            rhs[k - 1, o] = obs_radius[o] + margin + nx * cx + ny * cy
    return tilted_any


STAGE_GAUSS_NEWTON_BUFFERS = "f2 f2 f2 f2 f1 f3 f3 f1 b1 f3 f2"
"""The buffers of :func:`stage_gauss_newton_bound`: x_lin, w_lin, ref, state_weight,
input_weight, obs_a, obs_b, obs_radius, obs_active, stage_hessian, stage_gradient."""
_STAGE_GAUSS_NEWTON_ID = layout_id(STAGE_GAUSS_NEWTON_BUFFERS)


@njit(cache=True)
def stage_gauss_newton_bound(buffers, heading_index, position_x, position_y, speed_u, speed_v,
                             s_obs, zeta, obstacle_range):
    """:func:`stage_gauss_newton` on the buffers of a ``BufferTable`` (see ``buffers``)."""
    check_layout(buffers, _STAGE_GAUSS_NEWTON_ID)
    return stage_gauss_newton(
        floats2(buffers, 0), floats2(buffers, 1), floats2(buffers, 2), floats2(buffers, 3),
        floats1(buffers, 4), heading_index, position_x, position_y, speed_u, speed_v,
        floats3(buffers, 5), floats3(buffers, 6), floats1(buffers, 7), flags1(buffers, 8),
        s_obs, zeta, obstacle_range, floats3(buffers, 9), floats2(buffers, 10),
    )


@njit(cache=True)
def stage_gradient_bound(buffers, heading_index):
    """:func:`stage_gradient` on a table of :func:`stage_gauss_newton_bound`'s (obstacles unread)."""
    check_layout(buffers, _STAGE_GAUSS_NEWTON_ID)
    return stage_gradient(floats2(buffers, 0), floats2(buffers, 1), floats2(buffers, 2),
                          floats2(buffers, 3), floats1(buffers, 4), heading_index,
                          floats3(buffers, 9), floats2(buffers, 10))


CLEARANCE_HALFSPACES_BUFFERS = "f2 f2 f3 f3 f1 b1 f1 f1 f1 f3 f2"
"""The buffers of :func:`clearance_halfspaces_bound`: x_lin, ref, obs_a, obs_b, obs_radius,
obs_active, side_memory, side_chosen, side_rule, normals, rhs."""
_CLEARANCE_HALFSPACES_ID = layout_id(CLEARANCE_HALFSPACES_BUFFERS)


@njit(cache=True)
def clearance_halfspaces_bound(buffers, position_x, position_y, heading_index, margin, sin_tilt):
    """:func:`clearance_halfspaces` on the buffers of a ``BufferTable`` (see ``buffers``)."""
    check_layout(buffers, _CLEARANCE_HALFSPACES_ID)
    return clearance_halfspaces(
        floats2(buffers, 0), floats2(buffers, 1), position_x, position_y, heading_index,
        floats3(buffers, 2), floats3(buffers, 3), floats1(buffers, 4), flags1(buffers, 5),
        margin, sin_tilt, floats1(buffers, 6), floats1(buffers, 7), floats1(buffers, 8),
        floats3(buffers, 9), floats2(buffers, 10),
    )


@njit(cache=True)
def gauss_newton_value(
    x, w, slack, x_lin, w_lin, stage_hessian, stage_gradient, stage_cost, r_delta, u_prev,
    lm_weight, slack_quadratic, slack_linear,
):
    """The stage QP's objective (the Gauss-Newton model of the cost) at ``x``, ``w``, ``slack``.

    Shapes as in :class:`rti_mpc.stage_qp.StageQp`; ``x_lin``, ``w_lin`` are the
    linearisation point the stage terms were computed at.
    """
    n_stages = x.shape[0] - 1
    nx = x.shape[1]
    nu = w.shape[1]
    nz = nx + nu
    last = w.shape[0] - 1
    value = stage_cost
    for k in range(1, n_stages + 1):
        j = min(k - 1, last)
        H = stage_hessian[k - 1]
        g = stage_gradient[k - 1]
        for a in range(nz):
            da = x[k, a] - x_lin[k, a] if a < nx else w[j, a - nx] - w_lin[j, a - nx]
            value += g[a] * da
            for b in range(nz):
                db = x[k, b] - x_lin[k, b] if b < nx else w[j, b - nx] - w_lin[j, b - nx]
                value += 0.5 * da * H[a, b] * db
    for j in range(w.shape[0]):
        for i in range(nu):
            previous = u_prev[i] if j == 0 else w[j - 1, i]
            step = w[j, i] - previous
            change = w[j, i] - w_lin[j, i]
            value += r_delta[i] * step * step + lm_weight[i] * change * change
    for k in range(slack.shape[0]):
        for o in range(slack.shape[1]):
            s = slack[k, o]
            value += slack_quadratic * s * s + slack_linear * s
    return value


@njit(cache=True)
def adapt_damping(first_input, last_input, last_change, threshold, damping, base, lm_weight):
    """Levenberg-Marquardt weights that rise where the plan's first input alternates.

    Input ``i`` alternates when its change from the last sample reverses the previous
    change; the extra weight is ``damping[i]`` times ``min(1, -change * last_change /
    threshold[i]^2)`` (zero without a reversal), and otherwise decays by half per
    sample. Continuous in the inputs, so the same problem in other units (inputs and
    thresholds scaled together) damps the same way, not only up to a tie. Updates
    ``last_input`` and ``last_change`` (nu,) for the next call.
    """
    for i in range(first_input.shape[0]):
        change = first_input[i] - last_input[i]
        reversal = max(0.0, -change * last_change[i]) / (threshold[i] * threshold[i])
        target = damping[i] * min(1.0, reversal)
        lm_weight[i] = base[i] + max(target, 0.5 * (lm_weight[i] - base[i]))
        last_change[i] = change
        last_input[i] = first_input[i]
