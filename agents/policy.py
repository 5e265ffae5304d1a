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

A run whose agent sees a history (`HistoryObservation` last in its `env_wrapper`) has memory, and
its policy follows SB3's recurrent protocol: `predict(obs, state, episode_start)` returns the
history as `state` (one row per observation, `HISTORY_STATE` below), and a row starts afresh
where `episode_start` is True (or when `state` is None), exactly as the training wrapper resets:

    torque, state = policy.predict(obs, state=None, episode_start=np.array([True]))
    torque, state = policy.predict(obs, state=state, episode_start=np.array([False]))

A RecurrentPPO run (`policy: MlpLstmPolicy`) has memory too: its `state` is sb3-contrib's LSTM state
((hidden, cell), each (layers, B, cells)), threaded and reset by `episode_start` the same way.

A run with a privileged critic (`CriticState` last in its `env_wrapper`, `policy:
PrivilegedCriticPolicy`) trained on observations with the true state appended for its critic; its
actor never reads those entries, so `predict` fills them with zeros and runs from the raw
observation alone (a sensor run: from the sensors alone).

A full-state run also runs from the sensors: `load_policy(run, sensors={})` (or a dict of
`flexlink_gym.sensors.SensorSettings`) returns it fed a Kalman estimate of the state
(`agents.baselines.EstimatedStatePolicy.for_run`: certainty equivalence). A run trained on its
nominal link gets the filter `lqg` uses. A run whose payload was randomised gets the payload read
off the root strain at rest and refined by every later reading, and with its damping randomised
too a bank of filters over that range, weighed by their innovations
(`flexlink_gym.estimation.MultipleModelFilter`). Its
`predict` takes the sensor observation and threads the filter state as SB3's `state`, and its
`env_kwargs` are the run's with that sensor observation.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from flexlink_gym.wrappers import AgentObservation, CriticState, HistoryObservation

from .config import AgentSettings
from .run_dir import RunDir, read_config  # noqa: F401  (read_config: also agents.policy's)


def is_recurrent(policy) -> bool:
    """Whether an SB3 policy network is sb3-contrib's RecurrentActorCriticPolicy (an LSTM before its heads)."""
    return hasattr(policy, "lstm_actor")


