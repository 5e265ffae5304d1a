"""A behaviour-cloning warm start of PPO from the objective's optimum.

The expert of a manoeuvre is its `flexlink_gym.optimal.min_cost` plan (the open-loop optimum of
FlexLink-v0's own return), tracked by the LQR gain K of its target:

    τ = clip(τ_plan[k] − K (x − x_plan[k]), −max_torque, max_torque)      [N·m]

The manoeuvres are drawn from the training env's own reset distribution (a fixed draw, `seed`,
shared by every training seed). The expert is rolled out `rollouts` times per manoeuvre on the
training env's randomised links, with Gaussian noise of standard deviation 0 .. `noise` on the
agent's [-1, 1] action (DART, Laskey et al. 2017: the labels are the expert's actions at the
states the noise visits, so the clone learns to correct its own errors). Then:

- VecNormalize's observation and return statistics start from the demonstrations (with
  `freeze_normalization` both stay those through PPO);
- the policy network's mean action is fitted to the expert's actions (mean squared error) and the
  value network to the Monte Carlo returns of the reward PPO sees (shaped, normalised and
  discounted as in training), for `epochs` passes with Adam (an LSTM policy, RecurrentPPO's, over
  whole demonstrations from zero LSTM states, `sequence_outputs`; an MLP over shuffled samples);
- with `dagger_rounds` > 0, the clone is then rolled out itself, with the same noise, on the same
  manoeuvres (and plants); the states it visits are labelled with the expert's action there, added to
  the demonstrations, and the networks are fitted again for `dagger_epochs` passes over all of them,
  that many times (DAgger, Ross et al. 2011: the clone learns the expert's correction at the states
  its own errors lead to, which noise on the expert's action does not reach);
- PPO trains from there; with `bc_steps` > 0 the actor also keeps stepping towards the
  demonstrations' actions after each PPO update, ever more weakly until `bc_steps` env steps
  (`behaviour_cloning_callback`: PPO fine-tuned from a clone otherwise first unlearns it).

With `payload_plants: true` the demonstrations are payload-aware: each manoeuvre comes with the
plant the training env draws for it at the same reset (its payload mass, damping ratio and hub
inertia, from the env's own randomisation ranges), its plan is that plant's own `min_cost` plan
(`params` = the nominal link with the drawn values) and it is tracked by that plant's LQR gain, on
that plant (`plant_env_kwargs`). Without it every plan is the nominal link's, rolled out on the
randomised links.

The expert is used before training only: the policy has no controller in its loop. The settings are
`harness: {FlexLink-v0: {warm_start: {...}}}` in the hyperparameter file (the fields of `WarmStart`).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from flexlink_gym.physics.checks import check_integer, check_real


@dataclass(frozen=True)
class WarmStart:
    """Settings of the warm start (`harness.<env id>.warm_start` in the hyperparameter file)."""

    manoeuvres: int = 48  # drawn manoeuvres, one min_cost plan each (cached on disk)
    rollouts: int = 8  # noisy expert rollouts per manoeuvre
    noise: float = 0.3  # largest action-noise standard deviation (the rollouts span 0 .. noise)
    epochs: int = 30  # passes over the demonstrations
    learning_rate: float = 1e-3  # Adam
    batch_size: int = 1024
    value_weight: float = 1.0  # weight of the value loss against the action loss
    seed: int = 0  # the draw of the manoeuvres (the noise and the batches follow the training seed)
    plan_starts: tuple[float, ...] = (0.25,)  # rigid-move durations [s] that start each min_cost solve
    # train.py keeps the policy's exploration noise at log_std_init through PPO: with it learned, PPO widens the
    # noise of the clone (to std 18 of the [-1, 1] action within 0.5M steps) and loses its precision
    freeze_log_std: bool = True
    # PPO env steps during which only the value network learns (the clone's actor is held): PPO's first
    # updates otherwise follow advantages of a critic fitted to the expert rather than to the clone
    critic_steps: int = 0
    # each demonstration on the plant the training env draws for its manoeuvre, with that plant's own plan and LQR gain
    payload_plants: bool = False
    # the Hessian of the plans' min_cost solves: "exact" (the plans every run so far recorded) or "objective"
    # (~5x faster; other local optima, better or worse by a few per cent: see flexlink_gym.optimal.min_cost)
    plan_hessian: str = "exact"
    # train.py keeps VecNormalize's observation and return statistics at the demonstrations' through PPO (new and
    # resumed runs): updated by the training rollouts, they move the clone's inputs under its frozen actor (payload
    # run: 0.2 std of mean shift in 0.5M critic-only steps took its final angle error from 4-5 to 7-16 mrad)
    freeze_normalization: bool = False
    # rounds of the clone's own rollouts, labelled by the expert and added to the demonstrations (MLP policies)
    dagger_rounds: int = 0
    dagger_epochs: int = 10  # passes over all the demonstrations after each round
    # behaviour cloning beside PPO (MLP policies): after each PPO update from critic_steps until bc_steps env steps,
    # bc_batches minibatches (batch_size) of the demonstrations' action error step the actor with an Adam of its
    # own, at PPO's current learning rate x (1 - steps / bc_steps); 0 turns it off
    bc_steps: int = 0
    bc_batches: int = 10

    @classmethod
    def from_mapping(cls, value: Mapping[str, Any] | None) -> "WarmStart":
        if not isinstance(value, Mapping):
            raise ValueError(f"warm_start={value!r} is invalid: expected a mapping of {list(cls.field_names())}")
        unknown = sorted(set(value) - set(cls.field_names()))
        if unknown:
            raise ValueError(f"warm_start: unknown key(s) {unknown}; expected some of {list(cls.field_names())}")
        kw = dict(value)
        for name, low in (("manoeuvres", 1), ("rollouts", 1), ("epochs", 1), ("batch_size", 1), ("seed", 0),
                          ("critic_steps", 0), ("dagger_rounds", 0), ("dagger_epochs", 1), ("bc_steps", 0),
                          ("bc_batches", 1)):
            if name in kw:
                kw[name] = check_integer(f"warm_start.{name}", kw[name], low)
        for name, low_open in (("noise", False), ("learning_rate", True), ("value_weight", False)):
            if name in kw:
                kw[name] = check_real(f"warm_start.{name}", kw[name], 0.0, low_open=low_open)
        for name in ("freeze_log_std", "payload_plants", "freeze_normalization"):
            if name in kw and not isinstance(kw[name], bool):
                raise ValueError(f"warm_start.{name}={kw[name]!r} is invalid: expected true or false")
        if "plan_hessian" in kw:
            from flexlink_gym.optimal.derivatives import HESSIANS

            if kw["plan_hessian"] not in HESSIANS:
                raise ValueError(f"warm_start.plan_hessian={kw['plan_hessian']!r} is invalid: expected one of "
                                 f"{', '.join(HESSIANS)}")
        if "plan_starts" in kw:
            starts = kw["plan_starts"]
            if not isinstance(starts, (list, tuple)) or not starts:
                raise ValueError(f"warm_start.plan_starts={starts!r} is invalid: expected a list of durations in "
                                 "(0, 1] s")
            kw["plan_starts"] = tuple(check_real("warm_start.plan_starts", d, 0.0, 1.0, low_open=True, unit="s")
                                      for d in starts)
        return cls(**kw)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))


#: env kwargs that draw the plant of each episode (off on a demonstration's own plant)
PLANT_RANGES = ("payload_mass_range", "payload_low_fraction", "damping_ratio_range", "hub_inertia_range")


def draw_manoeuvres(env_kwargs: Mapping[str, Any], count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(θ0, target) (count,) [rad] of the training env's first resets with `seed`."""
    theta0, target, _ = draw_episodes(env_kwargs, count, seed)
    return theta0, target


