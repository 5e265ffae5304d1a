"""Agent-side transforms of FlexLink-v0 as Gymnasium wrappers, built from plain keyword arguments.

Every wrapper has a single-env form (a `gymnasium.Wrapper`) and a vector-env form (a
`gymnasium.vector.VectorWrapper`, prefixed `Vector`) that does the same thing to a batch; both
share one implementation of the transform. Their kwargs are plain data, so an RL Zoo yml, a
CleanRL `make_env` or an RLlib config can name them:

    env_wrapper:                                          # RL Zoo (agents/hyperparams/ppo.yml)
      - flexlink_gym.wrappers.TorqueRateAction: {max_torque_rate: 15.0}
      - flexlink_gym.wrappers.AgentObservation: {drop: [time], angle_error: true}

    env = AgentObservation(GravityFeedforwardAction(gym.make("FlexLink-v0")), drop=["time"], angle_error=True)
    envs = VectorAgentObservation(VectorGravityFeedforwardAction(gym.make_vec("FlexLink-v0", 8)), drop=["time"])

Order: each wrapper reads the raw FlexLink-v0 observation of the env it wraps, by name: the state
layout [θ, a_1..a_n, θ̇, ȧ_1..ȧ_n, target, θ0, time, τ_prev] (`task.ObservationLayout`) or, with
`observation="sensors"`, the sensor layout [encoder_angle, root_strain, (tip_acceleration), target,
θ0, time, τ_prev] (`sensors.SensorLayout`), so `AgentObservation` goes last (outermost). The hub
angle ("the angle" below: θ, or the encoder's reading of it) is entry 0 of both and stays there
through every wrapper. What needs the true state with sensors (the training-only shaping, the
episode metrics' final angle error) reads `info["state"]`, never the observation.

| wrapper                    | what it does                                                        |
|----------------------------|---------------------------------------------------------------------|
| `GravityFeedforwardAction` | action in [-1, 1] → torque [N·m], plus the gravity holding torque   |
| `TorqueRateAction`         | action in [-1, 1] → torque change from the previous torque [N·m]    |
| `EpisodeMetrics`           | `info["flexlink"]` at each episode's end: residual vibration, ...   |
| `PrecisionReward`          | training-only linear pull to rest at the target (reward shaping)    |
| `AgentObservation`         | the agent's observation: task features dropped, θ − target, scaling |
| `HistoryObservation`       | the last k observations and actions, optionally the first one too (`flexlink_gym.history`) |
| `CriticState`              | the true state (and the plant) appended, for a privileged critic    |

The vector forms work with both autoreset modes of the native vector env that reset by
themselves (`NEXT_STEP`, the default, and `SAME_STEP`, where a finished sub-env's last observation is `info["final_obs"]` and
its last step info `info["final_info"]`); `VectorAgentObservation` transforms `final_obs` too.

This module needs gymnasium and numpy only (no torch).
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import RecordConstructorArgs
from gymnasium.vector import AutoresetMode, VectorWrapper
from gymnasium.vector.utils import batch_space

from .history import HistoryObservation, VectorHistoryObservation
from .physics.link import FlexibleLink
from .physics.params import LinkParams
from .sensors import SensorLayout
from .task import BAND_ANGLE, BAND_ANGLE_MIN, BAND_VIBRATION, OBS_FEATURES, FlexLinkTask, ObservationLayout

#: names of the task features after the physical state [θ, a, θ̇, ȧ] in FlexLink-v0 observations
TASK_FEATURES = OBS_FEATURES
#: the fixed scalings of `AgentObservation(scale=...)`: by the bounds, or by `typical_scales`
OBS_SCALES = ("bounds", "typical")


# ---------------------------------------------------------------------------------------------
# validation and layout


def _check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name}={value!r} is invalid: expected true or false")
    return bool(value)


def _check_weight(name: str, value: Any, positive: bool = False) -> float:
    ok = not isinstance(value, bool) and isinstance(value, (int, float, np.floating, np.integer))
    if not ok or not math.isfinite(float(value)) or (float(value) <= 0 if positive else float(value) < 0):
        bound = "> 0" if positive else ">= 0"
        raise ValueError(f"{name}={value!r} is invalid: expected a finite number {bound}")
    return float(value)


def _flexlink_task(env, wrapper: str) -> FlexLinkTask:
    """The `FlexLinkTask` under `env` (single or vector); ValueError naming the wrapper when `env` does
    not wrap FlexLink-v0 (a Pendulum-v1 has a torque Box too, and a holding torque would silently saturate it)."""
    base = getattr(env, "unwrapped", None)
    task = getattr(base, "task", None)
    if not isinstance(task, FlexLinkTask):
        spec = getattr(base, "spec", None) or getattr(env, "spec", None)
        name = getattr(spec, "id", None) or type(base if base is not None else env).__name__
        raise ValueError(f"{wrapper}: env={name!r} is invalid: expected a FlexLink-v0 env (gym.make('FlexLink-v0') or "
                         "gym.make_vec('FlexLink-v0', n)), the wrappers read its task and observation layout")
    return task


def _layout(space: spaces.Space, task, wrapper: str) -> ObservationLayout | SensorLayout:
    """The layout of a raw FlexLink-v0 observation space: the task's `SensorLayout` when it observes
    sensors, else the `ObservationLayout`; ValueError if the space is not the raw observation."""
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"{wrapper}: observation_space={space!r} is invalid: expected the raw FlexLink-v0 Box (2n+6,)")
    dim = int(space.shape[0])
    sensors = getattr(task, "obs_index", None)
    if isinstance(sensors, SensorLayout):
        if dim != sensors.size:
            raise ValueError(f"{wrapper}: observation_space has {dim} entries: expected the raw FlexLink-v0 sensor "
                             f"observation {list(sensors.names)} (apply it below AgentObservation)")
        return sensors
    try:
        layout = ObservationLayout.from_size(dim, "observation_space")
    except ValueError:
        layout = None
    if layout is None or (task is not None and int(task.n) != layout.n):
        raise ValueError(f"{wrapper}: observation_space has {dim} entries: expected the raw FlexLink-v0 observation "
                         "[θ, a_1..a_n, θ̇, ȧ_1..ȧ_n, target, theta0, time, previous_torque] "
                         "(apply it below AgentObservation)")
    return layout


def _angle_index(layout: ObservationLayout | SensorLayout) -> int:
    """Index of the hub angle in a raw observation: θ, or the encoder's reading of it."""
    return layout.encoder_angle if isinstance(layout, SensorLayout) else layout.theta


