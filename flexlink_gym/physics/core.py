"""The batched physics core: equations of motion, RK4 with zero-order-hold torque, energy.

State rows are x = [θ, q_1..q_n, θ̇, q̇_1..q̇_n] (SI units); a batch is (B, 2+2n). Each row uses
its own coefficient row of `coef` (R, P) with R = B, or one shared row with R = 1, so a batch can
mix payloads, damping ratios and hub inertias. Coefficient rows are made by `pack(LinkModel)`.

The mass matrix [[J0 + qᵀM_c q, cᵀ], [c, M]] is inverted by its Schur complement with M⁻¹ and
S0 = J0 − cᵀM⁻¹c precomputed, so an evaluation costs O(n²) and no linear solve. S0 > 0 needs a
positive hub inertia.
"""

from __future__ import annotations

import functools
import math
import types

import numpy as np
import numba
from numba import njit, prange

from . import dispatch
from .model import LinkModel

# Fixed scalar slots of a coefficient row; vectors and matrices follow (see `layout`).
_J0, _S0, _G, _GRAV = 0, 1, 2, 3
#: the scalar slots by public name: J0 [kg·m²], S0 = J0 − cᵀM⁻¹c [kg·m²], G [N·m], g [m/s²]
J0_SLOT, S0_SLOT, GRAVITY_MOMENT_SLOT, GRAVITY_SLOT = _J0, _S0, _G, _GRAV

# Batches of fewer rows always run the serial kernel; from this size on, `DISPATCH` times the serial
# and the multi-threaded kernel on the live batch and runs the faster (see `dispatch`).
PARALLEL_MIN_BATCH = 256
_THREADS = max(1, min(8, numba.config.NUMBA_NUM_THREADS))


#: vectors (n,) then matrices (n, n, row-major) of a coefficient row, after the scalar slots
VECTORS = ("c", "Minv_c", "gamma", "tip", "tip_slope", "static")
MATRICES = ("Minv", "M_c", "K", "C", "M")
_SCALARS = 4
_NVEC = len(VECTORS)
# index of each vector / matrix in its group; a kernel finds its offset with _vec / _mat
_V_C, _V_MINV_C, _V_GAMMA, _V_TIP, _V_SLOPE, _V_STATIC = range(len(VECTORS))
_M_MINV, _M_MC, _M_K, _M_C, _M_M = range(len(MATRICES))

# The public face for kernels above the physics (the task): the vectors a task reads, by name.
#: index of ψ(L) (tip deflection = ψ(L)·q), ψ'(L) (tip slope) and q_s (static coordinates at θ = 0)
#: among VECTORS; `vector_offset(k, n)` gives its first slot in a row of n coordinates
TIP_VECTOR, TIP_SLOPE_VECTOR, STATIC_VECTOR = _V_TIP, _V_SLOPE, _V_STATIC


@njit(cache=True, inline="always")
def _vec(k, n):
    """Offset of vector k (a _V_ index) in a row for n coordinates."""
    return _SCALARS + k * n


vector_offset = _vec  # public name (njit: callable inside kernels)


@njit(cache=True, inline="always")
def _mat(k, n):
    """Offset of matrix k (an _M_ index) in a row for n coordinates."""
    return _SCALARS + _NVEC * n + k * n * n


@functools.lru_cache(maxsize=None)
def layout(n: int) -> dict[str, slice]:
    """Slices of a coefficient row for n elastic coordinates (shared: do not modify)."""
    out, k = {}, _SCALARS
    for name in VECTORS:
        out[name] = slice(k, k + n)
        k += n
    for name in MATRICES:
        out[name] = slice(k, k + n * n)
        k += n * n
    out["size"] = slice(0, k)
    return out


def row_size(n: int) -> int:
    return layout(n)["size"].stop


# offsets of the two-mode row (the paper's model), for the scalar kernel `_accel2`
_L2 = layout(2)
_MIC2, _GAM2, _MINV2, _MC2, _K2, _C2 = (_L2[k].start for k in ("Minv_c", "gamma", "Minv", "M_c", "K", "C"))
del _L2


@functools.lru_cache(maxsize=None)
def n_from_row_size(size: int) -> int:
    n = int(round((-6 + math.sqrt(36 - 20 * (4 - size))) / 10))
    if row_size(n) != size:
        raise ValueError(f"coefficient row size {size} does not match any number of coordinates")
    return n


def pack(model: LinkModel) -> np.ndarray:
    """One coefficient row (P,) for `model`."""
    m = model
    return pack_rows(
        np.array([m.J0]), m.M[None], m.M_c[None], m.K[None], m.C[None], m.c[None], m.gamma[None],
        np.array([m.G]), np.array([m.g]), m.tip[None], m.tip_slope[None], hub_inertia=m.params.hub_inertia,
    )[0]


