"""Every numba kernel of rti_mpc, in one bounded place.

Kernels take arrays and scalars only (never settings objects) and write into
preallocated buffers, so the hot path allocates nothing. All are compiled with
``cache=True`` so a second process starts warm.

Conventions shared with :mod:`rti_mpc.qp_layout`:

- a horizon of ``N`` stages has states ``x[0..N]`` (shape (N+1, 3)) and free
  inputs ``w[0..Nc-1]`` (shape (Nc, 3)); the input applied at stage ``k`` is
  ``w[min(k, Nc-1)]``;
- stage ``k = 1..N`` of the cost owns the local variables ``[x_k, nu_{k-1}]``
  (6 numbers), and its Gauss-Newton terms are a 6x6 Hessian and a 6-gradient;
- the QP is written in absolute variables around the linearisation point.
"""

from __future__ import annotations

import math

from numba import njit

OSQP_INF = 1e30
_TWO_PI = 2.0 * math.pi
_TINY = 1e-12


@njit(cache=True, inline="always")
def wrap_angle(angle):
    """Wrap an angle into (-pi, pi]."""
    wrapped = angle - _TWO_PI * math.floor((angle + math.pi) / _TWO_PI)
    if wrapped <= -math.pi:
        wrapped += _TWO_PI
    return wrapped


# --------------------------------------------------------------------------- model


@njit(cache=True)
def euler_step(x, nu, h, out):
    """One Euler step of the kinematics, written into ``out`` (3,)."""
    c, s = math.cos(x[2]), math.sin(x[2])
    out[0] = x[0] + h * (c * nu[0] - s * nu[1])
    out[1] = x[1] + h * (s * nu[0] + c * nu[1])
    out[2] = x[2] + h * nu[2]


@njit(cache=True)
def euler_jacobians(x, nu, h, A, B):
    """Jacobians of :func:`euler_step` with respect to x and nu, into A, B (3, 3)."""
    c, s = math.cos(x[2]), math.sin(x[2])
    A[:, :] = 0.0
    B[:, :] = 0.0
    A[0, 0] = 1.0
    A[1, 1] = 1.0
    A[2, 2] = 1.0
    A[0, 2] = h * (-s * nu[0] - c * nu[1])
    A[1, 2] = h * (c * nu[0] - s * nu[1])
    B[0, 0] = h * c
    B[0, 1] = -h * s
    B[1, 0] = h * s
    B[1, 1] = h * c
    B[2, 2] = h


@njit(cache=True)
def rollout(x0, w, h, out):
    """States from ``x0`` under the held inputs ``w`` (Nc, 3), into ``out`` (N+1, 3)."""
    n_stages = out.shape[0] - 1
    last = w.shape[0] - 1
    out[0, :] = x0
    for k in range(n_stages):
        euler_step(out[k], w[min(k, last)], h, out[k + 1])


# ----------------------------------------------------------------------- references


@njit(cache=True)
def reference_point(kind, circle, points, times, t, out):
    """The reference pose at time ``t`` into ``out`` (3,); see ``geometry``."""
    if kind == 0:
        wt = circle[3] * t
        out[0] = circle[0] + circle[2] * math.sin(wt)
        out[1] = circle[1] - circle[2] * math.cos(wt)
        out[2] = circle[4] + wt
        return
    m = times.shape[0]
    seg = 0
    while seg < m - 2 and t >= times[seg + 1]:
        seg += 1
    frac = (t - times[seg]) / (times[seg + 1] - times[seg])
    frac = min(max(frac, 0.0), 1.0)
    dx = points[seg + 1, 0] - points[seg, 0]
    dy = points[seg + 1, 1] - points[seg, 1]
    out[0] = points[seg, 0] + frac * dx
    out[1] = points[seg, 1] + frac * dy
    out[2] = math.atan2(dy, dx)


@njit(cache=True)
def reference_fill(kind, circle, points, times, t0, dt, out):
    """Reference poses at ``t0 + k dt``, k = 0..len(out)-1, into ``out`` (N+1, 3)."""
    for k in range(out.shape[0]):
        reference_point(kind, circle, points, times, t0 + k * dt, out[k])


