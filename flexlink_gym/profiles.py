"""Open-loop torque profiles of the paper and input-shaped profiles.

Every open-loop profile is a rigid rest-to-rest reference θ_R(t) with a piecewise-linear rigid
acceleration θ̈_R, so θ̇_R and θ_R are exact closed forms (piecewise quadratic and cubic). Its torque
is the rigid inverse dynamics with gravity feedforward along the reference (open loop under gravity):

    τ(t) = J0 θ̈_R(t) + G cos θ_R(t)           0 ≤ t < duration
    τ(t) = G cos θ0 (before 0),  G cos θf (holding, from `duration` on)

with J0 = `params.rigid_inertia` and G = `params.gravity_moment`; both depend on the payload, so
a profile is sized for one `LinkParams`. The guarantee: the RIGID model J0 θ̈ = τ − G cos θ driven
by τ(t) moves θ0 → θf in `duration` and ends at rest (exactly; tests integrate it with RK4).

The shapes (move D = θf − θ0 in T, bang-bang level A = 4D/T²):

- ``bang_bang``: θ̈_R = +A on [0, T/2), −A on [T/2, T).
- ``triangular``: θ̈_R rises linearly to the peak 2A at T/4, falls to 0 at T/2, mirrored negative
  on [T/2, T] (peak at 3T/4); same peak velocity 2D/T as bang-bang.
- ``trapezoidal``: each half-pulse ramps up over r·T/4, is flat, ramps down over r·T/4, with the
  ramp fraction r ∈ [0, 1] (default 0.5): r = 0 is bang-bang, r = 1 the triangle; the level is
  A / (1 − r/2).
- ``zv``, ``zvd``: the bang-bang acceleration convolved with the zero-vibration (ZV) or
  zero-vibration-derivative (ZVD) shaper tuned to the first FREE-HUB flexible mode of the link
  linearised at the target (``FlexibleLink(params).linearize(target)``: ~8.44 Hz for the
  defaults, not the clamped-free 4.50 Hz). The impulses sum to one, so the rigid move is kept and
  the reference stays piecewise linear; the duration grows by half (ZV) or one (ZVD) damped
  period T_d = 2π / (ω √(1 − ζ²)).

A profile given to a zero-order-hold simulation or controller should apply `average(t0, t1)`
over each step: exact for the J0 θ̈_R part (it is J0 Δθ̇_R / Δt), 6-point Gauss for G cos θ_R.

The closed-loop baseline, the LQR about the target, is `flexlink_gym.lqr`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .defaults import MAX_TORQUE
from .physics.checks import check_real
from .physics.link import FlexibleLink
from .physics.params import LinkParams

DEFAULT_RAMP_FRACTION = 0.5  # trapezoid: ramps take half of each half-pulse
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(6)


# --------------------------------------------------------------------------------------------
# piecewise-linear rigid acceleration
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PiecewiseLinear:
    """α(t) = Σ_k steps_k H(t − t_k) + ramps_k (t − t_k)₊, zero before its first term.

    Its integrals are exact: ∫α = Σ steps (t−t_k)₊ + ramps (t−t_k)₊²/2, ∫∫α = Σ steps (t−t_k)₊²/2
    + ramps (t−t_k)₊³/6. Times [s], steps [rad/s²], ramps [rad/s³].
    """

    times: np.ndarray  # (m,)
    steps: np.ndarray  # (m,)
    ramps: np.ndarray  # (m,)

    @classmethod
    def from_points(cls, points) -> "PiecewiseLinear":
        """Linear segments through consecutive (t, α) points; equal times make a jump; α = 0 outside."""
        times, steps, ramps = [], [], []
        for (ta, va), (tb, vb) in zip(points[:-1], points[1:]):
            if tb <= ta:
                continue
            s = (vb - va) / (tb - ta)
            times += [ta, tb]
            steps += [va, -vb]
            ramps += [s, -s]
        return cls(np.array(times, float), np.array(steps, float), np.array(ramps, float))

    def convolve(self, impulse_times, impulse_amplitudes) -> "PiecewiseLinear":
        """Σ_i A_i α(t − t_i): the signal passed through an impulse sequence (input shaper)."""
        it, ia = np.asarray(impulse_times, float), np.asarray(impulse_amplitudes, float)
        return PiecewiseLinear(
            (self.times[None, :] + it[:, None]).ravel(), (ia[:, None] * self.steps[None, :]).ravel(),
            (ia[:, None] * self.ramps[None, :]).ravel(),
        )

    def scaled(self, factor: float) -> "PiecewiseLinear":
        return PiecewiseLinear(self.times, factor * self.steps, factor * self.ramps)

    @property
    def end(self) -> float:
        return float(self.times.max())

    def integrals(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(α, ∫α, ∫∫α) at times t (any shape), from 0 at t = −∞."""
        t = np.asarray(t, dtype=float)
        tau = np.maximum(t[..., None] - self.times, 0.0)
        on = (t[..., None] >= self.times).astype(float)
        acc = on @ self.steps + tau @ self.ramps
        vel = tau @ self.steps + (tau**2 / 2) @ self.ramps
        pos = (tau**2 / 2) @ self.steps + (tau**3 / 6) @ self.ramps
        return acc, vel, pos


