"""The FlexLink-v0 task: observation, reward and termination, written once and batched.

`FlexLinkEnv` (one link) and `FlexLinkVectorEnv` (B links) both hold a `TaskBatch` and call
`FlexLinkTask.reset_rows` and `FlexLinkTask.step`; a single env is a batch of one. The physics is
`core.step_inplace`; this module only reads the coefficient rows (`core.layout`) and the states.

Per step, for each row b (a sub-env) of the batch, with the torque already clipped:

1. `core.step_inplace` advances the state over control_dt in control_dt/sim_dt RK4 steps;
2. one numba kernel (`_evaluate_rows`) rolls a non-finite state back to the last finite one,
   checks the failure conditions, computes the reward terms and writes the observation
   (float32, noise added and clipped to the bounds) and the outputs (reward, flags, info fields).
   With `observation="sensors"` the kernel is `_evaluate_sensor_rows`: the same scoring
   (`_score_row`), then the readings of `sensors.read_row` through the delay buffer.

A plant other than the core (the FE model of the evaluation) is scored by `FlexLinkTask.score`:
the same kernel, on a state reached elsewhere (`LinkSimulator.rollout`), gives the env's
observation, reward and termination. `decode_outputs` names the output row (for both envs).

Conventions (units SI): the state row is x = [θ, a_1..a_n, θ̇, ȧ_1..ȧ_n]; the observation is
[x, target, θ0, time, τ_prev] (indices by name: `ObservationLayout`, `FlexLinkTask.obs_index`; the sensor
observation: `sensors.SensorLayout`); the tip deflection is v_t = ψ(L)·a; the static sag at hub angle θ is
v_s(θ) = cos θ · ψ(L)·q_s (q_s the static coordinates at θ = 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np
from numba import njit

from . import objective
from . import sensors as sensor_model
from .physics import core
from .physics.link import FlexibleLink, LinkFamily
from .defaults import CONTROL_DT, MAX_TORQUE, SIM_DT
from .physics.checks import check_range, check_real
from .physics.params import LinkParams

# --- fixed task constants -------------------------------------------------------------------
ANGLE_LIMIT = 0.5 * math.pi  # allowed |θ0| and |target| [rad] (reset options and the ranges)
SPIN_LIMIT = 2.0 * math.pi  # failure when |θ − θ0| exceeds it: the link is spinning [rad]
HUB_RATE_LIMIT = 20.0  # failure when |θ̇| exceeds it [rad/s] (the paper manoeuvre peaks at ~5)
DEFLECTION_LIMIT = 0.5  # failure when |v_t| > 0.5·L: the model's small-deflection validity limit
MODAL_LIMIT = 1.0  # |a_i| ≤ MODAL_LIMIT·L/|ψ_i(L)|: one mode alone would bend the tip by a full L
MODAL_RATE_FACTOR = 2.0  # |ȧ_i| ≤ MODAL_RATE_FACTOR·ω_max·a_max,i (ω_max the highest free-hub frequency)

# reward (objective.band_cost): the settling band of the settling-time metric and the shaping scales
BAND_ANGLE = 0.01  # angle band: 1 % of the move [-]
BAND_ANGLE_MIN = 1e-3  # [rad] the angle band of a zero move
BAND_VIBRATION = 1e-3  # [m] vibration band: |v_t − v_s| < 1 mm
GUIDE_SCALE = 0.5  # [rad] angle error of guide cost w_guide (the paper's move)
DEFLECTION_SCALE = 0.1  # [m] tip vibration of deflection cost w_peak + w_peak4

#: failure codes of the kernel (index) and the names in info["failure"]
FAILURES = (None, "non_finite_state", "deflection_limit", "spin_limit", "hub_rate_limit", "modal_limit")
#: reward terms in info (each a non-positive float; the reward is their sum)
REWARD_TERMS = ("reward_band", "reward_guide", "reward_effort", "reward_torque_rate", "reward_deflection",
                "reward_failure")
#: the reward weights (env kwargs) and their defaults, and the slots of objective.band_weights each sets
REWARD_WEIGHTS = {"w_band": 1.0, "w_guide": 0.0125, "w_effort": 0.005, "w_torque_rate": 5.0, "w_peak": 0.125,
                  "w_peak4": 1.0}
_TERM_SLOTS = ((objective.B_BAND, objective.B_BAND_ANGLE, objective.B_BAND_VIB), (objective.B_GUIDE,),
               (objective.B_EFFORT,), (objective.B_RATE,), (objective.B_PEAK, objective.B_PEAK4))

# cfg slots of the kernel: scalars, then one objective weight vector per reward term, then the state bounds
(_CFG_CONTROL_DT, _CFG_EPISODE_STEPS, _CFG_TRUNCATION_STEPS, _CFG_FAILURE_WEIGHT, _CFG_WORST_STEP_COST,
 _CFG_DEFLECTION_LIMIT, _CFG_SPIN_LIMIT, _CFG_HUB_RATE_LIMIT, _CFG_OBS_NOISE_STD) = range(9)
_N_COST_TERMS = len(REWARD_TERMS) - 1  # the cost terms (failure apart)
_CFG_TERM_WEIGHTS = 9  # first weight vector: term j at _CFG_TERM_WEIGHTS + j·BAND_SIZE
_CFG_HEAD = _CFG_TERM_WEIGHTS + _N_COST_TERMS * objective.BAND_SIZE
# per-row episode slots (ep)
EP_TARGET, EP_THETA0, EP_HOLD, EP_STEP, EP_PREV = range(5)
EP_SIZE = 5
# output columns (out)
OUT_REWARD, OUT_TERM, OUT_TRUNC, OUT_FAIL, OUT_TIP, OUT_SLOPE, OUT_STATIC, OUT_TIME = range(8)
OUT_TERMS = 8  # the five reward terms follow, in the order of REWARD_TERMS (FlexLinkEnv.step relies on it)
OUT_SIZE = OUT_TERMS + len(REWARD_TERMS)

#: the observation layouts of FlexLink-v0 (kwarg `observation`): the state, or what a lab rig measures
OBSERVATIONS = ("state", "sensors")
#: observation features after the 2+2n state entries, in order (see `ObservationLayout`)
OBS_FEATURES = ("target", "theta0", "time", "previous_torque")


@dataclass(frozen=True)
class ObservationLayout:
    """Indices of the FlexLink-v0 observation [θ, a_1..a_n, θ̇, ȧ_1..ȧ_n, target, θ0, time, τ_prev] for n modes."""

    n: int

    @property
    def state(self) -> slice:
        return slice(0, 2 + 2 * self.n)

    theta = 0

    @property
    def a(self) -> slice:
        return slice(1, self.n + 1)

    @property
    def theta_dot(self) -> int:
        return self.n + 1

    @property
    def a_dot(self) -> slice:
        return slice(self.n + 2, 2 + 2 * self.n)

    def feature(self, name: str) -> int:
        """Index of the task feature `name` (one of OBS_FEATURES), after the 2+2n state entries."""
        return 2 + 2 * self.n + OBS_FEATURES.index(name)

    target = property(lambda self: self.feature("target"))
    theta0 = property(lambda self: self.feature("theta0"))
    time = property(lambda self: self.feature("time"))
    previous_torque = property(lambda self: self.feature("previous_torque"))

    @property
    def size(self) -> int:
        return 2 + 2 * self.n + len(OBS_FEATURES)

    @classmethod
    def from_size(cls, size: int, name: str = "obs") -> "ObservationLayout":
        """The layout of observations with `size` entries; ValueError naming `name` if no n >= 1 fits."""
        n = (size - 2 - len(OBS_FEATURES)) // 2
        if n < 1 or cls(n).size != size:
            raise ValueError(f"{name} has {size} entries per row: expected 2+2n+{len(OBS_FEATURES)} with n >= 1 "
                             "([θ, a_1..a_n, θ̇, ȧ_1..ȧ_n, target, theta0, time, previous_torque])")
        return cls(n)


class StepScore(NamedTuple):
    """What the task makes of a reached state: FlexLinkEnv.step's results for it."""

    observation: np.ndarray  # (obs_size,) float32
    reward: float
    terminated: bool
    truncated: bool
    info: dict[str, Any]  # step info of FlexLinkEnv (incl. "failure" when terminated)


