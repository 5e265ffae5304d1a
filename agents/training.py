"""PPO training on FlexLink-v0: run directory, resume, Ctrl-C safety, callbacks, final evaluation.

A run directory holds everything needed to reproduce, resume and evaluate the run; its files are
named once, in `agents.run_dir.RunDir` (whose docstring lists them).
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping

import yaml

from flexlink_gym.physics.checks import check_writable_dir

from . import config as cfg
from .run_dir import RunDir


@dataclass
class TrainArgs:
    """What `train.py` takes (each field is a flag of the same name, `_` -> `-`)."""

    timesteps: int | None = None  # total env steps (default: the config's n_timesteps)
    seed: int = 0  # seeds PPO, torch and the env's task distribution
    n_envs: int | None = None  # parallel envs of the native vector env (default: the config's)
    out: str | None = None  # run directory (default: runs/FlexLink-v0_<k>)
    resume: str | None = None  # run directory to continue, from its latest checkpoint or model
    config: str | None = None  # zoo-style hyperparameter yml (default: agents/hyperparams/ppo.yml)
    env_kwargs: dict[str, Any] = field(default_factory=dict)  # gymnasium.make kwargs, over the config's
    hyperparams: dict[str, Any] = field(default_factory=dict)  # hyperparameter overrides, over the config's
    eval_freq: int | None = None  # env steps between evaluations on fixed manoeuvres
    checkpoint_freq: int | None = None  # env steps between checkpoints
    checkpoint_seconds: float | None = None  # wall-clock seconds between checkpoints at most (default: the config's)
    demonstrations: str | None = None  # a run (its demonstrations.npz) or an .npz: the warm start's plans, not solved
    stop_after: int | None = None  # stop after this many env steps, n_timesteps (and so the schedules) unchanged
    progress_bar: bool = True
    evaluate: bool = True  # run the full evaluation at the end
    quick_eval: bool = False  # ... on the paper manoeuvre only (no robustness grid / FE plant)
    overwrite: bool = False  # allow --out to name an existing run directory
    verbose: int = 1


# ---------------------------------------------------------------------------------------------
# run directories


def default_run_dir(root: str | Path = "runs", env_id: str = cfg.ENV_ID) -> Path:
    root = Path(root)
    taken = [int(m.group(1)) for p in root.glob(f"{env_id}_*") if (m := re.fullmatch(rf"{re.escape(env_id)}_(\d+)", p.name))]
    return root / f"{env_id}_{max(taken, default=0) + 1}"


def latest_model(run_dir: Path) -> tuple[Path, Path | None, int]:
    """(model, vecnormalize stats or None, num_timesteps) of the most advanced save of a run."""
    run = RunDir(run_dir)
    candidates: list[tuple[int, Path, Path | None]] = []
    # the end of training (model.zip is the best evaluation with final_model: best)
    last = run.last_model if run.last_model.is_file() else run.model
    if last.is_file():
        steps = json.loads(run.state.read_text()).get("num_timesteps", 0) if run.state.is_file() else 0
        candidates.append((int(steps), last, run.stats_for(last)))
    for steps, path in run.saved_checkpoints():
        candidates.append((steps, path, run.stats_for(path)))
    if not candidates:
        raise ValueError(f"--resume={str(run_dir)!r} is invalid: the run has no saved model yet (no {run.MODEL}, no "
                         f"checkpoints/rl_model_*_steps.zip; it was stopped before its first checkpoint). Start it "
                         f"over with the same command and --out {run_dir} --overwrite")
    steps, model, stats = max(candidates, key=lambda c: c[0])
    return model, (stats if stats.is_file() else None), steps


def check_env_kwargs(env_kwargs: Mapping[str, Any]) -> None:
    """Build the env once so that a bad kwarg fails now, with the env's own ValueError."""
    import gymnasium as gym

    import flexlink_gym  # noqa: F401

    try:
        env = gym.make(cfg.ENV_ID, **dict(env_kwargs))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--env-kwargs {dict(env_kwargs)!r} is invalid: {exc}") from None
    env.close()