def _bang_bang_shape(T: float) -> PiecewiseLinear:
    """Unit-level bang-bang over T (a displacement of T²/4 per unit level)."""
    return PiecewiseLinear.from_points([(0.0, 1.0), (T / 2, 1.0), (T / 2, -1.0), (T, -1.0), (T, 0.0)])


def _trapezoid_shape(T: float, ramp_fraction: float) -> PiecewiseLinear:
    """Unit-level trapezoidal pulses (ramps of r·T/4) on [0, T/2] and negative on [T/2, T]."""
    tr, h = ramp_fraction * T / 4, T / 2
    return PiecewiseLinear.from_points([
        (0.0, 0.0), (tr, 1.0), (h - tr, 1.0), (h, 0.0), (h + tr, -1.0), (T - tr, -1.0), (T, 0.0),
    ])


def _sized(shape: PiecewiseLinear, move: float) -> PiecewiseLinear:
    """Scale a rest-to-rest shape so that its double integral at its end equals `move` [rad]."""
    _, _, pos = shape.integrals(np.array(shape.end))
    return shape.scaled(move / float(pos))


# --------------------------------------------------------------------------------------------
# open-loop torque profiles
# --------------------------------------------------------------------------------------------
class TorqueProfile:
    """Rigid-reference torque profile τ(t) = J0 θ̈_R + G cos θ_R (see the module docstring).

    Vectorised: every method takes times of any shape. Construct it with `bang_bang`,
    `triangular`, `trapezoidal`, `zv`, `zvd` or `make_profile`.
    """

    def __init__(self, name: str, accel: PiecewiseLinear, theta0: float, target: float,
                 params: LinkParams, max_torque: float | None = MAX_TORQUE, **info):
        self.name = name
        self.accel = accel
        self.theta0, self.target = float(theta0), float(target)
        self.params = params
        self.J0, self.G = params.rigid_inertia, params.gravity_moment
        self.duration = accel.end  # [s], end of the move (the reference is at rest from then on)
        self.info = info  # shape parameters (e.g. ramp_fraction, shaper frequency)
        self.max_torque = max_torque
        self.peak_torque = self._peak_torque()
        if max_torque is not None and self.peak_torque > max_torque:
            raise ValueError(
                f"duration={info.get('base_duration', self.duration)!r} is too short for the {name} move "
                f"{self.theta0!r} -> {self.target!r} rad: it needs a peak torque of {self.peak_torque:.2f} N·m "
                f"> max_torque={max_torque!r} N·m"
            )

    def reference(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rigid reference (θ_R [rad], θ̇_R [rad/s], θ̈_R [rad/s²]) at times t [s]."""
        t = np.asarray(t, dtype=float)
        acc, vel, pos = self.accel.integrals(np.clip(t, 0.0, self.duration))
        done = t >= self.duration  # exactly at rest at the target (no round-off left over)
        theta = np.where(done, self.target, self.theta0 + pos)
        vel = np.where(done | (t < 0), 0.0, vel)
        acc = np.where(done | (t < 0), 0.0, acc)
        return theta, vel, acc

    def __call__(self, t) -> np.ndarray:
        """τ(t) [N·m]."""
        theta, _, acc = self.reference(t)
        return self.J0 * acc + self.G * np.cos(theta)

    def average(self, t0, t1) -> np.ndarray:
        """Mean torque over [t0, t1] [N·m]: what a zero-order hold should apply over that step.

        J0·(θ̇_R(t1) − θ̇_R(t0))/(t1 − t0) exactly, plus G·mean(cos θ_R) by 6-point Gauss.
        Where t1 == t0 it is τ(t0).
        """
        t0, t1 = np.broadcast_arrays(np.asarray(t0, float), np.asarray(t1, float))
        h = t1 - t0
        _, v0, _ = self.reference(t0)
        _, v1, _ = self.reference(t1)
        nodes = (t0[..., None] + t1[..., None]) / 2 + h[..., None] / 2 * _GAUSS_X
        theta, _, _ = self.reference(nodes)
        grav = self.G * (np.cos(theta) @ _GAUSS_W) / 2
        safe = np.where(h > 0, h, 1.0)
        return np.where(h > 0, self.J0 * (v1 - v0) / safe + grav, self(t0))

    def step_torques(self, dt: float, t_final: float) -> np.ndarray:
        """Per-step averages over [k dt, (k+1) dt], k = 0..K−1, for `FlexibleLink.simulate`."""
        steps = int(round(t_final / dt))
        t = np.arange(steps + 1) * dt
        return self.average(t[:-1], t[1:])

    def _peak_torque(self) -> float:
        T = self.duration
        knots = np.unique(np.clip(self.accel.times, 0.0, T))
        eps = 1e-12 * max(T, 1.0)
        t = np.concatenate([np.linspace(0.0, T, 4001), knots, np.maximum(knots - eps, 0.0), [T + 1.0, -1.0]])
        return float(np.max(np.abs(self(t))))

    def __repr__(self) -> str:
        return (f"TorqueProfile({self.name!r}, {self.theta0} -> {self.target} rad in {self.duration:.4f} s, "
                f"peak {self.peak_torque:.2f} N·m)")


def _check_move(theta0, target, duration, max_torque) -> None:
    check_real("theta0", theta0, unit="rad")
    check_real("target", target, unit="rad")
    check_real("duration", duration, 0.0, low_open=True, unit="s")
    check_real("max_torque", max_torque, 0.0, low_open=True, unit="N·m", optional=True)


def bang_bang(theta0: float, target: float, duration: float, params: LinkParams | None = None,
              max_torque: float | None = MAX_TORQUE) -> TorqueProfile:
    """Bang-bang rigid acceleration ±4D/T², switching at T/2."""
    params = LinkParams.coerce(params)
    _check_move(theta0, target, duration, max_torque)
    accel = _sized(_bang_bang_shape(float(duration)), target - theta0)
    return TorqueProfile("bang_bang", accel, theta0, target, params, max_torque)


def _trapezoid_profile(name, theta0, target, duration, params, max_torque, ramp_fraction) -> TorqueProfile:
    params = LinkParams.coerce(params)
    _check_move(theta0, target, duration, max_torque)
    check_real("ramp_fraction", ramp_fraction, 0.0, 1.0)
    accel = _sized(_trapezoid_shape(float(duration), float(ramp_fraction)), target - theta0)
    return TorqueProfile(name, accel, theta0, target, params, max_torque, ramp_fraction=float(ramp_fraction))


def trapezoidal(theta0: float, target: float, duration: float, params: LinkParams | None = None,
                max_torque: float | None = MAX_TORQUE,
                ramp_fraction: float = DEFAULT_RAMP_FRACTION) -> TorqueProfile:
    """Trapezoidal rigid acceleration; ramps of ramp_fraction·T/4, level 4D/T²/(1 − r/2)."""
    return _trapezoid_profile("trapezoidal", theta0, target, duration, params, max_torque, ramp_fraction)


def triangular(theta0: float, target: float, duration: float, params: LinkParams | None = None,
               max_torque: float | None = MAX_TORQUE) -> TorqueProfile:
    """Triangular rigid acceleration peaking (±8D/T², twice bang-bang) at T/4 and 3T/4."""
    return _trapezoid_profile("triangular", theta0, target, duration, params, max_torque, 1.0)


# --------------------------------------------------------------------------------------------
# input shaping
# --------------------------------------------------------------------------------------------
def free_hub_mode(params: LinkParams | None, theta: float) -> tuple[float, float]:
    """(ω [rad/s], ζ) of the first flexible mode of the torque-driven (free-hub) link at rest at θ."""
    lin = FlexibleLink(LinkParams.coerce(params)).linearize(theta)
    return float(lin.frequencies[0]), max(0.0, float(lin.damping_ratios[0]))  # ζ: drop round-off below 0


def shaper_impulses(kind: str, omega: float, zeta: float) -> tuple[np.ndarray, np.ndarray]:
    """Impulse times [s] and amplitudes (sum 1) of the ZV or ZVD shaper for mode (ω, ζ)."""
    if not (math.isfinite(omega) and omega > 0):
        raise ValueError(f"omega={omega!r} is invalid: expected a finite frequency > 0 [rad/s]")
    if not (math.isfinite(zeta) and 0.0 <= zeta < 1.0):
        raise ValueError(f"zeta={zeta!r} is invalid: expected a damping ratio in [0, 1)")
    damped_period = 2 * math.pi / (omega * math.sqrt(1 - zeta**2))
    K = math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    if kind == "zv":
        return np.array([0.0, damped_period / 2]), np.array([1.0, K]) / (1 + K)
    if kind == "zvd":
        return np.array([0.0, damped_period / 2, damped_period]), np.array([1.0, 2 * K, K**2]) / (1 + K) ** 2
    raise ValueError(f"kind={kind!r} is invalid: expected 'zv' or 'zvd'")


def _shaped(kind: str, theta0, target, duration, params, max_torque, omega, zeta) -> TorqueProfile:
    params = LinkParams.coerce(params)
    _check_move(theta0, target, duration, max_torque)
    if omega is None or zeta is None:
        w, z = free_hub_mode(params, float(target))
        omega = w if omega is None else omega
        zeta = z if zeta is None else zeta
    times, amps = shaper_impulses(kind, float(omega), float(zeta))
    base = _sized(_bang_bang_shape(float(duration)), target - theta0)
    return TorqueProfile(kind, base.convolve(times, amps), theta0, target, params, max_torque,
                         base="bang_bang", base_duration=float(duration), omega=float(omega), zeta=float(zeta),
                         impulse_times=times, impulse_amplitudes=amps)


def zv(theta0: float, target: float, duration: float, params: LinkParams | None = None,
       max_torque: float | None = MAX_TORQUE, omega: float | None = None,
       zeta: float | None = None) -> TorqueProfile:
    """Bang-bang (sized for `duration`) shaped by ZV at the free-hub mode at the target (or ω, ζ given).

    It lasts duration + T_d/2.
    """
    return _shaped("zv", theta0, target, duration, params, max_torque, omega, zeta)


def zvd(theta0: float, target: float, duration: float, params: LinkParams | None = None,
        max_torque: float | None = MAX_TORQUE, omega: float | None = None,
        zeta: float | None = None) -> TorqueProfile:
    """Bang-bang (sized for `duration`) shaped by ZVD; lasts duration + T_d."""
    return _shaped("zvd", theta0, target, duration, params, max_torque, omega, zeta)


#: the paper's three profiles, the two input-shaped ones, and all five open-loop profiles
PAPER_PROFILES = ("bang_bang", "triangular", "trapezoidal")
SHAPED_PROFILES = ("zv", "zvd")
OPEN_LOOP = PAPER_PROFILES + SHAPED_PROFILES

PROFILES: dict[str, Callable[..., TorqueProfile]] = {
    "bang_bang": bang_bang, "triangular": triangular, "trapezoidal": trapezoidal, "zv": zv, "zvd": zvd,
}


def make_profile(name: str, theta0: float, target: float, duration: float, params: LinkParams | None = None,
                 max_torque: float | None = MAX_TORQUE, **kwargs) -> TorqueProfile:
    """The profile called `name` (one of PROFILES) for the move θ0 → target in `duration`."""
    if name not in PROFILES:
        raise ValueError(f"profile={name!r} is invalid: expected one of {sorted(PROFILES)}")
    return PROFILES[name](theta0, target, duration, params, max_torque, **kwargs)