@njit(cache=True, inline="always")
def _task_features(obs, b, j, ep, time, time_high):
    """The task features of row b from column j on: target [rad], θ0 [rad], time [s] (at most time_high), τ_prev [N·m]."""
    obs[b, j] = ep[b, EP_TARGET]
    obs[b, j + 1] = ep[b, EP_THETA0]
    obs[b, j + 2] = min(time, time_high)
    obs[b, j + 3] = ep[b, EP_PREV]


@njit(cache=True, inline="always")
def _observe(x, ep, cfg, noise, obs, b, S, O, time):
    lo = _CFG_HEAD
    hi = _CFG_HEAD + O
    std = cfg[_CFG_OBS_NOISE_STD]
    for i in range(S):
        v = x[b, i]
        if std > 0.0:
            v += std * noise[b, i]
        obs[b, i] = min(max(v, cfg[lo + i]), cfg[hi + i])
    _task_features(obs, b, S, ep, time, cfg[hi + S + 2])


@njit(cache=True)
def _observe_rows(x, ep, cfg, noise, obs, rows):
    """Observation of the rows `rows` at time 0 (after a reset)."""
    S = x.shape[1]
    O = obs.shape[1]
    for b in rows:
        _observe(x, ep, cfg, noise, obs, b, S, O, 0.0)


_stage_cost = njit(cache=True, inline="always")(objective.band_cost)
_stage_arguments = njit(cache=True, inline="always")(objective.stage_arguments)


@njit(cache=True, inline="always")
def _cos(x):
    return math.cos(x)


