"""The one episode loop of the agent side: evaluation, video and the training callbacks all call it.

    from agents.rollout import rollout
    run = rollout(policy, PAPER_MANOEUVRE, policy.env_kwargs)     # Rollout: arrays + metrics
    run.metrics["residual_tip_amplitude"]                          # [m]

A policy is anything with SB3's `predict(obs, state, episode_start, deterministic)` on raw
FlexLink-v0 observations, torque [N·m] out (the baselines, `FlexLinkPolicy`); with
`observation="sensors"` in the env kwargs it reads the sensor observation (`lqg`), and the
metrics still come from the true state (`info["state"]`, `info["tip_deflection"]`). The loop keeps
SB3's recurrent protocol: `state` is threaded from one call to the next, and `episode_start` is
True on the first step of the episode only; a policy's `reset()`, when it has one, is called
before the episode. Every episode is deterministic: one manoeuvre from rest in static
equilibrium, the manoeuvre's horizon, randomisation and observation noise off (`eval_env_kwargs`).
The metrics read the true state (`info["state"]`, `info["tip_deflection"]`), never the
observation, so that they are the same for the state and the sensor observation.

`fe_rollout` closes the same loop around the finite-element plant, whose state the policy sees
through `flexlink_gym.fe_plant.ModalProjection`; FlexLink-v0's task scores each step, so the
reward and the failure rules are the env's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from flexlink_gym import FiniteElementLink, FlexibleLink, LinkParams
from flexlink_gym.fe_plant import ModalProjection
from flexlink_gym.manoeuvres import Manoeuvre
from flexlink_gym.metrics import episode_metrics
from flexlink_gym.task import FlexLinkTask

FE_ELEMENTS = 10  # elements of the FE plant of the evaluation
#: env kwargs that draw a random plant or add noise: switched off for evaluation
RANDOMISATION_OFF = {"payload_mass_range": None, "payload_low_fraction": 0.0, "damping_ratio_range": None,
                     "hub_inertia_range": None, "obs_noise_std": 0.0}


@dataclass
class Rollout:
    """One evaluated episode: samples (K+1,) and per-step torque and reward (K,)."""

    t: np.ndarray  # [s]
    theta: np.ndarray  # [rad]
    tip_deflection: np.ndarray  # v_t [m]
    static_tip_deflection: np.ndarray  # v_s(θ) [m]
    torque: np.ndarray  # applied (after clipping) [N·m]
    reward: np.ndarray
    theta0: float
    target: float
    failure: bool
    metrics: dict[str, Any]
    state: np.ndarray | None = None  # (K+1, 2+2n) [θ, a, θ̇, ȧ] of the env (info["state"]); None on the FE plant


def nominal_params(env_kwargs: Mapping[str, Any]) -> LinkParams:
    """The nominal link of a run's env kwargs (its `params`, default Table 1)."""
    return LinkParams.coerce(env_kwargs.get("params"))


def eval_env_kwargs(env_kwargs: Mapping[str, Any], manoeuvre: Manoeuvre, params: LinkParams | None = None) -> dict:
    """The training env kwargs with randomisation and noise off, the manoeuvre's horizon and `params`."""
    out = dict(env_kwargs)
    out.update(RANDOMISATION_OFF)
    out["episode_duration"] = float(manoeuvre.horizon)
    out.pop("render_mode", None)
    if params is not None:
        out["params"] = params
    return out