class FlexLinkPolicy:
    """SB3-style `predict` over a PPO model, its observation normaliser and the agent-side wrappers.

    The raw observation goes through the run's `AgentObservation` (then VecNormalize); the
    network's [-1, 1] action goes through its action wrapper to a torque [N·m]: the
    very wrappers of training (`flexlink_gym.wrappers`), built on the env of `env_kwargs`.
    With a history its state is HISTORY_STATE (module docstring).
    """

    #: state of a history policy, per row: [the ([D +] k·D + k·A) entries the network saw last (HistoryObservation's
    #: layout), the [-1, 1] action (A,) it took then]; None for a memoryless policy
    HISTORY_STATE = "history view, last action"

    def __init__(self, model, vecnormalize=None, env_kwargs: Mapping[str, Any] | None = None,
                 agent: AgentSettings | None = None):
        self.model = model
        self.vecnormalize = vecnormalize
        self.env_kwargs = dict(env_kwargs or {})
        self.agent = agent if agent is not None else AgentSettings()
        self.observation_space = model.observation_space
        env = outer = self.agent.wrap_env(_make_env(self.env_kwargs))
        # the critic's entries (CriticState: true state, plant), zero-filled for the actor, which never reads them
        self._critic_entries = env.critic_size if isinstance(env, CriticState) else 0
        env = env.env if self._critic_entries else env
        self._history_wrapper = env if isinstance(env, HistoryObservation) else None
        if self._history_wrapper is not None:
            env = env.env
        self._obs_wrapper = env if isinstance(env, AgentObservation) else None
        self._action_wrapper = env if self._obs_wrapper is None else env.env
        self.action_space = self._action_wrapper.env.action_space  # the env's torque Box [N·m]
        if outer is not self._action_wrapper and outer.observation_space.shape != model.observation_space.shape:
            raise ValueError(f"agent settings {self.agent} give observations of shape "
                             f"{outer.observation_space.shape}, the model expects {model.observation_space.shape}")
        outer.close()

    @property
    def has_memory(self) -> bool:
        """True when the agent sees a history or has an LSTM: `predict` then needs `state` and `episode_start`
        threaded."""
        return self._history_wrapper is not None or is_recurrent(self.model.policy)

    def agent_observation(self, obs: np.ndarray) -> np.ndarray:
        """Raw FlexLink-v0 observation(s) -> the agent's observation (AgentObservation), before any history."""
        obs = np.asarray(obs, dtype=np.float32)
        return self._obs_wrapper.observation(obs) if self._obs_wrapper is not None else obs

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """Raw FlexLink-v0 observation(s) -> what a memoryless network sees (the agent's observation, normalised).
        A history policy's network sees a history: `remember` builds it from the state."""
        if self._history_wrapper is not None:
            raise ValueError("normalize(obs) is invalid for a policy with a history: what its network sees depends "
                             "on the state (use remember(obs, state, episode_start))")
        return self._normalized(self.agent_observation(obs))

    def _normalized(self, obs: np.ndarray) -> np.ndarray:
        if self._critic_entries:
            obs = np.concatenate([obs, np.zeros((*np.shape(obs)[:-1], self._critic_entries), dtype=np.float32)], axis=-1)
        if self.vecnormalize is None or not getattr(self.vecnormalize, "norm_obs", False):
            return obs
        return self.vecnormalize.normalize_obs(obs).astype(np.float32)

    def predict(self, observation: np.ndarray, state=None, episode_start=None, deterministic: bool = True):
        """Raw observation(s) (obs_dim,) or (B, obs_dim) -> (torque(s) [N·m], state).

        With a history, `state` is HISTORY_STATE (B, k·D + k·A + A) and rows whose `episode_start` is
        True, or all rows when `state` is None, begin a new history at this observation."""
        if self._history_wrapper is None:
            action, state = self.model.predict(self.normalize(observation), state, episode_start, deterministic)
            return self._action_wrapper.torque_for(action, observation), state
        seen, state = self.remember(observation, state, episode_start)
        single = np.ndim(observation) == 1
        action, _ = self.model.predict(self._normalized(seen[0] if single else seen), None, None, deterministic)
        action = np.clip(action, self.model.action_space.low, self.model.action_space.high)  # as PPO steps the env
        if state.shape[1] > seen.shape[1]:  # the history stacks actions: keep this one for the next step
            state[:, seen.shape[1]:] = np.asarray(action, dtype=np.float32).reshape(state.shape[0], -1)
        return self._action_wrapper.torque_for(action, observation), state

    def remember(self, observation: np.ndarray, state=None, episode_start=None) -> tuple[np.ndarray, np.ndarray]:
        """(the history the network sees now (B, k·D + k·A), the new state): the history of `state`
        advanced by this observation and the action stored in `state`, or begun afresh at it (as
        `HistoryObservation` does at reset) where `episode_start` is True or `state` is None."""
        buffer = self._history_wrapper.history
        obs = np.atleast_2d(self.agent_observation(observation))
        rows = obs.shape[0]
        view_size = buffer.space.shape[0]
        width = view_size + buffer.act_size
        history = type(buffer)(self._history_wrapper.env.observation_space, self._history_wrapper.env.action_space,
                               buffer.k, rows, buffer.actions, type(self).__name__, buffer.first)
        if state is None:
            fresh = np.ones(rows, dtype=bool)
            last = np.zeros((rows, buffer.act_size), dtype=np.float32)
        else:
            state = np.asarray(state, dtype=np.float32)
            if state.shape != (rows, width):
                raise ValueError(f"state has shape {state.shape}: expected ({rows}, {width}) ({self.HISTORY_STATE}) "
                                 "or None")
            history.load(state[:, :view_size])
            last = state[:, view_size:]
            fresh = np.zeros(rows, dtype=bool) if episode_start is None else np.asarray(
                np.broadcast_to(np.asarray(episode_start, dtype=bool).ravel(), (rows,)))
        going = np.flatnonzero(~fresh)
        history.push(going, obs[going], last[going])
        history.start(np.flatnonzero(fresh), obs[fresh])
        seen = history.view()
        return seen, np.concatenate([seen, np.zeros((rows, buffer.act_size), dtype=np.float32)], axis=1)

    def reset(self) -> None:
        """Stateless policy: nothing to reset (kept for the baselines' interface)."""


def _make_env(env_kwargs: Mapping[str, Any]):
    import gymnasium as gym

    import flexlink_gym  # noqa: F401

    return gym.make("FlexLink-v0", **dict(env_kwargs))


def load_policy(run_dir: str | Path, model_file: str | None = None, device: str = "cpu",
                trusted: bool = False, sensors: Mapping[str, Any] | None = None):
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

    sensors: None for the run's own observation (a `FlexLinkPolicy`); a dict of sensor settings ({}
    for the defaults) drives a full-state run from those sensors through the Kalman filter its training
    calls for (`EstimatedStatePolicy.for_run`; ValueError for a run that observes the sensors itself).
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
    policy = FlexLinkPolicy(model, vecnormalize, env_kwargs, agent)
    if sensors is None:
        return policy
    if env_kwargs.get("observation", "state") != "state":
        raise ValueError(f"sensors={dict(sensors)!r} is invalid for run_dir={str(run_dir)!r}: the run observes "
                         f"observation={env_kwargs['observation']!r}; expected a run on the state observation")
    from .baselines import EstimatedStatePolicy

    return EstimatedStatePolicy.for_run(policy, sensors=sensors)


def _unpickle_statistics(path: Path, venv):
    """A trusted VecNormalize pickle (this runs any code the file names)."""
    from stable_baselines3.common.vec_env import VecNormalize

    try:
        vecnormalize = VecNormalize.load(str(path), venv)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a corrupt file
        raise ValueError(f"{str(path)!r} is not a valid VecNormalize pickle: {type(exc).__name__}: {exc}") from None
    vecnormalize.training = False
    return vecnormalize
