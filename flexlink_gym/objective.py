"""Per-step costs of FlexLink-v0, each written once as pure arithmetic.

A stage cost is a plain function of scalars

    cost(e, vib, rate, tip, tau_rel, dtau, move, w, exp) -> float (>= 0; the reward is −cost)

with, after a control step,

| argument  | meaning |
|-----------|---------|
| `e`       | θ − target [rad] |
| `vib`     | v_t − v_s(θ), tip vibration about the static sag at the current angle [m] |
| `rate`    | θ̇ [rad/s] |
| `tip`     | v_t, the total tip deflection (static sag included) [m] |
| `tau_rel` | τ − τ_hold(target), torque relative to the holding torque at the target [N·m] |
| `dtau`    | τ − τ_prev, the change of applied torque (τ_prev of the first step: τ_hold(θ0)) [N·m] |
| `move`    | \\|target − θ0\\| [rad] |
| `w`       | the weights and scales, a float sequence indexed by the constants below |
| `exp`     | the exponential of the scalar type |

It uses only +, −, ·, / and `exp`, so the same function is compiled by numba (pass an njit-ed
`exp`, e.g. `objective.nb_exp`) for the task kernel and evaluated on CasADi symbols (pass
`casadi.exp`) by `optimal.min_cost`: the env and its optimum share one definition. The module
imports only numpy.

`v0_cost` is the reward FlexLink-v0 ships today (saturated squares; see `task._evaluate_rows`).
`band_cost` is the proposed replacement (issue 9): the time spent outside the settling band plus
shaping terms. Its weights are `BAND_WEIGHTS` (see its docstring for the terms and why).
"""

from __future__ import annotations

import math

import numpy as np

# --- the reward FlexLink-v0 ships today (task._evaluate_rows) ------------------------------
#: slots of `w` for `v0_cost`
V0_WA, V0_WV, V0_WR, V0_WT, V0_SA, V0_SV, V0_SR, V0_ST, V0_CAP = range(9)


def v0_weights(w_angle=1.0, w_vib=0.5, w_rate=0.05, w_torque=0.01, angle_scale=0.5, vibration_scale=0.01,
               rate_scale=5.0, max_torque=50.0, cap=4.0) -> np.ndarray:
    """`w` of `v0_cost` (defaults: the env's)."""
    return np.array([w_angle, w_vib, w_rate, w_torque, angle_scale, vibration_scale, rate_scale, max_torque, cap],
                    dtype=float)


def v0_cost(e, vib, rate, tip, tau_rel, dtau, move, w, exp):
    """w_a·ρ(e/s_a) + w_v·ρ(vib/s_v) + w_r·ρ(θ̇/s_r) + w_t·ρ(τ_rel/τ_max), ρ(u) = u²/(1 + u²/cap)."""
    cap = w[V0_CAP]
    u = e / w[V0_SA]
    c = w[V0_WA] * (u * u / (1.0 + u * u / cap))
    u = vib / w[V0_SV]
    c = c + w[V0_WV] * (u * u / (1.0 + u * u / cap))
    u = rate / w[V0_SR]
    c = c + w[V0_WR] * (u * u / (1.0 + u * u / cap))
    u = tau_rel / w[V0_ST]
    c = c + w[V0_WT] * (u * u / (1.0 + u * u / cap))
    return c


# --- the proposed reward: band cost plus shaping -------------------------------------------
#: slots of `w` for `band_cost`
(B_BAND_ANGLE, B_BAND_VIB, B_GUIDE, B_EFFORT, B_RATE, B_PEAK, B_EPS_ANGLE, B_EPS_VIB, B_GUIDE_SCALE,
 B_TORQUE_SCALE, B_PEAK_SCALE, B_EPS_MIN, B_BAND, B_PEAK4) = range(14)
BAND_SIZE = 14


def band_weights(band_angle=1.0, band_vib=1.0, guide=0.05, effort=0.02, torque_rate=1.0, peak=0.2,
                 eps_angle=0.01, eps_vib=1e-3, guide_scale=0.5, max_torque=50.0, peak_scale=0.1,
                 eps_min=1e-3, band=0.0, peak4=0.0) -> np.ndarray:
    """`w` of `band_cost`.

    band_angle, band_vib: weights of the two band terms; guide, effort, torque_rate, peak: weights
    of the shaping terms; eps_angle: the angle band as a fraction of the move (1 %); eps_vib: the
    vibration band [m] (1 mm); guide_scale [rad]; max_torque [N·m] scales τ_rel and Δτ;
    peak_scale [m]; eps_min [rad]: the angle band when the move is zero; band: weight of the joint
    band term (outside the settling band in angle OR vibration).
    """
    return np.array([band_angle, band_vib, guide, effort, torque_rate, peak, eps_angle, eps_vib, guide_scale,
                     max_torque, peak_scale, eps_min, band, peak4], dtype=float)


def band_cost(e, vib, rate, tip, tau_rel, dtau, move, w, exp):
    """Time outside the settling band, plus shaping (all terms ≥ 0, all 0 at rest on target).

        w_ba·(1 − exp(−(e/ε_θ)²)) + w_bv·(1 − exp(−(vib/ε_v)²))      band: 1 per step outside
        + w_g·(e/s_g)²                                                  weak angle guide
        + w_e·(τ_rel/τ_max)²                                            effort above holding
        + w_r·(Δτ/τ_max)²                                               torque rate (chatter)
        + w_p·(vib/s_p)²                                                deflection (peaks)

    ε_θ = eps_angle·move (eps_min if the move is smaller than eps_min/eps_angle), ε_v = eps_vib:
    the bands of the settling-time metric, so the band terms count the steps outside the band.
    The band terms saturate at 1 but every shaping term is a plain square that never saturates:
    no deflection, angle error or torque chatter is nearly free.
    """
    eps = w[B_EPS_ANGLE] * move
    if eps < w[B_EPS_MIN]:
        eps = w[B_EPS_MIN]
    ua = e / eps
    ua = ua * ua
    uv = vib / w[B_EPS_VIB]
    uv = uv * uv
    c = w[B_BAND_ANGLE] * (1.0 - exp(-ua)) + w[B_BAND_VIB] * (1.0 - exp(-uv)) + w[B_BAND] * (1.0 - exp(-(ua + uv)))
    u = e / w[B_GUIDE_SCALE]
    c = c + w[B_GUIDE] * (u * u)
    u = tau_rel / w[B_TORQUE_SCALE]
    c = c + w[B_EFFORT] * (u * u)
    u = dtau / w[B_TORQUE_SCALE]
    c = c + w[B_RATE] * (u * u)
    u = vib / w[B_PEAK_SCALE]
    u = u * u
    c = c + w[B_PEAK] * u + w[B_PEAK4] * (u * u)
    return c


def np_exp(x):
    """The exponential of floats (and numpy arrays)."""
    return np.exp(x)


def _make_nb_exp():
    try:
        from numba import njit
    except ImportError:  # pragma: no cover - numba is a dependency
        return math.exp

    @njit(cache=True)
    def nb_exp(x):
        return math.exp(x)

    return nb_exp


#: an njit-ed exponential to pass as `exp` when a stage cost runs inside a numba kernel
nb_exp = _make_nb_exp()
