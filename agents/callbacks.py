"""Training callbacks: evaluation on fixed manoeuvres, checkpoints with VecNormalize stats, metrics.

SB3 counts callback calls, one per vector step, so every frequency here is given in env steps
and divided by n_envs (as RL Zoo does for EvalCallback's eval_freq).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecNormalize

from .run_dir import RunDir
from .run_files import save_model_and_statistics
from .vec_env import find_wrapper

if TYPE_CHECKING:
    from .config import AgentSettings


def calls_for(env_steps: int, n_envs: int) -> int:
    """Callback calls (vector steps) for a frequency given in env steps."""
    return max(int(env_steps) // int(n_envs), 1)


class EpisodeMetricsCallback(BaseCallback):
    """Logs the domain metrics of finished training episodes (`flexlink_gym.wrappers.EpisodeMetrics`'
    `infos[i]["flexlink"]`) per rollout.

    TensorBoard names: `rollout/residual_vibration` [m], `rollout/final_angle_error` [rad],
    `rollout/peak_torque` [N·m], `rollout/env_return` (the env's own return, also when the reward
    is shaped) and `rollout/failure_rate`, beside SB3's `rollout/ep_rew_mean`.
    """

    def __init__(self, verbose: int = 0):
        super().__init__(verbose)
        self._buffer: dict[str, list[float]] = {}

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            metrics = info.get("flexlink")
            if metrics:
                for key, value in metrics.items():
                    self._buffer.setdefault(key, []).append(float(value))
        return True

    def _on_rollout_end(self) -> None:
        for key, values in self._buffer.items():
            name = "failure_rate" if key == "failure" else key
            self.logger.record(f"rollout/{name}", float(np.mean(values)))
        self._buffer = {}


class ManoeuvreEvalCallback(BaseCallback):
    """Every `eval_freq` env steps, runs the current policy on fixed manoeuvres and logs the metrics.

    The policy is the deterministic one, with the training VecNormalize's current observation
    statistics (frozen for the evaluation). Logs `eval/<metric>` (the mean over manoeuvres) and
    `eval/<manoeuvre>/<metric>`, appends to the run's eval/evaluations.json, and keeps
    eval/best_model.zip (+ its eval/best_vecnormalize.json) by the selection return (`selection_return`).
    With `stop_on_target` ({metric: threshold}), training stops at the first evaluation where every mean
    metric is at or below its threshold.

    `plants` ({label: LinkParams}, the harness's `eval_plants`): every manoeuvre is also run on each of
    these plants (randomisation off). An entry of evaluations.json then carries, beside `mean` and
    `manoeuvres` (the nominal link's, as without plants), `plants` ({label: {manoeuvre: metrics}}),
    `payload_mean` (the mean of each metric over the plants' episodes) and `selection_return`: the
    mean return over every episode, nominal and plants, which picks best_model.zip, so that a payload
    policy is kept by how it carries payloads and not by the nominal link alone. Logged as
    `eval/payload/<metric>` and `eval/selection_return`.
    """

    def __init__(
        self, env_kwargs: Mapping[str, Any], manoeuvres: Mapping[str, Any], eval_freq: int, n_envs: int,
        run_dir: str | Path, stop_on_target: Mapping[str, float] | None = None, verbose: int = 1,
        agent: "AgentSettings | None" = None, plants: "Mapping[str, Any] | None" = None,
    ):
        super().__init__(verbose)
        self.agent = agent
        self.plants = dict(plants or {})
        self.env_kwargs = dict(env_kwargs)
        self.manoeuvres = dict(manoeuvres)
        self.eval_freq_calls = calls_for(eval_freq, n_envs)
        self.run = RunDir(run_dir)
        self.stop_on_target = dict(stop_on_target or {})
        self.best_return = -math.inf
        self.history: list[dict[str, Any]] = []
        self.target_reached = False

    def _init_callback(self) -> None:
        self.run.eval.mkdir(parents=True, exist_ok=True)
        path = self.run.evaluations
        if path.is_file():  # resumed run: keep the earlier evaluations
            try:
                self.history = json.loads(path.read_text())
                self.best_return = max((selection_return(h) for h in self.history), default=-math.inf)
            except (ValueError, KeyError, TypeError):
                self.history = []

    def _on_step(self) -> bool:
        if self.n_calls % self.eval_freq_calls != 0:
            return True
        return self.evaluate_now()

    def evaluate_now(self) -> bool:
        from .rollout import rollout
        from .policy import FlexLinkPolicy

        vecnorm = find_wrapper(self.training_env, VecNormalize)
        policy = FlexLinkPolicy(self.model, vecnorm, self.env_kwargs, self.agent)
        per = {name: rollout(policy, man, self.env_kwargs).metrics for name, man in self.manoeuvres.items()}
        mean = mean_metrics(list(per.values()))
        entry = {"timesteps": int(self.num_timesteps), "mean": mean, "manoeuvres": per}
        if self.plants:
            on_plants = {label: {name: rollout(policy, man, self.env_kwargs, params).metrics
                                 for name, man in self.manoeuvres.items()} for label, params in self.plants.items()}
            episodes = [m for by_man in on_plants.values() for m in by_man.values()]
            entry.update(plants=on_plants, payload_mean=mean_metrics(episodes))
            every = [m["return"] for m in list(per.values()) + episodes if m.get("return") is not None]
            entry["selection_return"] = float(np.mean(every)) if every else None
            for k, v in entry["payload_mean"].items():
                if v is not None:
                    self.logger.record(f"eval/payload/{k}", v)
            if entry["selection_return"] is not None:
                self.logger.record("eval/selection_return", entry["selection_return"])
        for k, v in mean.items():
            if v is not None:
                self.logger.record(f"eval/{k}", v)
        for name, m in per.items():
            for k in ("residual_tip_amplitude", "final_angle_error", "return"):
                if m.get(k) is not None:
                    self.logger.record(f"eval/{name}/{k}", m[k])
        self.history.append(entry)
        self.run.evaluations.write_text(json.dumps(self.history, indent=1))
        score = selection_return(entry)
        if score > self.best_return:
            self.best_return = score
            save_model_and_statistics(self.model, vecnorm, self.run.best_model, self.run.best_vecnormalize)
        if self.verbose:
            print(
                f"eval @ {self.num_timesteps}: return {mean['return']:.2f}  residual "
                f"{mean['residual_tip_amplitude'] * 1e3:.2f} mm  angle error {mean['final_angle_error']:.2e} rad"
                + (f"  | plants: return {entry['payload_mean']['return']:.2f} residual "
                   f"{entry['payload_mean']['residual_tip_amplitude'] * 1e3:.2f} mm  angle error "
                   f"{entry['payload_mean']['final_angle_error']:.2e} rad" if self.plants else "")
            )
        self.logger.dump(self.num_timesteps)
        if self.stop_on_target and all(
            mean.get(k) is not None and mean[k] <= float(v) for k, v in self.stop_on_target.items()
        ):
            self.target_reached = True
            if self.verbose:
                print(f"stop_on_target {self.stop_on_target} reached at {self.num_timesteps} steps")
            return False
        return True


def mean_metrics(episodes: list[Mapping[str, Any]]) -> dict[str, float | None]:
    """The mean of each metric of `flexlink_gym.metrics.METRIC_NAMES` over episodes (None where none has
    it) and `failures`, their count of failed episodes."""
    from flexlink_gym.metrics import METRIC_NAMES

    mean: dict[str, Any] = {}
    for k in METRIC_NAMES:
        values = [m[k] for m in episodes if m.get(k) is not None]
        mean[k] = float(np.mean(values)) if values else None
    mean["failures"] = sum(bool(m.get("failure")) for m in episodes)
    return mean


def selection_return(entry: Mapping[str, Any]) -> float:
    """The return that ranks an evaluation of evaluations.json for best_model.zip: its
    `selection_return` (every episode, nominal and `plants`) when it has one, else the nominal mean
    return; -inf when there is none."""
    value = entry.get("selection_return")
    if value is None:
        value = entry["mean"].get("return")
    return -math.inf if value is None else float(value)


class RunCheckpoint(BaseCallback):
    """Checkpoints of the run (`RunDir.checkpoint(steps)`: the model and its normaliser statistics as
    JSON) every `checkpoint_freq` env steps and at the first rollout start after `checkpoint_seconds`
    of wall-clock time [s] since the last one, so that a `kill -9` loses at most that time plus one
    rollout and its update. None disables either.

    The wall-clock saves fall between PPO's update and its next rollout: their weights are those that
    every counted step has trained, so a resumed run ends at exactly its total.
    """

    def __init__(self, run_dir: str | Path, n_envs: int, checkpoint_freq: int | None = None,
                 checkpoint_seconds: float | None = 60.0, clock=time.monotonic, verbose: int = 0):
        super().__init__(verbose)
        self.run = RunDir(run_dir)
        self.freq_calls = calls_for(checkpoint_freq, n_envs) if checkpoint_freq else None
        self.seconds = float(checkpoint_seconds) if checkpoint_seconds else None
        self.clock = clock
        self.saved: list[int] = []

    def _on_training_start(self) -> None:
        self.run.checkpoints.mkdir(parents=True, exist_ok=True)
        self._last = self.clock()

    def _on_rollout_start(self) -> None:
        if self.seconds is not None and self.clock() - self._last >= self.seconds:
            self.save()

    def _on_step(self) -> bool:
        if self.freq_calls is not None and self.n_calls % self.freq_calls == 0:
            self.save()
        return True

    def save(self) -> None:
        """Write the checkpoint at the current step (the zip first, the statistics beside it)."""
        model_path, stats_path = self.run.checkpoint(self.num_timesteps)
        save_model_and_statistics(self.model, find_wrapper(self.training_env, VecNormalize), model_path, stats_path)
        self.saved.append(int(self.num_timesteps))
        self._last = self.clock()
        if self.verbose:
            print(f"checkpoint at {self.num_timesteps} steps -> {model_path}", flush=True)


class StopAfter(BaseCallback):
    """Stops training once `steps` env steps are done (a prefix of a longer run: its schedules unchanged)."""

    def __init__(self, steps: int):
        super().__init__(0)
        self.steps = int(steps)

    def _on_step(self) -> bool:
        return self.num_timesteps < self.steps
