"""State estimation from the sensor observation: the Kalman filter of the `lqg` baseline.

`SensorKalmanFilter` estimates the state x = [θ, a, θ̇, ȧ] of FlexLink-v0 from the readings of
`flexlink_gym.sensors` (encoder, root strain, optional tip accelerometer, optional delay):

- gain: the steady-state Kalman gain of the link linearised about rest at the target
  (`FlexibleLink.linearize`), discretised with the torque held over control_dt (zero-order hold),
  with the measurement matrix the Jacobian of the exact sensor model there;
- prediction: the nonlinear model itself (`core.step`, the env's own RK4 substeps) with the
  applied torque, so gravity at other angles and the large move cost the filter no model error;
- correction: the innovation against the exact sensor model (`sensors.measure`: no noise, no
  quantisation) at the prediction. Quantisation enters as noise of variance step²/12.

With a delay of d steps the readings are of x_{k−d}: the filter corrects its estimate of x_{k−d}
and predicts it d steps forward with the torques applied since (kept in the filter state).

Noise covariances (`KalmanNoise`): R = diag(q²/12, σ_ε² + lsb²/12, σ_a² + res²/12) from the
sensor settings; Q = σ_τ²·B_d B_dᵀ + σ_x²·I, process noise entering as a torque disturbance plus a
small floor on every state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm, solve_discrete_are

from . import sensors as sensor_model
from .defaults import CONTROL_DT, SIM_DT
from .physics import core
from .physics.checks import check_real
from .physics.link import FlexibleLink
from .physics.params import LinkParams


@dataclass(frozen=True)
class KalmanNoise:
    """Process noise of the filter (the measurement noise comes from the sensor settings)."""

    torque_std: float = 0.1  # σ_τ [N·m]: unmodelled torque per control step (0.1: the best of 0.1, 1, 10 on the evaluation manoeuvres)
    state_std: float = 1e-5  # σ_x [SI units of each state]: a floor that keeps Q positive definite

    def __post_init__(self):
        check_real("torque_std", self.torque_std, 0.0, unit="N·m")
        check_real("state_std", self.state_std, 0.0, low_open=True)


class SensorKalmanFilter:
    """Fixed-gain extended Kalman filter about rest at `target` [rad]; see the module docstring.

    The filter state of B rows is an array (B, S + d) after the observation of step k: the estimate
    of x_{k−d} (S = 2+2n), then the d torques τ_{k−d}..τ_{k−1} applied since, oldest first (before
    the episode, at rest: the holding torque).
    """

    def __init__(self, params: LinkParams | dict | None, target: float,
                 sensors: sensor_model.SensorSettings | dict | None = None, control_dt: float = CONTROL_DT,
                 sim_dt: float = SIM_DT, noise: KalmanNoise = KalmanNoise()):
        self.params = LinkParams.coerce(params)
        self.sensors = sensor_model.SensorSettings.coerce(sensors)
        self.target = check_real("target", target, unit="rad")
        self.control_dt = check_real("control_dt", control_dt, 0.0, low_open=True, unit="s")
        self.substeps = max(1, int(round(self.control_dt / check_real("sim_dt", sim_dt, 0.0, low_open=True,
                                                                       unit="s"))))
        self.noise = noise
        self.link = link = FlexibleLink(self.params)
        self.coef = link.coef
        self.state_size = S = 2 + 2 * link.n
        self.delay = self.sensors.delay_steps
        self.gains = sensor_model.strain_gains(link, self.sensors.gauge_position)[None, :]
        self.scfg = sensor_model.sensor_cfg(self.sensors, self.params.length, self.params.gravity, self.control_dt)
        lin = link.linearize(self.target)
        E = expm(np.block([[lin.A, lin.B], [np.zeros((1, S + 1))]]) * self.control_dt)
        self.Ad, self.Bd = E[:S, :S], E[:S, S:]
        self.C = self._jacobian(lin.x_eq, lin.torque_eq)
        s = self.sensors
        r = [s.encoder_step**2 / 12, s.strain_noise_std**2 + s.strain_step**2 / 12]
        if s.accelerometer:
            r.append(s.accelerometer_noise_std(self.control_dt) ** 2 + s.accelerometer_resolution**2 / 12)
        self.R = np.diag(r)
        self.Q = noise.torque_std**2 * (self.Bd @ self.Bd.T) + noise.state_std**2 * np.eye(S)
        P = solve_discrete_are(self.Ad.T, self.C.T, self.Q, self.R)  # a-priori steady-state covariance
        self.P = P
        self.K = P @ self.C.T @ np.linalg.inv(self.C @ P @ self.C.T + self.R)  # (S, M) Kalman gain

    def _jacobian(self, x_eq: np.ndarray, torque_eq: float) -> np.ndarray:
        """∂h/∂x (M, S) of the exact sensor model at x_eq, by central differences (step 1e-6 of each scale)."""
        S = self.state_size
        scale = np.maximum(np.abs(x_eq), 1e-2)
        steps = 1e-6 * scale
        plus = x_eq[None, :] + np.diag(steps)
        minus = x_eq[None, :] - np.diag(steps)
        hp = self.measure(plus, np.full(S, torque_eq))
        hm = self.measure(minus, np.full(S, torque_eq))
        return ((hp - hm) / (2 * steps[:, None])).T

    def measure(self, x: np.ndarray, torque) -> np.ndarray:
        """Noiseless readings (B, M) of states x (B, S) with the torque held over the step that reached them."""
        return sensor_model.measure(x, torque, self.coef, self.gains, self.scfg)

    def initial_state(self, theta0) -> np.ndarray:
        """Filter states (B, S + d) at rest in static equilibrium at θ0 (B,) [rad], held."""
        theta0 = np.atleast_1d(np.asarray(theta0, np.float64))
        out = np.empty((theta0.size, self.memory_size))
        for b, th in enumerate(theta0):
            out[b, :self.state_size] = self.link.static_state(float(th))
        out[:, self.state_size:] = self.link.holding_torque(theta0)[:, None]
        return out

    def estimate(self, state: np.ndarray) -> np.ndarray:
        """x̂_k (B, S) of filter states: x̂_{k−d} predicted through the torques applied since."""
        S, d = self.state_size, self.delay
        x = np.array(state[:, :S], dtype=np.float64, order="C")  # a copy: the filter state stays as it is
        for j in range(d):
            core.step_inplace(x, np.ascontiguousarray(state[:, S + j]), self.control_dt, self.substeps, self.coef)
        return x

    @property
    def memory_size(self) -> int:
        """Entries of one row of the filter state: S + d."""
        return self.state_size + self.delay

    def update(self, state: np.ndarray, torque: np.ndarray, readings: np.ndarray) -> np.ndarray:
        """New filter states after a step: `torque` (B,) [N·m] was applied since the last update and
        `readings` (B, M) are the sensor entries of the observation that followed."""
        return self.correct(state, torque, readings)[0]

    def correct(self, state: np.ndarray, torque: np.ndarray, readings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(`update`'s new filter states, the innovations (B, M): the readings less their prediction)."""
        S = self.state_size
        state = np.array(state, dtype=np.float64)
        history = np.concatenate([state[:, S:], np.asarray(torque, np.float64).reshape(-1, 1)], axis=1)
        tau_then = np.ascontiguousarray(history[:, 0])  # the torque of the step that reached x_{k−d}
        x = np.ascontiguousarray(state[:, :S])
        core.step_inplace(x, tau_then, self.control_dt, self.substeps, self.coef)
        innovation = np.asarray(readings, np.float64) - self.measure(x, tau_then)
        x += innovation @ self.K.T
        state[:, :S] = x
        state[:, S:] = history[:, 1:]
        return state, innovation