def draw_episodes(env_kwargs: Mapping[str, Any], count: int, seed: int) -> tuple[np.ndarray, np.ndarray, list]:
    """(θ0, target) (count,) [rad] and the plant (`LinkParams`) of each of the training env's first
    resets with `seed`: the nominal link with the payload mass, damping ratio and hub inertia that
    the env drew (for the ranges it sets)."""
    from flexlink_gym import LinkParams

    from .vec_env import make_native_vec_env

    venv = make_native_vec_env(count, env_kwargs)
    obs, info = venv.reset(seed=int(seed))
    layout = venv.task.obs_index  # the state or the sensor layout: both name target and theta0
    venv.close()
    nominal = LinkParams.coerce(env_kwargs.get("params"))
    fields = {"payload_mass_range": "payload_mass", "damping_ratio_range": "damping_ratio",
              "hub_inertia_range": "hub_inertia"}
    drawn = {name: np.asarray(info[name], dtype=np.float64) for key, name in fields.items() if env_kwargs.get(key)}
    plants = [nominal.replace(**{name: float(values[i]) for name, values in drawn.items()}) for i in range(count)]
    return obs[:, layout.theta0].astype(np.float64), obs[:, layout.target].astype(np.float64), plants


def plant_env_kwargs(env_kwargs: Mapping[str, Any], params) -> dict[str, Any]:
    """The training env kwargs on one fixed plant `params` (its randomisation of the plant off)."""
    out = {k: v for k, v in env_kwargs.items() if k not in PLANT_RANGES}
    out["params"] = params
    return out


def expert_plans(env_kwargs: Mapping[str, Any], theta0: np.ndarray, target: np.ndarray, starts=(0.25,),
                 verbose: int = 0, plants: list | None = None, hessian: str = "exact") -> list:
    """The `min_cost` plan of each manoeuvre on the env's nominal link (disk-cached), solved over the
    machine's cores (`min_cost_many`: each plan equals its `min_cost`); with `plants` (one
    `LinkParams` per manoeuvre), each on its own plant (`plant_env_kwargs`)."""
    from flexlink_gym import optimal

    problems = [{"theta0": float(a), "target": float(b), "rigid_durations": tuple(starts), "hessian": hessian,
                 "env_kwargs": env_kwargs if plants is None else plant_env_kwargs(env_kwargs, plants[i])}
                for i, (a, b) in enumerate(zip(theta0, target))]
    plans = optimal.min_cost_many(problems, cache=True)
    if verbose > 1:
        for i, (a, b, plan) in enumerate(zip(theta0, target, plans)):
            print(f"  plan {i + 1}/{len(theta0)}: {a:+.3f} -> {b:+.3f} rad, return {plan.ret:.2f}", flush=True)
    return plans


