"""What a lab rig measures: the hub encoder, a strain gauge on the link and an optional tip accelerometer.

`SensorSettings` holds the settings (frozen, validated), `SensorLayout` names the entries of the
sensor observation, and `read_rows` is the one sensor model: the numba task kernel calls its row
function, and the Kalman filter of `flexlink_gym.estimation` calls it (noiseless, unquantised) as
its measurement model. Per row, with the state x = [θ, a_1..a_n, θ̇, ȧ_1..ȧ_n] and the torque τ
held over the step that reached it:

- encoder: θ_e = q·round(θ/q), q = 2π/encoder_counts [rad] (zeroed at θ = 0, error within ±q/2);
- strain: ε = (h/2)·w''(x_g) + bias + σ_ε·N(0, 1), w'' = Σ φ_i''(x_g)·a_i, h = sqrt(12·I/A) the
  thickness of the rectangular strip (3.2 mm for Table 1), read by a `adc_bits` ADC over
  ±strain_full_scale: rounded to its step 2·full_scale/2^bits and clipped to its codes;
- tip accelerometer (optional): the specific force of the tip point along the link normal in the
  tip frame (rotated by θ + w'(L)), gravity included, as a MEMS sensor reads it (+g at rest with
  the link horizontal). In the hub frame the tip point (L, w_L) accelerates by
  a_x = −θ̇²L − 2θ̇ẇ_L − θ̈w_L, a_y = ẅ_L + θ̈L − θ̇²w_L, and gravity adds (g sin θ, g cos θ);
  the reading is −sin φ_t·f_x + cos φ_t·f_y + σ_a·N(0, 1), σ_a = noise_density·sqrt(1/(2·control_dt))
  (the density over the Nyquist bandwidth of the control rate), quantised to
  `accelerometer_resolution` and clipped to ±accelerometer_range. θ̈ and ä are the core's
  accelerations at x with τ still applied (the sample is taken before the next command).

A delay of d whole control steps shows the readings of d steps ago (at the start of an episode,
the readings at rest).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from numba import njit

from .physics import core
from .physics.checks import check_integer, check_real

STANDARD_GRAVITY = 9.80665  # [m/s²], the unit g of accelerometer data sheets

#: task features after the sensor entries (the same as after the state in the state layout)
SENSOR_TASK_FEATURES = ("target", "theta0", "time", "previous_torque")


@dataclass(frozen=True)
class SensorSettings:
    """Settings of the sensor observation (SI units); see the module docstring for the model.

    Sources: Quanser's SRV02 servo reads its hub with a 4096 counts/rev encoder (8192 in the
    high-resolution option) and its FLEXGAGE strain gauge, at the link root, through a 16-bit ADC;
    AutomationShield's LinkShield reads an ADXL345 tip accelerometer (±16 g, 3.9 mg per LSB at full
    resolution). No noise figure is published for these rigs: the strain noise (1 µε) and the
    accelerometer noise density (400 µg/√Hz, the order of an ADXL345's rms noise of about one LSB at
    a 100 Hz output rate) are assumptions.
    """

    encoder_counts: int = 8192  # [counts/rev]: on a 0.762 m link, 4096 counts move the tip 1.17 mm per count, above the 1 mm band; 8192: 0.58 mm
    gauge_position: float = 0.0  # x_g [m] from the hub, in [0, L): the gauge sits at the root
    strain_noise_std: float = 1e-6  # σ_ε [-] (1 µε, assumed)
    strain_bias: float = 0.0  # [-], added to every reading (the filter of `estimation` treats it as calibrated)
    adc_bits: int = 16  # strain ADC resolution [bits]
    strain_full_scale: float = 3e-3  # ± range of the strain ADC [-] (the 50 %-of-L failure limit bends the root ~3e-3)
    accelerometer: bool = False  # add the tip accelerometer entry
    accelerometer_noise_density: float = 400e-6 * STANDARD_GRAVITY  # [m/s²/√Hz] (assumed, see above)
    accelerometer_range: float = 16.0 * STANDARD_GRAVITY  # ± [m/s²] (ADXL345: ±16 g)
    accelerometer_resolution: float = 3.9e-3 * STANDARD_GRAVITY  # [m/s²] per count (ADXL345 full resolution); 0: none
    delay_steps: int = 0  # sensing delay [whole control steps]

    def __post_init__(self):
        check_integer("sensors['encoder_counts']", self.encoder_counts, 4, 2**31)
        check_real("sensors['gauge_position']", self.gauge_position, 0.0, unit="m")
        check_real("sensors['strain_noise_std']", self.strain_noise_std, 0.0, 1.0)
        check_real("sensors['strain_full_scale']", self.strain_full_scale, 0.0, 1.0, low_open=True)
        check_real("sensors['strain_bias']", self.strain_bias, -self.strain_full_scale, self.strain_full_scale,
                   low_open=True, high_open=True)
        check_integer("sensors['adc_bits']", self.adc_bits, 2, 32)
        if not isinstance(self.accelerometer, (bool, np.bool_)):
            raise ValueError(f"sensors['accelerometer']={self.accelerometer!r} is invalid: expected True or False")
        check_real("sensors['accelerometer_noise_density']", self.accelerometer_noise_density, 0.0, 10.0,
                   unit="m/s²/√Hz")
        check_real("sensors['accelerometer_range']", self.accelerometer_range, 0.0, 1e4, low_open=True, unit="m/s²")
        check_real("sensors['accelerometer_resolution']", self.accelerometer_resolution, 0.0,
                   self.accelerometer_range, unit="m/s²")
        check_integer("sensors['delay_steps']", self.delay_steps, 0, 1000)

    @classmethod
    def coerce(cls, value: "SensorSettings | Mapping[str, Any] | None") -> "SensorSettings":
        """Accept a SensorSettings, a dict of its fields or None (defaults)."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, Mapping):
            names = [f.name for f in dataclasses.fields(cls)]
            unknown = sorted(set(value) - set(names))
            if unknown:
                raise ValueError(f"sensors has unknown setting(s) {unknown}: expected settings among {names}")
            return cls(**value)
        raise ValueError(f"sensors={value!r} is invalid: expected a SensorSettings, a dict or None")

    @property
    def encoder_step(self) -> float:
        """q = 2π/encoder_counts [rad]."""
        return 2.0 * math.pi / self.encoder_counts

    @property
    def strain_step(self) -> float:
        """ADC step 2·full_scale/2^bits [-]."""
        return 2.0 * self.strain_full_scale / 2.0**self.adc_bits

    def accelerometer_noise_std(self, control_dt: float) -> float:
        """σ_a [m/s²]: the noise density over the Nyquist bandwidth 1/(2·control_dt)."""
        return self.accelerometer_noise_density * math.sqrt(0.5 / control_dt)