@njit(cache=True)
def path_reference_time(kind, circle, points, times, px, py, gx, gy, t):
    """Section 3.3.1's reference point as a reference time (``t`` when no cut).

    Lines through (px, py) parallel to the axes cut the path; the cut nearest the
    goal (gx, gy) wins, ties going to the earlier time.
    """
    best_d2 = math.inf
    best_tau = t
    if kind == 0:
        cx, cy, radius, omega = circle[0], circle[1], circle[2], circle[3]
        period = _TWO_PI / abs(omega)
        for along_x in (True, False):
            offset = (py - cy) if along_x else (px - cx)
            if abs(offset) > radius:
                continue
            half = math.sqrt(radius * radius - offset * offset)
            for sign in (-1.0, 1.0):
                if along_x:
                    x, y = cx + sign * half, py
                else:
                    x, y = px, cy + sign * half
                phase = math.atan2(x - cx, -(y - cy))
                tau = (phase - omega * t) / omega
                tau = t + (tau - round(tau / period) * period)
                d2 = (x - gx) ** 2 + (y - gy) ** 2
                if d2 < best_d2 or (d2 == best_d2 and tau < best_tau):
                    best_d2, best_tau = d2, tau
        return best_tau
    for i in range(points.shape[0] - 1):
        ax, ay = points[i, 0], points[i, 1]
        bx, by = points[i + 1, 0], points[i + 1, 1]
        for axis in range(2):
            if axis == 0:
                a, b, p = ay, by, py
            else:
                a, b, p = ax, bx, px
            if a == b:
                continue
            s = (p - a) / (b - a)
            if 0.0 <= s <= 1.0:
                x, y = ax + s * (bx - ax), ay + s * (by - ay)
                tau = times[i] + s * (times[i + 1] - times[i])
                d2 = (x - gx) ** 2 + (y - gy) ** 2
                if d2 < best_d2 or (d2 == best_d2 and tau < best_tau):
                    best_d2, best_tau = d2, tau
    return best_tau


# ------------------------------------------------------------------------ obstacles


@njit(cache=True, inline="always")
def nearest_on_segment(px, py, ax, ay, bx, by):
    """Nearest point of segment a-b to p and its parameter s in [0, 1]."""
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    s = 0.0
    if length2 > 0.0:
        s = ((px - ax) * dx + (py - ay) * dy) / length2
        s = min(max(s, 0.0), 1.0)
    return ax + s * dx, ay + s * dy, s


@njit(cache=True)
def obstacle_clearances(px, py, obs_a, obs_b, obs_radius, nearest_out, clearance_out):
    """Nearest core points (n, 2) and clearances (n,) from (px, py)."""
    for o in range(obs_radius.shape[0]):
        cx, cy, _ = nearest_on_segment(
            px, py, obs_a[o, 0], obs_a[o, 1], obs_b[o, 0], obs_b[o, 1]
        )
        nearest_out[o, 0] = cx
        nearest_out[o, 1] = cy
        clearance_out[o] = math.hypot(px - cx, py - cy) - obs_radius[o]


@njit(cache=True)
def min_active_clearance(px, py, obs_a, obs_b, obs_radius, obs_active):
    """Smallest clearance [m] from (px, py) to the active obstacles (inf if none)."""
    best = math.inf
    for o in range(obs_radius.shape[0]):
        if not obs_active[o]:
            continue
        cx, cy, _ = nearest_on_segment(
            px, py, obs_a[o, 0], obs_a[o, 1], obs_b[o, 0], obs_b[o, 1]
        )
        best = min(best, math.hypot(px - cx, py - cy) - obs_radius[o])
    return best


@njit(cache=True, inline="always")
def potential_shape(clearance, zeta, obstacle_range):
    """The potential's residual factor g(d) and its derivative dg/dd.

    ``g = 1/sqrt(d^2 + zeta) - 1/sqrt(range^2 + zeta)`` for ``d < range`` and 0
    beyond, with ``d`` clipped at 0 inside the obstacle; the squared residual
    S v^2 g^2 therefore falls to zero continuously (with zero slope) at the range.
    """
    if clearance >= obstacle_range:
        return 0.0, 0.0
    offset = 0.0
    if obstacle_range < math.inf:
        offset = 1.0 / math.sqrt(obstacle_range * obstacle_range + zeta)
    d = max(clearance, 0.0)
    denom = d * d + zeta
    g = 1.0 / math.sqrt(denom) - offset
    dg = 0.0
    if clearance > 0.0:
        dg = -d / (denom * math.sqrt(denom))
    return g, dg


# ------------------------------------------------------------------------ the costs


