"""From FlexLink's native Gymnasium vector env to SB3's `VecEnv`, and the training stack.

SB3 cannot take a Gymnasium `VectorEnv`. `GymnasiumVecEnv` adapts one that resets finished
sub-envs in the same step (`AutoresetMode.SAME_STEP`):

- the returned observation of a finished sub-env is already the first one of the next episode;
  the last one is `info["final_obs"][i]` and goes to `infos[i]["terminal_observation"]`;
- `infos[i]["TimeLimit.truncated"] = truncated and not terminated`, so PPO bootstraps the value
  of a timed-out episode and not of a failed one;
- Gymnasium's dict-of-arrays info (with `_key` masks) becomes SB3's list of per-env dicts; a
  finished sub-env's info is its final step's info (`final_info`), its reset info goes to
  `reset_infos[i]`.

The training stack is `make_training_env`: the agent-side transforms are the Gymnasium vector
wrappers of `flexlink_gym.wrappers` (the same ones an RL Zoo yml or a CleanRL script names),
applied to the native vector env before it is adapted (`AgentSettings.wrap_vector_env`):

    native make_vec (SAME_STEP) -> VectorGravityFeedforwardAction ([-1, 1] -> N·m, optionally
        around the nominal link's gravity holding torque) or VectorTorqueRateAction ([-1, 1] -> the
        torque's change) -> VectorEpisodeMetrics (residual
        vibration, final angle error: infos[i]["flexlink"]) -> VectorPrecisionReward (optional
        training-only shaping) -> VectorAgentObservation (optional) -> VectorHistoryObservation
        (optional: the last k agent observations and actions, the policy's memory)
        -> GymnasiumVecEnv -> VecMonitor -> VecNormalize
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Mapping

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecMonitor, VecNormalize

if TYPE_CHECKING:
    from .config import AgentSettings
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


def make_training_env(
    n_envs: int, env_kwargs: Mapping[str, Any] | None = None, seed: int | None = None,
    normalize: Mapping[str, Any] | None = None, vecnormalize_path: str | None = None,
    training: bool = True, check_nan: bool = False, agent: "AgentSettings | None" = None,
) -> VecEnv:
    """The SB3 training stack over the native vector env (see module doc).

    agent: the agent-side settings (default: plain [-1, 1] torque, the raw observation);
    normalize: VecNormalize kwargs or None; vecnormalize_path: load saved statistics instead.
    """
    from stable_baselines3.common.vec_env import VecCheckNan

    from .config import AgentSettings

    agent = agent if agent is not None else AgentSettings()
    native = make_native_vec_env(n_envs, env_kwargs)
    wrapped = agent.wrap_vector_env(native, training=training)
    venv: VecEnv = GymnasiumVecEnv(wrapped)
    venv = VecMonitor(venv)  # episode returns of the reward PPO sees (the env's, unless shaped)
    if check_nan:
        venv = VecCheckNan(venv, raise_exception=True)
    if vecnormalize_path is not None:  # plain JSON statistics (agents.run_files), never a pickle
        from .run_files import load_statistics

        venv = load_statistics(vecnormalize_path, venv, training=training)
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

