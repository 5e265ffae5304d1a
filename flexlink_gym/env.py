"""`FlexLinkEnv`: the FlexLink-v0 Gymnasium environment (one link; the task is `task.FlexLinkTask`)."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .rendering import BatchRendering, check_render_mode
from .task import FlexLinkTask

_ROW0 = np.zeros(1, dtype=np.int64)


def check_action(action: Any, shape: tuple[int, ...]) -> np.ndarray:
    """The action as a float64 array of `shape`; ValueError naming the field if it is not finite or misshaped."""
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"action={action!r} is invalid: expected torques [N·m] of shape {shape}") from None
    if a.shape != shape:
        raise ValueError(f"action has shape {a.shape} (action={action!r}): expected shape {shape}, torque [N·m]")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action={action!r} is invalid: expected finite torques [N·m]")
    return a


class FlexLinkEnv(BatchRendering, gym.Env):
    r"""
    ## Description

    A single flexible link, an Euler-Bernoulli steel strip clamped to a motor hub, turns in the
    vertical plane under gravity and carries a tip payload (the paper's Table-1 link by default).
    The model is the assumed-modes model of DESIGN §4 with `params.n_modes` clamped-free modes
    (two by default), integrated by RK4 with the torque held over each control step. The agent
    applies the hub torque and must move the link from rest at θ0 to rest at a target angle
    without leaving the tip vibrating: a rest-to-rest manoeuvre.

    The hub is "held" only by the agent: the env adds no torque of its own, so holding still
    needs the gravity holding torque (about 5.4 N·m horizontal, on the default link).

    ## Action Space

    `Box(-max_torque, max_torque, (1,), float32)`; out-of-range torque is clipped and the applied
    value is `info["torque"]`. A non-finite action or one of another shape raises ValueError.

    | Num | Action     | Min         | Max        | Unit |
    |-----|------------|-------------|------------|------|
    | 0   | hub torque | -max_torque | max_torque | N·m  |

    ## Observation Space

    `Box(low, high, (2n+5,), float32)`, with n = `params.n_modes`; ψ_i(L) is mode i at the tip
    (±2 for the clamped-free shapes) and ω_max the highest free-hub frequency (`FlexibleLink.
    highest_frequency`, at the stiffest randomised link). The state bounds are the failure limits
    (see Episode End), so a state inside them is never clipped. Only a terminal observation, or
    one with noise added (`obs_noise_std`), can be clipped to the bounds; `info["state"]` is the
    true state.

    | Num       | Observation                         | Min               | Max               | Unit  |
    |-----------|-------------------------------------|-------------------|-------------------|-------|
    | 0         | hub angle θ (from horizontal, CCW)  | -π/2 - 2π         | π/2 + 2π          | rad   |
    | 1..n      | modal coordinates a_i               | -L/\|ψ_i(L)\|     | L/\|ψ_i(L)\|      | m     |
    | n+1       | hub rate θ̇                          | -20               | 20                | rad/s |
    | n+2..2n+1 | modal rates ȧ_i                     | -2 ω_max a_max,i  | 2 ω_max a_max,i   | m/s   |
    | 2n+2      | target angle                        | -π/2              | π/2               | rad   |
    | 2n+3      | start angle θ0 of the episode       | -π/2              | π/2               | rad   |
    | 2n+4      | time since reset                    | 0                 | episode_duration  | s     |

    ## Rewards

    With e = θ − target, δv = v_t − v_s(θ) the tip deflection about the static sag at the
    current angle, τ_hold the holding torque at the target and the saturation
    ρ(u) = u² / (1 + u²/4) (quadratic near the goal, below 4 far from it):

        r = −[ w_angle·ρ(e/0.5) + w_vib·ρ(δv/0.01) + w_rate·ρ(θ̇/5) + w_torque·ρ((τ − τ_hold)/max_torque) ]
            + r_failure

    with defaults (w_angle, w_vib, w_rate, w_torque) = (1, 0.5, 0.05, 0.01). The scales are the
    paper's move (0.5 rad), 1 cm of tip vibration and the manoeuvre's peak rate (5 rad/s), so a
    step costs O(1) (at most 4·Σw = 6.24) and exactly 0 at rest in static equilibrium at the
    target with τ = τ_hold. Each term is in `info` (`reward_angle`, `reward_vibration`,
    `reward_rate`, `reward_torque`, `reward_failure`).

    Why the minimiser is the vibration-free rest-to-rest manoeuvre: every term is ≥ 0 in cost and
    all vanish together only when θ = target, θ̇ = 0, the tip sits on its static sag and the
    torque equals τ_hold, i.e. at rest in static equilibrium at the target (a link still
    vibrating there moves δv, and through the coupling the hub). The cost of every step spent
    away from it is paid until the episode's end, and with little damping a residual vibration
    is paid on every remaining step, so the best return moves quickly and arrives at rest
    without residual vibration; the transient deflection during the move trades against the
    move's speed through w_vib/w_angle.

    Shaping, and the one exception to O(1): a failure (termination) adds
    r_failure = −w_failure·(4·Σw)·(steps left until episode_duration), the worst possible cost
    of the rest of the episode, so that ending an episode early can never pay more than staying
    (with negative rewards, termination would otherwise be a reward). It adds no bonus.

    ## Starting State

    Rest in static equilibrium under gravity at θ0 (`FlexibleLink.static_state`: θ̇ = 0,
    a = cos θ0·q_s). θ0 ~ U(theta0_range) and target = θ0 + U(move_range) (defaults ±0.5 and
    ±0.6 rad, so moves go both ways and include the paper's +0.5); `reset(options={"theta0": ..,
    "target": ..})` fixes either, each within [-π/2, π/2] rad. With randomisation ranges set,
    each episode draws its payload mass, damping ratio and hub inertia uniformly; the drawn
    values are in the reset info.

    ## Episode End

    Truncation at the time limit: `episode_duration`/`control_dt` steps (200 by default; the
    registered `max_episode_steps=200` agrees). Termination on a failure, named in
    `info["failure"]`:

    - `non_finite_state`: the state is not finite (the state is rolled back to the last finite
      one, which the observation and `info["state"]` show);
    - `deflection_limit`: |v_t| > 0.5·L, the small-deflection model's validity limit (the
      paper's open-loop profiles bend the tip up to ~30 % of L and run to the end);
    - `spin_limit`: |θ − θ0| > 2π;
    - `hub_rate_limit`: |θ̇| > 20 rad/s, four times the paper manoeuvre's peak rate and below the
      lowest clamped frequency (28 rad/s), beyond which the model's centrifugal softening
      (K − θ̇²M) destabilises the first mode, an artefact of this model class (DESIGN §4);
    - `modal_limit`: some |a_i| or |ȧ_i| beyond its bound in the table above.

    ## Arguments

    | Argument              | Default     | Meaning                                                           |
    |-----------------------|-------------|-------------------------------------------------------------------|
    | `params`              | `None`      | `LinkParams` or dict of its fields (None: Table 1)                |
    | `max_torque`          | 50.0        | torque limit [N·m] (the paper's triangular profile peaks ~43)     |
    | `control_dt`          | 0.005       | control step [s]; `render_fps` = round(1/control_dt)              |
    | `sim_dt`              | 0.001       | RK4 step [s]; must divide control_dt; ω_max·sim_dt ≤ 2            |
    | `episode_duration`    | 1.0         | episode length [s]                                                |
    | `theta0_range`        | (-0.5, 0.5) | start angle distribution [rad]                                    |
    | `move_range`          | (-0.6, 0.6) | target − θ0 distribution [rad]                                    |
    | `payload_mass_range`  | `None`      | (low, high) [kg] per episode, or None: `params.payload_mass`      |
    | `damping_ratio_range` | `None`      | (low, high) [-] per episode (all modes), or None: `params`        |
    | `hub_inertia_range`   | `None`      | (low, high) [kg·m²] per episode, or None: `params.hub_inertia`    |
    | `obs_noise_std`       | 0.0         | std of Gaussian noise on the state part of the observation (SI)   |
    | `w_angle`, `w_vib`, `w_rate`, `w_torque` | 1, 0.5, 0.05, 0.01 | reward weights (see Rewards)      |
    | `w_failure`           | 1.0         | scale of the failure cost (see Rewards)                           |
    | `render_mode`         | `None`      | `"rgb_array"` (or `"human"` through `gym.make`)                   |

    `info` at each step: `tip_deflection` v_t [m], `tip_slope` [rad], `torque` (applied) [N·m],
    `time` [s], `static_tip_deflection` v_s(θ) [m], `state` (true state, float64), the reward
    terms, and `failure` when terminated. At reset: `state`, `tip_deflection`, `tip_slope`,
    `static_tip_deflection`, `time`, `theta0`, `target`, `payload_mass`, `damping_ratio`,
    `hub_inertia`.

    >>> import gymnasium as gym, flexlink_gym
    >>> env = gym.make("FlexLink-v0")
    >>> obs, info = env.reset(seed=42, options={"theta0": 0.0, "target": 0.5})
    >>> obs.shape, float(obs[6])
    ((9,), 0.5)

    ## Vectorized environment

    `gym.make_vec("FlexLink-v0", num_envs=64)` builds the native batched `FlexLinkVectorEnv`
    over the same core and task (same kwargs, plus `autoreset_mode`):

    >>> envs = gym.make_vec("FlexLink-v0", num_envs=64)
    >>> obs, info = envs.reset(seed=42)
    >>> obs.shape
    (64, 9)

    ## Version History

    * v0: initial version.

    ## References

    * The assumed-modes model of a single flexible link with hub inertia, payload, gravity and
      modal damping (the paper this project reproduces; DESIGN.md §4).
    * Gymnasium's classic-control environments (documentation format).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 200}

    def __init__(self, render_mode: str | None = None, **kwargs: Any):
        self.task = FlexLinkTask(**kwargs)
        check_render_mode(render_mode, self.metadata["render_modes"])
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": round(1.0 / self.task.control_dt)}
        t = self.task
        self.max_torque = t.max_torque
        self.action_space = spaces.Box(-t.max_torque, t.max_torque, (1,), np.float32)
        self.observation_space = spaces.Box(t.obs_low, t.obs_high, dtype=np.float32)
        self._batch = t.new_batch(1)
        self._started = False

    # --- Gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        opts = self.task.check_options(options, 1)
        self.task.reset_rows(self._batch, _ROW0, self.np_random, opts.get("theta0"), opts.get("target"))
        self._started = True
        info = {k: (v[0] if v.ndim > 1 else float(v[0])) for k, v in self.task.reset_info(self._batch, _ROW0).items()}
        return self._batch.obs[0].copy(), info

    def step(self, action):
        if type(action) is np.ndarray and action.shape == (1,):
            tau = float(action[0])
            if not math.isfinite(tau):
                check_action(action, (1,))
        else:
            tau = float(check_action(action, (1,))[0])
        if not self._started:
            raise RuntimeError("FlexLinkEnv.step called before reset")
        b = self._batch
        mt = self.max_torque
        tau = mt if tau > mt else (-mt if tau < -mt else tau)
        b.tau[0] = tau
        self.task.step(b, self.np_random)
        info = self.task.step_info(b, 0)
        reward, terminated, truncated = info.pop("reward"), info.pop("terminated"), info.pop("truncated")
        info["torque"] = tau
        return b.obs[0].copy(), reward, terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode: make the env with render_mode='rgb_array'")
            return None
        return self._frame(0)

    def close(self):
        self._close_renderer()
