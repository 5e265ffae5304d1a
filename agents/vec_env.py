"""From FlexLink's native Gymnasium vector env to SB3's `VecEnv`, and the wrappers training uses.

SB3 cannot take a Gymnasium `VectorEnv`. `GymnasiumVecEnv` adapts one that resets finished
sub-envs in the same step (`AutoresetMode.SAME_STEP`):

- the returned observation of a finished sub-env is already the first one of the next episode;
  the last one is `info["final_obs"][i]` and goes to `infos[i]["terminal_observation"]`;
- `infos[i]["TimeLimit.truncated"] = truncated and not terminated`, so PPO bootstraps the value
  of a timed-out episode and not of a failed one;
- Gymnasium's dict-of-arrays info (with `_key` masks) becomes SB3's list of per-env dicts; a
  finished sub-env's info is its final step's info (`final_info`), its reset info goes to
  `reset_infos[i]`.

The training stack is `make_training_env`:

    native make_vec (SAME_STEP) -> GymnasiumVecEnv -> VecRescaleAction ([-1, 1] -> N·m, optionally
        plus the nominal link's gravity holding torque)
        -> VecEpisodeMetrics (residual vibration, final angle error) -> VecMonitor
        -> VecPrecisionReward (optional training-only shaping) -> VecAgentObs (optional) -> VecNormalize
"""

from __future__ import annotations

from typing import Any, Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecMonitor, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

ENV_ID = "FlexLink-v0"


def make_native_vec_env(num_envs: int, env_kwargs: Mapping[str, Any] | None = None, env_id: str = ENV_ID):
    """FlexLink's native batched vector env with same-step autoreset (what `GymnasiumVecEnv` needs)."""
    import flexlink_gym  # noqa: F401  (registers FlexLink-v0)

    if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
        raise ValueError(f"n_envs={num_envs!r} is invalid: expected an integer >= 1")
    kwargs = dict(env_kwargs or {})
    kwargs.setdefault("autoreset_mode", AutoresetMode.SAME_STEP)
    return gym.make_vec(env_id, num_envs=int(num_envs), vectorization_mode="vector_entry_point", **kwargs)


def split_infos(info: Mapping[str, Any], num_envs: int) -> list[dict[str, Any]]:
    """Gymnasium's vector info (arrays with `_key` masks, nested dicts) -> one dict per sub-env."""
    out: list[dict[str, Any]] = [{} for _ in range(num_envs)]
    for key, value in info.items():
        if key.startswith("_"):
            continue
        mask = info.get("_" + key)
        if isinstance(value, Mapping):
            parts = split_infos(value, num_envs)
            for i in range(num_envs):
                if mask is None or mask[i]:
                    out[i][key] = parts[i]
            continue
        for i in range(num_envs):
            if mask is None or mask[i]:
                out[i][key] = value[i] if _is_batched(value, num_envs) else value
    return out


def _is_batched(value: Any, num_envs: int) -> bool:
    return isinstance(value, (np.ndarray, list, tuple)) and len(value) == num_envs