DEMONSTRATIONS_FORMAT = "flexlink-demonstrations-1"


@dataclass(frozen=True)
class RecordedPlan:
    """A min_cost plan as a run records it: what the expert of `rollout_expert` reads."""

    theta0: float  # [rad]
    target: float  # [rad]
    torques: np.ndarray  # (K,) [N·m]
    states: np.ndarray  # (K+1, 2+2n) [θ, a, θ̇, ȧ]
    ret: float  # the env's return of the torques


def plans_key(env_kwargs: Mapping[str, Any], settings: WarmStart) -> dict[str, Any]:
    """The inputs that determine the warm start's plans (besides the drawn manoeuvres themselves)."""
    from .config import to_plain

    key = {"env_kwargs": to_plain(dict(env_kwargs)), "manoeuvres": settings.manoeuvres, "seed": settings.seed,
           "plan_starts": list(settings.plan_starts)}
    if settings.plan_hessian != "exact":  # the key of the plans recorded before the setting existed
        key["plan_hessian"] = settings.plan_hessian
    return key


def save_plans(path, plans, env_kwargs: Mapping[str, Any], settings: WarmStart) -> None:
    """Record the warm start's plans as plain arrays (npz, no pickles) with the inputs that keyed them
    (`plans_key`, as JSON) and the solver versions that made them."""
    import json
    from importlib.metadata import version

    meta = {"format": DEMONSTRATIONS_FORMAT, "key": plans_key(env_kwargs, settings),
            "solver": {"casadi": version("casadi"), "numpy": np.__version__}}
    tmp = f"{path}.partial.npz"
    np.savez_compressed(tmp, theta0=np.array([p.theta0 for p in plans], dtype=np.float64),
             target=np.array([p.target for p in plans], dtype=np.float64),
             torques=np.stack([p.torques for p in plans]).astype(np.float64),
             states=np.stack([p.states for p in plans]).astype(np.float64),
             returns=np.array([p.ret for p in plans], dtype=np.float64), meta=np.array(json.dumps(meta)))
    __import__("os").replace(tmp, path)


def load_plans(path, env_kwargs: Mapping[str, Any] | None = None, settings: WarmStart | None = None,
               theta0: np.ndarray | None = None, target: np.ndarray | None = None) -> list[RecordedPlan]:
    """The plans recorded in `path` (npz read with allow_pickle=False). With env_kwargs and settings,
    and the drawn theta0/target, checks that they are this warm start's plans: a ValueError names the
    file and the input that differs."""
    import json
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in ("theta0", "target", "torques", "states", "returns", "meta")}
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"{str(path)!r} is not a valid demonstrations file: {type(exc).__name__}: {exc}") from None
    try:
        meta = json.loads(str(arrays["meta"]))
    except ValueError:
        meta = {}
    if meta.get("format") != DEMONSTRATIONS_FORMAT:
        raise ValueError(f"{str(path)!r} is not a valid demonstrations file: format {meta.get('format')!r}, expected "
                         f"{DEMONSTRATIONS_FORMAT!r}")
    M = arrays["theta0"].shape[0]
    if arrays["torques"].ndim != 2 or arrays["states"].ndim != 3 or any(
            arrays[k].shape[0] != M for k in ("target", "torques", "states", "returns")) or \
            arrays["states"].shape[1] != arrays["torques"].shape[1] + 1:
        raise ValueError(f"{str(path)!r} is not a valid demonstrations file: inconsistent array shapes")
    if env_kwargs is not None and settings is not None:
        recorded, wanted = meta.get("key", {}), plans_key(env_kwargs, settings)
        for name in wanted:
            if recorded.get(name) != wanted[name]:
                raise ValueError(f"{str(path)!r} does not hold this run's plans: {name} is {recorded.get(name)!r} there, "
                                 f"{wanted[name]!r} here")
    for name, drawn in (("theta0", theta0), ("target", target)):
        if drawn is not None and not np.array_equal(np.asarray(drawn, dtype=np.float64), arrays[name]):
            raise ValueError(f"{str(path)!r} does not hold this run's plans: its {name} differ from this run's draw")
    return [RecordedPlan(float(a), float(b), u, x, float(r)) for a, b, u, x, r in
            zip(arrays["theta0"], arrays["target"], arrays["torques"], arrays["states"], arrays["returns"])]


