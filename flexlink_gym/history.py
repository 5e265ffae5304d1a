"""A history of the last k observations and actions as the observation: memory for a feedforward policy.

A policy that must identify something it is not told (FlexLink-v0's payload, say) needs to see
how the plant answered its torques. `HistoryObservation` (single env) and
`VectorHistoryObservation` (any `gymnasium.vector.VectorEnv`, the native
`gym.make_vec("FlexLink-v0", num_envs=N)` included) give it the last k of both, with one
transform (`HistoryBuffer`) behind the two forms:

    env = HistoryObservation(gym.make("FlexLink-v0"), k=4)
    envs = VectorHistoryObservation(gym.make_vec("FlexLink-v0", num_envs=8), k=4)
    env_wrapper: [{flexlink_gym.history.HistoryObservation: {k: 4}}]        # RL Zoo yml

Observation at step t (k·D + k·A entries, float32), with o the wrapped env's observation (D,) and
a the action passed to `step` (A,), before any clipping by the env:

| Num                 | Observation                                     |
|---------------------|-------------------------------------------------|
| 0 .. k·D−1          | o_{t−k+1}, …, o_t: oldest first, the newest last |
| k·D .. k·D+k·A−1    | a_{t−k}, …, a_{t−1}: oldest first; a_{t−1} led to o_t |

With `first=True` the episode's first observation o_0 (D entries) comes ahead of them all, for the
whole episode: what the plant looked like at rest (for FlexLink-v0, the static sag and the holding
torque that a payload sets) stays in view after it has left the last k.

The bounds are the wrapped spaces' bounds, tiled. **At reset** (and for the rows of a vector env
that reset) the history is filled with the reset observation repeated k times and with zero
actions (for FlexLink-v0 a zero action is zero torque: the padding says "no torque was applied",
not "the link was held"). With `actions=False` only the k observations are stacked.

Vector autoreset: NEXT_STEP rows that ended on the previous step restart their history from the
reset observation that this step returns (their action is ignored by the env and not stored);
SAME_STEP rows that end have `info["final_obs"][i]` replaced by their stacked final history,
then restart from the new episode's first observation; DISABLED rows restart on
`reset(options={"reset_mask": mask})`. No other row's history is touched.

This module needs gymnasium and numpy only.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import RecordConstructorArgs
from gymnasium.vector import AutoresetMode, VectorWrapper
from gymnasium.vector.utils import batch_space

from .physics.checks import check_integer


def _flat_box(space: spaces.Space, name: str, wrapper: str) -> spaces.Box:
    if not isinstance(space, spaces.Box):
        raise ValueError(f"{wrapper}: {name}={space!r} is invalid: expected a gymnasium.spaces.Box")
    return space


class HistoryBuffer:
    """The last k observations (B, k, D) and actions (B, k, A) of B rows, with `first` each row's first observation
    (B, D) too; `view()` flattens them (B, [D +] k·D + k·A)."""

    def __init__(self, observation_space: spaces.Box, action_space: spaces.Box, k: int, rows: int, actions: bool,
                 wrapper: str, first: bool = False):
        obs_space = _flat_box(observation_space, "observation_space", wrapper)
        act_space = _flat_box(action_space, "action_space", wrapper)
        for name, value in (("actions", actions), ("first", first)):
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f"{name}={value!r} is invalid: expected true or false")
        self.k = check_integer("k", k, low=1)
        self.actions, self.first = bool(actions), bool(first)
        self.obs_size = int(np.prod(obs_space.shape))
        self.act_size = int(np.prod(act_space.shape)) if self.actions else 0
        self.initial = np.zeros((rows, self.obs_size if self.first else 0), dtype=np.float32)  # o_0 of each row
        self.obs = np.zeros((rows, self.k, self.obs_size), dtype=np.float32)
        self.act = np.zeros((rows, self.k, self.act_size), dtype=np.float32)
        copies = self.k + int(self.first)
        low = [np.tile(obs_space.low.ravel(), copies)]
        high = [np.tile(obs_space.high.ravel(), copies)]
        if self.actions:
            low.append(np.tile(act_space.low.ravel(), self.k))
            high.append(np.tile(act_space.high.ravel(), self.k))
        self.space = spaces.Box(np.concatenate(low).astype(np.float32), np.concatenate(high).astype(np.float32),
                                dtype=np.float32)

    def start(self, rows, obs) -> None:
        """Rows `rows` (index or mask) begin an episode at observations obs (len(rows), D)."""
        self.obs[rows] = np.asarray(obs, dtype=np.float32).reshape(-1, 1, self.obs_size)
        self.act[rows] = 0.0
        if self.first:
            self.initial[rows] = np.asarray(obs, dtype=np.float32).reshape(-1, self.obs_size)

    def push(self, rows, obs, actions) -> None:
        """Rows `rows` took `actions` (len(rows), A) and now observe obs (len(rows), D)."""
        self.obs[rows] = np.concatenate(
            [self.obs[rows, 1:], np.asarray(obs, dtype=np.float32).reshape(-1, 1, self.obs_size)], axis=1)
        if self.actions:
            self.act[rows] = np.concatenate(
                [self.act[rows, 1:], np.asarray(actions, dtype=np.float32).reshape(-1, 1, self.act_size)], axis=1)

    def view(self, rows=slice(None)) -> np.ndarray:
        """The stacked observations of `rows`, (len(rows), [D +] k·D + k·A) float32."""
        obs, act = self.obs[rows], self.act[rows]
        return np.concatenate([self.initial[rows], obs.reshape(obs.shape[0], -1), act.reshape(act.shape[0], -1)],
                              axis=1)

    def load(self, views: np.ndarray) -> None:
        """Every row's history from its view (rows, [D +] k·D + k·A): the inverse of `view()`."""
        views = np.asarray(views, dtype=np.float32)
        rows, first = self.obs.shape[0], self.initial.shape[1]
        stacked = self.k * self.obs_size
        self.initial[:] = views[:, :first]
        self.obs[:] = views[:, first:first + stacked].reshape(rows, self.k, self.obs_size)
        self.act[:] = views[:, first + stacked:].reshape(rows, self.k, self.act_size)