@njit(cache=True)
def stage_gauss_newton(
    x_lin, w_lin, ref, state_weight, input_weight,
    obs_a, obs_b, obs_radius, obs_active, s_obs, zeta, obstacle_range,
    stage_hessian, stage_gradient,
):
    """Gauss-Newton terms of the stage costs at the linearisation point.

    Stage ``k = 1..N`` costs ``||x_k - ref_k||^2_Wx[k] + ||nu_{k-1}||^2_Wu`` (the
    heading error wrapped) plus, per active obstacle, the eq.-11 potential written
    as two squared residuals ``sqrt(S) u g(d)`` and ``sqrt(S) v g(d)``.

    Writes ``stage_hessian[k-1]`` (6, 6) = 2 J'J and ``stage_gradient[k-1]`` (6,)
    = 2 J'r over the local variables [x_k, nu_{k-1}]; returns the cost sum r'r.
    """
    n_stages = x_lin.shape[0] - 1
    last = w_lin.shape[0] - 1
    sqrt_s = math.sqrt(s_obs)
    use_obstacles = s_obs > 0.0
    cost = 0.0
    for k in range(1, n_stages + 1):
        H = stage_hessian[k - 1]
        g = stage_gradient[k - 1]
        H[:, :] = 0.0
        g[:] = 0.0
        nu = w_lin[min(k - 1, last)]
        for i in range(3):
            e = x_lin[k, i] - ref[k, i]
            if i == 2:
                e = wrap_angle(e)
            wx = state_weight[k, i]
            H[i, i] += 2.0 * wx
            g[i] += 2.0 * wx * e
            cost += wx * e * e
            wu = input_weight[i]
            H[3 + i, 3 + i] += 2.0 * wu
            g[3 + i] += 2.0 * wu * nu[i]
            cost += wu * nu[i] * nu[i]
        if not use_obstacles:
            continue
        px, py = x_lin[k, 0], x_lin[k, 1]
        for o in range(obs_radius.shape[0]):
            if not obs_active[o]:
                continue
            cx, cy, _ = nearest_on_segment(
                px, py, obs_a[o, 0], obs_a[o, 1], obs_b[o, 0], obs_b[o, 1]
            )
            dx, dy = px - cx, py - cy
            dist = math.hypot(dx, dy)
            factor, dfactor = potential_shape(dist - obs_radius[o], zeta, obstacle_range)
            if factor == 0.0 and dfactor == 0.0:
                continue
            nx, ny = 0.0, 0.0
            if dist > _TINY:
                nx, ny = dx / dist, dy / dist
            for axis in range(2):
                speed = nu[axis]
                r = sqrt_s * speed * factor
                jx = sqrt_s * speed * dfactor * nx
                jy = sqrt_s * speed * dfactor * ny
                jv = sqrt_s * factor
                cost += r * r
                g[0] += 2.0 * jx * r
                g[1] += 2.0 * jy * r
                g[3 + axis] += 2.0 * jv * r
                H[0, 0] += 2.0 * jx * jx
                H[0, 1] += 2.0 * jx * jy
                H[1, 1] += 2.0 * jy * jy
                H[0, 3 + axis] += 2.0 * jx * jv
                H[1, 3 + axis] += 2.0 * jy * jv
                H[3 + axis, 3 + axis] += 2.0 * jv * jv
        # only the upper triangle was accumulated above; mirror it
        for a in range(6):
            for b in range(a + 1, 6):
                H[b, a] = H[a, b]
    return cost