@njit(cache=True, inline="always")
def _score_row(x, x_prev, tau, cf, ep, cfg, out, b, S, n, hi, o_tip, o_slope, o_static):
    """Row b after a physics step: roll back a non-finite state, failure, reward and outputs; returns
    the time [s]. hi: first slot of the state bounds' upper half in cfg (the modal limits)."""
    fail = 0
    finite = True
    for i in range(S):
        if not math.isfinite(x[b, i]):
            finite = False
    if finite:
        for i in range(S):
            x_prev[b, i] = x[b, i]
    else:
        fail = 1
        for i in range(S):
            x[b, i] = x_prev[b, i]
    th = x[b, 0]
    thd = x[b, n + 1]
    tip = 0.0
    slope = 0.0
    sag0 = 0.0
    modal_out = False
    for i in range(n):
        a = x[b, 1 + i]
        tip += cf[o_tip + i] * a
        slope += cf[o_slope + i] * a
        sag0 += cf[o_tip + i] * cf[o_static + i]
        if abs(a) > cfg[hi + 1 + i] or abs(x[b, n + 2 + i]) > cfg[hi + n + 2 + i]:
            modal_out = True
    sag = math.cos(th) * sag0
    if fail == 0:
        if abs(tip) > cfg[_CFG_DEFLECTION_LIMIT]:
            fail = 2
        elif abs(th - ep[b, EP_THETA0]) > cfg[_CFG_SPIN_LIMIT]:
            fail = 3
        elif abs(thd) > cfg[_CFG_HUB_RATE_LIMIT]:
            fail = 4
        elif modal_out:
            fail = 5
    k = ep[b, EP_STEP] + 1.0
    ep[b, EP_STEP] = k
    time = k * cfg[_CFG_CONTROL_DT]
    # the reward: objective.band_cost, one weight vector per term (their sum is the whole cost)
    e, vib, rate, tip_, tau_rel, dtau = _stage_arguments(th, thd, tip, sag0, ep[b, EP_TARGET], tau[b], ep[b, EP_PREV],
                                                         ep[b, EP_HOLD], _cos)
    move = abs(ep[b, EP_TARGET] - ep[b, EP_THETA0])
    ep[b, EP_PREV] = tau[b]
    total = 0.0
    for j in range(_N_COST_TERMS):
        w = cfg[_CFG_TERM_WEIGHTS + j * objective.BAND_SIZE:_CFG_TERM_WEIGHTS + (j + 1) * objective.BAND_SIZE]
        r = -_stage_cost(e, vib, rate, tip_, tau_rel, dtau, move, w, objective.nb_exp)
        out[b, OUT_TERMS + j] = r
        total += r
    r_fail = 0.0
    if fail > 0:  # the worst cost of a live step, for this step and every step left: failing never pays
        r_fail = -cfg[_CFG_FAILURE_WEIGHT] * cfg[_CFG_WORST_STEP_COST] * max(cfg[_CFG_EPISODE_STEPS] - k + 1.0, 1.0)
    out[b, OUT_REWARD] = total + r_fail
    out[b, OUT_TERM] = 1.0 if fail > 0 else 0.0
    out[b, OUT_TRUNC] = 1.0 if k >= cfg[_CFG_TRUNCATION_STEPS] else 0.0
    out[b, OUT_FAIL] = fail
    out[b, OUT_TIP] = tip
    out[b, OUT_SLOPE] = slope
    out[b, OUT_STATIC] = sag
    out[b, OUT_TIME] = time
    out[b, OUT_TERMS + _N_COST_TERMS] = r_fail
    return time


@njit(cache=True)
def _evaluate_rows(x, x_prev, tau, coef, ep, cfg, noise, obs, out):
    """Task after a physics step, for every row b: failure, reward, observation and outputs.

    x, x_prev: (B, S) states after and before the step (x_prev is updated to x);
    tau (B,) applied torque [N·m]; coef (1 or B, P); ep (B, EP_SIZE) [target, θ0, τ_hold, step count,
    τ_prev] (τ_prev is updated to tau); cfg (_CFG_HEAD + 2·O,) constants, reward weights and state-layout
    observation bounds; noise (B, S) standard normals (read only when cfg[_CFG_OBS_NOISE_STD] > 0);
    obs (B, O) float32 and out (B, OUT_SIZE) are written.
    """
    B, S = x.shape
    n = (S - 2) // 2
    O = obs.shape[1]
    shared = coef.shape[0] == 1
    o_tip = core.vector_offset(core.TIP_VECTOR, n)
    o_slope = core.vector_offset(core.TIP_SLOPE_VECTOR, n)
    o_static = core.vector_offset(core.STATIC_VECTOR, n)
    hi = _CFG_HEAD + (cfg.shape[0] - _CFG_HEAD) // 2
    for b in range(B):
        cf = coef[0] if shared else coef[b]
        time = _score_row(x, x_prev, tau, cf, ep, cfg, out, b, S, n, hi, o_tip, o_slope, o_static)
        _observe(x, ep, cfg, noise, obs, b, S, O, time)


@njit(cache=True, inline="always")
def _observe_sensors(x, b, acc, gains, ep, scfg, noise, hist, obs, time, fill):
    """Sensor observation of row b: readings of x[b] (acc [m/s²]: its accelerometer reading, when
    the buffer has that column), through its delay buffer hist[b] (D+1, M) (fill: every slot, at
    a reset), then the task features; float32, clipped. Rows are indexed, not sliced, and no
    function is called here: the sensor env's hot path."""
    g = 0 if gains.shape[0] == 1 else b
    k = 0 if noise.shape[0] == 1 else b
    encoder, strain = sensor_model.encoder_and_strain(x, b, gains, g, scfg, noise, k)
    M = hist.shape[2]
    slots = hist.shape[1]
    step = int(ep[b, EP_STEP])
    for s in range(slots):
        if fill or s == step % slots:
            hist[b, s, 0] = encoder
            hist[b, s, 1] = strain
            if M > 2:
                hist[b, s, 2] = acc
    src = (step + 1) % slots
    lo = sensor_model.SC_HEAD
    hi = sensor_model.SC_HEAD + obs.shape[1]
    for i in range(M):
        obs[b, i] = min(max(hist[b, src, i], scfg[lo + i]), scfg[hi + i])
    _task_features(obs, b, M, ep, time, scfg[hi + M + 2])


@njit(cache=True)
def _tip_accelerations(x, tau, coef, scfg, noise, rows, acc):
    """The accelerometer readings [m/s²] of the rows `rows` into acc (B,): a pass of its own, since a call
    in the observation loop slows that loop ~1.5x even when the accelerometer is off."""
    S = x.shape[1]
    n = (S - 2) // 2
    dx = np.empty(S)
    Mca = np.empty(n)
    fa = np.empty(n)
    for b in rows:
        acc[b] = sensor_model.tip_acceleration(x, b, tau[b], coef[0] if coef.shape[0] == 1 else coef[b], scfg, noise,
                                               0 if noise.shape[0] == 1 else b, False, dx, Mca, fa)


