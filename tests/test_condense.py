"""The condensed QP of the dense backend against the states eliminated by hand in numpy.

``_kernels.condense`` builds the Hessian by a backward recursion over the stages; the
reference here stacks the lifted dynamics ``X = Mx x0 + Gw w + E`` as explicit
matrices and forms ``Zw' blkdiag(H_k) Zw`` directly, on random stage QPs of the
dynamic vehicles' size (6 states, full A_k and B_k, stage Hessians with state-input
cross terms), with and without soft rows and rate rows. Tolerance: 1e-10 relative to
the largest entry (the two orders of summation differ in rounding only).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rti_mpc._kernels.buffers import BufferTable
from rti_mpc._kernels.condense import (
    CONDENSE_BUFFERS,
    condense,
    condensed_gradient,
    condensed_measurement,
    condensing_kernels,
    guess_active_set,
    scale_condensed,
    scale_measurement,
)

INF = 1e30


def _random_qp(rng, N, Nc, nx, nu, nh):
    nz = nx + nu
    qp = dict(
        x_lin=rng.normal(size=(N + 1, nx)),
        w_lin=rng.normal(size=(Nc, nu)),
        dyn_A=np.eye(nx) + 0.2 * rng.normal(size=(N, nx, nx)),
        dyn_B=rng.normal(size=(N, nx, nu)),
        dyn_c=rng.normal(size=(N, nx)),
        r_delta=rng.uniform(0.0, 2.0, nu),
        lm_weight=rng.uniform(0.0, 1.0, nu),
        u_prev=rng.normal(size=nu),
        normals=rng.normal(size=(N, nh, 2)),
        rhs=rng.normal(size=(N, nh)),
        rate_step=rng.uniform(0.1, 1.0, nu),
        u_lower=-rng.uniform(0.5, 2.0, nu),
        u_upper=rng.uniform(0.5, 2.0, nu),
    )
    roots = rng.normal(size=(N, nz, nz))
    qp["stage_hessian"] = np.einsum("kab,kcb->kac", roots, roots)  # symmetric, coupled
    qp["stage_gradient"] = rng.normal(size=(N, nz))
    if nh:
        qp["rhs"][0, 0] = -INF  # an inactive row keeps an infinite bound
    return qp


def _lifted(qp):
    """``X = Mx x0 + Gw w + E``: the stacked states x_1..x_N as explicit matrices."""
    A, B, c = qp["dyn_A"], qp["dyn_B"], qp["dyn_c"]
    N, nx, nu = B.shape
    Nc = qp["w_lin"].shape[0]
    Mx = np.zeros((N + 1, nx, nx))
    Gw = np.zeros((N + 1, nx, Nc * nu))
    E = np.zeros((N + 1, nx))
    Mx[0] = np.eye(nx)
    for k in range(N):
        S = np.zeros((nu, Nc * nu))
        S[:, nu * min(k, Nc - 1):][:, :nu] = np.eye(nu)
        Mx[k + 1] = A[k] @ Mx[k]
        Gw[k + 1] = A[k] @ Gw[k] + B[k] @ S
        E[k + 1] = A[k] @ E[k] + c[k]
    return Mx, Gw, E


def _reference(qp, slack_quadratic, slack_linear, explicit_slacks):
    """H, f0, F, the general rows and bounds of the condensed QP, formed directly."""
    N, nx, nu = qp["dyn_B"].shape
    Nc = qp["w_lin"].shape[0]
    nh = qp["rhs"].shape[1]
    n_w = Nc * nu
    Mx, Gw, E = _lifted(qp)
    H = np.zeros((n_w, n_w))
    F = np.zeros((n_w, nx))
    f = np.zeros(n_w)
    for k in range(1, N + 1):
        S = np.zeros((nu, n_w))
        S[:, nu * min(k - 1, Nc - 1):][:, :nu] = np.eye(nu)
        Zw = np.vstack([Gw[k], S])
        Zx = np.vstack([Mx[k], np.zeros((nu, nx))])
        Hk, gk = qp["stage_hessian"][k - 1], qp["stage_gradient"][k - 1]
        ze = np.concatenate([E[k] - qp["x_lin"][k], -qp["w_lin"][min(k - 1, Nc - 1)]])
        H += Zw.T @ Hk @ Zw
        F += Zw.T @ Hk @ Zx
        f += Zw.T @ (Hk @ ze + gk)
    # increments (the first from the last applied input) and Levenberg-Marquardt damping
    D = np.eye(n_w) - np.eye(n_w, k=-nu)
    R = np.diag(np.tile(qp["r_delta"], Nc))
    H += 2.0 * D.T @ R @ D + 2.0 * np.diag(np.tile(qp["lm_weight"], Nc))
    f -= 2.0 * np.tile(qp["lm_weight"], Nc) * qp["w_lin"].ravel()
    f[:nu] -= 2.0 * qp["r_delta"] * qp["u_prev"]
    n_s = N * nh if explicit_slacks else 0
    n_var = n_w + n_s
    Hv = np.zeros((n_var, n_var))
    Hv[:n_w, :n_w] = H
    Hv[n_w:, n_w:] = 2.0 * slack_quadratic * np.eye(n_s)
    fv = np.concatenate([f, np.full(n_s, slack_linear)])
    Fv = np.vstack([F, np.zeros((n_s, nx))])
    rate = np.hstack([D, np.zeros((n_w, n_s))])
    rate_base = np.zeros(n_w)
    rate_base[:nu] = qp["u_prev"]
    step = np.tile(qp["rate_step"], Nc)
    rows, Bx, lower = [], [], []
    for k in range(N):
        for o in range(nh):
            n = qp["normals"][k, o]
            row = np.zeros(n_var)
            row[:n_w] = n @ Gw[k + 1][:2]
            if explicit_slacks:
                row[n_w + k * nh + o] = 1.0
            rows.append(row)
            Bx.append(n @ Mx[k + 1][:2])
            rhs = qp["rhs"][k, o]
            lower.append(-INF if rhs <= -INF else rhs - n @ E[k + 1][:2])
    return dict(H=Hv, f0=fv, F=Fv, rate=rate, rate_lower=rate_base - step, rate_upper=rate_base + step,
                rows=np.array(rows).reshape(-1, n_var), Bx=np.array(Bx).reshape(-1, nx),
                row_lower=np.array(lower))


def _condensed(qp, slack_quadratic, slack_linear, explicit_slacks, has_rates=True,
               unrolled=False):
    N, nx, nu = qp["dyn_B"].shape
    Nc = qp["w_lin"].shape[0]
    nh = qp["rhs"].shape[1]
    n_w = Nc * nu
    n_var = n_w + (N * nh if explicit_slacks else 0)
    n_general = (n_w if has_rates else 0) + N * nh
    out = dict(
        M=np.full((N + 1, nx, nx), np.nan), G=np.full((N + 1, nx, n_w), np.nan),
        e=np.full((N + 1, nx), np.nan), W=np.full((2, nx, nx), np.nan),
        Y=np.full((2, nx, n_w), np.nan), WB=np.full((nx, nu), np.nan), D=np.full((Nc, nu, nu), np.nan),
        lam=np.full((2, nx), np.nan), lin=np.full(nx + nu, np.nan),
        H=np.full((n_var, n_var), np.nan), f0=np.full(n_var, np.nan),
        F=np.full((n_var, nx), np.nan), A=np.full((n_general, n_var), np.nan),
        lower0=np.full(n_var + n_general, np.nan), upper0=np.full(n_var + n_general, np.nan),
        Bx=np.full((N * nh, nx), np.nan),
    )
    kernel = condensing_kernels(nx, nu)[0] if unrolled else condense
    kernel(_buffers(qp, out), slack_quadratic, slack_linear, 0, 1, has_rates, True)
    return out


def _buffers(qp, out):
    """The kernels' buffer table of these arrays (which the dicts keep alive)."""
    stage = tuple(qp[k] for k in ("x_lin", "w_lin", "dyn_A", "dyn_B", "dyn_c", "stage_hessian",
                                  "stage_gradient", "r_delta", "lm_weight", "u_prev", "normals",
                                  "rhs", "rate_step", "u_lower", "u_upper"))
    scratch = tuple(out[k] for k in ("M", "G", "e", "W", "Y", "WB", "D", "lam", "lin"))
    outputs = tuple(out[k] for k in ("H", "f0", "F", "A", "lower0", "upper0", "Bx"))
    return BufferTable(CONDENSE_BUFFERS, *stage, *scratch, *outputs).addresses