class GymnasiumVecEnv(VecEnv):
    """SB3 `VecEnv` over a Gymnasium `VectorEnv` with `AutoresetMode.SAME_STEP` (see module doc)."""

    def __init__(self, env: gym.vector.VectorEnv):
        mode = env.metadata.get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                f"autoreset_mode={mode!r} is invalid: GymnasiumVecEnv needs AutoresetMode.SAME_STEP "
                "(make_vec(..., autoreset_mode=AutoresetMode.SAME_STEP))"
            )
        self.env = env  # before super().__init__, which reads render_mode through get_attr
        self._actions: np.ndarray | None = None
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)

    # --- VecEnv API ----------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        seeds = [s for s in self._seeds if s is not None]
        # The native env draws every sub-env from one generator: the first seed seeds the batch.
        seed = int(seeds[0]) if seeds else None
        options = self._common_options()
        obs, info = self.env.reset(seed=seed, options=options)
        self.reset_infos = split_infos(info, self.num_envs)
        self._reset_seeds()
        self._reset_options()
        return obs

    def _common_options(self) -> dict[str, Any] | None:
        opts = [o for o in self._options if o]
        if not opts:
            return None
        if len(opts) != self.num_envs or any(o != opts[0] for o in opts):
            raise ValueError("set_options with different options per sub-env is not supported by the native vector env")
        return opts[0]

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float32).reshape((self.num_envs, *self.action_space.shape))

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, terminated, truncated, info = self.env.step(self._actions)
        terminated = np.asarray(terminated, dtype=bool)
        truncated = np.asarray(truncated, dtype=bool)
        dones = terminated | truncated
        infos = split_infos(info, self.num_envs)
        if dones.any():
            final_obs = info["final_obs"]
            final_infos = split_infos(info["final_info"], self.num_envs) if "final_info" in info else infos
            for i in np.flatnonzero(dones):
                self.reset_infos[i] = {k: v for k, v in infos[i].items() if k not in ("final_obs", "final_info")}
                step_info = {k: v for k, v in final_infos[i].items() if k not in ("final_obs", "final_info")}
                step_info["terminal_observation"] = np.asarray(final_obs[i])
                step_info["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
                infos[i] = step_info
        return obs, np.asarray(rewards, dtype=np.float32), dones, infos

    def close(self) -> None:
        self.env.close()

    # --- attributes: the native env is one object for all sub-envs -----------------------
    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        target = self.env
        if not hasattr(target, attr_name):
            target = self.env.unwrapped
        value = getattr(target, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        if indices is not None and len(list(self._get_indices(indices))) != self.num_envs:
            raise ValueError("set_attr on a subset of sub-envs is not supported by the native vector env")
        setattr(self.env.unwrapped, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        result = getattr(self.env, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self):
        frames = self.env.render()
        return list(frames) if frames is not None else [None] * self.num_envs

    def render(self, mode: str | None = None):
        if (mode or self.render_mode) == "rgb_array":
            return super().render(mode="rgb_array")
        return super().render(mode)

    @property
    def unwrapped_vector_env(self) -> gym.vector.VectorEnv:
        return self.env.unwrapped


class GravityFeedforward:
    """τ_ff(θ) [N·m]: the torque that holds the nominal link at rest at θ (`FlexibleLink.holding_torque`).

    With it, the agent's action is the torque beyond gravity compensation of the nominal link.
    """

    def __init__(self, params=None):
        from flexlink_gym import FlexibleLink, LinkParams

        self.link = FlexibleLink(LinkParams.coerce(params))

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        return np.asarray(self.link.holding_torque(np.asarray(theta, dtype=np.float64)), dtype=np.float64)


class VecRescaleAction(VecEnvWrapper):
    """The agent acts in [-1, 1]; the env gets low + (a + 1)/2 · (high − low), here ±max_torque [N·m].

    With `feedforward` (a `GravityFeedforward`), the env gets τ_ff(θ) + that torque, θ the hub
    angle of the current observation (the env clips the sum to ±max_torque).
    """

    def __init__(self, venv: VecEnv, feedforward: "GravityFeedforward | None" = None):
        space = venv.action_space
        if not isinstance(space, spaces.Box):
            raise ValueError(f"action_space={space!r} is invalid: VecRescaleAction needs a Box")
        self.low = space.low.astype(np.float64)
        self.high = space.high.astype(np.float64)
        self.feedforward = feedforward
        self._theta = np.zeros(venv.num_envs)
        unit = spaces.Box(-1.0, 1.0, shape=space.shape, dtype=np.float32)
        super().__init__(venv, action_space=unit)

    def to_env(self, actions: np.ndarray) -> np.ndarray:
        return rescale_action(actions, self.low, self.high, self.feedforward, self._theta)

    def step_async(self, actions: np.ndarray) -> None:
        self.venv.step_async(self.to_env(actions))

    def reset(self) -> VecEnvObs:
        obs = self.venv.reset()
        self._theta = np.asarray(obs[:, 0], dtype=np.float64).copy()
        return obs

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        self._theta = np.asarray(obs[:, 0], dtype=np.float64).copy()
        return obs, rewards, dones, infos


def rescale_action(actions: np.ndarray, low: np.ndarray, high: np.ndarray, feedforward=None,
                   theta: np.ndarray | None = None) -> np.ndarray:
    """[-1, 1] -> [low, high], clipped first; plus feedforward(θ) and clipped again if given (float32)."""
    a = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
    out = low + 0.5 * (a + 1.0) * (high - low)
    if feedforward is not None:
        ff = feedforward(theta)
        out = np.clip(out + (ff[:, None] if out.ndim == 2 else ff.reshape(out.shape)), low, high)
    return out.astype(np.float32)


class VecEpisodeMetrics(VecEnvWrapper):
    """Puts FlexLink's domain metrics of each finished episode into `infos[i]["flexlink"]`.

    - `residual_vibration`: max |v_t − v_s(θ)| [m] over the last `residual_window` [s] of the episode
      (the tip deflection about static equilibrium, as the evaluation measures it);
    - `final_angle_error`: |θ − target| [rad] at the episode's end;
    - `peak_torque`: max |τ| applied [N·m].

    Reads the raw observation (θ at index 0, the target at index 2 + 2n) and the step infos
    `tip_deflection`, `static_tip_deflection`, `torque` and `time`; place it below VecNormalize.
    """

    def __init__(self, venv: VecEnv, n_modes: int, episode_duration: float = 1.0, residual_window: float = 0.5):
        super().__init__(venv)
        self.target_index = 2 + 2 * int(n_modes)
        self.window_start = float(episode_duration) - float(residual_window)
        self._resid = np.zeros(self.num_envs)
        self._peak = np.zeros(self.num_envs)

    def reset(self) -> VecEnvObs:
        self._resid[:] = 0.0
        self._peak[:] = 0.0
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        for i, info in enumerate(infos):
            if "tip_deflection" in info and float(info.get("time", 0.0)) >= self.window_start - 1e-9:
                dev = abs(float(info["tip_deflection"]) - float(info.get("static_tip_deflection", 0.0)))
                self._resid[i] = max(self._resid[i], dev)
            if "torque" in info:
                self._peak[i] = max(self._peak[i], abs(float(info["torque"])))
            if dones[i]:
                last = info.get("terminal_observation", obs[i])
                info["flexlink"] = {
                    "residual_vibration": float(self._resid[i]),
                    "final_angle_error": float(abs(last[0] - last[self.target_index])),
                    "peak_torque": float(self._peak[i]),
                    "failure": bool(info.get("failure", False)),
                }
                self._resid[i] = 0.0
                self._peak[i] = 0.0
        return obs, rewards, dones, infos


class VecPrecisionReward(VecEnvWrapper):
    """Training-only reward shaping: adds −w_angle·min(|e|/angle_scale, 1) − w_vib·min(|δv|/vib_scale, 1).

    e = θ − target [rad] and δv = v_t − v_s(θ) [m] after the step. The env's reward is quadratic
    near the goal (its gradient vanishes there); these linear terms keep a constant pull towards
    exact rest at the target, which is what the final angle error and the residual vibration
    measure. The env's own reward is kept in `infos[i]["env_reward"]`; evaluation returns are
    always the env's reward. Place it below VecNormalize (it reads raw observations).
    """

    def __init__(self, venv: VecEnv, n_modes: int, w_angle: float = 0.0, angle_scale: float = 0.05,
                 w_vib: float = 0.0, vib_scale: float = 0.005):
        super().__init__(venv)
        for name, value in (("w_angle", w_angle), ("w_vib", w_vib)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"reward_shaping.{name}={value!r} is invalid: expected a finite number >= 0")
        for name, value in (("angle_scale", angle_scale), ("vib_scale", vib_scale)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"reward_shaping.{name}={value!r} is invalid: expected a finite number > 0")
        self.target_index = 2 + 2 * int(n_modes)
        self.w_angle, self.angle_scale, self.w_vib, self.vib_scale = w_angle, angle_scale, w_vib, vib_scale

    def reset(self) -> VecEnvObs:
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        shaped = rewards.astype(np.float64).copy()
        for i, info in enumerate(infos):
            last = info.get("terminal_observation", obs[i]) if dones[i] else obs[i]
            e = abs(float(last[0]) - float(last[self.target_index]))
            dv = abs(float(info.get("tip_deflection", 0.0)) - float(info.get("static_tip_deflection", 0.0)))
            shaped[i] -= self.w_angle * min(e / self.angle_scale, 1.0) + self.w_vib * min(dv / self.vib_scale, 1.0)
            info["env_reward"] = float(rewards[i])
        return obs, shaped.astype(np.float32), dones, infos


#: names of the task features after the physical state [θ, a, θ̇, ȧ] in FlexLink-v0 observations
TASK_FEATURES = ("target", "theta0", "time")


class AgentObservation:
    """What the agent sees of a raw FlexLink-v0 observation (D,) or (B, D): one definition for
    training (`VecAgentObs`) and for `load_policy`.

    drop: task features removed (any of TASK_FEATURES). Without `time` the policy is a
    time-invariant feedback law, and the 1 s time limit is a truncation that PPO bootstraps
    through (TimeLimit.truncated), as it is for this regulation task.
    angle_error: append e = θ − target [rad], the regulation error, so that the network does not
    have to form the difference of two separately normalised inputs to the precision the final
    angle needs.
    """

    def __init__(self, obs_size: int, drop=(), angle_error: bool = False):
        unknown = sorted(set(drop) - set(TASK_FEATURES))
        if unknown:
            raise ValueError(f"drop_obs={list(drop)!r} is invalid: expected names among {list(TASK_FEATURES)}")
        first = obs_size - len(TASK_FEATURES)
        gone = {first + TASK_FEATURES.index(name) for name in drop}
        self.columns = np.array([i for i in range(obs_size) if i not in gone], dtype=np.int64)
        self.target_index = first
        self.angle_error = bool(angle_error)
        self.identity = not gone and not self.angle_error

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if self.identity:
            return obs
        out = obs[..., self.columns]
        if self.angle_error:
            err = obs[..., 0:1] - obs[..., self.target_index:self.target_index + 1]
            out = np.concatenate([out, err], axis=-1)
        return out

    def space(self, space: spaces.Box) -> spaces.Box:
        low, high = space.low[self.columns], space.high[self.columns]
        if self.angle_error:
            span = np.float32(space.high[0] + space.high[self.target_index])
            low, high = np.append(low, -span), np.append(high, span)
        return spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)


class VecAgentObs(VecEnvWrapper):
    """Applies an `AgentObservation` to observations and terminal observations."""

    def __init__(self, venv: VecEnv, transform: AgentObservation):
        self.transform = transform
        super().__init__(venv, observation_space=transform.space(venv.observation_space))

    def reset(self) -> VecEnvObs:
        return self.transform(self.venv.reset())

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        for i in np.flatnonzero(dones):
            if "terminal_observation" in infos[i]:
                infos[i]["terminal_observation"] = self.transform(infos[i]["terminal_observation"])
        return self.transform(obs), rewards, dones, infos


def make_training_env(
    n_envs: int, env_kwargs: Mapping[str, Any] | None = None, seed: int | None = None,
    normalize: Mapping[str, Any] | None = None, vecnormalize_path: str | None = None,
    training: bool = True, check_nan: bool = False, reward_shaping: Mapping[str, float] | None = None,
    gravity_feedforward: bool = False, drop_obs: tuple[str, ...] | list[str] = (), angle_error_obs: bool = False,
) -> VecEnv:
    """The SB3 training stack over the native vector env (see module doc).

    normalize: VecNormalize kwargs or None; vecnormalize_path: load saved statistics instead.
    """
    from stable_baselines3.common.vec_env import VecCheckNan

    native = make_native_vec_env(n_envs, env_kwargs)
    venv: VecEnv = GymnasiumVecEnv(native)
    task = native.unwrapped.task  # FlexLinkTask: the validated settings of the env
    n_modes, duration = int(task.n), float(task.episode_duration)
    feedforward = GravityFeedforward((env_kwargs or {}).get("params")) if gravity_feedforward else None
    venv = VecRescaleAction(venv, feedforward)
    venv = VecEpisodeMetrics(venv, n_modes=n_modes, episode_duration=duration)
    venv = VecMonitor(venv)  # episode returns of the env's own reward
    if reward_shaping:
        venv = VecPrecisionReward(venv, n_modes=n_modes, **dict(reward_shaping))
    transform = AgentObservation(venv.observation_space.shape[0], drop_obs, angle_error_obs)
    if not transform.identity:
        venv = VecAgentObs(venv, transform)
    if check_nan:
        venv = VecCheckNan(venv, raise_exception=True)
    if vecnormalize_path is not None:
        venv = VecNormalize.load(vecnormalize_path, venv)
        venv.training = training
    elif normalize is not None:
        venv = VecNormalize(venv, training=training, **dict(normalize))
    if seed is not None:
        venv.seed(int(seed))
    return venv


def find_wrapper(venv: VecEnv, cls: type) -> Any:
    """The first wrapper of type `cls` in a VecEnv stack, or None."""
    while True:
        if isinstance(venv, cls):
            return venv
        if not isinstance(venv, VecEnvWrapper):
            return None
        venv = venv.venv