def _write_yaml(path: Path, data: Any) -> None:
    with open(path, "w") as f:
        yaml.safe_dump(cfg.to_plain(data), f, sort_keys=False)


# ---------------------------------------------------------------------------------------------
# training


def resolve(args: TrainArgs) -> tuple[Path, dict[str, Any]]:
    """(run_dir, resolved config) for a new run or for --resume; fails fast on bad input."""
    if args.resume is not None:
        run_dir = Path(args.resume)
        if not RunDir(run_dir).config.is_file():
            raise ValueError(f"--resume={args.resume!r} is invalid: no {RunDir.CONFIG} in it")
        with open(RunDir(run_dir).config) as f:
            config = yaml.safe_load(f)
        hp = config["hyperparams"]
        if args.env_kwargs:
            raise ValueError(f"--env-kwargs {args.env_kwargs!r} is invalid with --resume: the run's env is fixed")
        if args.n_envs is not None and args.n_envs != hp["n_envs"]:
            raise ValueError(f"--n-envs={args.n_envs!r} is invalid with --resume: the run uses {hp['n_envs']}")
        hp.update(args.hyperparams)
        latest_model(run_dir)  # fails now, with how to start over, when nothing was saved
    else:
        hp = cfg.load_hyperparams(args.config)
        hp.update(args.hyperparams)
        if args.n_envs is not None:
            hp["n_envs"] = args.n_envs
        env_kwargs = dict(hp.get("env_kwargs") or {})
        env_kwargs.update(args.env_kwargs)
        hp["env_kwargs"] = env_kwargs
        config = {"env_id": cfg.ENV_ID, "algo": "ppo", "seed": args.seed, "hyperparams": hp, "env_kwargs": env_kwargs}
        run_dir = Path(args.out) if args.out is not None else default_run_dir()
        if RunDir(run_dir).config.exists() and not args.overwrite:
            raise ValueError(
                f"--out={str(run_dir)!r} is invalid: it already holds a run; use --resume {run_dir} or --overwrite"
            )
    if args.timesteps is not None:
        hp["n_timesteps"] = args.timesteps
    if args.eval_freq is not None:
        hp["eval_freq"] = args.eval_freq
    if args.checkpoint_freq is not None:
        hp["checkpoint_freq"] = args.checkpoint_freq
    if args.checkpoint_seconds is not None:
        hp["checkpoint_seconds"] = args.checkpoint_seconds
    hp.setdefault("checkpoint_seconds", cfg.CHECKPOINT_SECONDS)
    cfg.validate_hyperparams(hp, source="hyperparams")
    canonical_agent_settings(hp)
    for key in ("eval_freq", "checkpoint_freq"):
        value = hp.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)) or value < 1):
            raise ValueError(f"--{key.replace('_', '-')}={value!r} is invalid: expected an integer >= 1")
    batch = hp.get("n_steps", 2048) * hp["n_envs"]
    if hp.get("batch_size", 64) > batch:
        raise ValueError(f"batch_size={hp['batch_size']!r} is invalid: larger than n_steps·n_envs = {batch}")
    check_env_kwargs(config["env_kwargs"])
    if hp.get("warm_start"):
        from .demonstrations import WarmStart

        warm = WarmStart.from_mapping(hp["warm_start"])
        done_steps = latest_model(run_dir)[2] if args.resume is not None else None
        if done_steps is not None and done_steps < warm.bc_steps:  # the demonstrations live in the first session
            raise ValueError(f"warm_start.bc_steps={warm.bc_steps} is invalid for a run resumed at {done_steps} "
                             f"steps: expected at most {done_steps} (a resumed run has no demonstrations to clone)")
    if args.demonstrations is not None:
        demonstrations_file(args.demonstrations, hp)
    if hp.get("final_model", "last") not in ("last", "best"):
        raise ValueError(f"final_model={hp['final_model']!r} is invalid: expected last or best")
    check_writable_dir("--resume" if args.resume is not None else "--out", run_dir)
    return run_dir, config