def _true_state_layout(layout: ObservationLayout | SensorLayout, task) -> ObservationLayout | None:
    """The layout of `info["state"]` when the observation is the sensors' (the state is read from the
    info then), None when the observation holds the state itself."""
    return ObservationLayout(int(task.n)) if isinstance(layout, SensorLayout) else None


def _nominal_params(params, task) -> LinkParams:
    if params is not None:
        try:
            return LinkParams.coerce(params)
        except TypeError as exc:
            raise ValueError(f"params={params!r} is invalid: {exc}") from None
    if task is not None and getattr(task, "params", None) is not None:
        return task.params
    return LinkParams()


def _mode(env) -> AutoresetMode:
    mode = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
    return AutoresetMode(mode) if isinstance(mode, str) else mode


def _last_step(obs: np.ndarray, info: Mapping[str, Any], done: np.ndarray, mode: AutoresetMode):
    """(last observations (N, D), last step infos) of every row, the final ones for finished SAME_STEP rows."""
    if mode != AutoresetMode.SAME_STEP or not done.any() or "final_obs" not in info:
        return obs, info
    last = np.array(obs, copy=True)
    rows = np.flatnonzero(done)
    last[rows] = np.stack([np.asarray(info["final_obs"][i]) for i in rows])
    final = info.get("final_info", {})
    merged = dict(info)
    n = len(done)
    for key, value in final.items():
        if key.startswith("_") or not isinstance(value, np.ndarray) or len(value) != n:
            continue
        base = info.get(key)
        arr = np.array(base, copy=True) if isinstance(base, np.ndarray) and base.shape == value.shape else np.zeros_like(value)
        arr[rows] = value[rows]
        merged[key] = arr
        mask = np.array(info.get("_" + key, np.zeros(n, dtype=bool)), dtype=bool, copy=True)
        mask[rows] = np.asarray(final.get("_" + key, np.ones(n, dtype=bool)), dtype=bool)[rows]
        merged["_" + key] = mask
    return last, merged


# ---------------------------------------------------------------------------------------------
# torque: [-1, 1] around the gravity holding torque


