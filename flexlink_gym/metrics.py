"""Evaluation metrics of a rest-to-rest run, computed from plain arrays.

`episode_metrics` returns exactly the names of the evaluation JSON:

| metric | meaning |
|---|---|
| `final_angle_error` | \\|θ(end) − target\\| [rad] |
| `residual_tip_amplitude` | max \\|v_t − v_s(θ)\\| over the last `residual_window` s [m] |
| `max_tip_deflection` | max \\|v_t\\| over the run [m] |
| `settling_time` | first time after which \\|θ − target\\| < 1 % of the move and \\|v_t − v_s(θ)\\| < 1 mm for the rest of the run [s]; None if never |
| `peak_torque` | max \\|τ\\| [N·m] |
| `control_effort` | ∫τ² dt [N²·m²·s] |
| `return` | the summed reward (None when no reward is given) |
| `torque_variation` | Σ\\|τ_k − τ_{k−1}\\| over the control steps, τ_{−1} the holding torque at θ0 [N·m] |
| `time_optimal_ratio` | settling_time / the time-optimal duration at this run's own max \\|v_t\\| (None if it never settles) |

`torque_variation` is in `episode_metrics` when `initial_torque` is given (the holding torque at
θ0, `FlexibleLink.holding_torque(theta0)`). `time_optimal_ratio` needs an optimal-control solve
(`flexlink_gym.optimal.time_optimal_duration`, CasADi), which this module does not import: the
evaluation solves for the duration and calls `time_optimal_ratio(settling_time, duration)`.
"""

from __future__ import annotations

import math

import numpy as np

from .task import BAND_ANGLE, BAND_ANGLE_MIN, BAND_VIBRATION

METRIC_NAMES = (
    "final_angle_error", "residual_tip_amplitude", "max_tip_deflection", "settling_time", "peak_torque",
    "control_effort", "return",
)
#: metrics added by the evaluation beside METRIC_NAMES
EXTRA_METRIC_NAMES = ("torque_variation", "time_optimal_ratio")
# The settling band is the task's (the reward counts the steps outside it): |θ − target| < BAND_ANGLE·|move|
# (BAND_ANGLE_MIN [rad] when θ0 == target: 1 % of nothing is nothing) and |v_t − v_s| < BAND_VIBRATION [m].


def torque_variation(torque, initial_torque: float) -> float:
    """Σ|τ_k − τ_{k−1}| [N·m] over the control steps, with τ_{−1} = initial_torque (the holding
    torque at θ0, so a run that starts by holding the link pays nothing for it). Chatter between the
    limits every step shows here: 2·τ_max per step."""
    tau = np.asarray(torque, dtype=float).ravel()
    if not (isinstance(initial_torque, (int, float, np.integer, np.floating)) and math.isfinite(float(initial_torque))):
        raise ValueError(f"initial_torque={initial_torque!r} is invalid: expected a finite number [N·m]")
    if tau.size == 0:
        return 0.0
    if not np.all(np.isfinite(tau)):
        raise ValueError("torque has non-finite values: expected finite torques [N·m]")
    return float(np.sum(np.abs(np.diff(np.concatenate([[float(initial_torque)], tau])))))


def time_optimal_ratio(settling_time: float | None, time_optimal_duration: float | None) -> float | None:
    """settling_time / time_optimal_duration: 1.0 is the physical limit (None if the run never
    settles). time_optimal_duration [s] is `optimal.time_optimal_duration(...)` of the same
    manoeuvre with max_tip_deflection = the run's own max |v_t|."""
    if settling_time is None:
        return None
    if time_optimal_duration is None or not (math.isfinite(time_optimal_duration) and time_optimal_duration > 0):
        raise ValueError(f"time_optimal_duration={time_optimal_duration!r} is invalid: expected a number > 0 [s]")
    if not (math.isfinite(settling_time) and settling_time >= 0):
        raise ValueError(f"settling_time={settling_time!r} is invalid: expected None or a number >= 0 [s]")
    return float(settling_time) / float(time_optimal_duration)


def episode_metrics(t, theta, tip_deflection, static_tip_deflection, torque, target: float, theta0: float,
                    reward=None, residual_window: float = 0.5, initial_torque: float | None = None) -> dict:
    """The metrics of the module docstring for one run.

    t, theta, tip_deflection (v_t), static_tip_deflection (v_s(θ)): (K+1,) samples [s, rad, m, m].
    torque: (K,) values held over [t_k, t_{k+1}] (zero-order hold), or (K+1,) samples
    (trapezoidal rule). reward: per-step rewards (summed) or None. residual_window [s]: the last
    part of the run over which the residual vibration is measured (t ≥ t_end − window).
    initial_torque [N·m]: the holding torque at θ0; when given, `torque_variation` is added (for
    per-step torques; with sampled torques the variation is over the samples).
    """
    t = np.asarray(t, dtype=float).ravel()
    theta = np.asarray(theta, dtype=float).ravel()
    vt = np.asarray(tip_deflection, dtype=float).ravel()
    vs = np.broadcast_to(np.asarray(static_tip_deflection, dtype=float), vt.shape).ravel()
    tau = np.asarray(torque, dtype=float).ravel()
    n = t.size
    if n < 2:
        raise ValueError(f"t has {n} samples: expected at least 2")
    for name, arr in (("theta", theta), ("tip_deflection", vt), ("static_tip_deflection", vs)):
        if arr.size != n:
            raise ValueError(f"{name} has {arr.size} samples: expected {n}, one per time in t")
    if tau.size not in (n - 1, n):
        raise ValueError(f"torque has {tau.size} values: expected {n - 1} (one per step) or {n} (one per sample)")
    if not (math.isfinite(residual_window) and residual_window > 0):
        raise ValueError(f"residual_window={residual_window!r} is invalid: expected a finite number > 0 [s]")
    if np.any(np.diff(t) <= 0):
        raise ValueError("t is invalid: expected strictly increasing times")

    dt = np.diff(t)
    effort = float(np.sum(tau**2 * dt)) if tau.size == n - 1 else float(np.sum((tau[1:] ** 2 + tau[:-1] ** 2) / 2 * dt))
    vib = np.abs(vt - vs)
    window = t >= t[-1] - residual_window - 1e-12
    move = abs(float(target) - float(theta0))
    angle_tol = BAND_ANGLE * move if move > 0 else BAND_ANGLE_MIN
    settled = (np.abs(theta - target) < angle_tol) & (vib < BAND_VIBRATION)
    bad = np.flatnonzero(~settled)
    if bad.size == 0:
        settling = float(t[0])
    elif bad[-1] == n - 1:
        settling = None
    else:
        settling = float(t[bad[-1] + 1])
    out = {
        "final_angle_error": float(abs(theta[-1] - target)),
        "residual_tip_amplitude": float(np.max(vib[window])),
        "max_tip_deflection": float(np.max(np.abs(vt))),
        "settling_time": settling,
        "peak_torque": float(np.max(np.abs(tau))),
        "control_effort": effort,
        "return": None if reward is None else float(np.sum(np.asarray(reward, dtype=float))),
    }
    if initial_torque is not None:
        out["torque_variation"] = torque_variation(tau, initial_torque)
    return out


def trajectory_metrics(traj, target: float, theta0: float, reward=None, residual_window: float = 0.5,
                       initial_torque: float | None = None) -> dict:
    """`episode_metrics` of a `Trajectory` from `FlexibleLink.simulate` (or any object with its fields)."""
    return episode_metrics(traj.t, traj.theta, traj.tip_deflection, traj.static_tip_deflection, traj.torque,
                           target, theta0, reward, residual_window, initial_torque)
