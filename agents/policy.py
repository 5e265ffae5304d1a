"""A trained PPO policy that takes raw FlexLink-v0 observations and returns torques in N·m.

    >>> from agents import load_policy
    >>> policy = load_policy("agents/pretrained")
    >>> env = gymnasium.make("FlexLink-v0", **policy.env_kwargs)
    >>> obs, _ = env.reset(seed=0)
    >>> torque, _ = policy.predict(obs)            # deterministic by default, like evaluate_policy

The VecNormalize observation normalisation of training is applied inside, with the saved
statistics and no updates; the [-1, 1] action of the network is rescaled to the env's torque Box.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml

from .vec_env import rescale_action

MODEL_FILE = "model.zip"
VECNORMALIZE_FILE = "vecnormalize.pkl"
CONFIG_FILE = "config.yml"


class FlexLinkPolicy:
    """SB3-style `predict` over a PPO model, its observation normaliser and the torque bounds."""

    def __init__(self, model, vecnormalize=None, env_kwargs: Mapping[str, Any] | None = None,
                 action_low: np.ndarray | None = None, action_high: np.ndarray | None = None,
                 gravity_feedforward: bool = False, drop_obs=(), angle_error_obs: bool = False):
        self.model = model
        self.vecnormalize = vecnormalize
        self.env_kwargs = dict(env_kwargs or {})
        if action_low is None or action_high is None:
            space = _env_action_space(self.env_kwargs)
            action_low, action_high = space.low, space.high
        self.action_low = np.asarray(action_low, dtype=np.float64)
        self.action_high = np.asarray(action_high, dtype=np.float64)
        self.observation_space = model.observation_space
        from .vec_env import AgentObservation

        obs_size = model.observation_space.shape[0] + len(tuple(drop_obs)) - int(bool(angle_error_obs))
        self.agent_observation = AgentObservation(obs_size, tuple(drop_obs), angle_error_obs)
        self.feedforward = None
        if gravity_feedforward:
            from .vec_env import GravityFeedforward

            self.feedforward = GravityFeedforward(self.env_kwargs.get("params"))

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """Raw FlexLink-v0 observation(s) -> what the network sees (features dropped, normalised)."""
        obs = self.agent_observation(obs)
        if self.vecnormalize is None or not getattr(self.vecnormalize, "norm_obs", False):
            return obs
        return self.vecnormalize.normalize_obs(obs).astype(np.float32)

    def predict(self, observation: np.ndarray, state=None, episode_start=None, deterministic: bool = True):
        """Raw observation(s) (obs_dim,) or (B, obs_dim) -> (torque(s) [N·m], state)."""
        action, state = self.model.predict(self.normalize(observation), state, episode_start, deterministic)
        theta = None
        if self.feedforward is not None:
            obs = np.asarray(observation, dtype=np.float64)
            theta = obs[..., 0].reshape(-1)
        return rescale_action(action, self.action_low, self.action_high, self.feedforward, theta), state

    def reset(self) -> None:
        """Stateless policy: nothing to reset (kept for the baselines' interface)."""


def _env_action_space(env_kwargs: Mapping[str, Any]):
    import gymnasium as gym

    import flexlink_gym  # noqa: F401

    env = gym.make("FlexLink-v0", **dict(env_kwargs))
    try:
        return env.action_space
    finally:
        env.close()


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
    hp = config.get("hyperparams", {})
    return FlexLinkPolicy(model, vecnormalize, env_kwargs, gravity_feedforward=bool(hp.get("gravity_feedforward", False)),
                          drop_obs=hp.get("drop_obs") or (), angle_error_obs=bool(hp.get("angle_error_obs", False)))