class PolicyStepper:
    """A policy driven step by step through one episode: threads its recurrent state and sets
    `episode_start` on the first step only (SB3's protocol). Construct one per episode."""

    def __init__(self, policy):
        self.policy = policy
        self.state = None
        self.episode_start = True
        reset = getattr(policy, "reset", None)
        if callable(reset):
            reset()

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic action (torque [N·m]) for one raw observation."""
        action, self.state = self.policy.predict(obs, state=self.state, episode_start=np.array([self.episode_start]),
                                                 deterministic=True)
        self.episode_start = False
        return np.asarray(action)


def rollout(policy, manoeuvre: Manoeuvre, env_kwargs: Mapping[str, Any], params: LinkParams | None = None,
            seed: int = 0) -> Rollout:
    """Run `policy` (SB3-style predict on raw observations, torque out) for one manoeuvre in FlexLink-v0."""
    import gymnasium as gym

    import flexlink_gym  # noqa: F401

    env = gym.make("FlexLink-v0", **eval_env_kwargs(env_kwargs, manoeuvre, params))
    try:
        obs, info = env.reset(seed=seed, options={"theta0": manoeuvre.theta0, "target": manoeuvre.target})
        stepper = PolicyStepper(policy)
        # θ from the true state: obs[0] is the quantised (maybe delayed) encoder in the sensor layout
        t, theta = [0.0], [float(info["state"][0])]
        vt, vs = [float(info["tip_deflection"])], [float(info["static_tip_deflection"])]
        states = [np.asarray(info["state"], dtype=np.float64)]
        tau, rew = [], []
        failure, done = False, False
        while not done:
            action = stepper.act(obs)
            obs, reward, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float32).reshape(env.action_space.shape))
            t.append(float(info["time"]))
            theta.append(float(info["state"][0]))
            vt.append(float(info["tip_deflection"]))
            vs.append(float(info["static_tip_deflection"]))
            states.append(np.asarray(info["state"], dtype=np.float64))
            tau.append(float(info["torque"]))
            rew.append(float(reward))
            failure = bool(info.get("failure", False))
            done = terminated or truncated
        hold0 = env.unwrapped.task.link.holding_torque(manoeuvre.theta0)
    finally:
        env.close()
    arrays = [np.asarray(v) for v in (t, theta, vt, vs, tau, rew)]
    return _finish(arrays, manoeuvre, failure, hold0, np.stack(states))


def fe_rollout(policy, manoeuvre: Manoeuvre, env_kwargs: Mapping[str, Any], n_elements: int = FE_ELEMENTS) -> Rollout:
    """`policy` in closed loop with the FE plant; observations through `ModalProjection`.

    The physics is `LinkSimulator.rollout` on the FE link; FlexLink-v0's task scores each reached
    (projected) state, so the observation, reward and termination are the env's own.
    """
    params = nominal_params(env_kwargs)
    fe = FiniteElementLink(params, n_elements=n_elements)
    projection = ModalProjection(FlexibleLink(params), fe)
    task = FlexLinkTask(**eval_env_kwargs(env_kwargs, manoeuvre))
    batch = task.episode(manoeuvre.theta0, manoeuvre.target)
    obs = [batch.obs[0].copy()]
    rew: list[float] = []
    failure = [False]  # the task terminated the episode
    stepper = PolicyStepper(policy)

    def controller(k: int, x: np.ndarray) -> float:
        action = stepper.act(obs[-1])
        return float(np.clip(np.asarray(action, dtype=np.float64).ravel()[0], -task.max_torque, task.max_torque))

    def stop(k: int, x: np.ndarray, torque: float) -> bool:
        score = task.score(batch, projection.state(x), torque)
        obs.append(score.observation)
        rew.append(score.reward)
        failure[0] = score.terminated
        return score.terminated

    traj = fe.rollout(controller, manoeuvre.horizon, task.control_dt, theta0=manoeuvre.theta0,
                      substeps=fe.substeps_for(task.control_dt), stop=stop)
    arrays = [traj.t, traj.theta, traj.tip_deflection, traj.static_tip_deflection, traj.torque, np.asarray(rew)]
    # a run cut short without a task failure met a non-finite FE state
    return _finish(arrays, manoeuvre, failure[0] or traj.torque.size < task.episode_steps,
                   fe.holding_torque(manoeuvre.theta0))


def _finish(arrays, manoeuvre: Manoeuvre, failure: bool, initial_torque: float,
            states: np.ndarray | None = None) -> Rollout:
    t, theta, vt, vs, tau, rew = arrays
    metrics = episode_metrics(t, theta, vt, vs, tau, manoeuvre.target, manoeuvre.theta0, rew,
                              residual_window=manoeuvre.residual_window, initial_torque=initial_torque)
    if failure:
        metrics["failure"] = True
    return Rollout(t, theta, vt, vs, tau, rew, manoeuvre.theta0, manoeuvre.target, failure, metrics, states)