@njit(cache=True)
def _evaluate_sensor_rows(x, x_prev, tau, coef, ep, cfg, scfg, gains, noise, hist, obs, out):
    """`_evaluate_rows` with the sensor observation: scfg `sensors.sensor_cfg` with the sensor-layout
    bounds, gains (1 or B, n) strain gains, noise (1 or B, 2) standard normals, hist (B, D+1, M)
    the delay buffers; the other arguments as in `_evaluate_rows`. Every row is scored first, then
    observed (the accelerometer, if any, between)."""
    B, S = x.shape
    n = (S - 2) // 2
    o_tip = core.vector_offset(core.TIP_VECTOR, n)
    o_slope = core.vector_offset(core.TIP_SLOPE_VECTOR, n)
    o_static = core.vector_offset(core.STATIC_VECTOR, n)
    hi = _CFG_HEAD + (cfg.shape[0] - _CFG_HEAD) // 2
    for b in range(B):
        cf = coef[0] if coef.shape[0] == 1 else coef[b]
        _score_row(x, x_prev, tau, cf, ep, cfg, out, b, S, n, hi, o_tip, o_slope, o_static)
    acc = np.zeros(B)  # [m/s²], read only with an accelerometer
    if hist.shape[2] > 2:
        _tip_accelerations(x, tau, coef, scfg, noise, np.arange(B), acc)
    for b in range(B):
        _observe_sensors(x, b, acc[b], gains, ep, scfg, noise, hist, obs, out[b, OUT_TIME], False)


@njit(cache=True)
def _observe_sensor_rows(x, coef, gains, ep, scfg, noise, hist, obs, rows):
    """Sensor observation of the rows `rows` at time 0 (after a reset): the link at rest under the
    holding torque ep[:, EP_PREV]; every delay slot holds these readings."""
    acc = np.zeros(x.shape[0])  # [m/s²], read only with an accelerometer
    if hist.shape[2] > 2:
        _tip_accelerations(x, ep[:, EP_PREV].copy(), coef, scfg, noise, rows, acc)
    for b in rows:
        _observe_sensors(x, b, acc[b], gains, ep, scfg, noise, hist, obs, 0.0, True)


class TaskBatch:
    """The mutable arrays of B episodes (one per sub-env); made by `FlexLinkTask.new_batch`."""

    def __init__(self, task: "FlexLinkTask", size: int):
        S, O = task.state_size, task.obs_size
        self.size = size
        self.x = np.zeros((size, S))  # true states (B, S)
        self.x_prev = np.zeros((size, S))  # last finite states (B, S)
        self.tau = np.zeros(size)  # applied torque (B,) [N·m]
        self.coef = task.link.coef.copy() if not task.randomised else np.repeat(task.link.coef, size, axis=0)
        self.ep = np.zeros((size, EP_SIZE))  # target [rad], θ0 [rad], τ_hold at target [N·m], step count, τ_prev [N·m]
        self.noise = np.zeros((size if task.obs_noise_std > 0 else 1, S))
        self.obs = np.zeros((size, O), dtype=np.float32)
        self.out = np.zeros((size, OUT_SIZE))
        self.payload_mass = np.full(size, task.params.payload_mass)  # [kg]
        self.damping_ratio = np.full(size, task.params.damping_ratios()[0])  # [-]
        self.hub_inertia = np.full(size, task.params.hub_inertia)  # [kg·m²]
        if task.sensors is not None:
            width = task.obs_index.size - len(sensor_model.SENSOR_TASK_FEATURES)  # sensor readings per row
            self.noise = np.zeros((size if task.sensor_noisy else 1, 2))  # strain, accelerometer standard normals
            self.sensor_history = np.zeros((size, task.sensors.delay_steps + 1, width))  # delay buffers
            self.strain_gains = np.repeat(task.strain_gains, size, axis=0) if task.per_row_gains \
                else task.strain_gains.copy()  # (1 or B, n) [1/m]


def _check_obs_noise_std(value: Any, n: int) -> tuple[float, np.ndarray | None]:
    """(the core's std, the per-component scale or None) of `obs_noise_std`: one std [SI] for every state
    component, or 2+2n of them in the state's order [θ, a_1..a_n, θ̇, ȧ_1..ȧ_n] (rad, modal, rad/s, modal/s)."""
    if np.ndim(value) == 0:
        return check_real("obs_noise_std", value, 0.0), None
    size = 2 + 2 * n
    try:
        scale = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        scale = None
    if scale is None or scale.shape != (size,) or not (np.all(np.isfinite(scale)) and np.all(scale >= 0)):
        raise ValueError(f"obs_noise_std={value!r} is invalid: expected a finite number >= 0, or {size} of them, one "
                         f"per state component [θ, a_1..a_{n}, θ̇, ȧ_1..ȧ_{n}] [SI]")
    return (1.0, scale) if np.any(scale > 0) else (0.0, None)


