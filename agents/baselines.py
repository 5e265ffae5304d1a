"""Baseline controllers for FlexLink-v0 with Stable-Baselines3's `predict()` interface.

Every policy here takes FlexLink-v0 observations, one (D,) or a batch (N, D), laid out as

    [θ, a_1..a_n, θ̇, ȧ_1..ȧ_n, target, theta0, time, previous_torque]     (D = 2 + 2n + 4, SI units)

(`flexlink_gym.task.ObservationLayout` names the indices; the policies read θ, θ̇, a, ȧ, target,
theta0 and time through it and ignore previous_torque)

and returns `(actions, state)` with actions the hub torque [N·m], shape (N, 1) (or (1,) for a
single observation), clipped to ±max_torque, so `evaluate_policy` and the project's evaluation
treat them exactly like a PPO model.

- `OpenLoopPolicy` plays a torque profile of `flexlink_gym.profiles` for the manoeuvre in the
  observation (θ0, target): for the control step starting at time t it outputs the step average
  `profile.average(t, t + control_dt)`, the exact zero-order-hold equivalent of the profile's
  J0·θ̈_R part. The time in the observation (float32) is snapped to the control grid first.
  Profiles are cached per (θ0, target).
- `LQRPolicy` applies `flexlink_gym.lqr.LQRController` about the target (cached per target).
- `PlanPolicy` plays an open-loop torque plan of `flexlink_gym.optimal` for the manoeuvre in the
  observation, one torque per control step, and hands over to a feedback policy (the LQR) when
  the plan ends: `time_optimal` (the shortest rest-to-rest move under the torque limit, then the
  LQR holds the target) and `optimal` (the `min_cost` plan: the open-loop optimum of the env's
  own return over one episode). Plans are cached per (θ0, target).

- `LQGPolicy` (`lqg`, in SENSOR_BASELINES) reads the sensor observation instead: the LQR on the
  estimate of a Kalman filter (`flexlink_gym.estimation`), its filter state threaded as SB3's
  recurrent state.
- `NMPCPolicy` runs `flexlink_gym.nmpc.NMPCController` (receding-horizon control on the nominal
  model, warm-started from its previous solution; `disturbance_observer=True` for offset-free
  tracking of an unknown load), one controller per row of the batch, reset at `episode_start`.
- `LQIPolicy`, `AdaptiveLQRPolicy` (policies with memory) and `OracleLQRPolicy` apply the laws of
  `flexlink_gym.payload_control` for an unknown payload: `lqi` (nominal design with an integral
  of the angle error), `adaptive_lqr` (payload estimated from the observations, gain scheduled
  on it) and `oracle_lqr` (the LQR of the true plant: it knows the payload; a reference, never
  the row to beat). Their `state` is the per-row memory (N, memory_size), started on the rows
  with `episode_start` (or when `state` is None) and returned for the caller to thread back.

`make_baselines(params, true_params=...)` builds the baselines of the evaluation by name
(BASELINE_NAMES): every one designed on `params` (the nominal link) except `oracle_lqr`, which is
designed on `true_params` (the plant it runs on); `lqg` (in SENSOR_BASELINES) must be run on
FlexLink-v0 made with `observation="sensors"` and the default sensor settings.
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from typing import Callable

import numpy as np

from flexlink_gym.defaults import CONTROL_DT, MAX_TORQUE, SIM_DT
from flexlink_gym.lqr import LQRController, LQRWeights
from flexlink_gym.payload_control import (LQI_WEIGHTS, PAYLOAD_LQR_WEIGHTS, AdaptiveLQRController, LQIController,
                                          LQISettings, PayloadEstimator, RLSSettings)
from flexlink_gym.physics.checks import check_real
from flexlink_gym.physics.params import LinkParams
from flexlink_gym.profiles import OPEN_LOOP, TorqueProfile, make_profile
from flexlink_gym.task import ObservationLayout

PLAN_NAMES = ("time_optimal", "optimal")
#: the payload baselines: lqi and adaptive_lqr know the nominal link, oracle_lqr the true plant
PAYLOAD_NAMES = ("lqi", "adaptive_lqr", "oracle_lqr")
BASELINE_NAMES = OPEN_LOOP + ("lqr",) + PAYLOAD_NAMES + PLAN_NAMES + ("nmpc", "lqg")
#: baselines with memory (SB3's recurrent protocol: they return a state to thread back)
MEMORY_NAMES = ("lqi", "adaptive_lqr", "lqg")


def _batch(obs, n_modes: int | None) -> tuple[np.ndarray, bool, ObservationLayout]:
    obs = np.asarray(obs, dtype=np.float64)
    single = obs.ndim == 1
    obs2 = obs[None, :] if single else obs
    if obs2.ndim != 2:
        raise ValueError(f"obs has shape {obs.shape}: expected (D,) or (N, D)")
    lay = ObservationLayout.from_size(obs2.shape[1])
    if n_modes is not None and lay.n != n_modes:
        raise ValueError(f"obs has {obs2.shape[1]} entries per row: expected {ObservationLayout(n_modes).size} "
                         "([θ, a_1..a_n, θ̇, ȧ_1..ȧ_n, target, theta0, time, previous_torque])")
    if not np.all(np.isfinite(obs2)):
        raise ValueError("obs has non-finite entries: expected finite observations")
    return obs2, single, lay


class _Policy(ABC):
    """Shared `predict` plumbing: subclasses give `_torques(obs2, n) -> (N,)`."""

    n_modes: int | None = None
    max_torque: float = MAX_TORQUE

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        obs2, single, lay = _batch(obs, self.n_modes)
        u = np.clip(self._torques(obs2, lay), -self.max_torque, self.max_torque).astype(np.float32)[:, None]
        return (u[0] if single else u), state

    @abstractmethod
    def _torques(self, obs2: np.ndarray, lay: ObservationLayout) -> np.ndarray:
        """Torques [N·m] (N,) for observations obs2 (N, lay.size) of an n-mode link."""


class OpenLoopPolicy(_Policy):
    """Plays `profile_factory(theta0, target)` open loop; see the module docstring.

    profile_factory: (θ0 [rad], target [rad]) -> TorqueProfile (anything with `average(t0, t1)`).
    """

    def __init__(self, profile_factory: Callable[[float, float], TorqueProfile], control_dt: float = CONTROL_DT,
                 max_torque: float = MAX_TORQUE, n_modes: int | None = None):
        check_real("control_dt", control_dt, 0.0, low_open=True, unit="s")
        check_real("max_torque", max_torque, 0.0, low_open=True, unit="N·m")
        self.profile_factory, self.control_dt, self.max_torque, self.n_modes = (
            profile_factory, float(control_dt), float(max_torque), n_modes)
        self._cache: dict[tuple[float, float], TorqueProfile] = {}

    def profile(self, theta0: float, target: float) -> TorqueProfile:
        key = (float(theta0), float(target))
        if key not in self._cache:
            self._cache[key] = self.profile_factory(*key)
        return self._cache[key]

    def _torques(self, obs2: np.ndarray, lay: ObservationLayout) -> np.ndarray:
        target, theta0 = obs2[:, lay.target], obs2[:, lay.theta0]
        t = np.round(obs2[:, lay.time] / self.control_dt) * self.control_dt  # float32 time snapped to the grid
        out = np.empty(obs2.shape[0])
        pairs, inverse = np.unique(np.stack([theta0, target], 1), axis=0, return_inverse=True)
        for k, (th0, tf) in enumerate(pairs):
            rows = inverse.ravel() == k
            out[rows] = self.profile(th0, tf).average(t[rows], t[rows] + self.control_dt)
        return out


class LQRPolicy(_Policy):
    """u = τ_eq − K(x − x_eq) about the target in the observation, clipped; one gain per target."""

    def __init__(self, params: LinkParams | dict | None = None, max_torque: float = MAX_TORQUE,
                 weights: LQRWeights = LQRWeights()):
        self.params = LinkParams.coerce(params)
        check_real("max_torque", max_torque, 0.0, low_open=True, unit="N·m")
        self.max_torque, self.weights, self.n_modes = float(max_torque), weights, self.params.n_modes
        self._cache: dict[float, LQRController] = {}

    def controller(self, target: float) -> LQRController:
        key = float(target)
        if key not in self._cache:
            self._cache[key] = LQRController(self.params, key, self.weights, self.max_torque)
        return self._cache[key]

    def _torques(self, obs2: np.ndarray, lay: ObservationLayout) -> np.ndarray:
        x, target = obs2[:, lay.state], obs2[:, lay.target]
        out = np.empty(obs2.shape[0])
        targets, inverse = np.unique(target, return_inverse=True)
        for k, tf in enumerate(targets):
            rows = inverse.ravel() == k
            out[rows] = self.controller(tf)(x[rows])
        return out


#: models in the damping bank of a run driven from the sensors whose damping was randomised (`damping_bank`)
DAMPING_BANK_SIZE = 4


def damping_bank(damping_range, size: int = DAMPING_BANK_SIZE) -> tuple[float, ...]:
    """`size` damping ratios evenly over damping_range (low, high) for `estimation.MultipleModelFilter`:
    (0, 0.03) gives (0, 0.01, 0.02, 0.03)."""
    low, high = (float(v) for v in damping_range)
    return tuple(round(float(xi), 12) for xi in np.linspace(low, high, size))


class EstimatedStatePolicy:
    """A full-state policy on the sensor observation: `policy` (SB3's `predict` on the state layout
    `task.ObservationLayout`, e.g. `agents.load_policy` of a full-state run or `LQRPolicy`) is fed
    the estimate x̂ of `flexlink_gym.estimation.SensorKalmanFilter` (one filter and gain per
    target, designed on `params`) in place of [θ, a, θ̇, ȧ], with the sensor observation's task
    features (target, θ0, time, τ_prev) after it: certainty equivalence. With `identify_payload` (a link
    whose payload is unknown) the filter is `estimation.PayloadIdentifyingFilter` on `params`: the
    payload is identified from the static root strain of each episode's first observation (with
    `refine_payload`, refined by every later reading, in motion as at rest), and with
    `damping_ratios` too the damping is weighed online by a bank of filters over those ratios
    (`estimation.MultipleModelFilter`). With `payload_range` (low, high) [kg] each target's identifying filter
    builds the gains of those payloads when it is made (`PayloadIdentifyingFilter.prepare`, about 1 s for the
    73 cells of 0–0.72 kg with a bank of four), so that no step of a move solves a Riccati equation;
    `prepare(targets)` makes the filters of known targets ahead of a run.

    FlexLink-v0 must be made with `observation="sensors", sensors=sensors`. The recurrent state
    (SB3's protocol) is the filter state, an array (N, kalman_filter(target).memory_size), or the pair (filter
    state, `policy`'s state) when `policy` has memory (`has_memory`). Rows with `episode_start`
    (or every row when `state` is None) start at rest at the θ0 of their observation, the others
    are corrected with the readings and τ_prev of theirs.
    """

    def __init__(self, policy, params: LinkParams | dict | None = None, sensors=None,
                 control_dt: float = CONTROL_DT, sim_dt: float = SIM_DT, noise=None, identify_payload: bool = False,
                 damping_ratios=None, refine_payload: bool = False, payload_range=None):
        from flexlink_gym.estimation import KalmanNoise
        from flexlink_gym.sensors import SensorLayout, SensorSettings

        if not isinstance(identify_payload, (bool, np.bool_)):
            raise ValueError(f"identify_payload={identify_payload!r} is invalid: expected True or False")
        if damping_ratios is not None and not identify_payload:
            raise ValueError(f"damping_ratios={damping_ratios!r} is invalid without identify_payload=True")
        if not isinstance(refine_payload, (bool, np.bool_)):
            raise ValueError(f"refine_payload={refine_payload!r} is invalid: expected True or False")
        if refine_payload and not identify_payload:
            raise ValueError(f"refine_payload={refine_payload!r} is invalid without identify_payload=True")
        if payload_range is not None and not identify_payload:
            raise ValueError(f"payload_range={payload_range!r} is invalid without identify_payload=True")
        if payload_range is not None:
            if np.ndim(payload_range) != 1 or len(payload_range) != 2:
                raise ValueError(f"payload_range={payload_range!r} is invalid: expected (low, high) [kg]")
            low = check_real("payload_range[0]", payload_range[0], 0.0, unit="kg")
            payload_range = (low, check_real("payload_range[1]", payload_range[1], low, unit="kg"))
        self.payload_range = payload_range
        self.refine_payload = bool(refine_payload)
        self.policy, self.identify_payload = policy, bool(identify_payload)
        self.damping_ratios = None if damping_ratios is None else tuple(damping_ratios)
        self.params, self.sensors = LinkParams.coerce(params), SensorSettings.coerce(sensors)
        self.layout = SensorLayout(self.sensors.accelerometer)
        self.control_dt, self.sim_dt = control_dt, sim_dt
        self.noise = KalmanNoise() if noise is None else noise
        self.has_memory = bool(getattr(policy, "has_memory", False))
        self._filters: dict = {}

    @classmethod
    def for_run(cls, policy, sensors=None) -> "EstimatedStatePolicy":
        """`policy` (a full-state run's, with its training `env_kwargs`) on the filter its training calls for. A run
        whose payload was randomised (payload_mass_range above 0) identifies the payload at rest and refines it
        with every later reading, and weighs `damping_bank(damping_ratio_range)` when its damping was randomised too;
        any other run gets `lqg`'s filter of the run's link."""
        kwargs = dict(getattr(policy, "env_kwargs", None) or {})
        params = LinkParams.coerce(kwargs.get("params"))
        payload, damping = kwargs.get("payload_mass_range"), kwargs.get("damping_ratio_range")
        if payload is None or float(max(payload)) <= 0.0:
            return cls(policy, params, sensors)
        identifying = {"identify_payload": True, "refine_payload": True,
                       "payload_range": (float(min(payload)), float(max(payload)))}
        if damping is None or float(damping[0]) == float(damping[1]):
            params = params if damping is None else params.replace(damping_ratio=float(damping[0]))
            return cls(policy, params, sensors, **identifying)
        return cls(policy, params, sensors, damping_ratios=damping_bank(damping), **identifying)

    @property
    def env_kwargs(self) -> dict:
        """`policy`'s env kwargs (when it has them) with the sensor observation this policy reads."""
        return {**dict(getattr(self.policy, "env_kwargs", None) or {}), "observation": "sensors",
                "sensors": dataclasses.asdict(self.sensors)}

    def kalman_filter(self, target: float):
        """The filter about `target` [rad]: a `SensorKalmanFilter` of `params`, or with `identify_payload` a
        `PayloadIdentifyingFilter` on it."""
        from flexlink_gym.estimation import PayloadIdentifyingFilter, SensorKalmanFilter

        key = float(target)
        if key not in self._filters:
            args = (self.params, key, self.sensors, self.control_dt, self.sim_dt, self.noise)
            if not self.identify_payload:
                self._filters[key] = SensorKalmanFilter(*args)
            else:
                kf = PayloadIdentifyingFilter(*args, damping_ratios=self.damping_ratios,
                                              refine_payload=self.refine_payload)
                if self.payload_range is not None:
                    kf.prepare(min(self.payload_range[0], kf.max_payload), min(self.payload_range[1], kf.max_payload))
                self._filters[key] = kf
        return self._filters[key]

    def prepare(self, targets) -> None:
        """Make the filters of `targets` [rad] now (with `payload_range`, their gains too), ahead of a run; each target
        as the float32 observation carries it, which is the filter's key."""
        for target in np.atleast_1d(np.asarray(targets, dtype=np.float32)):
            self.kalman_filter(np.float64(target))

    def estimate(self, obs2: np.ndarray, state, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(new filter states (N, memory_size), estimates x̂ (N, S)) after the sensor observations obs2 (N, D)."""
        lay = self.layout
        N = obs2.shape[0]
        readings = obs2[:, :len(lay.sensors)]
        target, theta0 = obs2[:, lay.target], obs2[:, lay.theta0]
        new_state, x_hat = None, None
        targets, inverse = np.unique(target, return_inverse=True)
        for k, tf in enumerate(targets):
            rows = np.flatnonzero(inverse.ravel() == k)
            kf = self.kalman_filter(tf)
            if new_state is None:
                new_state, x_hat = np.empty((N, kf.memory_size)), np.empty((N, kf.state_size))
            fresh, going = rows[starts[rows]], rows[~starts[rows]]
            if fresh.size:
                new_state[fresh] = kf.initial_state(theta0[fresh], readings[fresh])
            if going.size:
                new_state[going] = kf.update(np.asarray(state)[going], obs2[going, lay.previous_torque],
                                             readings[going])
            x_hat[rows] = kf.estimate(new_state[rows])
        return new_state, x_hat

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        obs = np.asarray(obs, dtype=np.float64)
        single = obs.ndim == 1
        obs2 = obs[None, :] if single else obs
        lay = self.layout
        if obs2.ndim != 2 or obs2.shape[1] != lay.size:
            raise ValueError(f"obs has shape {obs.shape}: expected ({lay.size},) or (N, {lay.size}) {list(lay.names)}")
        if not np.all(np.isfinite(obs2)):
            raise ValueError("obs has non-finite entries: expected finite observations")
        N = obs2.shape[0]
        filter_state, inner_state = (state if self.has_memory and state is not None else (state, None))
        starts = (np.ones(N, bool) if state is None or episode_start is None
                  else np.asarray(episode_start, bool).ravel())
        filter_state, x_hat = self.estimate(obs2, filter_state, starts)
        state_obs = np.concatenate([x_hat, obs2[:, len(lay.sensors):]], axis=1)  # the state layout, float64
        starts_in = np.asarray(starts) if self.has_memory else episode_start
        u, inner_state = self.policy.predict(state_obs[0] if single else state_obs, inner_state, starts_in,
                                             deterministic)
        return u, ((filter_state, inner_state) if self.has_memory else filter_state)


class LQGPolicy(EstimatedStatePolicy):
    """`lqg`: the LQR of `LQRPolicy` on the estimate of `flexlink_gym.estimation.SensorKalmanFilter`
    (`EstimatedStatePolicy` of an `LQRPolicy`), from the sensor observation
    (`flexlink_gym.sensors.SensorLayout`) of FlexLink-v0 made with `observation="sensors",
    sensors=sensors`; one filter and gain per target. Its state is the filter state (N, 2+2n+delay_steps).
    """

    def __init__(self, params: LinkParams | dict | None = None, sensors=None, max_torque: float = MAX_TORQUE,
                 control_dt: float = CONTROL_DT, sim_dt: float = SIM_DT, noise=None,
                 weights: LQRWeights = LQRWeights()):
        self.lqr = LQRPolicy(params, max_torque, weights)
        self.max_torque = self.lqr.max_torque
        super().__init__(self.lqr, params, sensors, control_dt, sim_dt, noise)


class PlanPolicy(_Policy):
    """Plays `plan_factory(theta0, target)` (torques [N·m], one per control step from t = 0) open
    loop, then `hold` (a feedback policy) once the plan's steps are used up."""

    def __init__(self, plan_factory: Callable[[float, float], np.ndarray], hold: _Policy,
                 control_dt: float = CONTROL_DT, max_torque: float = MAX_TORQUE, n_modes: int | None = None):
        check_real("control_dt", control_dt, 0.0, low_open=True, unit="s")
        check_real("max_torque", max_torque, 0.0, low_open=True, unit="N·m")
        self.plan_factory, self.hold, self.control_dt, self.max_torque, self.n_modes = (
            plan_factory, hold, float(control_dt), float(max_torque), n_modes)
        self._cache: dict[tuple[float, float], np.ndarray] = {}

    def plan(self, theta0: float, target: float) -> np.ndarray:
        key = (float(theta0), float(target))
        if key not in self._cache:
            self._cache[key] = np.asarray(self.plan_factory(*key), dtype=np.float64).ravel()
        return self._cache[key]

    def _torques(self, obs2: np.ndarray, lay: ObservationLayout) -> np.ndarray:
        target, theta0 = obs2[:, lay.target], obs2[:, lay.theta0]
        step = np.round(obs2[:, lay.time] / self.control_dt).astype(np.int64)  # float32 time to the step index
        out = np.empty(obs2.shape[0])
        pairs, inverse = np.unique(np.stack([theta0, target], 1), axis=0, return_inverse=True)
        for k, (th0, tf) in enumerate(pairs):
            rows = np.flatnonzero(inverse.ravel() == k)
            torques = self.plan(th0, tf)
            playing = step[rows] < torques.size
            out[rows[playing]] = torques[step[rows[playing]]]
            if not playing.all():
                rest = rows[~playing]
                out[rest] = self.hold._torques(obs2[rest], lay)
        return out


class NMPCPolicy(_Policy):
    """τ from `flexlink_gym.nmpc.NMPCController` (built from `env_kwargs`, the nominal link, and
    `controller_kwargs`: horizon, disturbance_observer, ...), reading θ, a, θ̇, ȧ, target, theta0 and
    previous_torque through `ObservationLayout`. It has memory (the warm start, the disturbance
    estimate), one controller per batch row: `predict(obs, state, episode_start)` resets a row's
    controller where episode_start is True (and on a row's first call); `reset()` resets all. The
    SB3 `state` is passed through unchanged."""

    def __init__(self, env_kwargs: dict | None = None, **controller_kwargs):
        from flexlink_gym.nmpc import NMPCController

        self.env_kwargs, self.controller_kwargs = dict(env_kwargs or {}), controller_kwargs
        self._controllers: list[NMPCController] = [NMPCController(self.env_kwargs, **controller_kwargs)]
        self.max_torque, self.n_modes = self._controllers[0].max_torque, self._controllers[0].n
        self._episode_start: np.ndarray | None = None

    def reset(self) -> None:
        for c in self._controllers:
            c.reset()

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        self._episode_start = None if episode_start is None else np.asarray(episode_start, dtype=bool).ravel()
        return super().predict(obs, state, episode_start, deterministic)

    def _torques(self, obs2: np.ndarray, lay: ObservationLayout) -> np.ndarray:
        from flexlink_gym.nmpc import NMPCController

        N = obs2.shape[0]
        start = self._episode_start
        if start is not None and start.size not in (1, N):
            raise ValueError(f"episode_start has {start.size} entries: expected {N}, one per observation")
        while len(self._controllers) < N:
            self._controllers.append(NMPCController(self.env_kwargs, **self.controller_kwargs))
        out = np.empty(N)
        for i in range(N):
            c = self._controllers[i]
            if start is not None and bool(start[i if start.size == N else 0]):
                c.reset()
            out[i] = c(obs2[i, lay.state], obs2[i, lay.target], obs2[i, lay.theta0], obs2[i, lay.previous_torque])
        return out


class OracleLQRPolicy(LQRPolicy):
    """`oracle_lqr`: the LQR designed at control_dt on the TRUE plant `true_params` (it knows the payload)."""

    def __init__(self, true_params: LinkParams | dict | None, max_torque: float = MAX_TORQUE,
                 weights: LQRWeights = PAYLOAD_LQR_WEIGHTS, control_dt: float = CONTROL_DT):
        super().__init__(true_params, max_torque, weights)
        self.control_dt = check_real("control_dt", control_dt, 0.0, low_open=True, unit="s")

    def controller(self, target: float) -> LQRController:
        key = float(target)
        if key not in self._cache:
            self._cache[key] = LQRController(self.params, key, self.weights, self.max_torque, self.control_dt)
        return self._cache[key]


class _MemoryPolicy(_Policy):
    """`predict` for a `torque(x, memory)` law of `flexlink_gym.payload_control`, one law per target."""

    memory_size: int

    def __init__(self, params: LinkParams | dict | None, max_torque: float, weights: LQRWeights):
        self.params = LinkParams.coerce(params)
        self.max_torque = check_real("max_torque", max_torque, 0.0, low_open=True, unit="N·m")
        self.weights, self.n_modes = weights, self.params.n_modes
        self._cache: dict = {}

    @abstractmethod
    def _design(self, target: float):
        """The law about `target` [rad]."""

    def controller(self, target: float):
        key = float(target)
        if key not in self._cache:
            self._cache[key] = self._design(key)
        return self._cache[key]

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        obs2, single, lay = _batch(obs, self.n_modes)
        rows = obs2.shape[0]
        fresh = np.ones(rows, dtype=bool) if state is None else np.asarray(
            np.broadcast_to(False if episode_start is None else episode_start, (rows,)), dtype=bool)
        memory = np.zeros((rows, self.memory_size)) if state is None else np.array(state, dtype=np.float64)
        if memory.shape != (rows, self.memory_size):
            raise ValueError(f"state has shape {memory.shape}: expected ({rows}, {self.memory_size}) or None")
        x, target = obs2[:, lay.state], obs2[:, lay.target]
        u = np.empty(rows)
        targets, inverse = np.unique(target, return_inverse=True)
        for k, tf in enumerate(targets):
            sel = np.flatnonzero(inverse.ravel() == k)
            law = self.controller(tf)
            start = sel[fresh[sel]]
            memory[start] = law.initial_memory(start.size)
            u[sel], memory[sel] = law.torque(x[sel], memory[sel])
        u = np.clip(u, -self.max_torque, self.max_torque).astype(np.float32)[:, None]
        return (u[0] if single else u), memory

    def _torques(self, obs2: np.ndarray, lay: ObservationLayout) -> np.ndarray:
        raise TypeError(f"{type(self).__name__} has memory: call predict(obs, state, episode_start)")


class LQIPolicy(_MemoryPolicy):
    """`lqi`: `LQIController` on the nominal link `params`, about the target in the observation."""

    memory_size = LQIController.memory_size

    def __init__(self, params: LinkParams | dict | None = None, max_torque: float = MAX_TORQUE,
                 weights: LQRWeights = LQI_WEIGHTS, settings: LQISettings = LQISettings(),
                 control_dt: float = CONTROL_DT):
        super().__init__(params, max_torque, weights)
        self.settings, self.control_dt = settings, control_dt

    def _design(self, target: float) -> LQIController:
        return LQIController(self.params, target, self.weights, self.settings, self.max_torque, self.control_dt)


class AdaptiveLQRPolicy(_MemoryPolicy):
    """`adaptive_lqr`: `AdaptiveLQRController` on the nominal link `params`; m̂ is `state[:, 0]` [kg]."""

    def __init__(self, params: LinkParams | dict | None = None, max_torque: float = MAX_TORQUE,
                 weights: LQRWeights = PAYLOAD_LQR_WEIGHTS, settings: RLSSettings = RLSSettings(),
                 control_dt: float = CONTROL_DT):
        super().__init__(params, max_torque, weights)
        self.settings = settings
        self.estimator = PayloadEstimator(self.params, settings, control_dt)
        self.memory_size = self.estimator.memory_size

    def _design(self, target: float) -> AdaptiveLQRController:
        return AdaptiveLQRController(self.params, target, self.weights, self.settings, self.max_torque,
                                     self.estimator.control_dt, self.estimator)


#: baselines that read the sensor observation (FlexLink-v0 with observation="sensors"), by name
SENSOR_BASELINES = {"lqg": LQGPolicy}


def make_baselines(params: LinkParams | dict | None = None, max_torque: float = MAX_TORQUE,
                   duration: float = 0.2, control_dt: float = CONTROL_DT,
                   env_kwargs: dict | None = None, true_params: LinkParams | dict | None = None) -> dict[str, _Policy]:
    """The evaluation's baselines by name (BASELINE_NAMES), all designed on `params` except
    `oracle_lqr`, designed on `true_params` (default `params`): the plant it runs on.

    Open-loop profiles move in `duration` [s] (ZV/ZVD then last longer by half / one damped
    period of the free-hub mode); a manoeuvre they cannot do within max_torque raises ValueError
    when first met. The plans (`time_optimal`, `optimal`) are solved for `params` when first met
    (CasADi; cached on disk by `flexlink_gym.optimal`); `optimal` optimises the return of
    FlexLink-v0 made with `env_kwargs` (its episode length and reward weights). `nmpc` predicts
    with the env of `env_kwargs` on `params`; `lqg` reads the sensor observation with the default
    sensor settings (SENSOR_BASELINES).
    """
    params = LinkParams.coerce(params)
    true_params = params if true_params is None else LinkParams.coerce(true_params)
    check_real("duration", duration, 0.0, low_open=True, unit="s")

    def factory(name: str):
        return lambda theta0, target: make_profile(name, theta0, target, duration, params, max_torque)

    out: dict[str, _Policy] = {
        name: OpenLoopPolicy(factory(name), control_dt, max_torque, params.n_modes) for name in OPEN_LOOP
    }
    out["lqr"] = LQRPolicy(params, max_torque)
    out["lqi"] = LQIPolicy(params, max_torque, control_dt=control_dt)
    out["adaptive_lqr"] = AdaptiveLQRPolicy(params, max_torque, control_dt=control_dt)
    out["oracle_lqr"] = OracleLQRPolicy(true_params, max_torque, control_dt=control_dt)
    plan_kwargs = {**dict(env_kwargs or {}), "params": params, "max_torque": max_torque, "control_dt": control_dt}
    sim_dt = plan_kwargs.get("sim_dt", SIM_DT)

    # the angles come from float32 observations: rounded to 1 µrad, a manoeuvre's plan is the one
    # solved (and cached) for its exact angles, e.g. by the evaluation's batch
    def time_optimal_plan(theta0: float, target: float) -> np.ndarray:
        from flexlink_gym.optimal import time_optimal

        return time_optimal(params, round(theta0, 6), round(target, 6), max_torque, None, control_dt, sim_dt,
                            cache=True).torques

    def min_cost_plan(theta0: float, target: float) -> np.ndarray:
        from flexlink_gym.optimal import min_cost

        return min_cost(params, round(theta0, 6), round(target, 6), env_kwargs=plan_kwargs, cache=True).torques

    for name, factory in (("time_optimal", time_optimal_plan), ("optimal", min_cost_plan)):
        out[name] = PlanPolicy(factory, out["lqr"], control_dt, max_torque, params.n_modes)
    out["nmpc"] = NMPCPolicy(plan_kwargs)
    out["lqg"] = LQGPolicy(params, max_torque=max_torque, control_dt=control_dt, sim_dt=sim_dt)
    return {name: out[name] for name in BASELINE_NAMES}