@njit(cache=True)
def clearance_halfspaces(
    x_lin, ref, obs_a, obs_b, obs_radius, obs_active, margin, sin_tilt,
    normals, rhs,
):
    """Linearised clearance constraints ``n . p_k + slack >= rhs`` per stage and obstacle.

    ``n`` is the unit normal from the obstacle's nearest core point to the stage's
    linearised position: the tangent half-plane, which never contains a convex
    obstacle. When the obstacle lies dead ahead (the normal within ``asin(sin_tilt)``
    of the reverse travel direction) and the nearest point is a point or a segment
    end, the normal is tilted to that angle toward the side the plan already leans
    to (left when exactly centred), so the plan slides past on one side instead of
    stopping in front. Inactive obstacles get a zero row with ``rhs = -inf``.
    Writes ``normals`` (N, n_obs, 2) and ``rhs`` (N, n_obs).
    """
    n_stages = x_lin.shape[0] - 1
    for k in range(1, n_stages + 1):
        px, py = x_lin[k, 0], x_lin[k, 1]
        tx, ty = ref[k, 0] - ref[k - 1, 0], ref[k, 1] - ref[k - 1, 1]
        tnorm = math.hypot(tx, ty)
        if tnorm <= _TINY:
            tx, ty = px - x_lin[k - 1, 0], py - x_lin[k - 1, 1]
            tnorm = math.hypot(tx, ty)
        if tnorm <= _TINY:
            tx, ty, tnorm = math.cos(x_lin[k, 2]), math.sin(x_lin[k, 2]), 1.0
        tx, ty = tx / tnorm, ty / tnorm
        lx, ly = -ty, tx
        for o in range(obs_radius.shape[0]):
            if not obs_active[o]:
                normals[k - 1, o, 0] = 0.0
                normals[k - 1, o, 1] = 0.0
                rhs[k - 1, o] = -OSQP_INF
                continue
            cx, cy, s = nearest_on_segment(
                px, py, obs_a[o, 0], obs_a[o, 1], obs_b[o, 0], obs_b[o, 1]
            )
            dx, dy = px - cx, py - cy
            dist = math.hypot(dx, dy)
            if dist > _TINY:
                nx, ny = dx / dist, dy / dist
            else:
                nx, ny = -tx, -ty
            at_end = s <= 0.0 or s >= 1.0
            if sin_tilt > 0.0 and at_end:
                along = nx * tx + ny * ty
                lateral = nx * lx + ny * ly
                if along < 0.0 and abs(lateral) < sin_tilt:
                    side = 1.0 if lateral >= 0.0 else -1.0
                    lateral = side * sin_tilt
                    along = -math.sqrt(1.0 - lateral * lateral)
                    nx = along * tx + lateral * lx
                    ny = along * ty + lateral * ly
            normals[k - 1, o, 0] = nx
            normals[k - 1, o, 1] = ny
            rhs[k - 1, o] = obs_radius[o] + margin + nx * cx + ny * cy


# ----------------------------------------------------------------------- QP filling


@njit(cache=True)
def fill_qp(
    x_lin, w_lin, z_lin, h, stage_hessian, stage_gradient, stage_cost,
    p_const, p_stage_map, q_const, r_delta, lm_weight, nu_prev,
    a_data, dyn_map, rate_map_present, dyn_row, rate_row, rate_step,
    hs_normals, hs_rhs, hs_map, hs_row, w_offset,
    p_data, q, lower, upper,
):
    """Write the QP's numbers in place: ``P.data``, ``q``, ``A.data``, ``l``, ``u``.

    The sparsity pattern never changes: every entry of the pattern is written
    (explicit zeros included). The initial-state rows are left to the feedback
    phase. Returns the constant that turns OSQP's objective into the
    Gauss-Newton model of the NLP cost.
    """
    n_stages = x_lin.shape[0] - 1
    n_free = w_lin.shape[0]
    last = n_free - 1
    p_data[:] = p_const
    q[:] = q_const
    constant = stage_cost
    # stage Gauss-Newton blocks over [x_k, nu_{k-1}]
    for k in range(1, n_stages + 1):
        H = stage_hessian[k - 1]
        g = stage_gradient[k - 1]
        j = min(k - 1, last)
        xk = 3 * k
        wj = w_offset + 3 * j
        entry = 0
        for a in range(6):
            for b in range(a, 6):
                p_data[p_stage_map[k - 1, entry]] += H[a, b]
                entry += 1
        for a in range(6):
            hz = 0.0
            for b in range(6):
                zb = x_lin[k, b] if b < 3 else w_lin[j, b - 3]
                hz += H[a, b] * zb
            za = x_lin[k, a] if a < 3 else w_lin[j, a - 3]
            index = xk + a if a < 3 else wj + a - 3
            q[index] += g[a] - hz
            constant += -g[a] * za + 0.5 * hz * za
    # increment weights: the first increment is from the last applied input
    for i in range(3):
        q[w_offset + i] -= 2.0 * r_delta[i] * nu_prev[i]
        constant += r_delta[i] * nu_prev[i] * nu_prev[i]
    # Levenberg-Marquardt damping of the free inputs around the linearisation point
    if lm_weight > 0.0:
        for j in range(n_free):
            for i in range(3):
                q[w_offset + 3 * j + i] -= 2.0 * lm_weight * w_lin[j, i]
                constant += lm_weight * w_lin[j, i] * w_lin[j, i]
    # linearised Euler dynamics: x_{k+1} - A_k x_k - B_k nu_k = x_k_lin - A_k x_k_lin
    for k in range(n_stages):
        nu = w_lin[min(k, last)]
        c, s = math.cos(x_lin[k, 2]), math.sin(x_lin[k, 2])
        a02 = h * (-s * nu[0] - c * nu[1])
        a12 = h * (c * nu[0] - s * nu[1])
        m = dyn_map[k]
        a_data[m[0]] = 1.0
        a_data[m[1]] = 1.0
        a_data[m[2]] = 1.0
        a_data[m[3]] = -1.0
        a_data[m[4]] = -1.0
        a_data[m[5]] = -1.0
        a_data[m[6]] = -a02
        a_data[m[7]] = -a12
        a_data[m[8]] = -h * c
        a_data[m[9]] = h * s
        a_data[m[10]] = -h * s
        a_data[m[11]] = -h * c
        a_data[m[12]] = -h
        row = dyn_row + 3 * k
        rhs0 = -a02 * x_lin[k, 2]
        rhs1 = -a12 * x_lin[k, 2]
        lower[row] = rhs0
        upper[row] = rhs0
        lower[row + 1] = rhs1
        upper[row + 1] = rhs1
        lower[row + 2] = 0.0
        upper[row + 2] = 0.0
    # rate bounds: the first increment is from the last applied input
    if rate_map_present:
        for j in range(n_free):
            for i in range(3):
                row = rate_row + 3 * j + i
                step = rate_step[i]
                base = nu_prev[i] if j == 0 else 0.0
                lower[row] = base - step if step < OSQP_INF else -OSQP_INF
                upper[row] = base + step if step < OSQP_INF else OSQP_INF
    # clearance half-planes on the stage positions, with slack
    n_obs = hs_rhs.shape[1]
    for k in range(n_stages):
        for o in range(n_obs):
            a_data[hs_map[k, o, 0]] = hs_normals[k, o, 0]
            a_data[hs_map[k, o, 1]] = hs_normals[k, o, 1]
            row = hs_row + k * n_obs + o
            lower[row] = hs_rhs[k, o]
            upper[row] = OSQP_INF
    return constant