def pack_rows(J0, M, M_c, K, C, c, gamma, G, g, tip, tip_slope, hub_inertia=None) -> np.ndarray:
    """Coefficient rows (B, P) from stacked model coefficients (scalars (B,), vectors (B, n), matrices (B, n, n))."""
    B, n = c.shape
    lay = layout(n)
    rows = np.zeros((B, row_size(n)))
    Minv = np.linalg.inv(M)
    Minv = 0.5 * (Minv + np.swapaxes(Minv, -1, -2))
    Minv_c = np.einsum("bij,bj->bi", Minv, c)
    S0 = J0 - np.einsum("bi,bi->b", c, Minv_c)
    if not np.all(S0 > 0):
        raise ValueError(f"hub_inertia={hub_inertia!r} leaves no positive hub inertia (S0={S0.min():.3g})")
    rows[:, _J0], rows[:, _S0], rows[:, _G], rows[:, _GRAV] = J0, S0, G, g
    for name, value in (("c", c), ("Minv_c", Minv_c), ("gamma", gamma), ("tip", tip), ("tip_slope", tip_slope)):
        rows[:, lay[name]] = value
    rows[:, lay["static"]] = -g[:, None] * np.linalg.solve(K, gamma[..., None])[..., 0]
    for name, value in (("Minv", Minv), ("M_c", M_c), ("K", K), ("C", C), ("M", M)):
        rows[:, lay[name]] = value.reshape(B, n * n)
    return rows


@njit(cache=True, fastmath=False, inline="always")
def _accel(x, tau, cf, n, out, Mca, fa):
    """Writes ẋ of one row into out. x (2+2n,), cf (P,), Mca, fa scratch (n,)."""
    o_mic = _vec(_V_MINV_C, n)
    o_gam = _vec(_V_GAMMA, n)
    o_minv = _mat(_M_MINV, n)
    o_mc = _mat(_M_MC, n)
    o_k = _mat(_M_K, n)
    o_cd = _mat(_M_C, n)
    th = x[0]
    thd = x[n + 1]
    cth = math.cos(th)
    sth = math.sin(th)
    g = cf[_GRAV]
    aMca = 0.0
    aMcad = 0.0
    gta = 0.0
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += cf[o_mc + i * n + j] * x[1 + j]
        Mca[i] = s
        aMca += x[1 + i] * s
        aMcad += x[n + 2 + i] * s
        gta += cf[o_gam + i] * x[1 + i]
    f_th = tau - 2.0 * thd * aMcad - cf[_G] * cth + g * sth * gta
    thd2 = thd * thd
    mic_fa = 0.0
    for i in range(n):
        s = thd2 * Mca[i] - g * cth * cf[o_gam + i]
        for j in range(n):
            s -= cf[o_k + i * n + j] * x[1 + j] + cf[o_cd + i * n + j] * x[n + 2 + j]
        fa[i] = s
        mic_fa += cf[o_mic + i] * s
    thdd = (f_th - mic_fa) / (cf[_S0] + aMca)
    out[0] = thd
    out[n + 1] = thdd
    for i in range(n):
        out[1 + i] = x[n + 2 + i]
        s = -cf[o_mic + i] * thdd
        for j in range(n):
            s += cf[o_minv + i * n + j] * fa[j]
        out[n + 2 + i] = s


#: public name of `_accel` for kernels above the physics (njit): state_derivative(x, τ, cf, n, out, Mca, fa)
#: writes ẋ of one row (2+2n,) into out; Mca, fa are scratch (n,)
state_derivative = _accel


@njit(cache=True, inline="always")
def _sincos_shifted(s0, c0, d, angle):
    """sin, cos of angle = θ + d from s0 = sin θ, c0 = cos θ. For |d| < 0.1 rad (an RK4 stage moves θ
    by h/2·θ̇ or h·θ̇, a few mrad) by angle addition with the Taylor series of sin d to d¹¹ and of
    cos d to d¹⁰ (truncation below 1e-19); else by the library."""
    if abs(d) < 0.1:
        d2 = d * d
        sd = d * (1.0 - d2 / 6.0 * (1.0 - d2 / 20.0 * (1.0 - d2 / 42.0 * (1.0 - d2 / 72.0 * (1.0 - d2 / 110.0)))))
        cd = 1.0 - d2 / 2.0 * (1.0 - d2 / 12.0 * (1.0 - d2 / 30.0 * (1.0 - d2 / 56.0 * (1.0 - d2 / 90.0))))
        return s0 * cd + c0 * sd, c0 * cd - s0 * sd
    return math.sin(angle), math.cos(angle)