class _Feedforward:
    """The agent's [-1, 1] action as a hub torque (float32 out): around the holding torque
    (`_FEEDFORWARD_DOC`) or, with max_torque_rate, as a torque rate (`_RATE_DOC`)."""

    def __init__(self, action_space: spaces.Box, params, feedforward: bool, task, wrapper: str,
                 max_torque_rate: float | None = None, observation_space: spaces.Space | None = None):
        if not isinstance(action_space, spaces.Box) or action_space.shape != (1,):
            raise ValueError(f"{wrapper}: action_space={action_space!r} is invalid: expected the FlexLink-v0 torque Box (1,)")
        self.low = action_space.low.astype(np.float64)
        self.high = action_space.high.astype(np.float64)
        self.feedforward = _check_bool("feedforward", feedforward)
        self.max_torque_rate = (None if max_torque_rate is None
                                else _check_weight("max_torque_rate", max_torque_rate, positive=True))
        self.link = FlexibleLink(_nominal_params(params, task)) if self.feedforward and self.max_torque_rate is None else None
        layout = _layout(observation_space, task, wrapper)
        self.angle_index = _angle_index(layout)
        self.prev_index = layout.previous_torque if self.max_torque_rate is not None else None  # τ_prev of the raw observation

    def holding_torque(self, theta: np.ndarray) -> np.ndarray:
        """τ_hold(θ) [N·m] of the nominal link, θ (B,) [rad]."""
        return np.asarray(self.link.holding_torque(np.asarray(theta, dtype=np.float64)), dtype=np.float64)

    def torque(self, actions: np.ndarray, theta: np.ndarray | None, previous: np.ndarray | None = None) -> np.ndarray:
        """actions (1,) or (B, 1) in [-1, 1], θ (B,) [rad], τ_prev (B,) [N·m] -> torques of the actions' shape."""
        a = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
        if self.max_torque_rate is not None:
            prev = np.asarray(previous, dtype=np.float64).reshape(-1)
            out = (prev[:, None] if a.ndim == 2 else prev.reshape(a.shape)) + self.max_torque_rate * a
            return np.clip(out, self.low, self.high).astype(np.float32)
        out = self.low + 0.5 * (a + 1.0) * (self.high - self.low)
        if self.link is not None:
            ff = self.holding_torque(np.asarray(theta, dtype=np.float64).reshape(-1))
            out = np.clip(out + (ff[:, None] if out.ndim == 2 else ff.reshape(out.shape)), self.low, self.high)
        return out.astype(np.float32)

    def action(self, torques: np.ndarray, theta: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
        """The inverse of `torque`: torques (B,) [N·m] -> the actions (B, 1) in [-1, 1] closest to giving them."""
        tau = np.asarray(torques, dtype=np.float64).reshape(-1, 1)
        if self.max_torque_rate is not None:
            a = (tau - np.asarray(previous, dtype=np.float64).reshape(-1, 1)) / self.max_torque_rate
        else:
            if self.link is not None:
                tau = tau - self.holding_torque(np.asarray(theta, dtype=np.float64).reshape(-1))[:, None]
            a = 2.0 * (tau - self.low) / (self.high - self.low) - 1.0
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def remember(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(the angle θ [rad], τ_prev) of raw observations (D,) or (B, D), as float64 arrays (B,)."""
        obs2 = np.asarray(obs, dtype=np.float64).reshape(-1, np.shape(obs)[-1])
        prev = obs2[:, self.prev_index].copy() if self.prev_index is not None else None
        return obs2[:, self.angle_index].copy(), prev


_FEEDFORWARD_DOC = """
    The agent acts in [-1, 1]; the env gets the hub torque

        τ = clip(τ_hold(θ) + max_torque·a, −max_torque, max_torque)      [N·m]

    with a clipped to [-1, 1] first and τ_hold(θ) the torque that holds the nominal link at rest
    in static equilibrium at the current hub angle θ (`FlexibleLink.holding_torque`; about
    5.4 N·m horizontal on the Table-1 link). So a = 0 holds the link still, and the action is
    the torque beyond gravity compensation. θ is that of the raw observation of the current
    step (with sensors, the encoder's reading): the wrapper keeps the last θ it saw (from reset,
    then from each step).

    | Num | Action                             | Min | Max | Unit         |
    |-----|------------------------------------|-----|-----|--------------|
    | 0   | hub torque beyond τ_hold(θ)        | -1  | 1   | max_torque   |

    The observation space is the wrapped env's.

    Args:
        params: the nominal link whose holding torque is added (`LinkParams` or a dict of its
            fields); None: the wrapped env's nominal `params` (its randomised episodes are not
            known to the agent, so the nominal link is what a controller would compensate).
        feedforward: False gives the plain rescale τ = max_torque·a (no holding torque).
"""

_RATE_DOC = """
    The agent acts in [-1, 1] on the torque's change; the env gets the hub torque

        τ = clip(τ_prev + max_torque_rate·a, −max_torque, max_torque)      [N·m]

    with a clipped to [-1, 1] first and τ_prev the previous applied torque of the raw observation
    (`previous_torque`; at reset the holding torque at θ0, so a = 0 holds the link still). No
    gravity feedforward is added: the previous torque already holds the link. Torque chatter is
    impossible by construction, and the exploration noise of a Gaussian policy perturbs the
    torque rate, not the torque.

    | Num | Action                             | Min | Max | Unit            |
    |-----|------------------------------------|-----|-----|-----------------|
    | 0   | change of the hub torque           | -1  | 1   | max_torque_rate |

    The observation space is the wrapped env's.

    Args:
        max_torque_rate: the torque change of a = 1 [N·m per control step] (> 0).
"""


class _TorqueMethods:
    """torque / torque_for / action_for of both torque actions, single and vector (over `self._ff`)."""

    def torque(self, actions: np.ndarray, theta: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
        """actions (1,) or (B, 1) in [-1, 1] at hub angles θ (B,) [rad] (and previous torques (B,) [N·m]
        for the rate action) -> torques [N·m] (float32)."""
        return self._ff.torque(actions, theta, previous)

    def torque_for(self, actions: np.ndarray, observation: np.ndarray) -> np.ndarray:
        """The torques [N·m] of actions (1,) or (B, 1) taken at raw observations (D,) or (B, D)."""
        return self._ff.torque(actions, *self._ff.remember(observation))

    def action_for(self, torques: np.ndarray, observation: np.ndarray) -> np.ndarray:
        """The actions (B, 1) in [-1, 1] closest to giving `torques` (B,) [N·m] at raw observations (B, D)."""
        return self._ff.action(torques, *self._ff.remember(observation))


class _TorqueActionWrapper(_TorqueMethods, gym.ActionWrapper):
    """The single-env plumbing of both torque actions: keeps the last (θ, τ_prev) the env showed."""

    _ff: _Feedforward

    def _init_action(self, env: gym.Env, ff: _Feedforward) -> None:
        gym.ActionWrapper.__init__(self, env)
        self._ff = ff
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._theta, self._prev = np.zeros(1), np.zeros(1)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._theta, self._prev = self._ff.remember(obs)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        self._theta, self._prev = self._ff.remember(obs)
        return obs, reward, terminated, truncated, info

    def action(self, action):
        return self._ff.torque(np.asarray(action).reshape(1), self._theta, self._prev)


class _VectorTorqueActionWrapper(_TorqueMethods, VectorWrapper):
    """The vector plumbing of both torque actions (actions (N, 1)); autoreset rows start from their new episode."""

    _ff: _Feedforward

    def _init_action(self, env: gym.vector.VectorEnv, ff: _Feedforward) -> None:
        VectorWrapper.__init__(self, env)
        self._ff = ff
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._theta, self._prev = np.zeros(self.num_envs), np.zeros(self.num_envs)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._theta, self._prev = self._ff.remember(obs)  # a partial reset returns every row's observation
        return obs, info

    def step(self, actions):
        a = np.asarray(actions).reshape(self.num_envs, 1)
        obs, rewards, terminated, truncated, info = self.env.step(self._ff.torque(a, self._theta, self._prev))
        self._theta, self._prev = self._ff.remember(obs)  # autoreset rows: θ0 and τ_hold(θ0) of the new episode
        return obs, rewards, terminated, truncated, info


class GravityFeedforwardAction(_TorqueActionWrapper, RecordConstructorArgs):
    __doc__ = "Torque rescaled to [-1, 1] around the gravity holding torque (single env).\n" + _FEEDFORWARD_DOC

    def __init__(self, env: gym.Env, params: LinkParams | Mapping[str, Any] | None = None, feedforward: bool = True):
        RecordConstructorArgs.__init__(self, params=params, feedforward=feedforward)
        self._init_action(env, _Feedforward(env.action_space, params, feedforward, _flexlink_task(env, type(self).__name__),
                                            type(self).__name__, observation_space=env.observation_space))


class VectorGravityFeedforwardAction(_VectorTorqueActionWrapper):
    __doc__ = ("Torque rescaled to [-1, 1] around the gravity holding torque (vector env; actions (N, 1)).\n"
               + _FEEDFORWARD_DOC)

    def __init__(self, env: gym.vector.VectorEnv, params: LinkParams | Mapping[str, Any] | None = None,
                 feedforward: bool = True):
        self._init_action(env, _Feedforward(env.single_action_space, params, feedforward, _flexlink_task(env, type(self).__name__),
                                            type(self).__name__, observation_space=env.single_observation_space))


class TorqueRateAction(_TorqueActionWrapper, RecordConstructorArgs):
    __doc__ = "The action as a torque rate: τ = τ_prev + max_torque_rate·a (single env).\n" + _RATE_DOC

    def __init__(self, env: gym.Env, max_torque_rate: float):
        RecordConstructorArgs.__init__(self, max_torque_rate=max_torque_rate)
        rate = _check_weight("max_torque_rate", max_torque_rate, positive=True)  # required: None is refused
        self._init_action(env, _Feedforward(env.action_space, None, False, _flexlink_task(env, type(self).__name__), type(self).__name__,
                                            rate, env.observation_space))


class VectorTorqueRateAction(_VectorTorqueActionWrapper):
    __doc__ = "The action as a torque rate: τ = τ_prev + max_torque_rate·a (vector env; actions (N, 1)).\n" + _RATE_DOC

    def __init__(self, env: gym.vector.VectorEnv, max_torque_rate: float):
        rate = _check_weight("max_torque_rate", max_torque_rate, positive=True)  # required: None is refused
        self._init_action(env, _Feedforward(env.single_action_space, None, False, _flexlink_task(env, type(self).__name__),
                                            type(self).__name__, rate, env.single_observation_space))


# ---------------------------------------------------------------------------------------------
# the agent's observation


class _Observation:
    """Columns kept, θ − target and tanh((θ − target) / fine_error) appended, optional per-entry scaling; works
    on (D,) and (B, D)."""

    def __init__(self, space: spaces.Box, drop: Sequence[str], angle_error: bool, scale: str | None, task,
                 wrapper: str, fine_error: float | None = None):
        if isinstance(drop, str) or not isinstance(drop, (list, tuple)):
            raise ValueError(f"drop={drop!r} is invalid: expected a list of names among {list(TASK_FEATURES)}")
        unknown = [d for d in drop if d not in TASK_FEATURES]
        if unknown:
            raise ValueError(f"drop={list(drop)!r} is invalid: expected names among {list(TASK_FEATURES)}")
        self.angle_error = _check_bool("angle_error", angle_error)
        self.fine_error = None if fine_error is None else _check_weight("fine_error", fine_error, positive=True)  # [rad]
        if scale is not None and scale not in OBS_SCALES:
            raise ValueError(f"scale={scale!r} is invalid: expected null or one of {list(OBS_SCALES)}")
        layout = _layout(space, task, wrapper)
        if scale == "typical" and isinstance(layout, SensorLayout):
            raise ValueError(f"scale={scale!r} is invalid with observation='sensors': typical scales are those of the "
                             "state entries; expected null (with VecNormalize) or 'bounds'")
        gone = {layout.feature(name) for name in drop}
        self.columns = np.array([i for i in range(layout.size) if i not in gone], dtype=np.int64)
        self.theta_index, self.target_index = _angle_index(layout), layout.target
        self.identity = not gone and not self.angle_error and self.fine_error is None and scale is None
        low, high = space.low[self.columns], space.high[self.columns]
        span = np.float32(space.high[self.theta_index] + space.high[self.target_index])
        if self.angle_error:
            low, high = np.append(low, -span), np.append(high, span)
        if self.fine_error is not None:
            low, high = np.append(low, np.float32(-1.0)), np.append(high, np.float32(1.0))
        self.divisor = None
        if scale is not None:
            full = typical_scales(space, task) if scale == "typical" else np.maximum(np.abs(space.low), np.abs(space.high))
            div = full[self.columns]
            if self.angle_error:
                div = np.append(div, full[self.theta_index] if scale == "typical" else float(span))
            if self.fine_error is not None:
                div = np.append(div, 1.0)  # tanh is within [-1, 1] already
            self.divisor = div.astype(np.float32)
            low, high = low / self.divisor, high / self.divisor
        self.space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if self.identity:
            return obs
        out = obs[..., self.columns]
        if self.angle_error or self.fine_error is not None:
            err = obs[..., self.theta_index:self.theta_index + 1] - obs[..., self.target_index:self.target_index + 1]
            if self.angle_error:
                out = np.concatenate([out, err], axis=-1)
            if self.fine_error is not None:
                out = np.concatenate([out, np.tanh(err / np.float32(self.fine_error))], axis=-1)
        if self.divisor is not None:
            out = out / self.divisor
        return out


def typical_scales(space: spaces.Box, task=None) -> np.ndarray:
    """Typical magnitudes of the raw observation entries (2n+6,), the divisors of `scale="typical"`.

    From the paper manoeuvre (0 → 0.5 rad in 0.2 s) under PPO, the LQR and the open-loop
    profiles: θ, target, θ0: 0.5 rad (the move); θ̇: 5 rad/s (its peak rate); a_i: 0.05 m·(ω_1/ω_i)²
    (a_1 peaks at 0.03..0.11 m, a_2 at 1..4 mm); ȧ_i: 2 m/s·(ω_1/ω_i) (ȧ_1 1.3..4.6 m/s, ȧ_2
    0.1..0.6 m/s); time: the episode duration; τ_prev: max_torque (its bound). ω_i are the link's
    clamped natural frequencies.
    """
    high = np.asarray(space.high, dtype=np.float64)
    lay = _layout(space, task, "typical_scales")
    n = lay.n
    link = task.link if task is not None and getattr(task, "link", None) is not None else FlexibleLink(LinkParams(n_modes=n))
    ratio = float(link.natural_frequencies[0]) / np.asarray(link.natural_frequencies, dtype=np.float64)
    out = np.empty_like(high)
    out[lay.theta] = 0.5
    out[lay.a] = 0.05 * ratio**2
    out[lay.theta_dot] = 5.0
    out[lay.a_dot] = 2.0 * ratio
    out[lay.target] = out[lay.theta0] = 0.5
    out[lay.time] = high[lay.time]  # the episode duration
    out[lay.previous_torque] = high[lay.previous_torque]  # max_torque
    return out


_OBSERVATION_DOC = """
    Of the raw observation [θ, a_1..a_n, θ̇, ȧ_1..ȧ_n, target, θ0, time, τ_prev] (2n+6 entries), keeps the
    physical state and the task features not in `drop`, in their order, then appends the angle
    error e = θ − target when `angle_error`. Of the sensor observation (`observation="sensors"`:
    [encoder_angle, root_strain, (tip_acceleration), target, θ0, time, τ_prev]) it keeps the
    readings in place of the state, the same way, and e is encoder_angle − target:

    | Num     | Observation                                  | Min             | Max            | Unit  |
    |---------|----------------------------------------------|-----------------|----------------|-------|
    | 0..2n+1 | [θ, a, θ̇, ȧ] as in FlexLink-v0 (sensors: the 2 or 3 readings) | as FlexLink-v0 | as FlexLink-v0 | SI |
    | next    | target, θ0, time, τ_prev: those not dropped, in order | as FlexLink-v0 | as FlexLink-v0 | rad, s, N·m |
    | next    | e = θ − target (only with angle_error)        | -(θ_max+π/2)    | θ_max + π/2    | rad   |
    | last    | tanh(e / fine_error) (only with fine_error)   | -1              | 1              | -     |

    With `scale`, every entry (and its bounds) is divided by a fixed scale: "bounds" by the
    larger magnitude of its bounds (so the space is within [-1, 1]), "typical" by
    `typical_scales` (θ, e by 0.5 rad, θ̇ by 5 rad/s, a_1 by 5 cm, τ_prev by max_torque, ...). The raw bounds span 0.38
    (a_i [m]) to 140 (ȧ_i [m/s]) and the values of a move 1e-3 to 8, so a learner without running
    normalisation (SB3's VecNormalize, Gymnasium's NormalizeObservation) needs one of them.

    Args:
        drop: task features hidden from the agent, any of "target", "theta0", "time",
            "previous_torque". Without "time" the policy is a time-invariant feedback law and the
            time limit is a truncation that the learner bootstraps through. Without
            "previous_torque" the reward's torque-rate term is not Markov in what the agent sees.
        angle_error: append e = θ − target [rad], the regulation error, so that a network need
            not form the difference of two separately normalised inputs to the precision the
            final angle needs.
        fine_error: append tanh(e / fine_error), fine_error [rad] > 0 (None: not): e resolved near the
            target. Running normalisation scales e by its spread over whole moves (0.16-0.26 rad), so the
            few mrad of a settling band (1 % of the move: 2.5 mrad for 0.25 rad; 3 counts of an
            8192-count encoder) are ~0.01 of an input; tanh(e / 5 mrad) is 0.46 there.
        scale: None (SI units), "bounds" or "typical" (the state layout only).
"""


class AgentObservation(gym.ObservationWrapper, RecordConstructorArgs):
    __doc__ = "The agent's observation of FlexLink-v0 (single env; also transforms (B, D) batches).\n" + _OBSERVATION_DOC

    def __init__(self, env: gym.Env, drop: Sequence[str] = (), angle_error: bool = False, scale: str | None = None,
                 fine_error: float | None = None):
        RecordConstructorArgs.__init__(self, drop=list(drop), angle_error=angle_error, scale=scale, fine_error=fine_error)
        gym.ObservationWrapper.__init__(self, env)
        self._transform = _Observation(env.observation_space, drop, angle_error, scale, _flexlink_task(env, type(self).__name__),
                                       type(self).__name__, fine_error)
        self.observation_space = self._transform.space

    def observation(self, observation):
        return self._transform(observation)


class VectorAgentObservation(VectorWrapper):
    __doc__ = ("The agent's observation of FlexLink-v0 (vector env; observations (N, D), and `final_obs`).\n"
               + _OBSERVATION_DOC)

    def __init__(self, env: gym.vector.VectorEnv, drop: Sequence[str] = (), angle_error: bool = False,
                 scale: str | None = None, fine_error: float | None = None):
        super().__init__(env)
        self._transform = _Observation(env.single_observation_space, drop, angle_error, scale, _flexlink_task(env, type(self).__name__),
                                       type(self).__name__, fine_error)
        self.single_observation_space = self._transform.space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)

    def observation(self, observation):
        return self._transform(observation)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self._transform(obs), info

    def step(self, actions):
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        if "final_obs" in info:
            final = np.array(info["final_obs"], copy=True)
            for i in np.flatnonzero(info.get("_final_obs", np.ones(self.num_envs, dtype=bool))):
                if final[i] is not None:
                    final[i] = self._transform(final[i])
            info = {**info, "final_obs": final}
        return self._transform(obs), rewards, terminated, truncated, info


# ---------------------------------------------------------------------------------------------
# episode metrics


class _Metrics:
    """Per-row accumulators of the residual vibration and the peak torque."""

    def __init__(self, space: spaces.Box, task, size: int, residual_window: float, wrapper: str):
        layout = _layout(space, task, wrapper)
        self.theta_index, self.target_index = _angle_index(layout), layout.target
        self.state_layout = _true_state_layout(layout, task)  # with sensors θ comes from info["state"]
        duration = float(task.episode_duration) if task is not None else 1.0
        window = _check_weight("residual_window", residual_window, positive=True)
        self.window_start = duration - window
        self.resid = np.zeros(size)
        self.peak = np.zeros(size)
        self.ret = np.zeros(size)

    def clear(self, rows=slice(None)) -> None:
        self.resid[rows] = 0.0
        self.peak[rows] = 0.0
        self.ret[rows] = 0.0

    def add(self, rows: np.ndarray, reward, tip, sag, torque, time) -> None:
        dev = np.abs(np.asarray(tip, dtype=np.float64) - np.asarray(sag, dtype=np.float64))
        inside = np.asarray(time, dtype=np.float64) >= self.window_start - 1e-9
        self.resid[rows] = np.where(inside, np.maximum(self.resid[rows], dev), self.resid[rows])
        self.peak[rows] = np.maximum(self.peak[rows], np.abs(np.asarray(torque, dtype=np.float64)))
        self.ret[rows] += np.asarray(reward, dtype=np.float64)

    def finish(self, rows: np.ndarray, last_obs: np.ndarray, failure: np.ndarray,
               last_state: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The metrics of `rows` ending at raw observations last_obs (len(rows), D) and, with sensors,
        true states last_state (len(rows), 2+2n) (`info["state"]`)."""
        last = np.asarray(last_obs, dtype=np.float32)
        if self.state_layout is None:
            theta = last[..., self.theta_index]
        else:
            if last_state is None:
                raise ValueError("the sensor observation's final angle error needs info['state'] (the true state)")
            theta = np.asarray(last_state, dtype=np.float32)[..., self.state_layout.theta]
        return {
            "residual_vibration": self.resid[rows].copy(),
            "final_angle_error": np.abs(theta - last[..., self.target_index]).astype(np.float64),
            "peak_torque": self.peak[rows].copy(),
            "env_return": self.ret[rows].copy(),
            "failure": np.asarray(failure, dtype=bool),
        }


_METRICS_DOC = """
    At the end of each episode (terminated or truncated) puts FlexLink's domain metrics into
    `info["flexlink"]`:

    | key                  | meaning                                                               | unit |
    |----------------------|-----------------------------------------------------------------------|------|
    | `residual_vibration` | max \\|v_t − v_s(θ)\\| over the last `residual_window` of the episode   | m    |
    | `final_angle_error`  | \\|θ − target\\| of the last observation (sensors: θ of info["state"])  | rad  |
    | `peak_torque`        | max \\|τ\\| applied                                                     | N·m  |
    | `env_return`         | the episode's summed reward of the env it wraps                       | -    |
    | `failure`            | whether the episode ended on a failure                                | -    |

    Spaces are unchanged. It reads the raw observation and the step infos `tip_deflection`,
    `static_tip_deflection`, `torque` and `time`, so place it below `AgentObservation`.

    Args:
        residual_window: the window [s] at the end of the episode (the evaluation's 0.5 s).
"""


class EpisodeMetrics(gym.Wrapper, RecordConstructorArgs):
    __doc__ = "FlexLink's episode metrics in the final step's info (single env).\n" + _METRICS_DOC

    def __init__(self, env: gym.Env, residual_window: float = 0.5):
        RecordConstructorArgs.__init__(self, residual_window=residual_window)
        gym.Wrapper.__init__(self, env)
        self._m = _Metrics(env.observation_space, _flexlink_task(env, type(self).__name__), 1, residual_window, type(self).__name__)

    def reset(self, *, seed=None, options=None):
        self._m.clear()
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._m.add(np.array([0]), [reward], [info.get("tip_deflection", 0.0)],
                    [info.get("static_tip_deflection", 0.0)], [info.get("torque", 0.0)], [info.get("time", 0.0)])
        if terminated or truncated:
            state = info.get("state")
            metrics = self._m.finish(np.array([0]), obs[None, :], np.array([bool(info.get("failure"))]),
                                     None if state is None else np.asarray(state)[None, :])
            info = {**info, "flexlink": {k: (bool(v[0]) if k == "failure" else float(v[0])) for k, v in metrics.items()}}
            self._m.clear()
        return obs, reward, terminated, truncated, info


class VectorEpisodeMetrics(VectorWrapper):
    __doc__ = ("FlexLink's episode metrics in the final step's info (vector env): `info['flexlink']` (NEXT_STEP) or "
               "`info['final_info']['flexlink']` (SAME_STEP), arrays with the mask `_flexlink`.\n" + _METRICS_DOC)

    def __init__(self, env: gym.vector.VectorEnv, residual_window: float = 0.5):
        super().__init__(env)
        self._m = _Metrics(env.single_observation_space, _flexlink_task(env, type(self).__name__), self.num_envs, residual_window,
                           type(self).__name__)
        self._mode = _mode(env)
        self._pending = np.zeros(self.num_envs, dtype=bool)  # NEXT_STEP: rows whose next step is a reset

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        mask = (options or {}).get("reset_mask")
        rows = slice(None) if mask is None else np.asarray(mask, dtype=bool)
        self._m.clear(rows)
        self._pending[rows] = False
        return obs, info

    def step(self, actions):
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        done = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
        stepped = ~self._pending
        self._m.clear(self._pending)
        last, step_info = _last_step(obs, info, done, self._mode)
        rows = np.flatnonzero(stepped)
        n = self.num_envs

        def field(key):
            return np.asarray(step_info.get(key, np.zeros(n)), dtype=np.float64)[rows]

        self._m.add(rows, np.asarray(rewards, dtype=np.float64)[rows], field("tip_deflection"),
                    field("static_tip_deflection"), field("torque"), field("time"))
        if done.any():
            failure = np.zeros(n, dtype=bool)
            if "failure" in step_info:
                mask = step_info.get("_failure", np.ones(n, dtype=bool))
                failure = np.asarray([bool(mask[i] and step_info["failure"][i]) for i in range(n)])
            full = self._m.finish(np.arange(n), last, failure, step_info.get("state"))
            metrics = {k: np.where(done, v, np.zeros_like(v)) for k, v in full.items()}
            self._m.clear(done)
            info = dict(info)
            if self._mode == AutoresetMode.SAME_STEP and "final_info" in info:
                info["final_info"] = {**info["final_info"], "flexlink": metrics, "_flexlink": done.copy()}
            else:
                info["flexlink"], info["_flexlink"] = metrics, done.copy()
        self._pending = done.copy() if self._mode == AutoresetMode.NEXT_STEP else np.zeros(n, dtype=bool)
        return obs, rewards, terminated, truncated, info


# ---------------------------------------------------------------------------------------------
# training-only reward shaping


class _Shaping:
    def __init__(self, space, task, w_angle, angle_scale, w_vib, vib_scale, wrapper, w_progress=0.0, gamma=0.995,
                 w_calm=0.0, w_settle=0.0):
        self.layout = _layout(space, task, wrapper)
        self.state_layout = _true_state_layout(self.layout, task)  # with sensors θ and a come from info["state"]
        self.w_settle = _check_weight("w_settle", w_settle)
        self.w_calm = _check_weight("w_calm", w_calm)
        link = FlexibleLink(_nominal_params(None, task))
        self.tip = np.asarray(link.model.tip, dtype=np.float64)  # v_t = tip·a [m]
        self.sag0 = float(self.tip @ link.model.static_coordinates)  # v_s(0) [m]
        self.w_angle = _check_weight("w_angle", w_angle)
        self.angle_scale = _check_weight("angle_scale", angle_scale, positive=True)
        self.w_vib = _check_weight("w_vib", w_vib)
        self.vib_scale = _check_weight("vib_scale", vib_scale, positive=True)
        self.w_progress = _check_weight("w_progress", w_progress)
        self.gamma = _check_weight("gamma", gamma, positive=True)
        if self.gamma > 1.0:
            raise ValueError(f"gamma={gamma!r} is invalid: expected a number in (0, 1]")

    def _true(self, obs: np.ndarray, state) -> tuple[np.ndarray, np.ndarray]:
        """(θ [rad], a [m]) of the true state: from the raw observation (float64), or with sensors
        from the states (D,) or (B, 2+2n) of `info["state"]`."""
        if self.state_layout is None:
            return obs[..., self.layout.theta], obs[..., self.layout.a]
        if state is None:
            raise ValueError("the shaping of the sensor observation needs info['state'] (the true state)")
        x = np.asarray(state, dtype=np.float64)
        return x[..., self.state_layout.theta], x[..., self.state_layout.a]

    def potential(self, obs: np.ndarray, state: np.ndarray | None = None) -> np.ndarray:
        """Φ(s) of raw observations (D,) or (B, D) (and with sensors their true states `info["state"]`):
        the progress, calm and settle potentials (see the doc)."""
        o = np.asarray(obs, dtype=np.float64)
        lay = self.layout
        theta, a = self._true(o, state)
        target = o[..., lay.target]
        e = theta - target
        phi = -self.w_progress * np.abs(e) / PROGRESS_SCALE
        if self.w_calm > 0 or self.w_settle > 0:  # the nominal link's tip vibration about its static sag
            vib = a @ self.tip - np.cos(theta) * self.sag0
            if self.w_calm > 0:
                phi = phi - self.w_calm * np.abs(vib) / CALM_SCALE
            if self.w_settle > 0:  # log distances to the settling band (1 % of the move, 1 mm)
                theta0 = o[..., lay.theta0]
                eps = np.maximum(BAND_ANGLE * np.abs(target - theta0), BAND_ANGLE_MIN)
                phi = phi - self.w_settle * (np.log1p(np.abs(e) / eps) + np.log1p(np.abs(vib) / BAND_VIBRATION))
        return phi

    def cost(self, last_obs: np.ndarray, tip, sag, state: np.ndarray | None = None) -> np.ndarray:
        last = np.asarray(last_obs, dtype=np.float64)
        e = np.abs(self._true(last, state)[0] - last[..., self.layout.target])
        dv = np.abs(np.asarray(tip, dtype=np.float64) - np.asarray(sag, dtype=np.float64))
        return self.w_angle * np.minimum(e / self.angle_scale, 1.0) + self.w_vib * np.minimum(dv / self.vib_scale, 1.0)


PROGRESS_SCALE = 0.5  # [rad] angle error of progress potential −w_progress (the paper's move)
CALM_SCALE = 0.01  # [m] tip vibration of calm potential −w_calm

_SHAPING_DOC = """
    Training-only reward shaping:

        r' = r − w_angle·min(|e|/angle_scale, 1) − w_vib·min(|δv|/vib_scale, 1) + γΦ(s') − Φ(s)

    with e = θ − target [rad] and δv = v_t − v_s(θ) [m] after the step, and the progress
    potential Φ(s) = −w_progress·|e|/0.5 rad − w_calm·|δv|/0.01 m − w_settle·[ln(1 + |e|/ε_θ) +
    ln(1 + |δv|/ε_v)] with ε_θ, ε_v the settling band of the reward (a failed state keeps its Φ: with Φ = 0 there, a
    failure far from the target would be paid |Φ|). θ, a and δv are the true state's: with the sensor
    observation θ and a are read from `info["state"]` (training-only shaping may use what the agent does
    not see). The linear terms keep a
    constant pull towards exact rest at the target, and they move the optimum. The potential term
    does not (Ng, Harada & Russell 1999: potential-based shaping leaves the optimal policies of the
    γ-discounted return unchanged): FlexLink-v0's settling-band reward is flat far from the
    target, and the potential pays each step's progress towards it at once. The env's own reward
    is kept in `info["env_reward"]`; evaluation returns are always the env's reward. Spaces are
    unchanged; it reads the raw observation, so place it below `AgentObservation`.

    Args:
        w_angle, w_vib: weights (>= 0); angle_scale [rad], vib_scale [m]: the errors where each
            term saturates (> 0); w_progress, w_calm, w_settle: weights of the potential (>= 0); gamma: the
            discount of the potential term (in (0, 1]). With the learner's discount the term leaves the
            optimum exactly unchanged, but standing still then earns (γ − 1)Φ ≥ 0 a step, most far from
            the target, which a learner of a 200-step episode can settle into; with gamma = 1 it earns
            nothing, and an episode's shaping sums to Φ(end) − Φ(start): the end state's distance.
"""


class PrecisionReward(gym.Wrapper, RecordConstructorArgs):
    __doc__ = "Linear precision terms added to the reward (single env).\n" + _SHAPING_DOC

    def __init__(self, env: gym.Env, w_angle: float = 0.0, angle_scale: float = 0.05, w_vib: float = 0.0,
                 vib_scale: float = 0.005, w_progress: float = 0.0, gamma: float = 0.995, w_calm: float = 0.0,
                 w_settle: float = 0.0):
        RecordConstructorArgs.__init__(self, w_angle=w_angle, angle_scale=angle_scale, w_vib=w_vib, vib_scale=vib_scale,
                                       w_progress=w_progress, gamma=gamma, w_calm=w_calm, w_settle=w_settle)
        gym.Wrapper.__init__(self, env)
        self._s = _Shaping(env.observation_space, _flexlink_task(env, type(self).__name__), w_angle, angle_scale, w_vib, vib_scale,
                           type(self).__name__, w_progress, gamma, w_calm, w_settle)
        self._phi = 0.0

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._phi = float(self._s.potential(obs, info.get("state")))
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        state = info.get("state")
        cost = float(self._s.cost(obs, info.get("tip_deflection", 0.0), info.get("static_tip_deflection", 0.0), state))
        phi = float(self._s.potential(obs, state))
        shaped = float(reward) - cost + self._s.gamma * phi - self._phi
        self._phi = phi
        return obs, shaped, terminated, truncated, {**info, "env_reward": float(reward)}


class VectorPrecisionReward(VectorWrapper):
    __doc__ = "Linear precision terms added to the rewards (vector env; `info['env_reward']` (N,)).\n" + _SHAPING_DOC

    def __init__(self, env: gym.vector.VectorEnv, w_angle: float = 0.0, angle_scale: float = 0.05,
                 w_vib: float = 0.0, vib_scale: float = 0.005, w_progress: float = 0.0, gamma: float = 0.995,
                 w_calm: float = 0.0, w_settle: float = 0.0):
        super().__init__(env)
        self._s = _Shaping(env.single_observation_space, _flexlink_task(env, type(self).__name__), w_angle, angle_scale, w_vib,
                           vib_scale, type(self).__name__, w_progress, gamma, w_calm, w_settle)
        self._mode = _mode(env)
        self._pending = np.zeros(self.num_envs, dtype=bool)
        self._phi = np.zeros(self.num_envs)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        mask = (options or {}).get("reset_mask")
        rows = slice(None) if mask is None else np.asarray(mask, dtype=bool)
        self._pending[rows] = False
        # the reset rows' info holds their true state; the others keep their potential
        self._phi[rows] = self._s.potential(obs, info.get("state"))[rows]
        return obs, info

    def step(self, actions):
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        done = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
        last, step_info = _last_step(obs, info, done, self._mode)
        n = self.num_envs
        last_state = step_info.get("state")
        cost = self._s.cost(last, step_info.get("tip_deflection", np.zeros(n)),
                            step_info.get("static_tip_deflection", np.zeros(n)), last_state)
        cost -= self._s.gamma * self._s.potential(last, last_state) - self._phi
        cost[self._pending] = 0.0  # NEXT_STEP reset steps carry no transition
        self._phi = self._s.potential(obs, info.get("state"))  # the new episode's start where a row was reset
        env_reward = np.asarray(rewards, dtype=np.float64)
        info = {**info, "env_reward": env_reward.copy(), "_env_reward": ~self._pending}
        self._pending = done.copy() if self._mode == AutoresetMode.NEXT_STEP else np.zeros(n, dtype=bool)
        return obs, env_reward - cost, terminated, truncated, info


# ---------------------------------------------------------------------------------------------
# the true state for a privileged critic


_CRITIC_DOC = """
    Appends the true state x = [θ, a_1..a_n, θ̇, ȧ_1..ȧ_n] of `info["state"]` (2+2n entries, float32,
    bounded by FlexLink-v0's state bounds) to the observation of the env it wraps, as its last entries:

    | Num          | Observation                                   |
    |--------------|-----------------------------------------------|
    | 0 .. D−1     | the wrapped env's observation (D entries)     |
    | D .. D+2n+1  | θ [rad], a_i [m], θ̇ [rad/s], ȧ_i [m/s]        |

    With `plant=True` the episode's plant follows: the tip payload m_p [kg] and the modal damping
    ratio ξ [-] of `info["payload_mass"]` and `info["damping_ratio"]` at the reset (2 more entries,
    bounded by the env's randomisation ranges), for a critic that knows what the actor must infer.

    It is the outermost wrapper (after `HistoryObservation`): for a privileged critic that sees the
    true state while the actor does not (`agents.privileged.PrivilegedCriticPolicy` zeroes these
    entries on the actor's side). A deployed policy has no true state: what runs the actor fills
    them with anything (`agents.policy` with zeros), since the actor never reads them.
"""


#: entries CriticState(plant=True) appends after the state: payload mass [kg], damping ratio [-]
PLANT_ENTRIES = 2


class _CriticState:
    def __init__(self, space: spaces.Space, task: FlexLinkTask, wrapper: str, plant: bool):
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"{wrapper}: observation_space={space!r} is invalid: expected a flat Box")
        if not isinstance(plant, bool):
            raise ValueError(f"{wrapper}: plant={plant!r} is invalid: expected true or false")
        self.plant = plant
        self.size = int(task.state_size) + (PLANT_ENTRIES if plant else 0)
        state = task.state_index.state  # the state entries of the state observation's bounds
        low, high = [space.low, task.state_low[state]], [space.high, task.state_high[state]]
        if plant:
            p = task.params
            masses = task.payload_mass_range or (p.payload_mass, p.payload_mass)
            damping = task.damping_ratio_range or (p.damping_ratio, p.damping_ratio)
            low.append(np.array([masses[0], damping[0]]))
            high.append(np.array([masses[1], damping[1]]))
        self.space = spaces.Box(np.concatenate(low).astype(np.float32), np.concatenate(high).astype(np.float32),
                                dtype=np.float32)

    def __call__(self, obs: np.ndarray, state: np.ndarray, plant: np.ndarray | None = None) -> np.ndarray:
        """obs (D,) or (B, D), state (2+2n,) or (B, 2+2n), plant (2,) or (B, 2) [m_p kg, ξ] when `plant`
        -> (D+size,) or (B, D+size) float32."""
        parts = [np.asarray(obs, dtype=np.float32), np.asarray(state, dtype=np.float32)]
        if self.plant:
            parts.append(np.asarray(plant, dtype=np.float32))
        return np.concatenate(parts, axis=-1)


