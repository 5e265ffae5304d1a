"""Evaluation metrics of a rest-to-rest run (DESIGN §3), computed from plain arrays.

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
"""

from __future__ import annotations

import math

import numpy as np

METRIC_NAMES = (
    "final_angle_error", "residual_tip_amplitude", "max_tip_deflection", "settling_time", "peak_torque",
    "control_effort", "return",
)
SETTLE_ANGLE_FRACTION = 0.01  # |θ − target| < 1 % of |move|
SETTLE_TIP = 1e-3  # |v_t − v_s| < 1 mm [m]
ZERO_MOVE_ANGLE_TOL = 1e-3  # [rad], the angle band when θ0 == target (1 % of nothing is nothing)


def episode_metrics(t, theta, tip_deflection, static_tip_deflection, torque, target: float, theta0: float,
                    reward=None, residual_window: float = 0.5) -> dict:
    """The metrics of DESIGN §3 for one run.

    t, theta, tip_deflection (v_t), static_tip_deflection (v_s(θ)): (K+1,) samples [s, rad, m, m].
    torque: (K,) values held over [t_k, t_{k+1}] (zero-order hold), or (K+1,) samples
    (trapezoidal rule). reward: per-step rewards (summed) or None. residual_window [s]: the last
    part of the run over which the residual vibration is measured (t ≥ t_end − window).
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
    angle_tol = SETTLE_ANGLE_FRACTION * move if move > 0 else ZERO_MOVE_ANGLE_TOL
    settled = (np.abs(theta - target) < angle_tol) & (vib < SETTLE_TIP)
    bad = np.flatnonzero(~settled)
    if bad.size == 0:
        settling = float(t[0])
    elif bad[-1] == n - 1:
        settling = None
    else:
        settling = float(t[bad[-1] + 1])
    return {
        "final_angle_error": float(abs(theta[-1] - target)),
        "residual_tip_amplitude": float(np.max(vib[window])),
        "max_tip_deflection": float(np.max(np.abs(vt))),
        "settling_time": settling,
        "peak_torque": float(np.max(np.abs(tau))),
        "control_effort": effort,
        "return": None if reward is None else float(np.sum(np.asarray(reward, dtype=float))),
    }


def trajectory_metrics(traj, target: float, theta0: float, reward=None, residual_window: float = 0.5) -> dict:
    """`episode_metrics` of a `Trajectory` from `FlexibleLink.simulate` (or any object with its fields)."""
    return episode_metrics(traj.t, traj.theta, traj.tip_deflection, traj.static_tip_deflection, traj.torque,
                           target, theta0, reward, residual_window)
