"""The one physics of platoon_gym (docs/model.md sections 1-3), compiled.

Truck model, per truck with driveline lag tau:

    s' = V,   V' = a,   a' = (-a + u) / tau

Held over a control period dt (zero-order hold), its exact solution is, with
E = exp(-dt/tau),

    a(dt) = E a + (1 - E) u
    V(dt) = V + tau (1 - E) a + (dt - tau (1 - E)) u
    s(dt) = s + V dt + tau (dt - tau (1 - E)) a + (dt^2/2 - tau (dt - tau (1 - E))) u

the exponential of :func:`truck_state_matrices` (tests check it against
scipy's expm); it is stable for every dt, unlike Euler, which diverges for
dt > 2 tau.

The leader is a truck whose input comes from its own continuous-time speed
controller (:mod:`platoon_gym.leader`); truck and controller are integrated
together, exactly, by the matrix exponential of their joint generator
(:func:`leader_generator`), computed here with Pade approximants and scaling
and squaring (Higham 2005, the method of scipy.linalg.expm) in compiled loops.

Every function here is compiled with numba and callable from Python: the step
(:mod:`platoon_gym.kernel`) inlines them, and the MPC's prediction model
(:func:`truck_discrete_matrices`) and the tests call the same code.
"""

from __future__ import annotations

import numpy as np

from platoon_gym._jit import inline, jit

#: Integer codes of the leader's saturation modes (the compiled step takes ints).
LEADER_SATURATION_CODES: dict[str, int] = {"none": 0, "total": 1, "controller": 2}
_NONE, _TOTAL, _CONTROLLER = 0, 1, 2
#: Leader transitions are stored per mode: 0 while its demand saturates, 1 while it is linear.
SATURATED, LINEAR = 0, 1


# --- trucks ------------------------------------------------------------------------------------


def truck_state_matrices(tau: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A, b) of one truck on the state (s, V, a) with input u: x' = A x + b u
    (shapes (..., 3, 3) and (..., 3) for an array of tau)."""
    tau = np.asarray(tau, dtype=np.float64)
    a = np.zeros(tau.shape + (3, 3))
    a[..., 0, 1] = a[..., 1, 2] = 1.0
    a[..., 2, 2] = -1.0 / tau
    b = np.zeros(tau.shape + (3,))
    b[..., 2] = 1.0 / tau
    return a, b


@jit
def one_minus_decay(tau, dt):
    """1 - exp(-dt/tau), accurate for dt << tau (scalars or arrays)."""
    return -np.expm1(-dt / tau)


@inline
def zoh_coefficients(tau, one_minus_e, dt):
    """(aa, au, va, vu, sa, su) of the exact step from tau and 1 - E = 1 - exp(-dt/tau):
    a' = aa a + au u,  V' = V + va a + vu u,  s' = s + dt V + sa a + su u."""
    v_u = dt - tau * one_minus_e
    return 1.0 - one_minus_e, one_minus_e, tau * one_minus_e, v_u, tau * v_u, 0.5 * dt * dt - tau * v_u