@dataclass
class Demonstrations:
    """Noisy expert rollouts, (steps, rows) major: what the agent saw, the expert's action, the reward."""

    observations: np.ndarray  # (K, B, D) the agent's observation before each step (not normalised)
    actions: np.ndarray  # (K, B) the expert's action in [-1, 1] at that state
    rewards: np.ndarray  # (K, B) the reward PPO sees (shaped when the harness shapes it), before VecNormalize
    alive: np.ndarray  # (K, B) bool: the row's episode was still running (False after a failure)
    noise: np.ndarray  # (B,) action-noise standard deviation of each row
    env_returns: np.ndarray  # (B,) FlexLink-v0's return of each row
    plan_returns: np.ndarray  # (B,) the plan's return on its link (the nominal one, or its own plant)


def rollout_expert(plans: list, env_kwargs: Mapping[str, Any], agent, rollouts: int, noise: float,
                   seed: int, learner=None) -> Demonstrations:
    """`rollouts` noisy rollouts of each plan's tracking expert through the agent's training stack.

    learner: a function of the agent's observations (B, D) to actions (B,) in [-1, 1]: it acts (with the
    same noise) in place of the expert, whose action at the states it visits is still the label (DAgger).
    The policy sees no time, so at a learner's state the expert tracks the plan's point nearest to it in
    (θ, θ̇) (each scaled by the plan's move and peak rate) rather than the plan's point at that time.

    The expert acts on the true state, the recorded observations are what the agent sees: with the
    state observation both are the observation's state entries (float32, as the agent sees them);
    with `observation="sensors"` the expert reads `info["state"]` and the agent's observations are
    the sensor readings (noise, quantisation and delay included) through the agent's wrappers."""
    from flexlink_gym.lqr import LQRController
    from flexlink_gym.wrappers import (VectorAgentObservation, VectorCriticState, VectorGravityFeedforwardAction,
                                       VectorHistoryObservation, VectorTorqueRateAction, critic_plant)

    from .vec_env import make_native_vec_env

    M = len(plans)
    B = M * rollouts
    native = make_native_vec_env(B, env_kwargs)
    task = native.task
    stack = agent.wrap_vector_env(native, training=True)
    # with CriticState (outermost) the true state follows what the actor sees, for the critic's value fit
    critic = stack if isinstance(stack, VectorCriticState) else None
    seen = stack.env if critic is not None else stack
    # with a history, what the agent sees is the history of its observations and of the executed actions
    history = seen.history if isinstance(seen, VectorHistoryObservation) else None
    below = seen.env if history is not None else seen
    observe = below.observation if isinstance(below, VectorAgentObservation) else (lambda o: o)
    inner = below.env if isinstance(below, VectorAgentObservation) else below
    act = inner
    while not isinstance(act, (VectorGravityFeedforwardAction, VectorTorqueRateAction)):
        act = act.env
    plan_of = np.repeat(np.arange(M), rollouts)
    K = plans[0].torques.size
    tau_plan = np.stack([p.torques for p in plans])[plan_of]  # (B, K)
    x_plan = np.stack([p.states for p in plans])[plan_of]  # (B, K+1, S)
    gains = np.stack([LQRController(task.params, p.target, max_torque=None).K[0] for p in plans])[plan_of]  # (B, S)
    sigma = np.tile(np.linspace(0.0, noise, rollouts), M)
    rng = np.random.default_rng(seed)
    raw, info = inner.reset(seed=int(seed), options={"theta0": np.array([p.theta0 for p in plans])[plan_of],
                                                     "target": np.array([p.target for p in plans])[plan_of]})
    sensors = task.obs_index is not task.state_index  # the expert reads info["state"], not the observation
    plant = critic_plant(info)  # each row's payload and damping, for a critic that sees the plant
    every_row = np.arange(B)
    if history is not None:
        history.start(every_row, observe(raw))
    obs = np.empty((K, B, stack.single_observation_space.shape[0]), dtype=np.float32)
    actions = np.empty((K, B), dtype=np.float32)
    rewards = np.zeros((K, B))
    alive = np.ones((K, B), dtype=bool)
    env_returns = np.zeros(B)
    running = np.ones(B, dtype=bool)
    max_torque = float(task.max_torque)
    if learner is not None:  # the plan's point nearest a state, for the expert's label there
        w_dot = task.state_index.theta_dot
        theta_scale = np.maximum(np.abs(x_plan[:, -1, 0] - x_plan[:, 0, 0]), 1e-3)[:, None]  # (B, 1) [rad]
        rate_scale = np.maximum(np.abs(x_plan[:, :, w_dot]).max(axis=1), 1e-3)[:, None]  # (B, 1) [rad/s]
        tau_held = np.concatenate([tau_plan, tau_plan[:, -1:]], axis=1)  # (B, K+1): the last torque holds the target
    for k in range(K):
        alive[k] = running
        x = np.asarray(info["state"] if sensors else raw[:, task.state_index.state], dtype=np.float64)
        if learner is None:
            tau_ref, x_ref = tau_plan[:, k], x_plan[:, k]
        else:
            nearest = np.argmin(((x[:, None, 0] - x_plan[:, :, 0]) / theta_scale) ** 2
                                + ((x[:, None, w_dot] - x_plan[:, :, w_dot]) / rate_scale) ** 2, axis=1)
            tau_ref, x_ref = tau_held[every_row, nearest], x_plan[every_row, nearest]
        tau = np.clip(tau_ref - np.einsum("bs,bs->b", gains, x - x_ref), -max_torque, max_torque)
        a = act.action_for(tau, raw)[:, 0]
        view = observe(raw) if history is None else history.view()
        obs[k] = view if critic is None else critic.append_state(view, info["state"], plant)
        actions[k] = a
        acting = a if learner is None else learner(obs[k])
        executed = np.clip(acting + sigma * rng.standard_normal(B), -1.0, 1.0).astype(np.float32)
        raw, r, terminated, truncated, info = inner.step(executed[:, None])
        if history is not None:
            history.push(every_row, observe(raw), executed[:, None])
        env_r = np.asarray(info.get("env_reward", r), dtype=np.float64)
        rewards[k] = np.where(running, r, 0.0)
        env_returns += np.where(running, env_r, 0.0)
        running &= ~np.asarray(terminated, dtype=bool)
    stack.close()
    return Demonstrations(obs, actions, rewards, alive, sigma, env_returns,
                          np.array([p.ret for p in plans])[plan_of])