def _close(got, expected):
    scale = max(1.0, float(np.abs(expected).max(initial=0.0)))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-10 * scale)


@pytest.mark.parametrize("unrolled", [False, True], ids=["generic", "unrolled"])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("N, Nc, nx, nu, nh, explicit", [
    (30, 10, 6, 2, 0, False),   # a dynamic tracker: no soft rows
    (30, 10, 6, 3, 2, False),   # soft rows priced by the solver
    (12, 12, 3, 3, 3, False),   # control horizon = horizon
    (9, 1, 3, 3, 4, True),      # one free input, explicit slacks
    (5, 3, 4, 1, 1, True),
])
def test_condensed_qp_equals_the_states_eliminated_by_hand(seed, N, Nc, nx, nu, nh, explicit,
                                                           unrolled):
    """Both kernels a backend may be given: the generic one and, for the built-in models'
    sizes (6x2, 6x3, 3x3 here; 4x1 has none and gets the generic one), the unrolled copy."""
    rng = np.random.default_rng(seed)
    qp = _random_qp(rng, N, Nc, nx, nu, nh)
    slack_quadratic, slack_linear = (0.0, 50.0) if explicit else (1e4, 10.0)
    got = _condensed(qp, slack_quadratic, slack_linear, explicit, unrolled=unrolled)
    ref = _reference(qp, slack_quadratic, slack_linear, explicit)
    n_w = Nc * nu
    n_var = got["H"].shape[0]
    _close(got["H"], ref["H"])
    np.testing.assert_array_equal(got["H"], got["H"].T)  # built symmetric, not only close
    _close(got["F"], ref["F"])
    _close(got["f0"], ref["f0"])
    # simple bounds, then the rate rows, then the soft position rows
    np.testing.assert_array_equal(got["lower0"][:n_w], np.tile(qp["u_lower"], Nc))
    np.testing.assert_array_equal(got["upper0"][:n_w], np.tile(qp["u_upper"], Nc))
    np.testing.assert_array_equal(got["lower0"][n_w:n_var], 0.0)
    np.testing.assert_array_equal(got["A"][:n_w], ref["rate"])
    _close(got["lower0"][n_var:n_var + n_w], ref["rate_lower"])
    _close(got["upper0"][n_var:n_var + n_w], ref["rate_upper"])
    _close(got["A"][n_w:], ref["rows"])
    _close(got["Bx"], ref["Bx"])
    lower_rows = got["lower0"][n_var + n_w:]
    assert lower_rows.shape == ref["row_lower"].shape
    if nh:
        assert lower_rows[0] == -INF
    _close(lower_rows, ref["row_lower"])
    np.testing.assert_array_equal(got["upper0"][n_var + n_w:], INF)