def truck_discrete_matrices(tau: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(A_d, b_d) of the exact step on (s, V, a): x(t + dt) = A_d x(t) + b_d u, for
    an array of tau: shapes (..., 3, 3) and (..., 3). The same coefficients the
    compiled step uses (:func:`zoh_coefficients`)."""
    tau = np.asarray(tau, dtype=np.float64)
    aa, au, va, vu, sa, su = zoh_coefficients(tau, one_minus_decay(tau, float(dt)), float(dt))
    a_d = np.zeros(tau.shape + (3, 3))
    a_d[..., 0, 0] = a_d[..., 1, 1] = 1.0
    a_d[..., 0, 1] = dt
    a_d[..., 0, 2], a_d[..., 1, 2], a_d[..., 2, 2] = sa, va, aa
    return a_d, np.stack(np.broadcast_arrays(su, vu, au), axis=-1)


@inline
def truck_zoh(s, v, a, u, dt, sa, su, va, vu, aa, au):
    """The exact step of the module docstring: new (s, V, a)."""
    return s + dt * v + sa * a + su * u, v + va * a + vu * u, aa * a + au * u


@inline
def saturate(command, u_min, u_max):
    """The input saturation f_i(u) = clip(u, u_min_i, u_max_i)  (docs/model.md (27))."""
    return min(max(command, u_min), u_max)


@inline
def gap_to_predecessor(s_ahead, s, length):
    """d_i = s_{i-1} - s_i - L_i."""
    return s_ahead - s - length


@inline
def spacing_error_of(gap, v, r, h):
    """e_i = d_i - (r_i + h_i V_i)  (docs/model.md (1)-(2))."""
    return gap - r - h * v


# --- the leader: truck + controller, integrated exactly ----------------------------------------
#
# Leader state x = (s_1, V_1, a_1, u_1). Its driveline input is alpha u_1 + mu, held over a
# (sub)step: alpha = 1, mu = w while linear; alpha = 0, mu = the saturated demand (plus w in
# "controller" mode) while saturated. The controller state always follows
#     u_1' = (-u_1 + k1 (V_1 - V_ref) + k2 a_1 + k3 u_1) / h_1.


@jit
def leader_generator(k1, k2, k3, tau, h, alpha):
    """6x6 generator of the leader augmented with its held inputs (mu, V_ref):
    the first four rows of expm(generator * dt) are the exact transition."""
    m = np.empty((6, 6))
    _leader_generator_into(m, k1, k2, k3, tau, h, alpha, 1.0)
    return m


@inline
def _leader_generator_into(m, k1, k2, k3, tau, h, alpha, t):
    """m <- :func:`leader_generator` times t, each entry as ``leader_generator(...) * t`` makes it."""
    m[:, :] = 0.0
    m[0, 1] = 1.0 * t
    m[1, 2] = 1.0 * t
    m[2, 2] = (-1.0 / tau) * t
    m[2, 3] = (alpha / tau) * t  # u_1 drives the driveline unless saturated
    m[2, 4] = (1.0 / tau) * t  # mu
    m[3, 1] = (k1 / h) * t
    m[3, 2] = (k2 / h) * t
    m[3, 3] = ((k3 - 1.0) / h) * t
    m[3, 5] = (-k1 / h) * t  # the controller regulates V_1 - V_ref


#: Columns of a stored leader transition (leader_transition_into): phi's but the position's,
#: then gamma_mu and gamma_ref. The position feeds back into nothing, so phi's first column is
#: e_0, exactly (tests/test_kernel.py), and holding it cost 1 MB at 16384 platoons.
STORED_TRANSITION_COLUMNS = 5


@jit
def leader_transition_into(out, k1, k2, k3, tau, h, dt):
    """out (2, 4, STORED_TRANSITION_COLUMNS): per mode (SATURATED, LINEAR) the rows
    [phi_1 phi_2 phi_3 | gamma_mu | gamma_ref] of x(t + dt) = phi x + gamma_mu mu + gamma_ref V_ref,
    phi's columns but the first (e_0: see STORED_TRANSITION_COLUMNS); :func:`leader_advanced` applies it."""
    # one buffer for the generator and the exponential's work (allocations, ten of them per
    # leader, took half the time of the two exponentials: a reset makes a new leader per row)
    work = np.empty((_EXPM_BUFFERS + 1, 6, 6))
    generator = work[_EXPM_BUFFERS]
    for mode in range(2):
        _leader_generator_into(generator, k1, k2, k3, tau, h, float(mode), dt)
        e = _expm_into(generator, 6, work)
        out[mode, :, :] = e[:4, 1:]


@jit
def leader_transitions(gains, tau, h, dt):
    """Stored exact transitions (n, 2, 4, STORED_TRANSITION_COLUMNS) of n leaders with gains (n, 3),
    tau_1 (n,), h_1 (n,) (see :func:`leader_transition_into`)."""
    out = np.empty((gains.shape[0], 2, 4, STORED_TRANSITION_COLUMNS))
    for k in range(gains.shape[0]):
        leader_transition_into(out[k], gains[k, 0], gains[k, 1], gains[k, 2], tau[k], h[k], dt)
    return out


@inline
def leader_input(u1, w, u_min, u_max, mode):
    """Saturation mode of a leader at a (sub)step start: (linear, mu, applied input).

    "total" saturates the demand u_1 + w, "controller" only u_1 (w passes), "none"
    nothing; mu is the held driveline input while saturated, w while linear."""
    demand = u1 if mode == _CONTROLLER else u1 + w
    clipped = demand if mode == _NONE else min(max(demand, u_min), u_max)
    linear = clipped == demand
    applied = clipped + w if mode == _CONTROLLER else clipped
    return linear, (w if linear else applied), applied


@inline
def leader_component(t, k, x0, x1, x2, x3, mu, v_ref):
    """Component k of x(t + dt) for a transition t (4, 6) = [phi | gamma_mu | gamma_ref]."""
    return t[k, 0] * x0 + t[k, 1] * x1 + t[k, 2] * x2 + t[k, 3] * x3 + t[k, 4] * mu + t[k, 5] * v_ref


@inline
def leader_advanced(t, k, x0, x1, x2, x3, mu, v_ref):
    """:func:`leader_component` of a stored transition t (4, STORED_TRANSITION_COLUMNS): the sum
    in the same order, phi e_0 = e_0 written in (the same bits, but where every term is zero)."""
    if k == 0:
        return x0 + t[0, 0] * x1 + t[0, 1] * x2 + t[0, 2] * x3 + t[0, 3] * mu + t[0, 4] * v_ref
    return t[k, 0] * x1 + t[k, 1] * x2 + t[k, 2] * x3 + t[k, 3] * mu + t[k, 4] * v_ref


# --- matrix exponential ------------------------------------------------------------------------
#
# Pade approximants of degree 3, 5, 7, 9 or 13, the lowest whose backward error bound holds at
# the matrix's 1-norm, with scaling and squaring beyond (Higham 2005; the method of
# scipy.linalg.expm). The leader's 6x6 generator over one period usually needs degree 7.

_PADE = (
    np.array([120.0, 60.0, 12.0, 1.0]),
    np.array([30240.0, 15120.0, 3360.0, 420.0, 30.0, 1.0]),
    np.array([17297280.0, 8648640.0, 1995840.0, 277200.0, 25200.0, 1512.0, 56.0, 1.0]),
    np.array([17643225600.0, 8821612800.0, 2075673600.0, 302702400.0, 30270240.0, 2162160.0, 110880.0, 3960.0,
              90.0, 1.0]),
    np.array([64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
              129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0, 40840800.0,
              960960.0, 16380.0, 182.0, 1.0]),
)  # fmt: skip
_THETA = (1.495585217958292e-2, 2.539398330063230e-1, 9.504178996162932e-1, 2.097847961257068e0, 5.371920351148152e0)


@inline
def _matmul_into(a, b, out, n):
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.0
        for k in range(n):
            aik = a[i, k]
            if aik != 0.0:
                for j in range(n):
                    out[i, j] += aik * b[k, j]


@inline
def _solve_into(a, x, n):
    """x <- a^-1 x (a is overwritten, both n x n), Gaussian elimination with partial pivoting."""
    for c in range(n):
        pivot = c
        for r in range(c + 1, n):
            if abs(a[r, c]) > abs(a[pivot, c]):
                pivot = r
        if pivot != c:
            for j in range(n):
                a[c, j], a[pivot, j] = a[pivot, j], a[c, j]
                x[c, j], x[pivot, j] = x[pivot, j], x[c, j]
        for r in range(c + 1, n):
            f = a[r, c] / a[c, c]
            if f != 0.0:
                for j in range(c, n):
                    a[r, j] -= f * a[c, j]
                for j in range(n):
                    x[r, j] -= f * x[c, j]
    for c in range(n - 1, -1, -1):
        for j in range(n):
            x[c, j] /= a[c, c]
        for r in range(c):
            f = a[r, c]
            if f != 0.0:
                for j in range(n):
                    x[r, j] -= f * x[c, j]


#: The (n, n) work buffers of :func:`_expm_into`.
_EXPM_BUFFERS = 8


@jit
def expm(a):
    """exp(a) of a small square matrix (see the comment above)."""
    n = a.shape[0]
    work = np.empty((_EXPM_BUFFERS, n, n))
    if n == 6:  # the leader's generator: its size known to the compiler, whose loops then unroll
        return _expm_into(a, 6, work).copy()  # (0.73 against 1.1 us, the same bits)
    return _expm_into(a, n, work).copy()


@inline
def _expm_into(a, n, work):
    """exp(a) of an n x n matrix, computed in work (_EXPM_BUFFERS, n, n): returns a view of it."""
    norm = 0.0
    for j in range(n):
        column = 0.0
        for i in range(n):
            column += abs(a[i, j])
        norm = max(norm, column)
    degree = 0
    while degree < 4 and norm > _THETA[degree]:
        degree += 1
    squarings = 0
    if degree == 4 and norm > _THETA[4]:
        squarings = int(np.ceil(np.log2(norm / _THETA[4])))
    scale = 2.0**-squarings
    b = _PADE[degree]
    # the scaled a, its even powers a^2 .. a^8, a product, and two sums
    x, p2, p4, p6, p8, product, odd, even = work[0], work[1], work[2], work[3], work[4], work[5], work[6], work[7]
    for i in range(n):
        for j in range(n):
            x[i, j] = a[i, j] * scale
    _matmul_into(x, x, p2, n)
    if degree >= 1:
        _matmul_into(p2, p2, p4, n)
    if degree >= 2:
        _matmul_into(p4, p2, p6, n)
    if degree == 3:
        _matmul_into(p6, p2, p8, n)
    odd[:, :] = 0.0  # sum of b_{2k+1} a^{2k}, then a times it
    even[:, :] = 0.0  # sum of b_{2k} a^{2k}
    for i in range(n):
        odd[i, i] = b[1]
        even[i, i] = b[0]
        for j in range(n):
            if degree < 4:  # u = a (b1 I + b3 a^2 + ...), v = b0 I + b2 a^2 + ...
                odd[i, j] += b[3] * p2[i, j]
                even[i, j] += b[2] * p2[i, j]
                if degree >= 1:
                    odd[i, j] += b[5] * p4[i, j]
                    even[i, j] += b[4] * p4[i, j]
                if degree >= 2:
                    odd[i, j] += b[7] * p6[i, j]
                    even[i, j] += b[6] * p6[i, j]
                if degree == 3:
                    odd[i, j] += b[9] * p8[i, j]
                    even[i, j] += b[8] * p8[i, j]
            else:  # degree 13, Higham's grouping: a^6 (b13 a^6 + b11 a^4 + b9 a^2) + ...
                product[i, j] = b[13] * p6[i, j] + b[11] * p4[i, j] + b[9] * p2[i, j]
                even[i, j] += b[6] * p6[i, j] + b[4] * p4[i, j] + b[2] * p2[i, j]
                odd[i, j] += b[7] * p6[i, j] + b[5] * p4[i, j] + b[3] * p2[i, j]
    if degree == 4:
        _matmul_into(p6, product, p8, n)
        for i in range(n):
            for j in range(n):
                odd[i, j] += p8[i, j]
                product[i, j] = b[12] * p6[i, j] + b[10] * p4[i, j] + b[8] * p2[i, j]
        _matmul_into(p6, product, p8, n)
        for i in range(n):
            for j in range(n):
                even[i, j] += p8[i, j]
    _matmul_into(x, odd, product, n)  # u
    for i in range(n):
        for j in range(n):
            x[i, j] = even[i, j] - product[i, j]  # v - u, solved against v + u
            even[i, j] += product[i, j]
    _solve_into(x, even, n)
    for _ in range(squarings):
        _matmul_into(even, even, product, n)
        even[:, :] = product
    return even
