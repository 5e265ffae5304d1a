"""A trained PPO policy that takes raw FlexLink-v0 observations and returns torques in N·m.

    >>> from agents import load_policy
    >>> policy = load_policy("agents/pretrained")
    >>> env = gymnasium.make("FlexLink-v0", **policy.env_kwargs)
    >>> obs, _ = env.reset(seed=0)
    >>> torque, _ = policy.predict(obs)            # deterministic by default, like evaluate_policy

The VecNormalize observation normalisation of training is applied inside, with the saved
statistics and no updates; the [-1, 1] action of the network becomes a torque through the run's
`flexlink_gym.wrappers.GravityFeedforwardAction` (the run's `AgentSettings`, from config.yml).

Runs trained before FlexLink-v0 observed the previous torque (its 2n+6th entry, `previous_torque`)
keep loading: when the saved model's observation size is the one its settings give with
`previous_torque` dropped too, the policy's `AgentObservation` drops it (`policy.legacy_observation`),
so the network sees exactly the observation it was trained on. Their configs' reward weights of
the old reward (`w_angle`, `w_vib`, `w_rate`, `w_torque`: OBSOLETE_ENV_KWARGS) are left out of
`policy.env_kwargs` (kept in `policy.obsolete_env_kwargs`): they no longer exist, and the env's
current reward is what evaluation reports.
"""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml

from flexlink_gym.wrappers import AgentObservation

from .config import AgentSettings

MODEL_FILE = "model.zip"
VECNORMALIZE_FILE = "vecnormalize.pkl"
CONFIG_FILE = "config.yml"
#: env kwargs of run configs that FlexLink-v0 no longer accepts (the reward weights before the settling-band reward)
OBSOLETE_ENV_KWARGS = ("w_angle", "w_vib", "w_rate", "w_torque")
#: the observation feature that runs trained on the older FlexLink-v0 observation did not see
LEGACY_FEATURE = "previous_torque"


class FlexLinkPolicy:
    """SB3-style `predict` over a PPO model, its observation normaliser and the agent-side wrappers.

    The raw observation goes through the run's `AgentObservation` (then VecNormalize); the
    network's [-1, 1] action goes through its `GravityFeedforwardAction` to a torque [N·m]: the
    very wrappers of training (`flexlink_gym.wrappers`), built on the env of `env_kwargs`.
    """

    def __init__(self, model, vecnormalize=None, env_kwargs: Mapping[str, Any] | None = None,
                 agent: AgentSettings | None = None):
        self.model = model
        self.vecnormalize = vecnormalize
        self.env_kwargs = dict(env_kwargs or {})
        self.agent = agent if agent is not None else AgentSettings()
        self.observation_space = model.observation_space
        self.legacy_observation = False  # load_policy: True for a run trained without previous_torque
        self.obsolete_env_kwargs: dict[str, Any] = {}  # load_policy: the run's env kwargs FlexLink-v0 dropped
        env = self.agent.wrap_env(_make_env(self.env_kwargs))
        self._obs_wrapper = env if isinstance(env, AgentObservation) else None
        self._action_wrapper = env if self._obs_wrapper is None else env.env
        self.action_space = self._action_wrapper.env.action_space  # the env's torque Box [N·m]
        if self._obs_wrapper is not None and self._obs_wrapper.observation_space.shape != model.observation_space.shape:
            raise ValueError(f"agent settings {self.agent} give observations of shape "
                             f"{self._obs_wrapper.observation_space.shape}, the model expects {model.observation_space.shape}")
        env.close()

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """Raw FlexLink-v0 observation(s) -> what the network sees (the agent's observation, normalised)."""
        obs = np.asarray(obs, dtype=np.float32)
        if self._obs_wrapper is not None:
            obs = self._obs_wrapper.observation(obs)
        if self.vecnormalize is None or not getattr(self.vecnormalize, "norm_obs", False):
            return obs
        return self.vecnormalize.normalize_obs(obs).astype(np.float32)

    def predict(self, observation: np.ndarray, state=None, episode_start=None, deterministic: bool = True):
        """Raw observation(s) (obs_dim,) or (B, obs_dim) -> (torque(s) [N·m], state)."""
        action, state = self.model.predict(self.normalize(observation), state, episode_start, deterministic)
        return self._action_wrapper.torque_for(action, observation), state

    def reset(self) -> None:
        """Stateless policy: nothing to reset (kept for the baselines' interface)."""