@dataclass(frozen=True)
class SensorLayout:
    """Indices of the sensor observation [encoder_angle, root_strain, (tip_acceleration), target, θ0,
    time, τ_prev]; `feature(name)` gives any entry's index."""

    accelerometer: bool = False

    @property
    def sensors(self) -> tuple[str, ...]:
        """The sensor entries, in order."""
        return ("encoder_angle", "root_strain") + (("tip_acceleration",) if self.accelerometer else ())

    @property
    def names(self) -> tuple[str, ...]:
        return self.sensors + SENSOR_TASK_FEATURES

    def feature(self, name: str) -> int:
        """Index of the entry `name` (one of `names`); ValueError naming the allowed names otherwise."""
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"name={name!r} is not an entry of the sensor observation: expected one of "
                             f"{list(self.names)}") from None

    encoder_angle = property(lambda self: self.feature("encoder_angle"))
    root_strain = property(lambda self: self.feature("root_strain"))
    target = property(lambda self: self.feature("target"))
    theta0 = property(lambda self: self.feature("theta0"))
    time = property(lambda self: self.feature("time"))
    previous_torque = property(lambda self: self.feature("previous_torque"))

    @property
    def tip_acceleration(self) -> int:
        return self.feature("tip_acceleration")

    @property
    def size(self) -> int:
        return len(self.names)


def strip_thickness(area: float, area_moment: float) -> float:
    """h = sqrt(12·I/A) [m] of a rectangular strip bending about its thin axis (I = b h³/12, A = b h)."""
    return math.sqrt(12.0 * area_moment / area)