#: public name of `_sincos_shifted` for kernels above the physics (njit): sin, cos of θ + d from sin θ, cos θ
shifted_sincos = _sincos_shifted


@njit(cache=True, inline="always")
def _accel2(sth, cth, a1, a2, thd, b1, b2, tau, cf):
    """(θ̈, ä1, ä2) for two elastic coordinates (the paper's model): `_accel` written out on scalars.

    Offsets are those of layout(2) (_MIC2, _GAM2, _MINV2, _MC2, _K2, _C2); matrices are row-major.
    """
    g = cf[_GRAV]
    m1 = cf[_MC2] * a1 + cf[_MC2 + 1] * a2
    m2 = cf[_MC2 + 2] * a1 + cf[_MC2 + 3] * a2
    aMca = a1 * m1 + a2 * m2
    aMcad = b1 * m1 + b2 * m2
    gta = cf[_GAM2] * a1 + cf[_GAM2 + 1] * a2
    f_th = tau - 2.0 * thd * aMcad - cf[_G] * cth + g * sth * gta
    thd2 = thd * thd
    f1 = thd2 * m1 - g * cth * cf[_GAM2] - (cf[_K2] * a1 + cf[_K2 + 1] * a2) - (cf[_C2] * b1 + cf[_C2 + 1] * b2)
    f2 = thd2 * m2 - g * cth * cf[_GAM2 + 1] - (cf[_K2 + 2] * a1 + cf[_K2 + 3] * a2) - (cf[_C2 + 2] * b1 + cf[_C2 + 3] * b2)
    thdd = (f_th - cf[_MIC2] * f1 - cf[_MIC2 + 1] * f2) / (cf[_S0] + aMca)
    return (thdd, cf[_MINV2] * f1 + cf[_MINV2 + 1] * f2 - cf[_MIC2] * thdd,
            cf[_MINV2 + 2] * f1 + cf[_MINV2 + 3] * f2 - cf[_MIC2 + 1] * thdd)


@njit(cache=True, inline="always")
def _rk4_pair2(X, Y, tx, ty, cx, cy, h, substeps):
    """RK4 substeps of two two-mode rows X, Y (torques tx, ty; coefficient rows cx, cy) on scalars.

    The two rows are independent; stepping them in one loop lets the processor overlap their
    dependency chains (about 1.5x the throughput of one row at a time). X and Y may be the same row.
    """
    hh = 0.5 * h
    s = h / 6.0
    th, a1, a2, w, b1, b2 = X[0], X[1], X[2], X[3], X[4], X[5]
    TH, A1, A2, W, B1, B2 = Y[0], Y[1], Y[2], Y[3], Y[4], Y[5]
    for _ in range(substeps):
        sin_x, cos_x = math.sin(th), math.cos(th)
        sin_y, cos_y = math.sin(TH), math.cos(TH)
        p1, q1, r1 = _accel2(sin_x, cos_x, a1, a2, w, b1, b2, tx, cx)
        P1, Q1, R1 = _accel2(sin_y, cos_y, A1, A2, W, B1, B2, ty, cy)
        w2, c1, c2 = w + hh * p1, b1 + hh * q1, b2 + hh * r1
        W2, C1, C2 = W + hh * P1, B1 + hh * Q1, B2 + hh * R1
        sa, ca = _sincos_shifted(sin_x, cos_x, hh * w, th + hh * w)
        SA, CA = _sincos_shifted(sin_y, cos_y, hh * W, TH + hh * W)
        p2, q2, r2 = _accel2(sa, ca, a1 + hh * b1, a2 + hh * b2, w2, c1, c2, tx, cx)
        P2, Q2, R2 = _accel2(SA, CA, A1 + hh * B1, A2 + hh * B2, W2, C1, C2, ty, cy)
        w3, d1, d2 = w + hh * p2, b1 + hh * q2, b2 + hh * r2
        W3, D1, D2 = W + hh * P2, B1 + hh * Q2, B2 + hh * R2
        sa, ca = _sincos_shifted(sin_x, cos_x, hh * w2, th + hh * w2)
        SA, CA = _sincos_shifted(sin_y, cos_y, hh * W2, TH + hh * W2)
        p3, q3, r3 = _accel2(sa, ca, a1 + hh * c1, a2 + hh * c2, w3, d1, d2, tx, cx)
        P3, Q3, R3 = _accel2(SA, CA, A1 + hh * C1, A2 + hh * C2, W3, D1, D2, ty, cy)
        w4, e1, e2 = w + h * p3, b1 + h * q3, b2 + h * r3
        W4, E1, E2 = W + h * P3, B1 + h * Q3, B2 + h * R3
        sa, ca = _sincos_shifted(sin_x, cos_x, h * w3, th + h * w3)
        SA, CA = _sincos_shifted(sin_y, cos_y, h * W3, TH + h * W3)
        p4, q4, r4 = _accel2(sa, ca, a1 + h * d1, a2 + h * d2, w4, e1, e2, tx, cx)
        P4, Q4, R4 = _accel2(SA, CA, A1 + h * D1, A2 + h * D2, W4, E1, E2, ty, cy)
        th += s * (w + 2.0 * w2 + 2.0 * w3 + w4)
        a1 += s * (b1 + 2.0 * c1 + 2.0 * d1 + e1)
        a2 += s * (b2 + 2.0 * c2 + 2.0 * d2 + e2)
        w += s * (p1 + 2.0 * p2 + 2.0 * p3 + p4)
        b1 += s * (q1 + 2.0 * q2 + 2.0 * q3 + q4)
        b2 += s * (r1 + 2.0 * r2 + 2.0 * r3 + r4)
        TH += s * (W + 2.0 * W2 + 2.0 * W3 + W4)
        A1 += s * (B1 + 2.0 * C1 + 2.0 * D1 + E1)
        A2 += s * (B2 + 2.0 * C2 + 2.0 * D2 + E2)
        W += s * (P1 + 2.0 * P2 + 2.0 * P3 + P4)
        B1 += s * (Q1 + 2.0 * Q2 + 2.0 * Q3 + Q4)
        B2 += s * (R1 + 2.0 * R2 + 2.0 * R3 + R4)
    X[0], X[1], X[2], X[3], X[4], X[5] = th, a1, a2, w, b1, b2
    Y[0], Y[1], Y[2], Y[3], Y[4], Y[5] = TH, A1, A2, W, B1, B2


