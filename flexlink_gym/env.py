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


def check_env_kwargs(kwargs: Any, own: tuple[str, ...] = ("render_mode",)) -> None:
    """ValueError naming every unknown kwarg and listing the valid ones (`FlexLinkTask`'s and `own`),
    with the nearest valid name of each."""
    import difflib
    import inspect

    valid = [n for n in inspect.signature(FlexLinkTask.__init__).parameters if n != "self"] + list(own)
    unknown = [k for k in kwargs if k not in valid]
    if unknown:
        hints = [f"{k!r} (did you mean {close[0]!r}?)" if (close := difflib.get_close_matches(k, valid, 1)) else repr(k)
                 for k in unknown]
        raise ValueError(f"unknown FlexLink-v0 kwarg(s) {', '.join(hints)}: expected some of {sorted(valid)}")


class FlexLinkEnv(BatchRendering, gym.Env):
    r"""
    ## Description

    A single flexible link, an Euler-Bernoulli steel strip clamped to a motor hub, turns in the
    vertical plane under gravity and carries a tip payload (the paper's Table-1 link by default).
    The model is the assumed-modes model of `flexlink_gym.physics.model` with `params.n_modes` clamped-free modes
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

    `Box(low, high, (2n+6,), float32)`, with n = `params.n_modes`; ψ_i(L) is mode i at the tip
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
    | 2n+5      | previous applied torque τ_prev      | -max_torque       | max_torque        | N·m   |

    τ_prev is the torque applied on the last step (at reset, the holding torque at θ0): the reward's
    torque-rate term depends on it, so with it in the observation the reward is Markov.

    Normalisation is expected: the bounds span θ ±7.85 rad, a_i ±0.381 m, θ̇ ±20 rad/s,
    ȧ_i ±139.8 m/s (ratios from 0.38 to 140 between entries), and a move is smaller still (on the
    paper manoeuvre a_1 peaks at 0.03-0.11 m, a_2 at 1-4 mm, θ̇ at 3-8 rad/s, ȧ_1 at 1.3-4.6 m/s).
    Use running statistics (SB3's `VecNormalize(norm_obs=True)`, Gymnasium's
    `NormalizeObservation`) or the fixed scales of `flexlink_gym.wrappers.AgentObservation(
    scale="typical")` (θ, target, θ0 by 0.5 rad, θ̇ by 5 rad/s, a_i by 0.05 m·(ω₁/ω_i)², ȧ_i by
    2 m/s·(ω₁/ω_i), time by the episode duration, τ_prev by max_torque).

    ### Sensor observation (`observation="sensors"`)

    What a lab rig measures instead of the state, with the settings `sensors={...}`
    (`flexlink_gym.sensors.SensorSettings`, every one validated; the model in
    `flexlink_gym.sensors`). Entries (`flexlink_gym.sensors.SensorLayout`, by name through
    `env.unwrapped.task.obs_index.feature(name)`):

    | Num | Observation                                              | Min             | Max            | Unit |
    |-----|----------------------------------------------------------|-----------------|----------------|------|
    | 0   | `encoder_angle` θ_e = q·round(θ/q), q = 2π/encoder_counts | -π/2 - 2π       | π/2 + 2π       | rad  |
    | 1   | `root_strain` ε = (h/2)·w''(x_g) + bias + noise, ADC     | -full scale     | full scale     | -    |
    | 2   | `tip_acceleration` (only with `accelerometer=True`)      | -range          | range          | m/s² |
    | +0  | `target`, then `theta0`, `time`, `previous_torque`       | as above        | as above       |      |

    h = sqrt(12·I/A) is the strip's thickness (3.2 mm for Table 1), w'' = Σ φ_i''(x_g)·a_i. The
    accelerometer reads the specific force of the tip point along the link normal in the tip frame,
    gravity included (+g at rest, link horizontal). `info["state"]` stays the true state. Noise is
    drawn from the env's generator (`np_random`), so seeded runs repeat bit for bit, and the vector
    env of one sub-env equals the single env.

    | Setting                       | Default        | Unit     | Meaning and source                                      |
    |-------------------------------|----------------|----------|---------------------------------------------------------|
    | `encoder_counts`              | 8192           | 1/rev    | Quanser SRV02: 4096, 8192 high-res; 4096 moves this 0.762 m tip 1.17 mm a count (above the 1 mm band), 8192: 0.58 mm |
    | `gauge_position`              | 0.0            | m        | x_g in [0, L): Quanser FLEXGAGE sits at the root        |
    | `strain_noise_std`            | 1e-6           | -        | 1 µε Gaussian: assumed (no published figure)            |
    | `strain_bias`                 | 0.0            | -        | constant offset, within ±full scale                     |
    | `adc_bits`                    | 16             | bits     | the FLEXGAGE's 16-bit ADC                               |
    | `strain_full_scale`           | 3e-3           | -        | ± ADC range (the 0.5·L failure bend strains the root ~3e-3) |
    | `accelerometer`               | False          |          | add `tip_acceleration` (AutomationShield LinkShield: ADXL345) |
    | `accelerometer_noise_density` | 400 µg/√Hz     | m/s²/√Hz | assumed, ADXL345 order; std = density·sqrt(1/(2·control_dt)) |
    | `accelerometer_range`         | 16 g           | m/s²     | ADXL345 ±16 g                                           |
    | `accelerometer_resolution`    | 3.9 mg         | m/s²     | ADXL345 full resolution; 0: not quantised               |
    | `delay_steps`                 | 0              | steps    | the readings of that many control steps ago             |

    ## Rewards

    The reward is the benchmark: its optimum is the move a controls engineer wants, near the
    time-optimal frontier with a modest peak deflection, smooth torque and no residual vibration.
    With e = θ − target, δv = v_t − v_s(θ) the tip vibration about the static sag at the current
    angle, τ_hold the holding torque at the target, Δτ = τ − τ_prev and the settling band of the
    settling-time metric (ε_θ = 1 % of |target − θ0|, 1 mrad for a zero move; ε_v = 1 mm), the
    cost of a step is `flexlink_gym.objective.band_cost`:

        cost = w_band·(1 − exp(−[(e/ε_θ)² + (δv/ε_v)²]))       ~1 per step outside the settling band
             + w_guide·(e/0.5 rad)²                           a weak pull towards the target
             + w_effort·((τ − τ_hold)/max_torque)²             effort beyond holding the target
             + w_torque_rate·(Δτ/max_torque)²                  chatter: a jump between the limits costs 20
             + w_peak·(δv/0.1 m)² + w_peak4·(δv/0.1 m)⁴        peak deflection (16 a step at 200 mm)
        r = −cost + r_failure

    with defaults (w_band, w_guide, w_effort, w_torque_rate, w_peak, w_peak4) = (1, 0.0125,
    0.005, 5, 0.125, 1). Each term is in `info` (`reward_band`, `reward_guide`, `reward_effort`,
    `reward_torque_rate`, `reward_deflection`, `reward_failure`); all vanish together only at rest
    in static equilibrium at the target with τ = τ_hold.

    Why: the band term makes the return count the steps outside the settling band, so the best
    return settles early; it is one term of (e, δv) jointly, so damping the vibration in mid-move
    does not pay. The band is flat far from the target, hence the weak quadratic guide (a pure
    quadratic never enters the band within 1 s). No shaping term saturates, so neither a large
    deflection nor torque chatter is ever nearly free. A step costs ~1 outside the band and
    ~0 inside it; the shaping terms are O(0.01-1) on good moves.

    The optimum (`flexlink_gym.optimal.min_cost`, the open-loop best return of an episode, nominal
    link), against the time-optimal duration at its own peak deflection (`optimal.time_optimal`):
    θ 0 → 0.5 rad: 1.20× the frontier, peak |v_t| 85 mm, torque variation 131 N·m; 0.5 → 0:
    1.23×, 82 mm, 123 N·m; −0.3 → 0.5: 1.19×, 92 mm, 163 N·m; no residual vibration (< 0.05 mm).
    Check with `python -m flexlink_gym.optimal objective`. w_torque_rate trades smoothness against
    speed: 1.25 gives 1.13-1.20× with 195-285 N·m (and a 103 mm peak on the large move), 20 gives
    1.21-1.25× with 82-111 N·m.

    Failure (termination) adds r_failure = −w_failure·c_worst·(1 + steps left until
    episode_duration), c_worst the largest cost of a live step (every term at the failure limits,
    `objective.band_worst`; ≈ 283 on the default link), so ending an episode early never pays.
    This makes one step's reward as low as about −5.6e4. Learners that normalise rewards by a
    running std and then clip to ±10 (SB3's `VecNormalize` default `clip_reward=10`, CleanRL's
    `TransformReward` clip) distort such a step; normalise without clipping (or clip above the
    worst failure, e.g. `VecNormalize(clip_reward=1e5)`), or divide the reward by c_worst.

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
      (K − θ̇²M) destabilises the first mode, an artefact of this model class;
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
    | `payload_low_fraction` | 0.0       | share [0, 1] of episodes at `payload_mass_range`'s low end        |
    | `damping_ratio_range` | `None`      | (low, high) [-] per episode (all modes), or None: `params`        |
    | `hub_inertia_range`   | `None`      | (low, high) [kg·m²] per episode, or None: `params.hub_inertia`    |
    | `obs_noise_std`       | 0.0         | std of Gaussian noise on the observed state (SI): one, or 2+2n in [θ, a_i, θ̇, ȧ_i] order |
    | `w_band`, `w_guide`, `w_effort` | 1, 0.0125, 0.005 | reward weights (see Rewards)          |
    | `w_torque_rate`, `w_peak`, `w_peak4` | 5, 0.125, 1 | reward weights (see Rewards)          |
    | `w_failure`           | 1.0         | scale of the failure cost (see Rewards)                           |
    | `observation`         | `"state"`   | `"state"` (the table above) or `"sensors"` (see Sensor observation) |
    | `sensors`             | `None`      | sensor settings (dict or `SensorSettings`), with `"sensors"` only |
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
    ((10,), 0.5)
    >>> env = gym.make("FlexLink-v0", observation="sensors", sensors={"accelerometer": True})
    >>> obs, info = env.reset(seed=42, options={"theta0": 0.0, "target": 0.5})
    >>> obs.shape, env.unwrapped.task.obs_index.feature("target")
    ((7,), 3)

    ## Vectorized environment

    `gym.make_vec("FlexLink-v0", num_envs=64)` builds the native batched `FlexLinkVectorEnv`
    over the same core and task (same kwargs, plus `autoreset_mode`):

    >>> envs = gym.make_vec("FlexLink-v0", num_envs=64)
    >>> obs, info = envs.reset(seed=42)
    >>> obs.shape
    (64, 10)

    ## Version History

    * v0: the optional sensor observation (`observation="sensors"`; the state observation is the
      default and unchanged); the reward is the settling-band objective above (it was a sum of saturated squares of
      the angle error, vibration, hub rate and torque, whose optimum let large deflections and
      torque chatter cost almost nothing); the observation gained τ_prev (2n+6 entries).

    ## References

    * The assumed-modes model of a single flexible link with hub inertia, payload, gravity and
      modal damping (the paper this project reproduces; the equations in `flexlink_gym.physics.model`).
    * Gymnasium's classic-control environments (documentation format).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 200}

    def __init__(self, render_mode: str | None = None, **kwargs: Any):
        check_env_kwargs(kwargs)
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