def rollout_on_plants(plans: list, plants: list, env_kwargs: Mapping[str, Any], agent, rollouts: int,
                      noise: float, seed: int, learner=None) -> Demonstrations:
    """`rollout_expert` of each plan on its own plant (its plan, its LQR gain), rows in plan order."""
    return join_demonstrations([rollout_expert([plan], plant_env_kwargs(env_kwargs, params), agent, rollouts, noise,
                                               seed + i, learner) for i, (plan, params) in enumerate(zip(plans, plants))])


def join_demonstrations(parts: list) -> Demonstrations:
    """The rows of several Demonstrations of the same length, side by side."""
    return Demonstrations(*(np.concatenate([getattr(p, f.name) for p in parts], axis=1 if getattr(parts[0], f.name).ndim > 1
                                           else 0) for f in dataclasses.fields(Demonstrations)))


def warm_start(model, venv, agent, env_kwargs: Mapping[str, Any], settings: WarmStart, seed: int,
               verbose: int = 0, recorded=None, record_to=None, demonstrations_to=None) -> dict[str, Any]:
    """Fit `model`'s policy and value networks (and `venv`'s VecNormalize statistics) to the
    demonstrations; returns a report (sizes, expert returns, losses, times).

    recorded: a demonstrations.npz whose plans are used instead of solving (checked to be this warm
    start's: same inputs, same drawn manoeuvres); record_to: where to record the plans used; demonstrations_to: a
    list that receives the demonstrations fitted last (for `behaviour_cloning_callback`).
    """
    import torch
    from stable_baselines3.common.vec_env import VecNormalize

    from .policy import is_recurrent
    from .vec_env import find_wrapper

    policy = model.policy
    if settings.dagger_rounds and is_recurrent(policy):  # refused before any plan is solved
        raise ValueError(f"warm_start.dagger_rounds={settings.dagger_rounds} is invalid for a recurrent policy: "
                         "expected 0 (the clone's own rollouts are run for MLP policies only)")
    if settings.bc_steps and is_recurrent(policy):
        raise ValueError(f"warm_start.bc_steps={settings.bc_steps} is invalid for a recurrent policy: expected 0 "
                         "(behaviour cloning beside PPO steps MLP policies only)")
    t0 = time.time()
    theta0, target, plants = draw_episodes(env_kwargs, settings.manoeuvres, settings.seed)
    plants = plants if settings.payload_plants else None
    if recorded is not None:
        plans = load_plans(recorded, env_kwargs, settings, theta0, target)
        if verbose:
            print(f"warm start: {len(plans)} plans recorded in {recorded} (not solved)", flush=True)
    else:
        if verbose:
            print(f"warm start: solving {len(theta0)} min_cost plans (or reading them from the cache)", flush=True)
        plans = expert_plans(env_kwargs, theta0, target, settings.plan_starts, verbose, plants,
                             settings.plan_hessian)
    if record_to is not None:
        save_plans(record_to, plans, env_kwargs, settings)
    t_plans = time.time() - t0
    threads = torch.get_num_threads()

    def collect(learner, rollout_seed: int) -> Demonstrations:
        if plants is None:
            demo = rollout_expert(plans, env_kwargs, agent, settings.rollouts, settings.noise, rollout_seed, learner)
        else:
            demo = rollout_on_plants(plans, plants, env_kwargs, agent, settings.rollouts, settings.noise, rollout_seed,
                                     learner)
        # its large batches start numba's OpenMP workers, which reset the OpenMP thread count that torch reads
        # (1 -> 2 here: the fit and PPO's updates then ran 5x slower)
        torch.set_num_threads(threads)
        return demo

    demo = collect(None, seed)
    K, B, D = demo.observations.shape
    keep = demo.alive.reshape(-1)
    flat_obs = demo.observations.reshape(K * B, D)
    vecnorm = find_wrapper(venv, VecNormalize)
    gamma = float(model.gamma)
    reward_std = 1.0
    if vecnorm is not None:  # start VecNormalize's statistics from the (first) demonstrations
        if vecnorm.norm_obs:
            vecnorm.obs_rms.mean = flat_obs[keep].mean(axis=0).astype(np.float64)
            vecnorm.obs_rms.var = flat_obs[keep].var(axis=0).astype(np.float64)
            vecnorm.obs_rms.count = float(keep.sum())
        if vecnorm.norm_reward:
            ret, seen = np.zeros(B), []
            for k in range(K):
                ret = ret * gamma + demo.rewards[k]
                seen.append(ret[demo.alive[k]].copy())
            seen = np.concatenate(seen)
            vecnorm.ret_rms.mean, vecnorm.ret_rms.var, vecnorm.ret_rms.count = float(seen.mean()), float(seen.var()), float(seen.size)
            reward_std = np.sqrt(vecnorm.ret_rms.var + vecnorm.epsilon)

    def fit(demo: Demonstrations, epochs: int) -> list:
        K, B, D = demo.observations.shape
        flat_obs = demo.observations.reshape(K * B, D)
        norm_obs = np.asarray(normalized_obs(vecnorm, flat_obs), np.float32)
        rewards = demo.rewards
        if vecnorm is not None and vecnorm.norm_reward:
            rewards = np.clip(rewards / reward_std, -vecnorm.clip_reward, vecnorm.clip_reward)
        returns = np.zeros((K, B))
        following = np.zeros(B)
        for k in range(K - 1, -1, -1):  # Monte Carlo returns; a failed row's return ends at its failure
            following = np.where(demo.alive[k], rewards[k] + gamma * following, 0.0)
            returns[k] = following
        keep = demo.alive.reshape(-1)
        policy.set_training_mode(True)
        if is_recurrent(policy):
            return _fit_sequences(policy, opt, norm_obs.reshape(K, B, D), demo.actions, returns, demo.alive, settings,
                                  epochs, rng, verbose)
        return _fit_samples(policy, opt, norm_obs[keep], demo.actions.reshape(-1)[keep], returns.reshape(-1)[keep],
                            settings, epochs, rng, verbose)

    def clone(obs: np.ndarray) -> np.ndarray:  # the clone's mean action, deterministic, on the agent's observations
        x = normalized_obs(vecnorm, obs)
        with torch.no_grad():
            mean = policy.get_distribution(torch.as_tensor(np.asarray(x, dtype=np.float32))).distribution.mean
        return np.clip(mean.numpy()[:, 0], -1.0, 1.0)

    opt = torch.optim.Adam([p for name, p in policy.named_parameters() if name != "log_std"], lr=settings.learning_rate)
    rng = np.random.default_rng(seed)
    history = fit(demo, settings.epochs)
    rounds = []
    expert = demo  # the expert's own rollouts
    for r in range(settings.dagger_rounds):
        policy.set_training_mode(False)
        own = collect(clone, seed + 7919 * (r + 1))
        demo = join_demonstrations([demo, own])
        fitted = fit(demo, settings.dagger_epochs)
        clean = own.noise == 0.0
        rounds.append({"round": r + 1, "clone_return_mean_noise_free": float(own.env_returns[clean].mean()),
                       "clone_failures": int((~own.alive[-1]).sum()), "samples": int(demo.alive.sum()),
                       "final": fitted[-1]})
        if verbose:
            print(f"warm start: DAgger round {r + 1}: the clone returned {rounds[-1]['clone_return_mean_noise_free']:.2f} "
                  f"noise-free ({rounds[-1]['clone_failures']} failures); fitted again on {rounds[-1]['samples']} samples",
                  flush=True)
        history += fitted
    N = int(demo.alive.sum())
    policy.set_training_mode(False)
    if demonstrations_to is not None:
        demonstrations_to.append(demo)
    clean = expert.noise == 0.0
    report = {
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(settings).items()},
        "samples": int(N), "plans": len(plans),
        "plants": None if plants is None else [{"payload_mass": p.payload_mass, "damping_ratio": p.damping_ratio,
                                                "hub_inertia": p.hub_inertia} for p in plants],
        "plan_return_mean": float(np.mean([p.ret for p in plans])),
        "expert_return_mean_noise_free": float(expert.env_returns[clean].mean()),
        "expert_return_mean_noisy": float(expert.env_returns[~clean].mean()) if (~clean).any() else None,
        "expert_failures": int((~expert.alive[-1]).sum()), "dagger": rounds,
        "final": history[-1], "history": history,
        "plans_source": str(recorded) if recorded is not None else "solved", "plans_time_s": t_plans, "total_time_s": time.time() - t0,
    }
    if verbose:
        print(f"warm start: {len(plans)} plans (mean return {report['plan_return_mean']:.2f}), expert "
              f"{report['expert_return_mean_noise_free']:.2f} noise-free, {N} samples, "
              f"{report['total_time_s']:.0f} s", flush=True)
    return report