def strain_gains(link, gauge_position: float) -> np.ndarray:
    """(h/2)·φ_i''(x_g) (n,) [1/m]: strain per unit modal coordinate, for a `FlexibleLink`."""
    p = link.params
    if not gauge_position < p.length:
        raise ValueError(f"sensors['gauge_position']={gauge_position!r} is invalid: expected a position in "
                         f"[0, {p.length:g}) m (the link length)")
    curvature = link.model.basis(np.array([float(gauge_position)]))[2][0]
    return 0.5 * strip_thickness(p.area, p.area_moment) * curvature


# sensor cfg slots (`sensor_cfg`); the observation bounds (low, then high) follow the head
(SC_ENCODER_STEP, SC_STRAIN_NOISE, SC_STRAIN_BIAS, SC_STRAIN_STEP, SC_STRAIN_CODE_MIN, SC_STRAIN_CODE_MAX,
 SC_ACCELEROMETER, SC_ACCEL_NOISE, SC_ACCEL_STEP, SC_ACCEL_RANGE, SC_DELAY, SC_LENGTH, SC_GRAVITY) = range(13)
SC_HEAD = 13


def sensor_cfg(settings: SensorSettings, length: float, gravity: float, control_dt: float,
               low: np.ndarray | None = None, high: np.ndarray | None = None) -> np.ndarray:
    """The float64 constants of `read_rows` (head SC_HEAD), then the observation bounds when given."""
    s = settings
    head = np.zeros(SC_HEAD)
    head[SC_ENCODER_STEP] = s.encoder_step
    head[SC_STRAIN_NOISE], head[SC_STRAIN_BIAS], head[SC_STRAIN_STEP] = s.strain_noise_std, s.strain_bias, s.strain_step
    head[SC_STRAIN_CODE_MIN], head[SC_STRAIN_CODE_MAX] = -(2.0 ** (s.adc_bits - 1)), 2.0 ** (s.adc_bits - 1) - 1.0
    head[SC_ACCELEROMETER] = 1.0 if s.accelerometer else 0.0
    head[SC_ACCEL_NOISE] = s.accelerometer_noise_std(control_dt)
    head[SC_ACCEL_STEP], head[SC_ACCEL_RANGE] = s.accelerometer_resolution, s.accelerometer_range
    head[SC_DELAY], head[SC_LENGTH], head[SC_GRAVITY] = s.delay_steps, length, gravity
    if low is None:
        return head
    return np.concatenate([head, np.asarray(low, np.float64), np.asarray(high, np.float64)])


@njit(cache=True, inline="always")
def _quantise(v, step):
    return step * math.floor(v / step + 0.5)


@njit(cache=True)
def tip_acceleration(x, b, tau, cf, scfg, noise, k, exact, dx, Mca, fa):
    """The accelerometer's reading [m/s²] of row b (see `read_row`: noise[k, 1], scratch dx, Mca, fa)."""
    n = (x.shape[1] - 2) // 2
    th = x[b, 0]
    core.state_derivative(x[b], tau, cf, n, dx, Mca, fa)
    o_tip = core.vector_offset(core.TIP_VECTOR, n)
    o_slope = core.vector_offset(core.TIP_SLOPE_VECTOR, n)
    w = 0.0
    wd = 0.0
    wdd = 0.0
    slope = 0.0
    for i in range(n):
        w += cf[o_tip + i] * x[b, 1 + i]
        wd += cf[o_tip + i] * x[b, n + 2 + i]
        wdd += cf[o_tip + i] * dx[n + 2 + i]
        slope += cf[o_slope + i] * x[b, 1 + i]
    thd = x[b, n + 1]
    thdd = dx[n + 1]
    L = scfg[SC_LENGTH]
    grav = scfg[SC_GRAVITY]
    f_x = -thd * thd * L - 2.0 * thd * wd - thdd * w + grav * math.sin(th)  # specific force, hub frame [m/s²]
    f_y = wdd + thdd * L - thd * thd * w + grav * math.cos(th)
    sin_slope, cos_slope = core.shifted_sincos(0.0, 1.0, slope, slope)  # series for a small slope
    acc = -sin_slope * f_x + cos_slope * f_y  # along the tip normal
    if not exact:
        acc += scfg[SC_ACCEL_NOISE] * noise[k, 1]
        if scfg[SC_ACCEL_STEP] > 0.0:
            acc = _quantise(acc, scfg[SC_ACCEL_STEP])
        acc = min(max(acc, -scfg[SC_ACCEL_RANGE]), scfg[SC_ACCEL_RANGE])
    return acc


