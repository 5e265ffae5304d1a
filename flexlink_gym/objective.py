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

`v0_cost` is FlexLink-v0's reward before issue 9 (saturated squares).
`band_cost` is the proposed replacement (issue 9): the time spent outside the settling band plus
shaping terms that never saturate; `band_weights()` gives its recommended weights, `band_worst`
the failure cost's per-step bound. See `band_cost` for the terms, why, and the trade-off.

Check the optimum of a stage cost against the time-optimal frontier with
`python -m flexlink_gym.optimal objective` (band_cost) or `... objective --cost v0`.
"""

from __future__ import annotations

import math

import numpy as np

# --- the reward of FlexLink-v0 before issue 9 ------------------------------------------------
#: slots of `w` for `v0_cost`
V0_WA, V0_WV, V0_WR, V0_WT, V0_SA, V0_SV, V0_SR, V0_ST, V0_CAP = range(9)


def v0_weights(w_angle=1.0, w_vib=0.5, w_rate=0.05, w_torque=0.01, angle_scale=0.5, vibration_scale=0.01,
               rate_scale=5.0, max_torque=50.0, cap=4.0) -> np.ndarray:
    """`w` of `v0_cost` (defaults: the env's)."""
    return np.array([w_angle, w_vib, w_rate, w_torque, angle_scale, vibration_scale, rate_scale, max_torque, cap],
                    dtype=float)


def v0_cost(e, vib, rate, tip, tau_rel, dtau, move, w, exp):
    """w_a·ρ(e/s_a) + w_v·ρ(vib/s_v) + w_r·ρ(θ̇/s_r) + w_t·ρ(τ_rel/τ_max), ρ(u) = u²/(1 + u²/cap).

    Its open-loop optimum (1 s episode) chatters: torque variation ~1500 N·m on the paper
    manoeuvre and 0.5 → 0 rad, where it never settles (2.9 mm residual); on −0.3 → 0.5 rad it settles
    at 0.72 s (3.8× the frontier) with a 177 mm peak. The saturation makes large deflections cheap
    and the 0.01 torque weight makes chatter free (`python -m flexlink_gym.optimal objective --cost v0`).
    """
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


def band_weights(band=1.0, guide=0.0125, effort=0.005, torque_rate=5.0, peak=0.125, peak4=1.0, eps_angle=0.01,
                 eps_vib=1e-3, guide_scale=0.5, max_torque=50.0, peak_scale=0.1, eps_min=1e-3, band_angle=0.0,
                 band_vib=0.0) -> np.ndarray:
    """`w` of `band_cost` (defaults: the recommended weights).

    band: weight of the joint settling-band term; guide, effort, torque_rate, peak, peak4: weights
    of the shaping terms; eps_angle: the angle band as a fraction of the move (1 %); eps_vib: the
    vibration band [m] (1 mm); guide_scale [rad]; max_torque [N·m] scales τ_rel and Δτ;
    peak_scale [m]; eps_min [rad]: the angle band when the move is zero; band_angle, band_vib:
    separate angle and vibration band terms (0: see `band_cost` for why not).
    """
    return np.array([band_angle, band_vib, guide, effort, torque_rate, peak, eps_angle, eps_vib, guide_scale,
                     max_torque, peak_scale, eps_min, band, peak4], dtype=float)


def band_cost(e, vib, rate, tip, tau_rel, dtau, move, w, exp):
    """The proposed FlexLink-v0 cost: time outside the settling band, plus shaping.

        w_b·(1 − exp(−[(e/ε_θ)² + (vib/ε_v)²]))     outside the settling band (angle OR vibration)
        + w_g·(e/s_g)²                              weak angle guide
        + w_e·(τ_rel/τ_max)²                        effort above the holding torque
        + w_r·(Δτ/τ_max)²                           torque rate: chatter costs
        + w_p·(vib/s_p)² + w_p4·(vib/s_p)⁴          deflection about the static sag: peaks cost

    Recommended (`band_weights()`): w_b = 1, w_g = 0.0125, w_e = 0.005, w_r = 5, w_p = 0.125,
    w_p4 = 1; ε_θ = 1 % of the move (1 mrad for a zero move), ε_v = 1 mm, s_g = 0.5 rad,
    τ_max = 50 N·m, s_p = 0.1 m. (w_ba, w_bv: separate angle and vibration bands, 0 by default.)

    Why each term (all ≥ 0; all vanish together only at rest on the target, vib = 0, τ = τ_hold):

    - band: ε_θ and ε_v are the bands of the settling-time metric, so the term is ~1 for each step
      outside the settling band and ~0 inside it: the return counts the settling time. It is ONE
      term of (e, vib) jointly, not the sum of an angle band and a vibration band: with two terms
      the optimum pays ~1 a step less by damping the vibration into 1 mm in mid-move, and coasts
      (accelerate, coast at vib ≈ 0, brake: TV 190–470 N·m, 1.3–1.4× the frontier).
    - guide: the band is flat far from the target, so a weak quadratic pull (0.0125 at 0.5 rad)
      points the way there without making the move an exponential approach (pure quadratic costs
      never enter the band within 1 s).
    - effort: a small cost on τ − τ_hold, so holding still costs nothing and extra torque a little.
    - torque rate: Δτ = τ − τ_prev with τ_prev of the first step = τ_hold(θ0) (the policy needs τ_prev
      in its observation for the reward to be Markov). A jump between the limits costs 4·w_r = 20,
      20 steps outside the band, so chatter is never nearly free; a smooth ramp costs little.
    - deflection: plain square plus a quartic of vib/0.1 m. The quartic is weak below ~80 mm and
      steep above 100 mm (at 200 mm, 16 a step); with a quadratic alone, the best optimum of a large
      move (−0.3 → 0.5 rad) bends the tip 120–140 mm. No term saturates, so large deflections are
      never nearly free.

    Failure: the failing step and every step left are charged `band_worst(w, 2π + |move|_max,
    0.5·L + |v_s|)` ≈ 284 each (most of it the quartic at the deflection limit), so failing never
    pays. Cost: one exp and ~30 flops a step.

    The open-loop optimum (`optimal.min_cost`, 1 s episodes, 5 ms steps, nominal 2-mode link) against
    the frontier at its own peak (`optimal.time_optimal`), w_r varied, the rest as recommended
    (settling ratio / peak |v_t| [mm] / torque variation [N·m]; residual vibration < 0.05 mm in all):

    | w_r  | 0 → 0.5 rad        | 0.5 → 0 rad        | −0.3 → 0.5 rad     |
    |------|--------------------|--------------------|--------------------|
    | 1.25 | 1.20 / 82 / 195    | 1.15 / 89 / 223    | 1.13 / 103 / 285   |
    | 2.5  | 1.20 / 83 / 161    | 1.18 / 88 / 178    | 1.13 / 101 / 228   |
    | 5    | 1.20 / 85 / 131    | 1.23 / 82 / 123    | 1.19 / 92 / 163    |
    | 10   | 1.23 / 87 / 109    | 1.21 / 90 / 114    | 1.24 / 82 / 109    |
    | 20   | 1.24 / 92 / 97     | 1.25 / 84 / 82     | 1.21 / 90 / 111    |

    The smoother the torque, the further from the frontier; w_r = 5 meets every bar of issue 9
    (≤ 1.3×, ≤ 100 mm, ≤ 300 N·m, no residual) on all three with margin; w_r ≤ 2.5 lets the large
    move's peak pass 100 mm. Check: `python -m flexlink_gym.optimal objective`.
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


def band_worst(w, e_max, vib_max):
    """The largest `band_cost` of any step that has not failed: each term at the failure limits.

    e_max [rad]: the largest |θ − target| before a failure (spin limit 2π plus the largest move);
    vib_max [m]: the largest |v_t − v_s| (deflection limit 0.5·L plus the static sag); |τ − τ_hold|
    and |Δτ| are at most 2·τ_max. A failure that charges this for the failing step and every step
    left can never pay more than staying alive (the FlexLink-v0 failure rule).
    """
    u = e_max / w[B_GUIDE_SCALE]
    v = vib_max / w[B_PEAK_SCALE]
    return (w[B_BAND] + w[B_BAND_ANGLE] + w[B_BAND_VIB] + w[B_GUIDE] * (u * u) + 4.0 * w[B_EFFORT]
            + 4.0 * w[B_RATE] + w[B_PEAK] * (v * v) + w[B_PEAK4] * (v * v) * (v * v))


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