def normalized_obs(vecnorm, obs: np.ndarray) -> np.ndarray:
    """`obs` as the policy sees it: normalised by `vecnorm` (a VecNormalize, or None) when it normalises them."""
    return vecnorm.normalize_obs(obs) if vecnorm is not None and vecnorm.norm_obs else obs


def _log_epoch(history: list, epoch: int, loss_a: float, loss_v: float, epochs: int, verbose: int) -> None:
    history.append({"epoch": epoch + 1, "action_mse": loss_a, "value_mse": loss_v})
    if verbose > 1 or (verbose and epoch + 1 == epochs):
        print(f"warm start epoch {epoch + 1}: action mse {loss_a:.4g}, value mse {loss_v:.4g}", flush=True)


def _fit_samples(policy, opt, obs: np.ndarray, actions: np.ndarray, returns: np.ndarray, settings: WarmStart,
                 epochs: int, rng, verbose: int) -> list:
    """Fit an MLP policy's mean action and value (optimiser `opt`) to (N, D) observations, (N,) actions and returns,
    for `epochs` passes."""
    import torch

    X = torch.as_tensor(obs)
    A = torch.as_tensor(actions[:, None])
    G = torch.as_tensor(returns[:, None], dtype=torch.float32)
    N = X.shape[0]
    history: list = []
    for epoch in range(epochs):
        perm = torch.as_tensor(rng.permutation(N))
        tot_a = tot_v = 0.0
        for lo in range(0, N, settings.batch_size):
            idx = perm[lo:lo + settings.batch_size]
            mean = policy.get_distribution(X[idx]).distribution.mean
            value = policy.predict_values(X[idx])
            loss_a = torch.mean((mean - A[idx]) ** 2)
            loss_v = torch.mean((value - G[idx]) ** 2)
            opt.zero_grad()
            (loss_a + settings.value_weight * loss_v).backward()
            opt.step()
            tot_a += float(loss_a.detach()) * idx.numel()
            tot_v += float(loss_v.detach()) * idx.numel()
        _log_epoch(history, epoch, tot_a / N, tot_v / N, epochs, verbose)
    return history