def _rk4_rows(x, tau, h, substeps, coef, chunks):
    B, S = x.shape
    n = (S - 2) // 2
    shared = coef.shape[0] == 1
    per = (B + chunks - 1) // chunks
    for ch in prange(chunks):  # scratch is allocated once per chunk, not per row
        k1 = np.empty(S)
        k2 = np.empty(S)
        k3 = np.empty(S)
        k4 = np.empty(S)
        y = np.empty(S)
        Mca = np.empty(n)
        fa = np.empty(n)
        lo, hi = ch * per, min(B, (ch + 1) * per)
        if n == 2:
            for b in range(lo, hi, 2):
                c = b + 1 if b + 1 < hi else b  # an odd last row is paired with itself
                _rk4_pair2(x[b], x[c], tau[b], tau[c], coef[0] if shared else coef[b],
                           coef[0] if shared else coef[c], h, substeps)
            continue
        for b in range(lo, hi):
            cf = coef[0] if shared else coef[b]
            xb = x[b]
            t = tau[b]
            for _ in range(substeps):
                _accel(xb, t, cf, n, k1, Mca, fa)
                for i in range(S):
                    y[i] = xb[i] + 0.5 * h * k1[i]
                _accel(y, t, cf, n, k2, Mca, fa)
                for i in range(S):
                    y[i] = xb[i] + 0.5 * h * k2[i]
                _accel(y, t, cf, n, k3, Mca, fa)
                for i in range(S):
                    y[i] = xb[i] + h * k3[i]
                _accel(y, t, cf, n, k4, Mca, fa)
                for i in range(S):
                    xb[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


def _renamed(func, name):
    """A copy of func under another name, so the serial and parallel builds get their own cache files."""
    copy = types.FunctionType(func.__code__, func.__globals__, name, func.__defaults__, func.__closure__)
    copy.__qualname__ = name
    return copy


_rk4_serial = njit(cache=True)(_renamed(_rk4_rows, "_rk4_rows_serial"))
_rk4_parallel = njit(cache=True, parallel=True)(_renamed(_rk4_rows, "_rk4_rows_parallel"))

# Both kernels give the same numbers row by row; the choice only changes speed.
DISPATCH = dispatch.Adaptive(
    {"parallel": lambda x, tau, h, substeps, coef: _rk4_parallel(x, tau, h, substeps, coef, _THREADS),
     "serial": lambda x, tau, h, substeps, coef: _rk4_serial(x, tau, h, substeps, coef, 1)},
    on_first_call=dispatch.launch_threads)


@njit(cache=True)
def _derivative_rows(x, tau, coef, out):
    B, S = x.shape
    n = (S - 2) // 2
    shared = coef.shape[0] == 1
    Mca = np.empty(n)
    fa = np.empty(n)
    for b in range(B):
        _accel(x[b], tau[b], coef[0] if shared else coef[b], n, out[b], Mca, fa)


@njit(cache=True)
def _energy_rows(x, coef, out):
    B, S = x.shape
    n = (S - 2) // 2
    shared = coef.shape[0] == 1
    for b in range(B):
        cf = coef[0] if shared else coef[b]
        o_c = _vec(_V_C, n)
        o_gam = _vec(_V_GAMMA, n)
        o_mc = _mat(_M_MC, n)
        o_k = _mat(_M_K, n)
        o_m = _mat(_M_M, n)
        th, thd = x[b, 0], x[b, n + 1]
        aMca = 0.0
        cad = 0.0
        adMad = 0.0
        aKa = 0.0
        gta = 0.0
        for i in range(n):
            ai, adi = x[b, 1 + i], x[b, n + 2 + i]
            cad += cf[o_c + i] * adi
            gta += cf[o_gam + i] * ai
            for j in range(n):
                aMca += ai * cf[o_mc + i * n + j] * x[b, 1 + j]
                adMad += adi * cf[o_m + i * n + j] * x[b, n + 2 + j]
                aKa += ai * cf[o_k + i * n + j] * x[b, 1 + j]
        kinetic = 0.5 * (cf[_J0] + aMca) * thd * thd + thd * cad + 0.5 * adMad
        potential = 0.5 * aKa + cf[_G] * math.sin(th) + cf[_GRAV] * math.cos(th) * gta
        out[b] = kinetic + potential


def _as_batch(x: np.ndarray, torque, coef: np.ndarray):
    x = np.ascontiguousarray(x, dtype=np.float64)
    single = x.ndim == 1
    x2 = x[None, :] if single else x
    tau = np.ascontiguousarray(np.broadcast_to(np.asarray(torque, dtype=np.float64), (x2.shape[0],)))
    coef = np.ascontiguousarray(np.atleast_2d(coef), dtype=np.float64)
    if coef.shape[0] not in (1, x2.shape[0]) or coef.shape[1] != row_size((x2.shape[1] - 2) // 2):
        raise ValueError(f"coef of shape {coef.shape} does not fit states of shape {x2.shape}")
    return x2, tau, coef, single


def step_inplace(x: np.ndarray, torque: np.ndarray, dt: float, substeps: int, coef: np.ndarray) -> None:
    """Advance C-contiguous float64 states x (B, S) in place by `substeps` RK4 steps of dt/substeps.

    torque (B,) [N·m] is held over the whole interval (zero-order hold). No checks: hot path.
    """
    if x.shape[0] >= PARALLEL_MIN_BATCH:
        DISPATCH(x, torque, dt / substeps, substeps, coef)
    else:
        _rk4_serial(x, torque, dt / substeps, substeps, coef, 1)


def step(x: np.ndarray, torque, dt: float, substeps: int, coef: np.ndarray) -> np.ndarray:
    """RK4 over dt in `substeps` equal steps with torque held; x (B, S) or (S,). Returns new states."""
    x2, tau, coef, single = _as_batch(x, torque, coef)
    out = x2.copy()
    step_inplace(out, tau, float(dt), int(substeps), coef)
    return out[0] if single else out


def derivative(x: np.ndarray, torque, coef: np.ndarray) -> np.ndarray:
    """ẋ = f(x, τ) for states (B, S) or (S,)."""
    x2, tau, coef, single = _as_batch(x, torque, coef)
    out = np.empty_like(x2)
    _derivative_rows(x2, tau, coef, out)
    return out[0] if single else out


def holding_torque(theta, coef: np.ndarray):
    """Torque [N·m] that holds rest in static equilibrium at θ [rad]: G cos θ − g sin θ γᵀq_s(θ),
    q_s(θ) = cos θ · q_s(0). θ (B,) or a scalar; coef (1 or B, P)."""
    coef = np.atleast_2d(coef)
    lay = layout(n_from_row_size(coef.shape[1]))
    sag = coef[:, _GRAV] * (coef[:, lay["gamma"]] * coef[:, lay["static"]]).sum(axis=1)  # g γᵀq_s(0) [N·m]
    c = np.cos(theta)
    return c * (coef[:, _G] - sag * np.sin(theta))


def energy(x: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """Kinetic + strain + gravitational energy [J] (datum at hub height) of states (B, S) or (S,)."""
    x2, _, coef, single = _as_batch(x, 0.0, coef)
    out = np.empty(x2.shape[0])
    _energy_rows(x2, coef, out)
    return out[0] if single else out