class HistoryObservation(gym.ObservationWrapper, RecordConstructorArgs):
    """The last k observations and actions of a single env as its observation (module docstring).

    Args:
        k: how many observations (and actions) are stacked, >= 1.
        actions: stack the actions too (default True).
        first: put the episode's first observation ahead of them (default False).
    """

    def __init__(self, env: gym.Env, k: int = 4, actions: bool = True, first: bool = False):
        RecordConstructorArgs.__init__(self, k=k, actions=actions, first=first)
        gym.ObservationWrapper.__init__(self, env)
        self.history = HistoryBuffer(env.observation_space, env.action_space, k, 1, actions, type(self).__name__,
                                     first)
        self.observation_space = self.history.space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.history.start([0], obs)
        return self.history.view()[0], info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.history.push([0], obs, action)
        return self.history.view()[0], reward, terminated, truncated, info

    def observation(self, observation):
        """The stacked history, with `observation` as the newest entry (the wrapper's own state is not changed)."""
        obs = self.history.obs[0].copy()
        obs[-1] = np.asarray(observation, dtype=np.float32).ravel()
        return np.concatenate([self.history.initial[0], obs.ravel(), self.history.act[0].ravel()])


class VectorHistoryObservation(VectorWrapper):
    """The last k observations and actions of each sub-env of a vector env (module docstring)."""

    def __init__(self, env: gym.vector.VectorEnv, k: int = 4, actions: bool = True, first: bool = False):
        super().__init__(env)
        self.history = HistoryBuffer(env.single_observation_space, env.single_action_space, k, self.num_envs,
                                     actions, type(self).__name__, first)
        mode = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        self._mode = AutoresetMode(mode) if isinstance(mode, str) else mode
        self._pending = np.zeros(self.num_envs, dtype=bool)  # NEXT_STEP: rows whose next step is a reset
        self.single_observation_space = self.history.space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        mask = (options or {}).get("reset_mask")
        rows = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        self.history.start(rows, np.asarray(obs)[rows])
        self._pending[rows] = False
        return self.history.view(), info

    def step(self, actions):
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        obs = np.asarray(obs)
        actions = np.asarray(actions).reshape(self.num_envs, -1)
        done = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
        restart = self._pending.copy()
        stepped = np.flatnonzero(~restart)
        if self._mode == AutoresetMode.SAME_STEP and done.any() and "final_obs" in info:
            final = np.array(info["final_obs"], copy=True)
            ended = np.flatnonzero(done)
            self.history.push(ended, np.stack([np.asarray(final[i]) for i in ended]), actions[ended])
            for i in ended:
                final[i] = self.history.view([i])[0]
            info = {**info, "final_obs": final}
            self.history.start(ended, obs[ended])
            stepped = np.setdiff1d(stepped, ended)
        self.history.push(stepped, obs[stepped], actions[stepped])
        self.history.start(restart, obs[restart])
        self._pending = done & (self._mode == AutoresetMode.NEXT_STEP)
        return self.history.view(), rewards, terminated, truncated, info