def _make_env(env_kwargs: Mapping[str, Any]):
    import gymnasium as gym

    import flexlink_gym  # noqa: F401

    return gym.make("FlexLink-v0", **dict(env_kwargs))


def read_config(run_dir: str | Path) -> dict[str, Any]:
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        raise ValueError(f"run_dir={str(run_dir)!r} is invalid: no {CONFIG_FILE} in it")
    with open(path) as f:
        return yaml.safe_load(f) or {}


def load_policy(run_dir: str | Path, model_file: str | None = None, device: str = "cpu") -> FlexLinkPolicy:
    """The policy of a training run directory (model.zip, vecnormalize.pkl, config.yml).

    model_file: another model in the run (e.g. "best_model.zip"); its VecNormalize stats are the
    matching `best_vecnormalize.pkl` when present. `policy.env_kwargs` are the gymnasium.make
    kwargs of training (domain-randomisation ranges included).
    """
    from stable_baselines3 import PPO

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"run_dir={str(run_dir)!r} is invalid: not a directory")
    config = read_config(run_dir)
    model_path = run_dir / (model_file or MODEL_FILE)
    if not model_path.is_file():
        raise ValueError(f"run_dir={str(run_dir)!r} is invalid: no {model_path.name} in it")
    model = PPO.load(model_path, device=device)
    stats_name = VECNORMALIZE_FILE
    if model_file and model_file.startswith("best_") and (run_dir / "best_vecnormalize.pkl").is_file():
        stats_name = "best_vecnormalize.pkl"
    vecnormalize = None
    stats_path = run_dir / stats_name
    if stats_path.is_file():
        with open(stats_path, "rb") as f:
            vecnormalize = pickle.load(f)
        vecnormalize.training = False
    elif config.get("hyperparams", {}).get("normalize"):
        raise ValueError(f"run_dir={str(run_dir)!r} is invalid: the run normalises observations but has no {stats_name}")
    env_kwargs = dict(config.get("env_kwargs", {}))
    obsolete = {k: env_kwargs.pop(k) for k in OBSOLETE_ENV_KWARGS if k in env_kwargs}
    agent = AgentSettings.from_hyperparams(config.get("hyperparams", {}))
    legacy = _legacy_settings(agent, env_kwargs, model.observation_space.shape)
    policy = FlexLinkPolicy(model, vecnormalize, env_kwargs, legacy or agent)
    policy.legacy_observation = legacy is not None
    policy.obsolete_env_kwargs = obsolete
    return policy


def _agent_obs_shape(agent: AgentSettings, env_kwargs: Mapping[str, Any]) -> tuple[int, ...]:
    env = agent.wrap_env(_make_env(env_kwargs))
    try:
        return tuple(env.observation_space.shape)
    finally:
        env.close()


def _legacy_settings(agent: AgentSettings, env_kwargs: Mapping[str, Any],
                     model_shape: tuple[int, ...]) -> AgentSettings | None:
    """The settings with `previous_torque` dropped when only they match the model's observation
    shape (a run trained on the older FlexLink-v0 observation), else None."""
    if LEGACY_FEATURE in agent.drop_obs or _agent_obs_shape(agent, env_kwargs) == tuple(model_shape):
        return None
    legacy = dataclasses.replace(agent, drop_obs=tuple(agent.drop_obs) + (LEGACY_FEATURE,))
    return legacy if _agent_obs_shape(legacy, env_kwargs) == tuple(model_shape) else None