def sequence_outputs(policy, obs):
    """An LSTM policy's mean action and value (S, K) over S whole episodes obs (S, K, D) (a torch tensor),
    each from zero LSTM states at its first step, as an episode starts in RecurrentPPO."""
    import torch

    S, K, D = obs.shape
    lstm = policy.lstm_actor
    zeros = torch.zeros(lstm.num_layers, S, lstm.hidden_size)
    starts = torch.zeros(S * K)  # zero states at every episode's first step: nothing to reset within
    flat = obs.reshape(S * K, D)  # episode-major: the order sb3-contrib's _process_sequence reads
    dist, _ = policy.get_distribution(flat, (zeros, zeros), starts)
    critic = policy.lstm_critic if policy.lstm_critic is not None else lstm
    zeros_vf = torch.zeros(critic.num_layers, S, critic.hidden_size)
    value = policy.predict_values(flat, (zeros_vf, zeros_vf), starts)
    return dist.distribution.mean.reshape(S, K), value.reshape(S, K)


def _fit_sequences(policy, opt, obs: np.ndarray, actions: np.ndarray, returns: np.ndarray, alive: np.ndarray,
                   settings: WarmStart, epochs: int, rng, verbose: int) -> list:
    """Fit an LSTM policy's mean action and value (optimiser `opt`) over whole demonstrations: obs (K, B, D), actions,
    returns and alive (K, B). Each mini-batch holds batch_size/K whole episodes, run from zero LSTM
    states as an episode starts (RecurrentPPO's own start); steps after a failure are left out."""
    import torch

    K, B, D = obs.shape
    X = torch.as_tensor(np.ascontiguousarray(obs.transpose(1, 0, 2)))  # (B, K, D): episode-major, as the LSTM reads
    A = torch.as_tensor(np.ascontiguousarray(actions.T), dtype=torch.float32)
    G = torch.as_tensor(np.ascontiguousarray(returns.T), dtype=torch.float32)
    W = torch.as_tensor(np.ascontiguousarray(alive.T), dtype=torch.float32)
    per_batch = max(1, settings.batch_size // K)
    history: list = []
    for epoch in range(epochs):
        perm = torch.as_tensor(rng.permutation(B))
        tot_a = tot_v = 0.0
        for lo in range(0, B, per_batch):
            idx = perm[lo:lo + per_batch]
            mean, value = sequence_outputs(policy, X[idx])
            w = W[idx].reshape(-1)
            n = torch.clamp(w.sum(), min=1.0)
            loss_a = torch.sum(w * (mean.reshape(-1) - A[idx].reshape(-1)) ** 2) / n
            loss_v = torch.sum(w * (value.reshape(-1) - G[idx].reshape(-1)) ** 2) / n
            opt.zero_grad()
            (loss_a + settings.value_weight * loss_v).backward()
            opt.step()
            tot_a += float(loss_a.detach()) * float(n)
            tot_v += float(loss_v.detach()) * float(n)
        total = float(W.sum())
        _log_epoch(history, epoch, tot_a / total, tot_v / total, epochs, verbose)
    return history


def actor_parameters(policy) -> list:
    """The parameters of the policy's mean action (its LSTM if any, its MLP branch and action head; not log_std)."""
    from .policy import is_recurrent

    lstm = list(policy.lstm_actor.parameters()) if is_recurrent(policy) else []
    return lstm + list(policy.mlp_extractor.policy_net.parameters()) + list(policy.action_net.parameters())


def hold_actor_callback(policy, until_steps: int):
    """An SB3 callback that keeps the actor's parameters out of PPO's updates until `until_steps` env steps."""
    from stable_baselines3.common.callbacks import BaseCallback

    class HoldActor(BaseCallback):
        def _on_training_start(self) -> None:
            self._set(self.model.num_timesteps >= until_steps)

        def _on_step(self) -> bool:
            if self.model.num_timesteps >= until_steps and not self.released:
                self._set(True)
            return True

        def _set(self, trainable: bool) -> None:
            self.released = trainable
            for p in actor_parameters(policy):
                p.requires_grad_(trainable)

    return HoldActor()


def behaviour_cloning_callback(policy, demo: Demonstrations, settings: WarmStart, seed: int):
    """An SB3 callback that steps the actor of an MLP policy towards the demonstrations' actions after each
    PPO update, from `settings.critic_steps` (the actor's release) until `settings.bc_steps` env steps: each
    time `settings.bc_batches` minibatches of the mean action's squared error, with an Adam of its own at PPO's
    current learning rate x (1 - steps / bc_steps). The observations are normalised by the training env's
    VecNormalize as they are then. It logs `train/bc_action_mse` [squared action units] and `train/bc_weight`."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    from .vec_env import find_wrapper

    K, B, D = demo.observations.shape
    alive = demo.alive.reshape(-1)
    obs = demo.observations.reshape(K * B, D)[alive]
    actions = torch.as_tensor(demo.actions.reshape(-1)[alive][:, None], dtype=torch.float32)
    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(actor_parameters(policy), lr=1e-4)

    class BehaviourCloning(BaseCallback):
        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:  # the first rollout's start comes before any update: nothing to do
            steps = self.model.num_timesteps
            if steps == 0 or steps < settings.critic_steps or steps >= settings.bc_steps:
                return
            weight = 1.0 - steps / settings.bc_steps
            lr = float(self.model.lr_schedule(self.model._current_progress_remaining)) * weight
            for group in opt.param_groups:
                group["lr"] = lr
            vecnorm = find_wrapper(self.model.get_env(), VecNormalize)
            policy.set_training_mode(True)
            total = 0.0
            for _ in range(settings.bc_batches):
                idx = rng.integers(0, len(obs), settings.batch_size)
                x = normalized_obs(vecnorm, obs[idx])
                mean = policy.get_distribution(torch.as_tensor(np.asarray(x, np.float32))).distribution.mean
                loss = torch.mean((mean - actions[idx]) ** 2)
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += float(loss.detach())
            policy.set_training_mode(False)
            self.logger.record("train/bc_action_mse", total / settings.bc_batches)
            self.logger.record("train/bc_weight", weight)

    return BehaviourCloning()


def record_run_plans(run_dir, verbose: int = 1) -> dict[str, Any]:
    """Solve (or read from the optimal-control cache) the plans of a finished run's warm start, record
    them as RUN/demonstrations.npz, and compare their plan and noise-free expert returns with the run's
    warm_start.json. Returns {quantity: (recorded, now)}."""
    import json

    from .config import AgentSettings
    from .run_dir import RunDir, read_config

    run = RunDir(run_dir)
    config = read_config(run.root)
    hp, env_kwargs = config["hyperparams"], dict(config.get("env_kwargs", {}))
    if not hp.get("warm_start"):
        raise ValueError(f"run_dir={str(run_dir)!r} is invalid: its config has no warm_start")
    settings = WarmStart.from_mapping(hp["warm_start"])
    theta0, target = draw_manoeuvres(env_kwargs, settings.manoeuvres, settings.seed)
    plans = expert_plans(env_kwargs, theta0, target, settings.plan_starts, verbose, hessian=settings.plan_hessian)
    save_plans(run.demonstrations, plans, env_kwargs, settings)
    demo = rollout_expert(plans, env_kwargs, AgentSettings.from_hyperparams(hp), settings.rollouts, settings.noise,
                          int(config["seed"]))
    now = {"plan_return_mean": float(np.mean([p.ret for p in plans])),
           "expert_return_mean_noise_free": float(demo.env_returns[demo.noise == 0.0].mean())}
    recorded = json.loads(run.warm_start.read_text()) if run.warm_start.is_file() else {}
    out = {k: (recorded.get(k), v) for k, v in now.items()}
    if verbose:
        for k, (was, is_) in out.items():
            diff = "" if was is None else f"  (difference {is_ - was:+.3g})"
            print(f"{k}: recorded {was}, now {is_!r}{diff}")
    return out


if __name__ == "__main__":
    import sys

    if len(sys.argv) != 2:
        sys.exit("usage: python -m agents.demonstrations RUN_DIR   (records RUN_DIR/demonstrations.npz)")
    record_run_plans(sys.argv[1])