@pytest.mark.parametrize("unrolled", [False, True], ids=["generic", "unrolled"])
@pytest.mark.parametrize("seed", [0, 1])
def test_the_gradient_refresh_alone_gives_the_same_linear_term(seed, unrolled):
    """A new stage gradient after the condensing: ``condensed_gradient`` on the kept free response."""
    rng = np.random.default_rng(seed)
    qp = _random_qp(rng, 30, 10, 6, 2, 0)
    got = _condensed(qp, 1e4, 10.0, False, unrolled=unrolled)
    qp["stage_gradient"] = rng.normal(size=qp["stage_gradient"].shape)
    refresh = condensing_kernels(6, 2)[1] if unrolled else condensed_gradient
    refresh(_buffers(qp, got), 10.0)
    _close(got["f0"], _reference(qp, 1e4, 10.0, False)["f0"])


@pytest.mark.parametrize("nx, nu, nh", [(3, 3, 2), (6, 2, 0), (6, 3, 1)])
def test_the_unrolled_kernels_are_the_generic_ones_to_the_bit(nx, nu, nh):
    """The built-in models' sizes get copies compiled with the sizes as constants: the same
    sums in the same order, so every number written is the generic kernel's, bit for bit."""
    condense_sized, gradient_sized = condensing_kernels(nx, nu)
    assert condense_sized is not condense and gradient_sized is not condensed_gradient
    qp = _random_qp(np.random.default_rng(7), 25, 8, nx, nu, nh)
    generic = _condensed(qp, 1e4, 10.0, False, unrolled=False)
    sized = _condensed(qp, 1e4, 10.0, False, unrolled=True)
    for name, value in generic.items():
        np.testing.assert_array_equal(sized[name], value, err_msg=name)
    qp["stage_gradient"] = np.random.default_rng(8).normal(size=qp["stage_gradient"].shape)
    condensed_gradient(_buffers(qp, generic), 10.0)
    gradient_sized(_buffers(qp, sized), 10.0)
    np.testing.assert_array_equal(sized["f0"], generic["f0"])
    assert condensing_kernels(4, 1) == (condense, condensed_gradient)  # no copy: the generic one