def demonstrations_file(source: str | Path, hp: Mapping[str, Any]) -> Path:
    """The demonstrations.npz that --demonstrations names (a run directory or the file itself)."""
    path = Path(source)
    path = RunDir(path).demonstrations if path.is_dir() else path
    if not hp.get("warm_start"):
        raise ValueError(f"--demonstrations={str(source)!r} is invalid: the config has no warm_start to use them")
    if not path.is_file():
        raise ValueError(f"--demonstrations={str(source)!r} is invalid: no {path} (a run records its plans as "
                         f"{RunDir.DEMONSTRATIONS} when it warm-starts)")
    return path


def canonical_agent_settings(hp: dict[str, Any]) -> None:
    """hp's agent-side settings written once, as RL Zoo's `env_wrapper` list (checked by `AgentSettings`)."""
    hp["env_wrapper"] = cfg.AgentSettings.from_hyperparams(hp).env_wrapper()


def train(args: TrainArgs, resolved: tuple[Path, dict[str, Any]] | None = None) -> Path:
    """Train (or resume) a run; returns its directory. Ctrl-C saves the model and stats, then re-raises.

    resolved: the result of `resolve(args)` when the caller has already checked the arguments.
    """
    import torch
    from stable_baselines3.common.logger import configure

    from flexlink_gym.manoeuvres import EVALUATION_MANOEUVRES

    # SB3 and torch are imported here, not at the top: a bad argument is refused before they load
    from .callbacks import EpisodeMetricsCallback, ManoeuvreEvalCallback, RunCheckpoint, StopAfter
    from .rollout import nominal_params
    from .vec_env import make_training_env

    run_dir, config = resolved if resolved is not None else resolve(args)
    hp = config["hyperparams"]
    env_kwargs = config["env_kwargs"]
    resuming = args.resume is not None
    run_dir.mkdir(parents=True, exist_ok=True)
    run = RunDir(run_dir)
    session = len(list(run.logs.glob("*"))) if run.logs.is_dir() else 0
    _write_yaml(run.config, config)
    _write_yaml(run.args(session), asdict(args))
    with open(run.command, "a" if resuming else "w") as f:
        f.write(" ".join(shlex.quote(a) for a in sys.argv) + "\n")

    pin_determinism(int(hp.get("torch_threads", 1)))
    _record_system(run)
    n_envs = int(hp["n_envs"])
    total = int(hp["n_timesteps"])
    seed = int(config["seed"]) + session  # a resumed session draws fresh episodes
    agent = cfg.AgentSettings.from_hyperparams(hp)  # the agent-side settings, one object for env, callbacks, policy
    warm = None
    if hp.get("warm_start"):
        from .demonstrations import WarmStart

        warm = WarmStart.from_mapping(hp["warm_start"])
    fitted_demonstrations: list = []  # the warm start's, for behaviour cloning beside PPO
    if resuming:
        from .run_files import load_model

        model_path, stats_path, done_steps = latest_model(run_dir)
        venv = make_training_env(n_envs, env_kwargs, seed=seed, vecnormalize_path=str(stats_path) if stats_path else None,
                                 agent=agent)
        model = load_model(model_path, hp, venv.observation_space, venv.action_space, env=venv)  # nothing unpickled
        model.set_random_seed(seed)
        if args.verbose:
            print(f"resuming {run_dir} from {model_path.relative_to(run_dir)} at {done_steps} steps")
    else:
        venv = make_training_env(n_envs, env_kwargs, seed=seed, normalize=cfg.normalize_kwargs(hp), agent=agent)
        model = cfg.algorithm(hp)(cfg.policy_class(hp), venv, seed=seed, device="cpu", verbose=0, **cfg.ppo_kwargs(hp))
        if warm is not None:
            from .demonstrations import warm_start

            recorded = demonstrations_file(args.demonstrations, hp) if args.demonstrations is not None else None
            try:
                report = warm_start(model, venv, agent, env_kwargs, warm, seed, verbose=args.verbose,
                                    recorded=recorded, record_to=run.demonstrations,
                                    demonstrations_to=fitted_demonstrations)
            except KeyboardInterrupt:
                print(f"\ninterrupted during the warm start: no model was saved ({run_dir} holds its config only; the "
                      "plans solved so far are in the optimal-control cache). Start again with the same command and "
                      f"--out {run_dir} --overwrite", file=sys.stderr)
                venv.close()
                raise
            run.warm_start.write_text(json.dumps(report, indent=1))
    if warm is not None and warm.freeze_log_std and hasattr(model.policy, "log_std"):
        model.policy.log_std.requires_grad_(False)  # no gradient: Adam leaves the exploration noise as it is
    if warm is not None and warm.freeze_normalization:
        from stable_baselines3.common.vec_env import VecNormalize

        from .vec_env import find_wrapper

        vecnorm = find_wrapper(venv, VecNormalize)
        if vecnorm is not None:
            vecnorm.training = False  # still normalises, with the warm start's statistics (or the resumed run's)
    model.set_logger(configure(str(run.logs / str(session)), ["csv", "tensorboard"] + (["stdout"] if args.verbose > 1 else [])))
    # tensorboard events go to logs/<session>/ beside progress.csv

    callbacks = [EpisodeMetricsCallback()]
    eval_cb = None
    if hp.get("eval_freq"):
        eval_cb = ManoeuvreEvalCallback(
            env_kwargs, EVALUATION_MANOEUVRES, int(hp["eval_freq"]), n_envs, run.root,
            stop_on_target=hp.get("stop_on_target"), verbose=args.verbose, agent=agent,
            plants=cfg.eval_plants(hp.get("eval_plants"), nominal_params(env_kwargs)),
        )
        callbacks.append(eval_cb)
    if hp.get("checkpoint_freq") or hp.get("checkpoint_seconds"):
        callbacks.append(RunCheckpoint(run.root, n_envs, hp.get("checkpoint_freq"), hp.get("checkpoint_seconds")))
    if args.stop_after is not None:
        callbacks.append(StopAfter(int(args.stop_after)))
    if warm is not None and warm.critic_steps > 0:
        from .demonstrations import hold_actor_callback

        callbacks.append(hold_actor_callback(model.policy, warm.critic_steps))
    if warm is not None and warm.bc_steps > 0 and fitted_demonstrations:
        from .demonstrations import behaviour_cloning_callback

        callbacks.append(behaviour_cloning_callback(model.policy, fitted_demonstrations[0], warm, seed))

    remaining = total - int(model.num_timesteps)
    if args.verbose:
        print(f"training {run_dir}: {model.num_timesteps} -> {total} steps with {n_envs} envs", flush=True)
    interrupted = False
    start = time.time()
    previous_term = _set_signal(signal.SIGTERM, _raise_keyboard_interrupt)
    try:
        if remaining > 0:
            model.learn(
                remaining, callback=callbacks, reset_num_timesteps=not resuming, progress_bar=args.progress_bar,
                tb_log_name="tb",
            )
    except KeyboardInterrupt:
        interrupted = True
        print(f"\ninterrupted at {model.num_timesteps} steps: saving model and VecNormalize stats to {run_dir}", file=sys.stderr)
    finally:
        _set_signal(signal.SIGTERM, previous_term)
        save_run(model, run_dir, finished=not interrupted, wall_time=time.time() - start)
        venv.close()
    if interrupted:
        print(f"saved {run.model} and {run.vecnormalize.name} at {model.num_timesteps} steps; continue with "
              f"python train.py --resume {run_dir}", file=sys.stderr)
        raise KeyboardInterrupt
    if hp.get("final_model", "last") == "best" and eval_cb is not None and eval_cb.history:
        select_best_model(run_dir, eval_cb.history)
    if args.verbose:
        print(f"trained {model.num_timesteps} steps in {time.time() - start:.0f} s -> {run_dir}")
    if args.evaluate:
        from .evaluate import evaluate_run

        try:
            evaluate_run(run_dir, run.evaluation, seed=int(config["seed"]), quick=args.quick_eval, verbose=args.verbose,
                         payload_limits=False)  # the payload plants' limits: `python -m agents.evaluate RUN` (slow cold)
        except KeyboardInterrupt:
            print(f"\ninterrupted during the final evaluation: the trained model is saved ({run.model}, "
                  f"{model.num_timesteps} steps); no evaluation was written. Evaluate it with "
                  f"python -m agents.evaluate {run_dir} --out {run.evaluation}", file=sys.stderr)
            raise
    return run_dir