class FlexLinkTask:
    """Validated task settings, spaces and the batched reset/step of FlexLink-v0.

    Keyword arguments are those of `FlexLinkEnv` (see its docstring); all are checked here, so
    both envs raise the same ValueErrors.
    """

    def __init__(self, params: LinkParams | Mapping[str, Any] | None = None, max_torque: float = MAX_TORQUE,
                 control_dt: float = CONTROL_DT, sim_dt: float = SIM_DT, episode_duration: float = 1.0,
                 theta0_range: Sequence[float] = (-0.5, 0.5), move_range: Sequence[float] = (-0.6, 0.6),
                 payload_mass_range: Sequence[float] | None = None, payload_low_fraction: float = 0.0,
                 damping_ratio_range: Sequence[float] | None = None, hub_inertia_range: Sequence[float] | None = None,
                 obs_noise_std: float | Sequence[float] = 0.0,
                 w_band: float = REWARD_WEIGHTS["w_band"], w_guide: float = REWARD_WEIGHTS["w_guide"],
                 w_effort: float = REWARD_WEIGHTS["w_effort"], w_torque_rate: float = REWARD_WEIGHTS["w_torque_rate"],
                 w_peak: float = REWARD_WEIGHTS["w_peak"], w_peak4: float = REWARD_WEIGHTS["w_peak4"],
                 w_failure: float = 1.0, observation: str = "state",
                 sensors: "sensor_model.SensorSettings | Mapping[str, Any] | None" = None):
        self.params = LinkParams.coerce(params)
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation={observation!r} is invalid: expected one of {list(OBSERVATIONS)}")
        self.observation = observation
        if observation == "state" and sensors is not None:
            raise ValueError(f"sensors={sensors!r} is invalid with observation='state': sensor settings need "
                             "observation='sensors'")
        self.sensors = sensor_model.SensorSettings.coerce(sensors) if observation == "sensors" else None
        self.max_torque = check_real("max_torque", max_torque, 0.0, low_open=True)
        if self.max_torque > float(np.finfo(np.float32).max):
            raise ValueError(f"max_torque={max_torque!r} is invalid: the float32 action space needs <= "
                             f"{float(np.finfo(np.float32).max):.4g} N·m")
        self.control_dt = check_real("control_dt", control_dt, 0.0, low_open=True)
        self.sim_dt = check_real("sim_dt", sim_dt, 0.0, low_open=True)
        ratio = self.control_dt / self.sim_dt
        self.substeps = int(round(ratio))
        if self.substeps < 1 or abs(ratio - self.substeps) > 1e-9 * ratio:
            raise ValueError(f"sim_dt={sim_dt!r} is invalid: it must divide control_dt={control_dt!r} a whole number of times")
        self.sim_dt = self.control_dt / self.substeps
        self.episode_duration = check_real("episode_duration", episode_duration, 0.0, low_open=True)
        steps = self.episode_duration / self.control_dt
        self.episode_steps = int(round(steps))
        if self.episode_steps < 1 or abs(steps - self.episode_steps) > 1e-9 * steps:
            raise ValueError(f"episode_duration={episode_duration!r} is invalid: expected a whole number of "
                             f"control_dt={control_dt!r} steps")
        self.theta0_range = check_range("theta0_range", theta0_range, -ANGLE_LIMIT, ANGLE_LIMIT)
        self.move_range = check_range("move_range", move_range)
        lo, hi = self.theta0_range[0] + self.move_range[0], self.theta0_range[1] + self.move_range[1]
        if lo < -ANGLE_LIMIT or hi > ANGLE_LIMIT:
            raise ValueError(f"move_range={move_range!r} is invalid: with theta0_range={theta0_range!r} the target "
                             f"would reach [{lo:g}, {hi:g}], outside [-{ANGLE_LIMIT:g}, {ANGLE_LIMIT:g}] rad")
        self.payload_mass_range = check_range("payload_mass_range", payload_mass_range, 0.0, optional=True)
        self.payload_low_fraction = check_real("payload_low_fraction", payload_low_fraction, 0.0, 1.0)
        if self.payload_low_fraction > 0.0 and self.payload_mass_range is None:
            raise ValueError(f"payload_low_fraction={payload_low_fraction!r} is invalid without payload_mass_range: "
                             "expected 0.0, or a payload_mass_range whose low end it selects")
        self.damping_ratio_range = check_range("damping_ratio_range", damping_ratio_range, 0.0, 1.0, high_open=True,
                                          optional=True)
        self.hub_inertia_range = check_range("hub_inertia_range", hub_inertia_range, 0.0, low_open=True, optional=True)
        self.weights = {name: check_real(name, value, 0.0) for name, value in
                        (("w_band", w_band), ("w_guide", w_guide), ("w_effort", w_effort),
                         ("w_torque_rate", w_torque_rate), ("w_peak", w_peak), ("w_peak4", w_peak4),
                         ("w_failure", w_failure))}
        self.randomised = any(r is not None for r in
                              (self.payload_mass_range, self.damping_ratio_range, self.hub_inertia_range))

        self.link = FlexibleLink(self.params)
        self.family = LinkFamily(self.params) if self.randomised else None
        self.n = self.link.n
        self.state_size = 2 + 2 * self.n
        self.state_index = ObservationLayout(self.n)
        # the core adds obs_noise_std·z to the state; a per-component std scales z before (obs_noise_scale)
        self.obs_noise_std, self.obs_noise_scale = _check_obs_noise_std(obs_noise_std, self.n)
        self.obs_index = self.state_index if self.sensors is None else sensor_model.SensorLayout(
            self.sensors.accelerometer)
        self.obs_size = self.obs_index.size
        # RK4 stability at the stiffest link the randomisation can draw (least hub inertia and payload)
        omega = self.link.highest_frequency
        if self.hub_inertia_range is not None or self.payload_mass_range is not None:
            corner = self.params.replace(
                hub_inertia=self.hub_inertia_range[0] if self.hub_inertia_range else self.params.hub_inertia,
                payload_mass=self.payload_mass_range[0] if self.payload_mass_range else self.params.payload_mass)
            omega = max(omega, FlexibleLink(corner).highest_frequency)
        self.highest_frequency = omega
        if omega * self.sim_dt > 2.0:
            raise ValueError(
                f"sim_dt={sim_dt!r} is too large for n_modes={self.n}: the highest frequency {omega:.4g} rad/s gives "
                f"omega*sim_dt={omega * self.sim_dt:.3g} > 2.0 (RK4 stability); use sim_dt <= {2.0 / omega:.3g} s")
        self.state_low, self.state_high = self._bounds()
        self.cfg = self._cfg(self.episode_steps)
        if self.sensors is None:
            self.obs_low, self.obs_high = self.state_low, self.state_high
        else:
            s = self.sensors
            if self.obs_noise_std > 0:
                raise ValueError(f"obs_noise_std={obs_noise_std!r} is invalid with observation='sensors': the "
                                 "sensor settings carry their own noise")
            if s.delay_steps >= self.episode_steps:
                raise ValueError(f"sensors['delay_steps']={s.delay_steps!r} is invalid: expected an integer in "
                                 f"0..{self.episode_steps - 1} (shorter than the episode)")
            self.strain_gains = sensor_model.strain_gains(self.link, s.gauge_position)[None, :]  # (1, n) [1/m]
            high = np.array([ANGLE_LIMIT + SPIN_LIMIT, s.strain_full_scale]
                            + ([s.accelerometer_range] if s.accelerometer else [])
                            + [ANGLE_LIMIT, ANGLE_LIMIT, self.episode_duration, self.max_torque])
            low = -high
            low[self.obs_index.time] = 0.0
            self.obs_low, self.obs_high = low.astype(np.float32), high.astype(np.float32)
            self.sensor_cfg = sensor_model.sensor_cfg(s, self.params.length, self.params.gravity, self.control_dt,
                                                        self.obs_low, self.obs_high)
            self.sensor_noisy = s.strain_noise_std > 0 or (s.accelerometer and s.accelerometer_noise_density > 0)
            # clamped-mass shapes depend on the payload: with a payload range each row has its own gains
            self.per_row_gains = self.payload_mass_range is not None and self.params.mode_shapes == "clamped-mass"

    # --- spaces -----------------------------------------------------------------------------
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        L = self.params.length
        a_max = MODAL_LIMIT * L / np.abs(self.link.model.tip)
        high = np.concatenate([
            [ANGLE_LIMIT + SPIN_LIMIT], a_max, [HUB_RATE_LIMIT], MODAL_RATE_FACTOR * self.highest_frequency * a_max,
            [ANGLE_LIMIT, ANGLE_LIMIT, self.episode_duration, self.max_torque],
        ])
        low = -high
        low[self.state_index.time] = 0.0
        # the kernel clips to these float32 values, so a clipped observation is exactly on the bound
        return low.astype(np.float32), high.astype(np.float32)

    @property
    def reward_weights(self) -> np.ndarray:
        """`w` of objective.band_cost for this task's weights and scales (the whole cost)."""
        w = self.weights
        return objective.band_weights(
            band=w["w_band"], guide=w["w_guide"], effort=w["w_effort"], torque_rate=w["w_torque_rate"],
            peak=w["w_peak"], peak4=w["w_peak4"], eps_angle=BAND_ANGLE, eps_vib=BAND_VIBRATION,
            guide_scale=GUIDE_SCALE, max_torque=self.max_torque, peak_scale=DEFLECTION_SCALE, eps_min=BAND_ANGLE_MIN)

    @property
    def worst_step_cost(self) -> float:
        """The largest cost of a step that has not failed (objective.band_worst at the failure limits)."""
        L = self.params.length
        sag = abs(float(self.link.model.tip @ self.link.model.static_coordinates))
        if self.payload_mass_range is not None:  # the heaviest payload sags most
            heavy = FlexibleLink(self.params.replace(payload_mass=self.payload_mass_range[1])).model
            sag = max(sag, abs(float(heavy.tip @ heavy.static_coordinates)))
        e_max = SPIN_LIMIT + max(abs(self.move_range[0]), abs(self.move_range[1]), 2 * ANGLE_LIMIT)
        return float(objective.band_worst(self.reward_weights, e_max, DEFLECTION_LIMIT * L + sag))

    def _cfg(self, trunc_steps: int) -> np.ndarray:
        head = np.zeros(_CFG_HEAD)
        head[[_CFG_CONTROL_DT, _CFG_EPISODE_STEPS, _CFG_TRUNCATION_STEPS]] = \
            self.control_dt, self.episode_steps, trunc_steps
        head[[_CFG_FAILURE_WEIGHT, _CFG_WORST_STEP_COST]] = self.weights["w_failure"], self.worst_step_cost
        head[[_CFG_DEFLECTION_LIMIT, _CFG_SPIN_LIMIT, _CFG_HUB_RATE_LIMIT, _CFG_OBS_NOISE_STD]] = \
            DEFLECTION_LIMIT * self.params.length, SPIN_LIMIT, HUB_RATE_LIMIT, self.obs_noise_std
        whole = self.reward_weights
        for j, slots in enumerate(_TERM_SLOTS):
            w = whole.copy()
            w[[i for other in _TERM_SLOTS if other is not slots for i in other]] = 0.0  # this term's weights; scales stay
            head[_CFG_TERM_WEIGHTS + j * objective.BAND_SIZE:_CFG_TERM_WEIGHTS + (j + 1) * objective.BAND_SIZE] = w
        return np.concatenate([head, self.state_low.astype(np.float64), self.state_high.astype(np.float64)])

    def truncation_cfg(self, max_episode_steps: int | None) -> np.ndarray:
        """cfg with time-limit truncation at min(max_episode_steps, episode steps)."""
        steps = self.episode_steps if max_episode_steps is None else min(self.episode_steps, max_episode_steps)
        return self._cfg(steps)

    # --- episodes ---------------------------------------------------------------------------
    def new_batch(self, size: int) -> TaskBatch:
        return TaskBatch(self, size)

    def check_options(self, options: Mapping[str, Any] | None, size: int, extra: Sequence[str] = ()) -> dict:
        """reset options {"theta0": rad, "target": rad} as arrays (size,) (or None); ValueError otherwise."""
        if options is None:
            return {}
        if not isinstance(options, Mapping):
            raise ValueError(f"options={options!r} is invalid: expected a dict or None")
        allowed = ("theta0", "target", *extra)
        unknown = sorted(set(options) - set(allowed))
        if unknown:
            raise ValueError(f"reset options {unknown} are unknown: expected keys among {list(allowed)}")
        out = dict(options)
        for key in ("theta0", "target"):
            if options.get(key) is None:
                out[key] = None
                continue
            try:
                value = np.broadcast_to(np.asarray(options[key], dtype=np.float64), (size,))
            except (TypeError, ValueError):
                raise ValueError(f"options[{key!r}]={options[key]!r} is invalid: expected a number [rad]"
                                 + (f" or {size} numbers" if size > 1 else "")) from None
            if not np.all(np.isfinite(value)) or np.any(np.abs(value) > ANGLE_LIMIT):
                raise ValueError(f"options[{key!r}]={options[key]!r} is invalid: expected finite angles in "
                                 f"[-{ANGLE_LIMIT:.6g}, {ANGLE_LIMIT:.6g}] rad")
            out[key] = value
        return out

    def reset_rows(self, batch: TaskBatch, rows: np.ndarray, rng: np.random.Generator,
                   theta0: np.ndarray | None = None, target: np.ndarray | None = None) -> None:
        """Start new episodes in rows `rows` (int array): draws, static rest at θ0, observation.

        Draw order (fixed, so a stream does not depend on the options): θ0, move, then the payload
        mass (and, with payload_low_fraction > 0, whether it is the range's low end instead), damping
        ratio and hub inertia of those ranges that are set. θ0 ~ U(theta0_range),
        target = θ0 + U(move_range); options override the drawn values.
        """
        k = rows.size
        th0 = rng.uniform(*self.theta0_range, size=k)
        move = rng.uniform(*self.move_range, size=k)
        if self.payload_mass_range is not None:
            batch.payload_mass[rows] = rng.uniform(*self.payload_mass_range, size=k)
            if self.payload_low_fraction > 0.0:  # drawn only then, so that the default stream is unchanged
                low = rng.uniform(size=k) < self.payload_low_fraction
                batch.payload_mass[rows[low]] = self.payload_mass_range[0]
        if self.damping_ratio_range is not None:
            batch.damping_ratio[rows] = rng.uniform(*self.damping_ratio_range, size=k)
        if self.hub_inertia_range is not None:
            batch.hub_inertia[rows] = rng.uniform(*self.hub_inertia_range, size=k)
        if theta0 is not None:
            th0 = theta0[rows] if theta0.shape[0] == batch.size else theta0
        tgt = th0 + move if target is None else (target[rows] if target.shape[0] == batch.size else target)
        if self.randomised:
            xi = batch.damping_ratio[rows, None] if self.damping_ratio_range is not None \
                else np.broadcast_to(self.params.damping_ratios(), (k, self.n))
            batch.coef[rows] = self.family.rows(batch.hub_inertia[rows], batch.payload_mass[rows], xi)
            rows_coef = batch.coef[rows]
        else:
            rows_coef = batch.coef
        static = rows_coef[:, core.layout(self.n)["static"]]
        x = np.zeros((k, self.state_size))
        x[:, 0] = th0
        x[:, 1:self.n + 1] = np.cos(th0)[:, None] * static
        batch.x[rows] = x
        batch.x_prev[rows] = x
        batch.tau[rows] = 0.0
        batch.ep[rows, EP_TARGET] = tgt
        batch.ep[rows, EP_THETA0] = th0
        batch.ep[rows, EP_HOLD] = core.holding_torque(tgt, rows_coef)
        batch.ep[rows, EP_STEP] = 0.0
        batch.ep[rows, EP_PREV] = core.holding_torque(th0, rows_coef)  # held at rest before the episode
        if self.sensors is None:
            if self.obs_noise_std > 0:
                batch.noise[rows] = rng.standard_normal((k, self.state_size))
                if self.obs_noise_scale is not None:
                    batch.noise[rows] *= self.obs_noise_scale
            _observe_rows(batch.x, batch.ep, self.cfg, batch.noise, batch.obs, rows)
            return
        if self.per_row_gains:
            batch.strain_gains[rows] = [sensor_model.strain_gains(FlexibleLink(self.params.replace(
                payload_mass=float(m))), self.sensors.gauge_position) for m in batch.payload_mass[rows]]
        if self.sensor_noisy:
            batch.noise[rows] = rng.standard_normal((k, 2))
        _observe_sensor_rows(batch.x, batch.coef, batch.strain_gains, batch.ep, self.sensor_cfg, batch.noise,
                             batch.sensor_history, batch.obs, rows)

    def reset_info(self, batch: TaskBatch, rows: np.ndarray | slice) -> dict[str, np.ndarray]:
        """Fields of the reset info for `rows`, each an array (len(rows), ...)."""
        x = batch.x[rows]
        lay = core.layout(self.n)
        coef = batch.coef[rows] if self.randomised else batch.coef
        a = x[:, 1:self.n + 1]
        tip = (a * coef[:, lay["tip"]]).sum(axis=1)
        slope = (a * coef[:, lay["tip_slope"]]).sum(axis=1)
        sag0 = (coef[:, lay["tip"]] * coef[:, lay["static"]]).sum(axis=1)
        return {
            "state": x.copy(), "tip_deflection": tip, "tip_slope": slope,
            "static_tip_deflection": np.cos(x[:, 0]) * sag0, "time": np.zeros(len(x)),
            "theta0": batch.ep[rows, EP_THETA0].copy(), "target": batch.ep[rows, EP_TARGET].copy(),
            "payload_mass": batch.payload_mass[rows].copy(), "damping_ratio": batch.damping_ratio[rows].copy(),
            "hub_inertia": batch.hub_inertia[rows].copy(),
        }

    def step(self, batch: TaskBatch, rng: np.random.Generator, cfg: np.ndarray | None = None,
             noise_rows: np.ndarray | None = None) -> None:
        """Advance every row with batch.tau (already clipped) and evaluate the task into batch.obs/out.

        noise_rows: rows that draw observation noise (default all), in row order.
        """
        if self.obs_noise_std > 0 or (self.sensors is not None and self.sensor_noisy):
            if noise_rows is None:
                rng.standard_normal(out=batch.noise)
                if self.obs_noise_scale is not None:
                    batch.noise *= self.obs_noise_scale
            elif noise_rows.size:
                z = rng.standard_normal((noise_rows.size, batch.noise.shape[1]))
                batch.noise[noise_rows] = z if self.obs_noise_scale is None else z * self.obs_noise_scale
        core.step_inplace(batch.x, batch.tau, self.control_dt, self.substeps, batch.coef)
        self.evaluate(batch, cfg)

    def evaluate(self, batch: TaskBatch, cfg: np.ndarray | None = None) -> None:
        """Termination, reward and observation of the states batch.x reached with torques batch.tau
        (from batch.x_prev), into batch.obs and batch.out; also counts the step."""
        cfg = self.cfg if cfg is None else cfg
        if self.sensors is None:  # the hot path of the state observation: no slicing
            _evaluate_rows(batch.x, batch.x_prev, batch.tau, batch.coef, batch.ep, cfg, batch.noise, batch.obs,
                           batch.out)
        else:
            _evaluate_sensor_rows(batch.x, batch.x_prev, batch.tau, batch.coef, batch.ep, cfg, self.sensor_cfg,
                                  batch.strain_gains, batch.noise, batch.sensor_history, batch.obs, batch.out)

    def _evaluate(self, batch: TaskBatch, rows: slice, cfg: np.ndarray) -> None:
        """The task kernel of this observation on the rows `rows` (a slice) of the batch."""
        coef = batch.coef if not self.randomised else batch.coef[rows]
        if self.sensors is None:
            noise = batch.noise if batch.noise.shape[0] == 1 else batch.noise[rows]
            _evaluate_rows(batch.x[rows], batch.x_prev[rows], batch.tau[rows], coef, batch.ep[rows], cfg, noise,
                           batch.obs[rows], batch.out[rows])
            return
        noise = batch.noise if batch.noise.shape[0] == 1 else batch.noise[rows]
        gains = batch.strain_gains if batch.strain_gains.shape[0] == 1 else batch.strain_gains[rows]
        _evaluate_sensor_rows(batch.x[rows], batch.x_prev[rows], batch.tau[rows], coef, batch.ep[rows], cfg,
                              self.sensor_cfg, gains, noise, batch.sensor_history[rows], batch.obs[rows],
                              batch.out[rows])

    # --- scoring a state reached elsewhere ------------------------------------------------------
    def episode(self, theta0: float, target: float, seed: int = 0) -> TaskBatch:
        """A batch of one episode at rest in static equilibrium at θ0 [rad] with `target` [rad]."""
        batch = self.new_batch(1)
        opts = self.check_options({"theta0": theta0, "target": target}, 1)
        self.reset_rows(batch, np.zeros(1, dtype=np.int64), np.random.default_rng(seed), opts["theta0"],
                        opts["target"])
        return batch

    def score(self, batch: TaskBatch, x: np.ndarray, torque: float, row: int = 0) -> StepScore:
        """Reward, termination and observation of state x (2+2n,) reached from the row's last state
        with the applied `torque` [N·m], as FlexLinkEnv.step would give them; the row steps on.

        For a plant other than the core (e.g. the FE model, through a modal projection): the row's
        coefficients (the nominal link) give the tip deflection, static sag and holding torque.
        """
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.state_size,):
            raise ValueError(f"x has shape {x.shape}: expected ({self.state_size},) [θ, a, θ̇, ȧ]")
        one = slice(row, row + 1)
        batch.x[row] = x
        batch.tau[row] = torque
        self._evaluate(batch, one, self.cfg)
        info = self.step_info(batch, row)
        return StepScore(batch.obs[row].copy(), info.pop("reward"), info.pop("terminated"), info.pop("truncated"), info)

    def step_info(self, batch: TaskBatch, row: int) -> dict[str, Any]:
        """Row `row` of the last step's outputs by name (Python scalars): see `decode_outputs`."""
        return decode_outputs(batch, row)


