"""`FlexLinkVectorEnv`: FlexLink-v0 as a native batched Gymnasium vector env.

One state array (num_envs, 2+2n) goes through one `core.step_inplace` call and one task kernel
per step: the same core and the same task (`task.FlexLinkTask`) as `FlexLinkEnv`, so a vector
env of one sub-env reproduces the single env exactly (same seed, same draws, same numbers).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .env import check_action, check_env_kwargs
from .physics.checks import check_integer
from .rendering import BatchRendering, check_render_mode
from .task import REWARD_TERMS, FlexLinkTask, decode_outputs

_STEP_ONLY = ("torque", *REWARD_TERMS)  # step info keys that a reset sub-env does not have


class FlexLinkVectorEnv(BatchRendering, VectorEnv):
    """FlexLink-v0 with `num_envs` links stepped together; see `FlexLinkEnv` for the task.

    Arguments: `num_envs`, `max_episode_steps` (truncation at min(max_episode_steps,
    episode_duration/control_dt); `make_vec` passes the registered 200), `autoreset_mode`
    (`AutoresetMode` or its value: NEXT_STEP, the default, SAME_STEP or DISABLED), and every
    `FlexLinkEnv` kwarg. All sub-envs draw from one generator, `self.np_random`.

    Autoreset, as Gymnasium's `SyncVectorEnv` does it:

    - NEXT_STEP: a sub-env that ended is reset on the next `step`, which ignores its action and
      returns its reset observation with reward 0 and both flags False;
    - SAME_STEP: a sub-env that ends is reset in the same `step`; the returned observation is
      the new episode's first; the last one is `info["final_obs"][i]` and its step info is in
      `info["final_info"]` (arrays with `_key` masks);
    - DISABLED: ended sub-envs wait for `reset(options={"reset_mask": mask})`.

    `info` is a dict of arrays (num_envs, ...) with boolean masks `_key`: the step fields of
    `FlexLinkEnv` for sub-envs that stepped, the reset fields for those that were reset, and
    `failure` (object array of names) where terminated. `reset(options=...)` takes `theta0` and
    `target` as one angle or one per sub-env, and `reset_mask`. `render()` returns the rgb_array
    frame of sub-env 0.

    >>> import gymnasium as gym, flexlink_gym
    >>> envs = gym.make_vec("FlexLink-v0", num_envs=4, autoreset_mode="SameStep")
    >>> obs, info = envs.reset(seed=0)
    >>> obs, rew, term, trunc, info = envs.step(envs.action_space.sample())
    >>> rew.shape, obs.dtype
    ((4,), dtype('float32'))
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 200, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, max_episode_steps: int | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP, render_mode: str | None = None,
                 **kwargs: Any):
        num_envs = check_integer("num_envs", num_envs)
        max_episode_steps = check_integer("max_episode_steps", max_episode_steps, optional=True)
        try:
            self.autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ValueError(f"autoreset_mode={autoreset_mode!r} is invalid: expected one of "
                             f"{[m.value for m in AutoresetMode]}") from None
        check_render_mode(render_mode, self.metadata["render_modes"])
        check_env_kwargs(kwargs, ("num_envs", "max_episode_steps", "autoreset_mode", "render_mode"))
        self.task = task = FlexLinkTask(**kwargs)
        self.num_envs = int(num_envs)
        self.max_episode_steps = max_episode_steps
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": round(1.0 / task.control_dt),
                         "autoreset_mode": self.autoreset_mode}
        self.max_torque = task.max_torque
        self.single_action_space = spaces.Box(-task.max_torque, task.max_torque, (1,), np.float32)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_observation_space = spaces.Box(task.obs_low, task.obs_high, dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._cfg = task.truncation_cfg(max_episode_steps)
        self._batch = task.new_batch(self.num_envs)
        self._all = np.arange(self.num_envs)
        self._done = np.zeros(self.num_envs, dtype=bool)  # ended on the last step
        self._started = False

    # --- Gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        opts = self.task.check_options(options, self.num_envs, extra=("reset_mask",))
        rows = self._all
        mask = opts.get("reset_mask")
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_ or not mask.any():
                raise ValueError(f"options['reset_mask']={mask!r} is invalid: expected a bool array of shape "
                                 f"({self.num_envs},) with at least one True")
            if not self._started and not mask.all():
                raise ValueError("options['reset_mask'] must be all True on the first reset")
            rows = np.flatnonzero(mask)
        self.task.reset_rows(self._batch, rows, self.np_random, opts.get("theta0"), opts.get("target"))
        self._done[rows] = False
        self._started = True
        info = self._masked(self.task.reset_info(self._batch, rows), rows)
        return self._batch.obs.copy(), info

    def step(self, actions):
        if not self._started:
            raise RuntimeError("FlexLinkVectorEnv.step called before reset")
        a = check_action(actions, (self.num_envs, 1))
        b, task = self._batch, self.task
        pending = self._done.copy() if self.autoreset_mode == AutoresetMode.NEXT_STEP else None
        if self.autoreset_mode == AutoresetMode.DISABLED and self._done.any():
            raise RuntimeError(f"sub-envs {np.flatnonzero(self._done).tolist()} have ended: with autoreset_mode "
                               "DISABLED call reset(options={'reset_mask': mask}) first")
        np.clip(a[:, 0], -self.max_torque, self.max_torque, out=b.tau)
        stepped = self._all if pending is None or not pending.any() else np.flatnonzero(~pending)
        task.step(b, self.np_random, self._cfg, None if stepped is self._all else stepped)
        info = self._step_info()
        rewards, terminated, truncated = info.pop("reward"), info.pop("terminated"), info.pop("truncated")
        if pending is not None and pending.any():
            rows = np.flatnonzero(pending)
            task.reset_rows(b, rows, self.np_random)
            rewards[rows] = 0.0
            terminated[rows] = False
            truncated[rows] = False
            info = self._merge_reset(info, rows, pending)
        done = terminated | truncated
        if self.autoreset_mode == AutoresetMode.SAME_STEP and done.any():
            rows = np.flatnonzero(done)
            final_obs = np.full(self.num_envs, None, dtype=object)
            for i in rows:
                final_obs[i] = b.obs[i].copy()
            final_info = {}
            for key, value in info.items():
                if not key.startswith("_"):
                    final_info[key] = value
                    final_info["_" + key] = info["_" + key] & done
            task.reset_rows(b, rows, self.np_random)
            info = self._merge_reset(info, rows, done)
            info["final_obs"], info["_final_obs"] = final_obs, done.copy()
            info["final_info"], info["_final_info"] = final_info, done.copy()
            self._done[:] = False
        else:
            self._done = done
        return b.obs.copy(), rewards, terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode: make_vec(..., render_mode='rgb_array')")
            return None
        return self._frame(0)

    def close_extras(self, **kwargs: Any):
        self._close_renderer()

    # --- info -----------------------------------------------------------------------------------
    def _step_info(self) -> dict[str, Any]:
        """decode_outputs of every row, with the `_key` masks (failure masked where terminated)."""
        info = decode_outputs(self._batch)
        failure = info.pop("failure", None)
        every = np.ones(self.num_envs, dtype=bool)
        for key in [k for k in info if k not in ("reward", "terminated", "truncated")]:
            info["_" + key] = every
        if failure is not None:
            info["failure"], info["_failure"] = failure, info["terminated"].copy()
        return info

    def _merge_reset(self, info: dict[str, Any], rows: np.ndarray, mask: np.ndarray) -> dict[str, Any]:
        """info with the rows `rows` (bool `mask`) replaced by their reset info, as SyncVectorEnv does."""
        new = {k: v for k, v in info.items() if k not in ("final_obs", "_final_obs", "final_info", "_final_info")}
        for key, value in self.task.reset_info(self._batch, rows).items():
            if key in new:
                new[key] = new[key].copy()
                new[key][rows] = value
                new["_" + key] = new["_" + key] | mask
            else:
                arr = np.zeros((self.num_envs, *value.shape[1:]), dtype=value.dtype)
                arr[rows] = value
                new[key], new["_" + key] = arr, mask.copy()
        for key in _STEP_ONLY + ("failure",):
            if key in new:
                new["_" + key] = new["_" + key] & ~mask
        return new

    def _masked(self, fields: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, Any]:
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[rows] = True
        info: dict[str, Any] = {}
        for key, value in fields.items():
            arr = np.zeros((self.num_envs, *value.shape[1:]), dtype=value.dtype)
            arr[rows] = value
            info[key], info["_" + key] = arr, mask.copy()
        return info