@njit(cache=True, inline="always")
def encoder_and_strain(x, b, gains, g, scfg, noise, k):
    """(encoder angle [rad], root strain [-]) of row b of x (B, 2+2n) as read: quantised, the strain
    with its noise (noise[k, 0], a standard normal), bias and ADC; gains (1 or B, n), row g.
    Scalars, and rows indexed rather than sliced: this is the hot path of the sensor env's step."""
    strain = scfg[SC_STRAIN_BIAS] + scfg[SC_STRAIN_NOISE] * noise[k, 0]
    for i in range(gains.shape[1]):
        strain += gains[g, i] * x[b, 1 + i]
    code = math.floor(strain / scfg[SC_STRAIN_STEP] + 0.5)
    code = min(max(code, scfg[SC_STRAIN_CODE_MIN]), scfg[SC_STRAIN_CODE_MAX])
    return _quantise(x[b, 0], scfg[SC_ENCODER_STEP]), code * scfg[SC_STRAIN_STEP]


@njit(cache=True)
def read_row(x, b, tau, cf, gains, g, scfg, noise, k, exact, readings, dx, Mca, fa):
    """The sensor readings of row b of x into `readings` (2 or 3,); see the module docstring.

    x (B, 2+2n) states, tau [N·m] the torque held over the step that reached row b, cf its
    coefficient row, gains (1 or B, n) strain gains (row g), scfg sensor cfg, noise (1 or B, ≥ 2)
    standard normals (row k, read only when not exact); exact: no noise, no quantisation, no
    clipping (the measurement model of a filter). dx (2+2n,), Mca, fa (n,) are scratch.
    """
    if exact:
        strain = scfg[SC_STRAIN_BIAS]
        for i in range(gains.shape[1]):
            strain += gains[g, i] * x[b, 1 + i]
        readings[0] = x[b, 0]
        readings[1] = strain
    else:
        readings[0], readings[1] = encoder_and_strain(x, b, gains, g, scfg, noise, k)
    if scfg[SC_ACCELEROMETER] != 0.0:
        readings[2] = tip_acceleration(x, b, tau, cf, scfg, noise, k, exact, dx, Mca, fa)


@njit(cache=True)
def read_rows(x, tau, coef, gains, scfg, noise, exact, out):
    """`read_row` for every row: x (B, 2+2n), tau (B,), coef (1 or B, P), gains (1 or B, n),
    noise (B, 2) (or (1, 2) when exact), out (B, 2 or 3) is written."""
    B, S = x.shape
    n = (S - 2) // 2
    dx = np.empty(S)
    Mca = np.empty(n)
    fa = np.empty(n)
    readings = np.empty(out.shape[1])
    for b in range(B):
        read_row(x, b, tau[b], coef[0] if coef.shape[0] == 1 else coef[b], gains, 0 if gains.shape[0] == 1 else b,
                 scfg, noise, 0 if exact else b, exact, readings, dx, Mca, fa)
        for i in range(readings.shape[0]):
            out[b, i] = readings[i]


def measure(x: np.ndarray, torque, coef: np.ndarray, gains: np.ndarray, scfg: np.ndarray) -> np.ndarray:
    """Noiseless, unquantised readings (B, 2 or 3) of states x (B, S) or (S,) with torques (B,) or a scalar."""
    x = np.ascontiguousarray(np.atleast_2d(x), dtype=np.float64)
    tau = np.ascontiguousarray(np.broadcast_to(np.asarray(torque, np.float64), (x.shape[0],)))
    width = 3 if scfg[SC_ACCELEROMETER] != 0.0 else 2
    out = np.empty((x.shape[0], width))
    read_rows(x, tau, np.atleast_2d(coef), np.atleast_2d(gains), scfg, np.zeros((1, 2)), True, out)
    return out