def critic_plant(info: Mapping[str, Any]) -> np.ndarray:
    """[payload_mass kg, damping_ratio] of a reset info: (2,) single, (B, 2) vector."""
    return np.stack([np.asarray(info["payload_mass"], dtype=np.float64),
                     np.asarray(info["damping_ratio"], dtype=np.float64)], axis=-1)


class CriticState(gym.Wrapper, RecordConstructorArgs):
    __doc__ = "The true state appended to the observation, for a privileged critic (single env).\n" + _CRITIC_DOC

    def __init__(self, env: gym.Env, plant: bool = False):
        RecordConstructorArgs.__init__(self, plant=plant)
        gym.Wrapper.__init__(self, env)
        self._c = _CriticState(env.observation_space, _flexlink_task(env, type(self).__name__), type(self).__name__,
                               plant)
        self.observation_space = self._c.space
        self.critic_size = self._c.size  # the entries appended: 2+2n (+2 with the plant)
        self._plant = np.zeros(PLANT_ENTRIES)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._plant = critic_plant(info)
        return self._c(obs, info["state"], self._plant), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._c(obs, info["state"], self._plant), reward, terminated, truncated, info


class VectorCriticState(VectorWrapper):
    __doc__ = ("The true state appended to the observations, for a privileged critic (vector env; also to "
               "`final_obs`, from `final_info['state']`).\n" + _CRITIC_DOC)

    def __init__(self, env: gym.vector.VectorEnv, plant: bool = False):
        super().__init__(env)
        task = _flexlink_task(env, type(self).__name__)
        self._c = _CriticState(env.single_observation_space, task, type(self).__name__, plant)
        self.single_observation_space = self._c.space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.critic_size = self._c.size  # the entries appended: 2+2n (+2 with the plant)
        self._state = np.zeros((self.num_envs, task.state_size))  # the last true state of every row
        self._plant = np.zeros((self.num_envs, PLANT_ENTRIES))  # every row's plant since its reset

    def append_state(self, obs: np.ndarray, state: np.ndarray, plant: np.ndarray | None = None) -> np.ndarray:
        """Observations (B, D) with true states (B, 2+2n) (and plants (B, 2) [m_p kg, ξ]) appended."""
        return self._c(obs, state, plant)

    def _remember(self, info: Mapping[str, Any]) -> None:
        rows = np.asarray(info.get("_state", np.ones(self.num_envs, dtype=bool)), dtype=bool)
        self._state[rows] = np.asarray(info["state"])[rows]
        if "payload_mass" in info:  # the rows reset by this call
            reset = np.asarray(info.get("_payload_mass", np.ones(self.num_envs, dtype=bool)), dtype=bool)
            self._plant[reset] = critic_plant(info)[reset]

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._remember(info)  # a partial reset's info holds the reset rows only
        return self._c(obs, self._state, self._plant), info

    def step(self, actions):
        plant = self._plant.copy()  # the plant of the episodes that end here (final_obs)
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        if "final_obs" in info:
            final = np.array(info["final_obs"], copy=True)
            states = info["final_info"]["state"]
            for i in np.flatnonzero(info.get("_final_obs", np.ones(self.num_envs, dtype=bool))):
                if final[i] is not None:
                    final[i] = self._c(final[i], states[i], plant[i])
            info = {**info, "final_obs": final}
        self._remember(info)
        return self._c(obs, self._state, self._plant), rewards, terminated, truncated, info


#: the vector form of each single-env wrapper (what the harness applies to the native vector env)
VECTOR_FORMS: dict[type, type] = {
    GravityFeedforwardAction: VectorGravityFeedforwardAction,
    TorqueRateAction: VectorTorqueRateAction,
    EpisodeMetrics: VectorEpisodeMetrics,
    PrecisionReward: VectorPrecisionReward,
    AgentObservation: VectorAgentObservation,
    HistoryObservation: VectorHistoryObservation,
    CriticState: VectorCriticState,
}

__all__ = ["AgentObservation", "CriticState", "EpisodeMetrics", "GravityFeedforwardAction", "HistoryObservation", "PrecisionReward", "TASK_FEATURES",
           "TorqueRateAction", "VECTOR_FORMS", "VectorAgentObservation", "VectorCriticState", "VectorEpisodeMetrics",
           "VectorGravityFeedforwardAction", "VectorHistoryObservation", "VectorPrecisionReward", "VectorTorqueRateAction", "typical_scales"]