def test_the_scaled_copies_are_the_qp_in_scaled_variables():
    """``scale_condensed`` and ``scale_measurement`` against D H D, A D, D f and the bounds / d."""
    rng = np.random.default_rng(4)
    n, m = 7, 5
    d = rng.uniform(0.01, 1e4, n)
    H, A, f = rng.normal(size=(n, n)), rng.normal(size=(m, n)), rng.normal(size=n)
    lower, upper = rng.normal(size=n + m) - 2.0, rng.normal(size=n + m) + 2.0
    lower[[1, n + 2]] = -INF
    upper[[3, n + 4]] = np.inf  # beyond INF: INF out
    H_out, A_out = np.full_like(H, np.nan), np.full_like(A, np.nan)
    scale_condensed(H, A, d, H_out, A_out)
    D = np.diag(d)
    np.testing.assert_allclose(H_out, D @ H @ D, rtol=1e-15, atol=0)
    np.testing.assert_allclose(A_out, A @ D, rtol=1e-15, atol=0)
    f_out, l_out, u_out = (np.full(k, np.nan) for k in (n, n + m, n + m))
    scale = np.concatenate([d, np.ones(m)])
    scale_measurement(f, lower, upper, d, scale, f_out, l_out, u_out)
    np.testing.assert_allclose(f_out, d * f, rtol=1e-15, atol=0)
    expected_lower = np.where(lower <= -INF, -INF, lower / scale)
    expected_upper = np.where(upper >= INF, INF, upper / scale)
    np.testing.assert_array_equal(l_out, expected_lower)
    np.testing.assert_array_equal(u_out, expected_upper)
    assert l_out[1] == l_out[n + 2] == -INF and u_out[3] == u_out[n + 4] == INF


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 12), st.data())
def test_any_size_condenses_to_the_states_eliminated_by_hand(N, data):
    """Sizes the parametrised cases miss: one stage, one input, Nc = N, up to 7 states, no rate rows."""
    Nc = data.draw(st.integers(1, N), label="Nc")
    nx = data.draw(st.integers(2, 7), label="nx")  # the rows read positions 0 and 1
    nu = data.draw(st.integers(1, 4), label="nu")
    nh = data.draw(st.integers(0, 3), label="nh")
    explicit = data.draw(st.booleans(), label="explicit slacks") and nh > 0
    has_rates = data.draw(st.booleans(), label="rate rows")
    seed = data.draw(st.integers(0, 2**32 - 1), label="seed")
    qp = _random_qp(np.random.default_rng(seed), N, Nc, nx, nu, nh)
    slack_quadratic, slack_linear = (0.0, 50.0) if explicit else (1e4, 10.0)
    got = _condensed(qp, slack_quadratic, slack_linear, explicit, has_rates)
    ref = _reference(qp, slack_quadratic, slack_linear, explicit)
    _close(got["H"], ref["H"])
    _close(got["F"], ref["F"])
    _close(got["f0"], ref["f0"])
    n_rate = Nc * nu if has_rates else 0  # the soft rows follow the rate rows, if any
    n_var = got["H"].shape[0]
    assert got["A"].shape[0] == n_rate + N * nh
    _close(got["A"][n_rate:], ref["rows"])
    _close(got["lower0"][n_var + n_rate:], ref["row_lower"])
    _close(got["Bx"], ref["Bx"])


