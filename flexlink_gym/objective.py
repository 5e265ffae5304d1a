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

`band_cost` is FlexLink-v0's reward (negated): the time spent outside the settling band plus
shaping terms that never saturate; `band_weights(...)` packs its weights and scales (the task
passes its own: `FlexLinkTask.reward_weights`), `band_worst` bounds the failure cost per step.
`stage_arguments` builds the arguments (e, vib, rate, tip, τ_rel, Δτ) from a state, for floats,
numpy arrays and CasADi symbols alike. See `band_cost` for the terms, why, and the trade-off.

Check the optimum of the env's reward against the time-optimal frontier with
`python -m flexlink_gym.optimal objective`.
"""

from __future__ import annotations

import math

import numpy as np

# --- the reward: band cost plus shaping ------------------------------------------------------
#: slots of `w` for `band_cost`
(B_BAND_ANGLE, B_BAND_VIB, B_GUIDE, B_EFFORT, B_RATE, B_PEAK, B_EPS_ANGLE, B_EPS_VIB, B_GUIDE_SCALE,
 B_TORQUE_SCALE, B_PEAK_SCALE, B_EPS_MIN, B_BAND, B_PEAK4) = range(14)
BAND_SIZE = 14


def band_weights(*, band, guide, effort, torque_rate, peak, peak4, eps_angle, eps_vib, guide_scale, max_torque,
                 peak_scale, eps_min, band_angle=0.0, band_vib=0.0) -> np.ndarray:
    """`w` of `band_cost`. Every weight and scale is required: their defaults live in
    `flexlink_gym.task` (REWARD_WEIGHTS, BAND_ANGLE, BAND_ANGLE_MIN, BAND_VIBRATION, ...), and
    `FlexLinkTask.reward_weights` is the call that uses them.

    band: weight of the joint settling-band term; guide, effort, torque_rate, peak, peak4: weights
    of the shaping terms; eps_angle: the angle band as a fraction of the move [-]; eps_vib: the
    vibration band [m]; guide_scale [rad]; max_torque [N·m] scales τ_rel and Δτ; peak_scale [m];
    eps_min [rad]: the angle band when the move is zero; band_angle, band_vib: separate angle and
    vibration band terms (0: see `band_cost` for why not).
    """
    return np.array([band_angle, band_vib, guide, effort, torque_rate, peak, eps_angle, eps_vib, guide_scale,
                     max_torque, peak_scale, eps_min, band, peak4], dtype=float)


def stage_arguments(theta, theta_dot, tip, sag0, target, tau, tau_prev, tau_hold, cos):
    """(e, vib, rate, tip, tau_rel, dtau) of a stage cost after a control step, on any scalar type.

    theta [rad], theta_dot [rad/s], tip = v_t [m] after the step; sag0 = ψ(L)·q_s, the static tip
    sag at θ = 0 [m] (v_s(θ) = cos θ · sag0); target [rad]; tau, tau_prev [N·m]: the torque of the
    step and of the step before (τ_hold(θ0) for the first step); tau_hold = τ_hold(target) [N·m];
    cos: the cosine of the scalar type (math.cos, np.cos, casadi.cos).
    """
    return theta - target, tip - cos(theta) * sag0, theta_dot, tip, tau - tau_hold, tau - tau_prev


def band_cost(e, vib, rate, tip, tau_rel, dtau, move, w, exp):
    """FlexLink-v0's cost: time outside the settling band, plus shaping.

        w_b·(1 − exp(−[(e/ε_θ)² + (vib/ε_v)²]))     outside the settling band (angle OR vibration)
        + w_g·(e/s_g)²                              weak angle guide
        + w_e·(τ_rel/τ_max)²                        effort above the holding torque
        + w_r·(Δτ/τ_max)²                           torque rate: chatter costs
        + w_p·(vib/s_p)² + w_p4·(vib/s_p)⁴          deflection about the static sag: peaks cost

    FlexLink-v0's defaults (`flexlink_gym.task`): w_b = 1, w_g = 0.0125, w_e = 0.005, w_r = 5, w_p = 0.125,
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

    The smoother the torque, the further from the frontier; w_r = 5 meets every bar of the objective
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