class KalmanFilterBank:
    """Multiple-model estimation over candidate plants (a grid of tip payloads, say) that the link may be.

    One `SensorKalmanFilter` per plant runs on the same readings and torques. Each plant's
    probability is updated by the Gaussian likelihood of its filter's innovation ν, with the
    covariance of its steady-state gain, S = C P Cᵀ + R:

        ln p_j += −½ (νᵀ S_j⁻¹ ν + ln det S_j),   then normalised and floored at `floor`

    The floor lets a plant ruled out early come back. The estimate is the probability-weighted
    mean of the filters' estimates. Every filter starts at rest in its own plant's static
    equilibrium at θ0, so the first strain readings already weigh the payload by its sag.

    The same interface as `SensorKalmanFilter` (`initial_state`, `update`, `estimate`,
    `memory_size`). A state row is each filter's state (S + d entries, in plant order), then the
    J log-probabilities.
    """

    def __init__(self, plants, target: float, sensors: sensor_model.SensorSettings | dict | None = None,
                 control_dt: float = CONTROL_DT, sim_dt: float = SIM_DT, noise: KalmanNoise = KalmanNoise(),
                 floor: float = 1e-6):
        plants = list(plants)
        if not plants:
            raise ValueError("plants=[] is invalid: expected at least one plant (LinkParams or dict)")
        self.floor = check_real("floor", floor, 0.0, 1.0 / len(plants), low_open=True)
        self.filters = [SensorKalmanFilter(p, target, sensors, control_dt, sim_dt, noise) for p in plants]
        first = self.filters[0]
        if any(f.link.n != first.link.n for f in self.filters):
            raise ValueError("plants have different n_modes: expected one number of modes for every plant")
        self.target, self.state_size, self.delay = first.target, first.state_size, first.delay
        self.width = first.memory_size
        self.memory_size = len(plants) * self.width + len(plants)
        self._inv, self._logdet = [], []
        for f in self.filters:
            innovation_cov = f.C @ f.P @ f.C.T + f.R
            self._inv.append(np.linalg.inv(innovation_cov))
            self._logdet.append(np.linalg.slogdet(innovation_cov)[1])

    def _parts(self, state: np.ndarray):
        J, W = len(self.filters), self.width
        return [state[:, j * W:(j + 1) * W] for j in range(J)], state[:, J * W:]

    def initial_state(self, theta0) -> np.ndarray:
        """Bank states (B, memory_size) at rest at θ0 (B,) [rad], every plant equally probable."""
        parts = [f.initial_state(theta0) for f in self.filters]
        logp = np.full((parts[0].shape[0], len(self.filters)), -np.log(len(self.filters)))
        return np.concatenate(parts + [logp], axis=1)

    def update(self, state: np.ndarray, torque: np.ndarray, readings: np.ndarray) -> np.ndarray:
        """New bank states after a step (see `SensorKalmanFilter.update`)."""
        parts, logp = self._parts(np.asarray(state, dtype=np.float64))
        new, logp = [], np.array(logp, dtype=np.float64)
        for j, (f, part) in enumerate(zip(self.filters, parts)):
            corrected, nu = f.correct(part, torque, readings)
            new.append(corrected)
            logp[:, j] -= 0.5 * (np.einsum("bi,ij,bj->b", nu, self._inv[j], nu) + self._logdet[j])
        logp -= _logsumexp(logp)
        logp = np.maximum(logp, np.log(self.floor))
        logp -= _logsumexp(logp)
        return np.concatenate(new + [logp], axis=1)

    def probabilities(self, state: np.ndarray) -> np.ndarray:
        """Each plant's probability (B, J)."""
        return np.exp(self._parts(np.asarray(state, dtype=np.float64))[1])

    def estimate(self, state: np.ndarray) -> np.ndarray:
        """x̂_k (B, S): the probability-weighted mean of the filters' estimates."""
        parts, _ = self._parts(np.asarray(state, dtype=np.float64))
        p = self.probabilities(state)
        return sum(p[:, j:j + 1] * f.estimate(part) for j, (f, part) in enumerate(zip(self.filters, parts)))


def _logsumexp(logp: np.ndarray) -> np.ndarray:
    top = logp.max(axis=1, keepdims=True)
    return top + np.log(np.exp(logp - top).sum(axis=1, keepdims=True))
