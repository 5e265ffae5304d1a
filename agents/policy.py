"""A trained PPO policy that takes raw FlexLink-v0 observations and returns torques in N·m.

    >>> from agents import load_policy
    >>> policy = load_policy("agents/pretrained")
    >>> env = gymnasium.make("FlexLink-v0", **policy.env_kwargs)
    >>> obs, _ = env.reset(seed=0)
    >>> torque, _ = policy.predict(obs)            # deterministic by default, like evaluate_policy

The VecNormalize observation normalisation of training is applied inside, with the saved
statistics and no updates; the [-1, 1] action of the network becomes a torque through the run's
`flexlink_gym.wrappers` action wrapper of the run's `AgentSettings` (from config.yml):
`TorqueRateAction` or `GravityFeedforwardAction`.

Any model a run writes loads with its own statistics: `load_policy(run, model_file=...)` takes
model.zip (default), last_model.zip, eval/best_model.zip (or "best_model.zip") and
checkpoints/rl_model_<steps>_steps.zip (see `agents.run_dir.RunDir`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from flexlink_gym.wrappers import AgentObservation

from .config import AgentSettings
from .run_dir import RunDir, read_config  # noqa: F401  (read_config: also agents.policy's)


class FlexLinkPolicy:
    """SB3-style `predict` over a PPO model, its observation normaliser and the agent-side wrappers.

    The raw observation goes through the run's `AgentObservation` (then VecNormalize); the
    network's [-1, 1] action goes through its action wrapper to a torque [N·m]: the
    very wrappers of training (`flexlink_gym.wrappers`), built on the env of `env_kwargs`.
    """

    def __init__(self, model, vecnormalize=None, env_kwargs: Mapping[str, Any] | None = None,
                 agent: AgentSettings | None = None):
        self.model = model
        self.vecnormalize = vecnormalize
        self.env_kwargs = dict(env_kwargs or {})
        self.agent = agent if agent is not None else AgentSettings()
        self.observation_space = model.observation_space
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


def load_policy(run_dir: str | Path, model_file: str | None = None, device: str = "cpu",
                trusted: bool = False) -> FlexLinkPolicy:
    """The policy of a training run directory (model.zip, vecnormalize.json, config.yml).

    model_file: another model of the run, relative to it or by name ("last_model.zip",
    "best_model.zip" = eval/best_model.zip, "checkpoints/rl_model_512_steps.zip"); its VecNormalize
    statistics are the ones saved with it (`RunDir.stats_for`). `policy.env_kwargs` are the
    gymnasium.make kwargs of training (domain-randomisation ranges included).

    Safe by default: nothing from the run is unpickled (`agents.run_files`): the statistics are
    JSON, the model's pickled entries are rebuilt from config.yml and its weights are read with
    torch.load(weights_only=True). A run that holds pickles (*.pkl) is refused unless trusted=True,
    which unpickles its statistics and the model's entries as SB3 and RL Zoo do: only for a run
    directory whose author you trust.
    """
    from .run_files import load_model, load_statistics, refuse_pickles, statistics_venv

    run = RunDir(run_dir)
    if not run.root.is_dir():
        raise ValueError(f"run_dir={str(run_dir)!r} is invalid: not a directory")
    refuse_pickles(run.root, trusted)
    config = read_config(run.root)
    model_path = run.model_path(model_file)
    if not model_path.is_file():
        raise ValueError(f"run_dir={str(run_dir)!r} is invalid: no {model_path.name} in it")
    hp = config.get("hyperparams", {})
    agent = AgentSettings.from_hyperparams(hp)
    env_kwargs = dict(config.get("env_kwargs", {}))
    venv = statistics_venv(config)  # the agent's env: its spaces stand in for the model's pickled ones
    model = load_model(model_path, hp, venv.observation_space, venv.action_space, device=device, trusted=trusted)
    vecnormalize = None
    stats_path = run.stats_for(model_path)
    legacy = stats_path.with_suffix(".pkl")
    if stats_path.is_file():
        vecnormalize = load_statistics(stats_path, venv, training=False)
    elif trusted and legacy.is_file():  # a run written before the statistics were JSON
        vecnormalize = _unpickle_statistics(legacy, venv)
    elif hp.get("normalize"):
        raise ValueError(f"run_dir={str(run_dir)!r} is invalid: the run normalises observations but has no "
                         f"{stats_path.relative_to(run.root)} for {model_path.relative_to(run.root)}")
    return FlexLinkPolicy(model, vecnormalize, env_kwargs, agent)


def _unpickle_statistics(path: Path, venv):
    """A trusted VecNormalize pickle (this runs any code the file names)."""
    from stable_baselines3.common.vec_env import VecNormalize

    try:
        vecnormalize = VecNormalize.load(str(path), venv)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a corrupt file
        raise ValueError(f"{str(path)!r} is not a valid VecNormalize pickle: {type(exc).__name__}: {exc}") from None
    vecnormalize.training = False
    return vecnormalize