@njit(cache=True)
def shift_solution(z, x_view, w_view, n_slack_stages, slack_offset, slack_per_stage, h):
    """Shift a primal solution one sample forward, in place.

    ``x_view`` (N+1, 3) and ``w_view`` (Nc, 3) are views into ``z``; the last
    state is extrapolated with the held input, the last free input is kept.
    """
    n_stages = x_view.shape[0] - 1
    last = w_view.shape[0] - 1
    x_last0, x_last1, x_last2 = x_view[n_stages, 0], x_view[n_stages, 1], x_view[n_stages, 2]
    for k in range(n_stages):
        for i in range(3):
            x_view[k, i] = x_view[k + 1, i]
    c, s = math.cos(x_last2), math.sin(x_last2)
    held = w_view[last]
    x_view[n_stages, 0] = x_last0 + h * (c * held[0] - s * held[1])
    x_view[n_stages, 1] = x_last1 + h * (s * held[0] + c * held[1])
    x_view[n_stages, 2] = x_last2 + h * held[2]
    for j in range(last):
        for i in range(3):
            w_view[j, i] = w_view[j + 1, i]
    shift_block(z, slack_offset, n_slack_stages, slack_per_stage)


@njit(cache=True, inline="always")
def shift_block(vec, start, n_stages, per_stage):
    """Move ``n_stages`` stage blocks of ``per_stage`` entries one stage down; keep the last."""
    for i in range(start, start + (n_stages - 1) * per_stage):
        vec[i] = vec[i + per_stage]


@njit(cache=True)
def shift_duals(y, block_starts, block_stages, block_widths):
    """Shift every stage-structured block of the dual vector one stage down."""
    for b in range(block_starts.shape[0]):
        if block_stages[b] > 1:
            shift_block(y, block_starts[b], block_stages[b], block_widths[b])


@njit(cache=True)
def clip_inputs(w, lower, upper, nu_prev, rate_step):
    """Clip inputs (n, 3) in place into the rate band of their predecessor, then the box.

    Row 0's predecessor is ``nu_prev``; the box wins where the two disagree.
    """
    for j in range(w.shape[0]):
        for i in range(3):
            base = nu_prev[i] if j == 0 else w[j - 1, i]
            value = min(max(w[j, i], base - rate_step[i]), base + rate_step[i])
            w[j, i] = min(max(value, lower[i]), upper[i])


@njit(cache=True)
def all_finite(values):
    """Whether every entry of a 1-D array is finite."""
    for v in values:
        if not math.isfinite(v):
            return False
    return True