@pytest.mark.parametrize("explicit", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_warm_start_guess_marks_what_is_active_at_the_shifted_solution(seed, explicit):
    """``guess_active_set`` against the products ``A [w; s]`` taken by numpy, flag by flag.

    Each simple bound and row is placed exactly at its lower or upper bound, within the
    guess's tolerance of one, or well inside; soft rows keep DAQP's soft flag (8).
    """
    rng = np.random.default_rng(seed)
    n_free, nu, n_stages, n_rows = 3, 2, 4, 3
    w, slack = rng.normal(size=(n_free, nu)), rng.uniform(0.0, 1.0, (n_stages, n_rows))
    point = np.concatenate([w.ravel(), slack.ravel()]) if explicit else w.ravel()
    n_var, m = point.size, 10
    A = rng.normal(size=(m, n_var))
    A[rng.random(A.shape) < 0.3] = 0.0  # the rows' zeros are skipped: a row reads few inputs
    values = np.concatenate([point, A @ point])
    # 0 inside, 1 at the lower bound, 2 at the upper, 3 within the tolerance of the lower
    where = rng.permutation(np.arange(n_var + m) % 4)
    lower, upper = values - 1.0, values + 1.0
    lower[where == 1], upper[where == 2] = values[where == 1], values[where == 2]
    lower[where == 3] = values[where == 3] - 1e-10
    lower[::5], upper[1::5] = -INF, INF  # unbounded sides are never active
    first_soft = n_var + 4
    sense = np.full(n_var + m, -1, np.int32)
    guess_active_set(w, slack, A, lower, upper, first_soft, 1e-9, sense)
    tolerance = 1e-9 * (1.0 + np.abs(values))  # the products' rounding, far below the guess's
    at_lower = (lower > -INF) & (values <= lower + 1e-9 + tolerance)
    at_upper = ~at_lower & (upper < INF) & (values >= upper - 1e-9 - tolerance)
    expected = np.where(at_lower, 3, np.where(at_upper, 1, 0)) | np.where(
        np.arange(n_var + m) >= first_soft, 8, 0)
    np.testing.assert_array_equal(sense, expected)
    assert np.count_nonzero(expected & 3 == 3) >= 2 and np.count_nonzero(expected & 3 == 1) >= 2
    # the bounds alone (the soft kernel's guess): the rows' entries are not written
    bounds_only = np.full(n_var + m, -1, np.int32)
    guess_active_set(w, slack, A, lower, upper, first_soft, 1e-9, bounds_only, False)
    np.testing.assert_array_equal(bounds_only[:n_var], expected[:n_var])
    np.testing.assert_array_equal(bounds_only[n_var:], -1)
    # cold (no warm start), through condensed_measurement: the bounds start inactive, the
    # rows' entries are all written (soft flag from first_soft on) or, without rows, left
    f0, F, Bx, x0 = np.zeros(n_var), np.zeros((n_var, 3)), np.zeros((m, 3)), np.zeros(3)
    for rows, rows_expected in ((True, np.where(np.arange(n_var, n_var + m) >= first_soft, 8, 0)),
                                (False, np.full(m, -1))):
        cold = np.full(n_var + m, -1, np.int32)
        condensed_measurement(f0, F, lower, Bx, x0, n_var, np.zeros(n_var), lower.copy(), False,
                              w, slack, A, upper, first_soft, 8, cold, rows)
        np.testing.assert_array_equal(cold[:n_var], 0)
        np.testing.assert_array_equal(cold[n_var:], rows_expected)