def pin_determinism(threads: int = 1) -> None:
    """What makes a run repeat bit for bit on one machine: `threads` torch intra-op threads (the
    config's torch_threads) and torch's deterministic algorithms (an error, not a silent difference,
    if an op has none). numba's batched core computes each row alone, so its thread count does
    not change its results."""
    import torch

    torch.set_num_threads(int(threads))
    torch.use_deterministic_algorithms(True)


def system_record() -> dict[str, Any]:
    """The machine and library versions a run ran on (reproduction on another CPU is not promised)."""
    import platform
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, Any] = {"python": platform.python_version(), "machine": platform.machine(), "cpu": _cpu_name()}
    for name in ("numpy", "numba", "torch", "stable_baselines3", "gymnasium", "casadi"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def _cpu_name() -> str:
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _record_system(run: RunDir) -> None:
    state = json.loads(run.state.read_text()) if run.state.is_file() else {}
    state.setdefault("system", system_record())
    run.state.write_text(json.dumps(state, indent=1))


def _set_signal(signum, handler):
    """signal.signal on the main thread; elsewhere (a Ray Tune trial's runner thread, which may not
    set handlers) the handler stays the process's own. Returns the previous handler."""
    if threading.current_thread() is not threading.main_thread():
        return signal.getsignal(signum)
    return signal.signal(signum, handler)


def _raise_keyboard_interrupt(signum, frame):  # SIGTERM is handled like Ctrl-C
    raise KeyboardInterrupt


def select_best_model(run_dir: Path, history: list[dict[str, Any]]) -> None:
    """final_model: best: model.zip becomes the best evaluation of training (eval/best_model.zip, by
    `callbacks.selection_return`: the mean return over the evaluation manoeuvres, on the nominal link
    and on the config's `eval_plants`); the end of training stays as last_model.zip."""
    run = RunDir(run_dir)
    if not run.best_model.is_file():
        return
    for src, dst in ((run.model, run.last_model), (run.vecnormalize, run.last_vecnormalize)):
        if src.is_file():
            shutil.copyfile(src, dst)
    shutil.copyfile(run.best_model, run.model)
    if run.best_vecnormalize.is_file():
        shutil.copyfile(run.best_vecnormalize, run.vecnormalize)
    from .callbacks import selection_return

    top = max(history, key=selection_return)
    state = json.loads(run.state.read_text()) if run.state.is_file() else {}
    state.update(final_model="best", best_timesteps=int(top["timesteps"]), best_eval_return=float(top["mean"]["return"]))
    if top.get("selection_return") is not None:
        state["best_selection_return"] = float(top["selection_return"])
    run.state.write_text(json.dumps(state, indent=1))


def save_run(model, run_dir: Path, finished: bool, wall_time: float) -> None:
    """model.zip + vecnormalize.json + state.json; interrupted saves are as loadable as final ones."""
    from stable_baselines3.common.vec_env import VecNormalize

    from .run_files import save_model_and_statistics
    from .vec_env import find_wrapper

    # Ctrl-C is ignored while writing, so that a second one cannot leave a half-written zip.
    previous = _set_signal(signal.SIGINT, signal.SIG_IGN)
    run = RunDir(run_dir)
    try:
        save_model_and_statistics(model, find_wrapper(model.get_env(), VecNormalize), run.model, run.vecnormalize)
        state_path = run.state
        state = json.loads(state_path.read_text()) if state_path.is_file() else {}
        state.update(num_timesteps=int(model.num_timesteps), finished=bool(finished))
        state["wall_time_s"] = float(state.get("wall_time_s", 0.0)) + float(wall_time)
        state_path.write_text(json.dumps(state, indent=1))
    finally:
        _set_signal(signal.SIGINT, previous)