def decode_outputs(batch: TaskBatch, row: int | None = None) -> dict[str, Any]:
    """The last step's output rows by name: reward, terminated, truncated, the info fields (tip_deflection,
    tip_slope, torque, time, static_tip_deflection, state), the reward terms and, where terminated,
    failure. For one `row`: Python floats and bools (failure only when terminated); for row None:
    arrays (B,) for every row (failure an object array of names, None where not terminated, present
    only when some row terminated)."""
    if row is None:
        out = batch.out
        get = lambda col: out[:, col].copy()  # noqa: E731
        torque, state = batch.tau.copy(), batch.x.copy()
    else:
        values = batch.out[row].tolist()
        get = values.__getitem__
        torque, state = float(batch.tau[row]), batch.x[row].copy()
    info = {"reward": get(OUT_REWARD), "terminated": get(OUT_TERM) != 0.0, "truncated": get(OUT_TRUNC) != 0.0,
            "tip_deflection": get(OUT_TIP), "tip_slope": get(OUT_SLOPE), "torque": torque, "time": get(OUT_TIME),
            "static_tip_deflection": get(OUT_STATIC), "state": state}
    info.update((name, get(OUT_TERMS + j)) for j, name in enumerate(REWARD_TERMS))
    if row is None:
        terminated = info["terminated"]
        if terminated.any():
            failure = np.full(batch.size, None, dtype=object)
            for i in np.flatnonzero(terminated):
                failure[i] = FAILURES[int(batch.out[i, OUT_FAIL])]
            info["failure"] = failure
    elif info["terminated"]:
        info["failure"] = FAILURES[int(get(OUT_FAIL))]
    return info
