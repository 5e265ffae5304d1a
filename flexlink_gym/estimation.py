"""State estimation from the sensor observation: the Kalman filter of the `lqg` baseline,
`PayloadIdentifyingFilter` for a link whose tip payload is unknown (the payload read off the root
strain at rest, optionally refined by every later reading, then the Kalman filter of that plant; see its
docstring), and `MultipleModelFilter`,
a bank of those filters over the damping ratio, weighed by the likelihood of their innovations.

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

import copy
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm, solve_discrete_are

from . import sensors as sensor_model
from .defaults import CONTROL_DT, SIM_DT
from .physics import core
from .physics.checks import check_real
from .physics.link import FlexibleLink, LinkFamily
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
        self.innovation_cov = self.C @ P @ self.C.T + self.R  # (M, M) steady-state covariance of the innovations
        self._inv_innovation_cov = np.linalg.inv(self.innovation_cov)
        self._inv_payload_cov = np.linalg.inv(self.innovation_cov[1:, 1:])  # of the readings after the encoder
        self.K = P @ self.C.T @ self._inv_innovation_cov  # (S, M) Kalman gain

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

    def initial_state(self, theta0, readings=None) -> np.ndarray:
        """Filter states (B, S + d) at rest in static equilibrium at θ0 (B,) [rad], held (`readings`: unused)."""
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

    def on_rows(self, coef: np.ndarray, link: FlexibleLink | None = None) -> "SensorKalmanFilter":
        """This filter's gain on another model: `coef` the core's coefficient rows (one per state row, or one),
        `link` the link whose rest `initial_state` starts at (this filter's by default)."""
        view = copy.copy(self)
        view.coef = coef
        view.link = self.link if link is None else link
        return view

    def update(self, state: np.ndarray, torque: np.ndarray, readings: np.ndarray) -> np.ndarray:
        """New filter states after a step: `torque` (B,) [N·m] was applied since the last update and
        `readings` (B, M) are the sensor entries of the observation that followed."""
        return self.correct(state, torque, readings)[0]

    def correct(self, state: np.ndarray, torque: np.ndarray, readings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(new filter states (B, S + d), innovations (B, M): the readings less their prediction) of `update`."""
        x, history = self._predict(state, torque)
        innovation = np.asarray(readings, np.float64) - self.measure(x, history[:, 0])
        return self._corrected(x, history, innovation), innovation

    def correct_payload(self, state: np.ndarray, torque: np.ndarray, readings: np.ndarray, sensitivity: np.ndarray,
                        perturbed: "SensorKalmanFilter", step: float):
        """`correct`, with the sensitivity ψ = ∂x̂_{k−d}/∂m_p (B, S) of the estimate to the payload carried along:
        (new filter states, innovations ν (B, M), new ψ, score gᵀΣ⁻¹ν (B,), information gᵀΣ⁻¹g (B,)), where
        g = ∂ŷ/∂m_p is the sensitivity of the predicted readings and Σ the innovations' covariance, both over the
        readings after the encoder (the strain, and the accelerometer when fitted). The encoder is left out: its
        quantisation error is a deterministic function of the angle, constant at rest, not the white noise the
        filter assumes, and read as payload it biased the estimate. `perturbed` is the filter of the payload
        `step` [kg] heavier; the derivatives are its prediction from x̂ + step·ψ less this one's, over step. The
        gain's own dependence on m_p is neglected (recursive prediction-error identification)."""
        x, history = self._predict(state, torque)
        shifted = np.array(state, dtype=np.float64)
        shifted[:, :self.state_size] += step * np.asarray(sensitivity, np.float64)
        x_up, _ = perturbed._predict(shifted, torque)
        tau = history[:, 0]
        predicted = self.measure(x, tau)
        g = (perturbed.measure(x_up, tau) - predicted) / step
        innovation = np.asarray(readings, np.float64) - predicted
        new_sensitivity = (x_up - x) / step - g @ self.K.T
        g, nu = g[:, 1:], innovation[:, 1:]  # the encoder left out (see the docstring)
        weighted = g @ self._inv_payload_cov
        return (self._corrected(x, history, innovation), innovation, new_sensitivity,
                np.einsum("bi,bi->b", weighted, nu), np.einsum("bi,bi->b", weighted, g))

    def _predict(self, state: np.ndarray, torque: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x_{k−d} predicted from the filter state (B, S), the torques τ_{k−d}..τ_k (B, d + 1))."""
        S = self.state_size
        state = np.asarray(state, dtype=np.float64)
        history = np.concatenate([state[:, S:], np.asarray(torque, np.float64).reshape(-1, 1)], axis=1)
        x = np.array(state[:, :S], dtype=np.float64, order="C")
        core.step_inplace(x, np.ascontiguousarray(history[:, 0]), self.control_dt, self.substeps, self.coef)
        return x, history

    def _corrected(self, x: np.ndarray, history: np.ndarray, innovation: np.ndarray) -> np.ndarray:
        """The filter states (B, S + d): x corrected by the gain, then the torques applied since."""
        return np.concatenate([x + innovation @ self.K.T, history[:, 1:]], axis=1)

    @property
    def sensitivity_size(self) -> int:
        """Entries of the payload sensitivity ψ of one row (`correct_payload`): S."""
        return self.state_size


class MultipleModelFilter:
    """A bank of `SensorKalmanFilter`s of one link at several modal damping ratios ξ_j, run on the
    same readings (multiple-model adaptive estimation). Each filter's weight is the Gaussian
    likelihood of its innovations ν (covariance Σ = C P Cᵀ + R of its steady state), accumulated
    over the episode: the posterior p_j ∝ w_j·exp(−½ νᵀ Σ_j⁻¹ ν − ½ log det Σ_j), then
    w_j = floor + (1 − J·floor)·p_j, so that no model is lost for good and a model can win back
    its weight. The estimate is the weighted mean of the bank's.

    `params`: the link (payload included); its damping ratio is replaced by each of `damping_ratios`.
    The same interface as `SensorKalmanFilter`; a state row is [log w_1..log w_J, then the J
    filters' states (S + d each)].
    """

    def __init__(self, params: LinkParams | dict | None, target: float, damping_ratios,
                 sensors: sensor_model.SensorSettings | dict | None = None, control_dt: float = CONTROL_DT,
                 sim_dt: float = SIM_DT, noise: KalmanNoise = KalmanNoise(), floor: float = 1e-3):
        ratios = tuple(float(check_real("damping_ratios", xi, 0.0, 1.0, high_open=True)) for xi in damping_ratios)
        if len(ratios) < 2 or len(set(ratios)) != len(ratios):
            raise ValueError(f"damping_ratios={damping_ratios!r} is invalid: expected two or more distinct values "
                             "in [0, 1)")
        self.damping_ratios = ratios
        self.floor = check_real("floor", floor, 0.0, 1.0 / len(ratios), low_open=True, high_open=True)
        params = LinkParams.coerce(params)
        self.filters = [SensorKalmanFilter(params.replace(damping_ratio=xi), target, sensors, control_dt, sim_dt, noise)
                        for xi in ratios]
        first = self.filters[0]
        self.state_size, self.delay, self.target = first.state_size, first.delay, first.target
        self._row = first.memory_size  # entries of one filter's state
        self.memory_size = len(ratios) * (1 + self._row)
        self._log_det = [float(np.linalg.slogdet(kf.innovation_cov)[1]) for kf in self.filters]

    def _split(self, state: np.ndarray, j: int) -> np.ndarray:
        J = len(self.filters)
        return state[:, J + j * self._row:J + (j + 1) * self._row]

    def weights(self, state: np.ndarray) -> np.ndarray:
        """The models' weights (B, J), summing to 1."""
        w = np.exp(np.asarray(state, np.float64)[:, :len(self.filters)])
        return w / w.sum(axis=1, keepdims=True)

    def initial_state(self, theta0, readings=None) -> np.ndarray:
        """States (B, memory_size) at rest at θ0 (B,) [rad], every model weighted alike."""
        theta0 = np.atleast_1d(np.asarray(theta0, np.float64))
        J = len(self.filters)
        out = np.empty((theta0.size, self.memory_size))
        out[:, :J] = -np.log(J)
        for j, kf in enumerate(self.filters):
            self._split(out, j)[:] = kf.initial_state(theta0, readings)
        return out

    def update(self, state: np.ndarray, torque: np.ndarray, readings: np.ndarray) -> np.ndarray:
        """New states after a step: every filter corrected, the weights by its innovation's likelihood."""
        return self.correct(state, torque, readings)[0]

    def correct(self, state: np.ndarray, torque: np.ndarray, readings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(new states, innovations (B, M): the bank's, weighted by the new weights) of `update`."""
        state = np.array(state, dtype=np.float64)
        innovations = []
        for j, kf in enumerate(self.filters):
            new, nu = kf.correct(self._split(state, j), torque, readings)
            self._split(state, j)[:] = new
            innovations.append(nu)
        w = self._reweigh(state, innovations)
        return state, sum(w[:, j:j + 1] * nu for j, nu in enumerate(innovations))

    def correct_payload(self, state: np.ndarray, torque: np.ndarray, readings: np.ndarray, sensitivity: np.ndarray,
                        perturbed: "MultipleModelFilter", step: float):
        """`SensorKalmanFilter.correct_payload` of each filter (ψ (B, J·S): the filters' sensitivities in turn),
        the innovations, score and information the weighted means of the filters' by the new weights."""
        state = np.array(state, dtype=np.float64)
        S = self.state_size
        sensitivity = np.array(sensitivity, dtype=np.float64)
        innovations, scores, infos = [], [], []
        for j, (kf, up) in enumerate(zip(self.filters, perturbed.filters)):
            new, nu, sensitivity[:, j * S:(j + 1) * S], score, info = kf.correct_payload(
                self._split(state, j), torque, readings, sensitivity[:, j * S:(j + 1) * S], up, step)
            self._split(state, j)[:] = new
            innovations.append(nu)
            scores.append(score)
            infos.append(info)
        w = self._reweigh(state, innovations)
        return (state, sum(w[:, j:j + 1] * nu for j, nu in enumerate(innovations)), sensitivity,
                sum(w[:, j] * v for j, v in enumerate(scores)),
                sum(w[:, j] * v for j, v in enumerate(infos)))

    def _reweigh(self, state: np.ndarray, innovations: list) -> np.ndarray:
        """Weigh the models in `state` (in place) by the likelihood of their innovations; the new weights (B, J)."""
        J = len(self.filters)
        log_w = state[:, :J]
        for j, (kf, nu) in enumerate(zip(self.filters, innovations)):
            log_w[:, j] -= 0.5 * (np.einsum("bi,ij,bj->b", nu, kf._inv_innovation_cov, nu) + self._log_det[j])
        posterior = np.exp(log_w - log_w.max(axis=1, keepdims=True))
        posterior /= posterior.sum(axis=1, keepdims=True)
        state[:, :J] = np.log(self.floor + (1.0 - J * self.floor) * posterior)
        return self.weights(state)

    @property
    def sensitivity_size(self) -> int:
        """Entries of the payload sensitivities of one row: J·S."""
        return len(self.filters) * self.state_size

    def on_rows(self, coefs: list, link: FlexibleLink | None = None) -> "MultipleModelFilter":
        """The bank on other models: `coefs` the coefficient rows of each filter in turn
        (`SensorKalmanFilter.on_rows`)."""
        view = copy.copy(self)
        view.filters = [kf.on_rows(coef, link) for kf, coef in zip(self.filters, coefs)]
        return view

    def estimate(self, state: np.ndarray) -> np.ndarray:
        """x̂_k (B, S): the weighted mean of the bank's estimates."""
        state = np.asarray(state, dtype=np.float64)
        w = self.weights(state)
        return sum(w[:, j:j + 1] * kf.estimate(self._split(state, j)) for j, kf in enumerate(self.filters))


class PayloadIdentifyingFilter:
    """The Kalman filter of a link whose tip payload m_p is unknown: m_p is identified from the first
    readings of an episode, then the `SensorKalmanFilter` of the plant with that payload runs: its model that
    plant's, its gain that of the payload rounded to `resolution` (10 g, over which the gain changes by 0.4 %).

    Identification: an episode starts at rest in static equilibrium at θ0, where the root strain is
    ε_s(m_p, θ0) = (h/2)·φ''(x_g)·cos θ0·q_s(m_p), the static modal coordinates q_s under the link's
    weight and the payload's. The reading is inverted by the secant through m_p = 0 and
    `max_payload`, then one secant step from that estimate, clipped to [0, max_payload].
    With the default sensors the 1 µε noise resolves about 3.6 g (0.0025 of the link's mass) at θ0 = 0.
    The gauge must feel the weight: near a vertical link (|cos θ0| < `MIN_COS`) the payload is not
    identified and the filter of `params` (payload 0) runs. A strain bias is taken as calibrated
    (the env's `strain_bias` shifts the estimate by bias / (∂ε_s/∂m_p)).

    With `refine_payload`, every later reading refines m̂_p, in motion as at rest, by recursive
    prediction-error identification: the filter carries ψ = ∂x̂/∂m_p, the sensitivity of its estimate to the
    payload (`SensorKalmanFilter.correct_payload`), and with g = ∂ŷ/∂m_p the sensitivity of the predicted
    readings and ν the innovations (covariance Σ), over the readings after the encoder (its
    quantisation error is no white noise), m̂_p += gᵀΣ⁻¹ν / I, I += gᵀΣ⁻¹g. I starts at the first
    reading's information (∂ε_s/∂m_p)²/R_ε (0 if it was not identified) and ψ at ∂x_s/∂m_p, the static
    state's. Readings in motion inform it too: the root strain under the hub's acceleration bends with
    the payload's inertia. The derivatives are finite differences over `SENSITIVITY_STEP`, and
    the filter follows m̂_p.

    `params` is the link without its payload, with the damping the filters assume; with
    `damping_ratios` the damping is not assumed but weighed by a `MultipleModelFilter` over those
    ratios, on the identified payload. The same
    interface as `SensorKalmanFilter` (`initial_state(θ0, readings)`, `update`, `estimate`,
    `memory_size`); a state row is [m̂_p [kg], I [kg⁻²], ψ (`sensitivity_size` of that filter), then that
    filter's state].
    """

    MIN_COS = 0.05  # [-]: |cos θ| below which the gauge does not feel the weight enough to read the payload
    SENSITIVITY_STEP = 5e-3  # [kg]: the payload step of the finite-difference sensitivities

    def __init__(self, params: LinkParams | dict | None, target: float,
                 sensors: sensor_model.SensorSettings | dict | None = None, control_dt: float = CONTROL_DT,
                 sim_dt: float = SIM_DT, noise: KalmanNoise = KalmanNoise(), max_payload: float | None = None,
                 resolution: float = 0.01, damping_ratios=None, refine_payload: bool = False):
        self.params = LinkParams.coerce(params).replace(payload_mass=0.0)
        self.damping_ratios = None if damping_ratios is None else tuple(damping_ratios)
        self.sensors = sensor_model.SensorSettings.coerce(sensors)
        self.target = check_real("target", target, unit="rad")
        self.control_dt, self.sim_dt, self.noise = control_dt, sim_dt, noise
        default = 2.0 * self.params.link_mass  # [kg]: twice the link's mass
        self.max_payload = check_real("max_payload", default if max_payload is None else max_payload, 0.0,
                                      low_open=True, unit="kg")
        self.resolution = check_real("resolution", resolution, 0.0, low_open=True, unit="kg")  # the gains' grid
        if not isinstance(refine_payload, (bool, np.bool_)):
            raise ValueError(f"refine_payload={refine_payload!r} is invalid: expected True or False")
        self.refine_payload = bool(refine_payload)
        self._filters: dict[float, SensorKalmanFilter] = {}
        self._family = LinkFamily(self.params)  # the model's coefficient rows at any payload
        n = self.params.n_modes
        self._model_damping = (np.array([np.full(n, xi) for xi in self.damping_ratios]) if self.damping_ratios
                               else np.broadcast_to(np.asarray(self.params.damping_ratios(), np.float64), (1, n)))
        self._rows_memo: dict[bytes, list] = {}
        nominal = self.filter_for(0.0)
        self.state_size, self.delay = nominal.state_size, nominal.delay
        self.sensitivity_size = nominal.sensitivity_size
        self.memory_size = 2 + self.sensitivity_size + nominal.memory_size
        self._slope = self.static_strain(1.0, 0.0) - self.static_strain(0.0, 0.0)  # ∂ε_s/∂m_p at θ = 0 [1/kg]
        first = nominal.filters[0] if isinstance(nominal, MultipleModelFilter) else nominal
        self._strain_variance = float(first.R[1, 1])  # R_ε of a reading at rest

    def filter_for(self, payload_mass: float) -> SensorKalmanFilter | MultipleModelFilter:
        """The filter of the link with `payload_mass` [kg] rounded to `resolution` (cached): with
        `damping_ratios` the `MultipleModelFilter` over them. Its gain serves every payload that rounds to it
        (over 10 g the gain changes by 0.4 %); `on_payload` gives it the model of the payload itself."""
        key = self._key(payload_mass)
        if key not in self._filters:
            params = self.params.replace(payload_mass=key)
            args = (self.sensors, self.control_dt, self.sim_dt, self.noise)
            self._filters[key] = (SensorKalmanFilter(params, self.target, *args) if self.damping_ratios is None
                                  else MultipleModelFilter(params, self.target, self.damping_ratios, *args))
        return self._filters[key]

    def _key(self, payload_mass) -> float:
        return round(round(float(payload_mass) / self.resolution) * self.resolution, 12)

    def prepare(self, low: float = 0.0, high: float | None = None) -> int:
        """Build the filters of every `resolution` cell of the payloads [low, high] [kg] (high: `max_payload`) now, so
        that no step of a run builds one (the first step into a new cell otherwise solves a Riccati equation for each
        filter of the bank). Returns how many cells were built."""
        high = self.max_payload if high is None else high
        check_real("low", low, 0.0, self.max_payload, unit="kg")
        check_real("high", high, low, self.max_payload, unit="kg")
        cells = range(round(low / self.resolution), round(high / self.resolution) + 1)
        built = [key for key in (self._key(i * self.resolution) for i in cells) if key not in self._filters]
        for key in built:
            self.filter_for(key)
        return len(built)

    def on_payload(self, payload_mass, link: FlexibleLink | None = None) -> SensorKalmanFilter | MultipleModelFilter:
        """The filter of `payload_mass` (B,) [kg] rounded to `resolution`, on the model of each row's payload
        itself (`LinkFamily` rows: no quadrature); `link` the link whose rest it starts at."""
        masses = np.atleast_1d(np.asarray(payload_mass, np.float64))
        return self.filter_for(float(masses[0])).on_rows(self._model_rows(masses), link)

    def _model_rows(self, masses: np.ndarray):
        """The core's coefficient rows (B, P) of the payloads `masses` (B,) [kg]: one array, or with `damping_ratios`
        a list of one per filter of the bank."""
        key = masses.tobytes()
        if key not in self._rows_memo:  # the last few payloads' rows: the next `update` reuses `estimate`'s
            if len(self._rows_memo) >= 8:
                self._rows_memo.pop(next(iter(self._rows_memo)))
            B, damping = masses.size, self._model_damping
            rows = self._family.rows(self.params.hub_inertia, np.tile(masses, len(damping)),
                                     np.repeat(damping, B, axis=0))  # every model's rows in one call
            self._rows_memo[key] = [rows[j * B:(j + 1) * B] for j in range(len(damping))]
        rows = self._rows_memo[key]
        return rows[0] if self.damping_ratios is None else rows

    def static_strain(self, payload_mass: float, theta0: float) -> float:
        """ε_s: the noiseless root strain reading [-] at rest at θ0 [rad] with `payload_mass` [kg]."""
        link = FlexibleLink(self.params.replace(payload_mass=float(payload_mass)))
        x = link.static_state(float(theta0))
        gains = sensor_model.strain_gains(link, self.sensors.gauge_position)[None, :]
        scfg = sensor_model.sensor_cfg(self.sensors, self.params.length, self.params.gravity, self.control_dt)
        return float(sensor_model.measure(x, link.holding_torque(float(theta0)), link.coef, gains, scfg)[0, 1])

    def static_sensitivity(self, payload_mass: float, theta0: float) -> np.ndarray:
        """∂x_s/∂m_p (S,): the static state's at θ0 [rad], over SENSITIVITY_STEP above `payload_mass` [kg]."""
        step = self.SENSITIVITY_STEP
        rest = [FlexibleLink(self.params.replace(payload_mass=float(m))).static_state(float(theta0))
                for m in (payload_mass, payload_mass + step)]
        return (rest[1] - rest[0]) / step

    def identify(self, theta0, strain) -> np.ndarray:
        """m̂_p (B,) [kg] from the root strain readings (B,) at rest at θ0 (B,) [rad]; see the class docstring."""
        theta0, strain = np.atleast_1d(np.asarray(theta0, np.float64)), np.atleast_1d(np.asarray(strain, np.float64))
        out = np.zeros(theta0.size)
        top = self.max_payload
        for b, (th, eps) in enumerate(zip(theta0, strain)):
            if abs(np.cos(th)) < self.MIN_COS:
                continue
            e0, e1 = self.static_strain(0.0, th), self.static_strain(top, th)
            slope = (e1 - e0) / top
            m = float(np.clip((eps - e0) / slope, 0.0, top))
            m = float(np.clip(m + (eps - self.static_strain(m, th)) / slope, 0.0, top))
            out[b] = m
        return out

    def _groups(self, state: np.ndarray):
        """(rows, the filter of their payloads) for each group of rows whose payloads round alike."""
        keys = np.array([self._key(m) for m in state[:, 0]])
        for key in np.unique(keys):
            rows = np.flatnonzero(keys == key)
            yield rows, self.on_payload(state[rows, 0])

    def initial_state(self, theta0, readings=None) -> np.ndarray:
        """States (B, memory_size) at rest at θ0 (B,), the payload identified from `readings` (B, M)."""
        theta0 = np.atleast_1d(np.asarray(theta0, np.float64))
        if readings is None:
            raise ValueError("readings=None is invalid: the payload is identified from the first readings (B, M)")
        masses = self.identify(theta0, np.asarray(readings, np.float64)[:, 1])
        P = self.sensitivity_size
        out = np.empty((theta0.size, self.memory_size))
        for b, (m, th) in enumerate(zip(masses, theta0)):
            kf = self.on_payload(m, FlexibleLink(self.params.replace(payload_mass=float(m))))
            seen = abs(np.cos(th)) >= self.MIN_COS
            out[b, 0] = m
            out[b, 1] = (self._slope * np.cos(th)) ** 2 / self._strain_variance if seen else 0.0
            out[b, 2:2 + P] = np.tile(self.static_sensitivity(m, th), P // self.state_size)
            out[b, 2 + P:] = kf.initial_state(theta0[b:b + 1])[0]
        return out

    def update(self, state: np.ndarray, torque: np.ndarray, readings: np.ndarray) -> np.ndarray:
        """New states after a step (see `SensorKalmanFilter.update`), each row by its payload's filter."""
        state = np.array(state, dtype=np.float64)
        torque, readings = np.asarray(torque, np.float64).ravel(), np.asarray(readings, np.float64)
        P = self.sensitivity_size
        for rows, kf in self._groups(state):
            if not self.refine_payload:
                state[rows, 2 + P:] = kf.update(state[rows, 2 + P:], torque[rows], readings[rows])
                continue
            step = self.SENSITIVITY_STEP
            heavier = kf.on_rows(self._model_rows(state[rows, 0] + step))  # the same gain
            new, _, sensitivity, score, info = kf.correct_payload(
                state[rows, 2 + P:], torque[rows], readings[rows], state[rows, 2:2 + P], heavier, step)
            total = state[rows, 1] + info
            change = np.divide(score, total, out=np.zeros_like(total), where=total > 0)
            state[rows, 2 + P:], state[rows, 2:2 + P], state[rows, 1] = new, sensitivity, total
            state[rows, 0] = np.clip(state[rows, 0] + change, 0.0, self.max_payload)
        return state

    def estimate(self, state: np.ndarray) -> np.ndarray:
        """x̂_k (B, S) of the states, each by its payload's filter."""
        state = np.asarray(state, dtype=np.float64)
        out = np.empty((state.shape[0], self.state_size))
        for rows, kf in self._groups(state):
            out[rows] = kf.estimate(state[rows, 2 + self.sensitivity_size:])
        return out
