"""Reading and writing a run's model and normaliser files without running code from them.

What is safe to load from a run directory someone else wrote:

- the normaliser statistics are plain JSON (`save_statistics` / `load_statistics`): numbers only;
- a model.zip is read with `load_model`: the JSON entries of its `data` are read as data, every
  cloudpickled entry of `data` is replaced through SB3's `custom_objects` by the object this harness
  builds from the run's config.yml (the policy class, its kwargs, the schedules, the spaces), and the
  network parameters go through `torch.load(weights_only=True)` (SB3's `load_from_zip_file` does so).
  Nothing from the archive is unpickled;
- a run directory that still holds pickles (`*.pkl`, e.g. a VecNormalize saved by SB3 or RL Zoo) is
  refused unless the caller says `trusted=True`: unpickling such a file runs whatever code it names.
  `python -m agents.run_files convert RUN` turns a trusted run's pickles into JSON (and checks that
  the converted statistics normalise observations bit for bit as the pickles did).

A corrupt file (a truncated zip, statistics that are not the JSON written here) raises a ValueError
that names the file and what is wrong with it.
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import zipfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

STATISTICS_FORMAT = "flexlink-vecnormalize-1"
_SETTINGS = ("norm_obs", "norm_reward", "clip_obs", "clip_reward", "gamma", "epsilon")
# entries of SB3's `data` that PPO rebuilds or re-creates itself when they are missing
_REBUILT = {"lr_schedule": None, "_last_obs": None, "_last_episode_starts": None, "_last_original_obs": None,
            "ep_info_buffer": None, "ep_success_buffer": None, "rollout_buffer_class": None}


# ---------------------------------------------------------------------------------------------
# normaliser statistics as JSON


def statistics_dict(vecnorm) -> dict[str, Any]:
    """A VecNormalize's settings and running statistics as plain data (float64 values exactly: JSON's
    float repr round-trips)."""
    out: dict[str, Any] = {"format": STATISTICS_FORMAT}
    for key in _SETTINGS:
        value = getattr(vecnorm, key)
        out[key] = bool(value) if isinstance(value, (bool, np.bool_)) else float(value)
    for name in ("obs_rms", "ret_rms"):
        rms = getattr(vecnorm, name)
        out[name] = {"mean": np.asarray(rms.mean, dtype=np.float64).tolist(),
                     "var": np.asarray(rms.var, dtype=np.float64).tolist(), "count": float(rms.count)}
    return out


def write_json(path: str | Path, data: Any, indent: int | None = None) -> None:
    """Write plain data to `path` as JSON, creating its folder (a temporary file, then renamed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=indent))
    tmp.replace(path)


def save_statistics(vecnorm, path: str | Path) -> None:
    """Write a VecNormalize's statistics to `path` as JSON (written to a temporary file, then renamed)."""
    write_json(path, statistics_dict(vecnorm))


def save_model_and_statistics(model, vecnorm, model_path: str | Path, stats_path: str | Path) -> None:
    """Write a model zip and (when `vecnorm` is not None) its statistics, each through a temporary file
    and a rename, the statistics first: a kill at any moment leaves either the old pair or the new one,
    never a truncated zip (a run's saves are found by their zip)."""
    model_path, stats_path = Path(model_path), Path(stats_path)
    if vecnorm is not None:
        save_statistics(vecnorm, stats_path)
    tmp = model_path.with_name(".partial_" + model_path.name)
    model.save(tmp)
    tmp.replace(model_path)


def read_statistics(path: str | Path) -> dict[str, Any]:
    """The checked statistics of `path`; ValueError naming the file and what is wrong."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ValueError(f"{str(path)!r} is not valid normaliser statistics: not readable JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != STATISTICS_FORMAT:
        raise ValueError(f"{str(path)!r} is not valid normaliser statistics: expected a JSON object with "
                         f"format {STATISTICS_FORMAT!r}")
    missing = [k for k in (*_SETTINGS, "obs_rms", "ret_rms") if k not in data]
    if missing:
        raise ValueError(f"{str(path)!r} is not valid normaliser statistics: missing {missing}")
    for name in ("obs_rms", "ret_rms"):
        rms = data[name]
        try:
            mean, var, count = (np.asarray(rms[k], dtype=np.float64) for k in ("mean", "var", "count"))
        except (TypeError, KeyError, ValueError):
            raise ValueError(f"{str(path)!r} is not valid normaliser statistics: {name} needs numeric mean, var "
                             "and count") from None
        if mean.shape != var.shape or count.shape != () or not (
                np.isfinite(mean).all() and np.isfinite(var).all() and (var >= 0).all() and count > 0):
            raise ValueError(f"{str(path)!r} is not valid normaliser statistics: {name} needs finite mean and var "
                             f"of one shape, var >= 0 and count > 0")
    return data


def load_statistics(path: str | Path, venv, training: bool = False):
    """A VecNormalize over `venv` with the statistics of the JSON file `path`."""
    from stable_baselines3.common.vec_env import VecNormalize

    data = read_statistics(path)
    obs_shape = tuple(venv.observation_space.shape)
    if len(data["obs_rms"]["mean"]) != int(np.prod(obs_shape)):
        raise ValueError(f"{str(path)!r} does not fit this run: statistics of {len(data['obs_rms']['mean'])} "
                         f"observation entries, the env observes {obs_shape}")
    vecnorm = VecNormalize(venv, training=training, **{k: data[k] for k in _SETTINGS})
    for name in ("obs_rms", "ret_rms"):
        rms = getattr(vecnorm, name)
        rms.mean = np.asarray(data[name]["mean"], dtype=np.float64).reshape(np.shape(rms.mean))
        rms.var = np.asarray(data[name]["var"], dtype=np.float64).reshape(np.shape(rms.var))
        rms.count = float(data[name]["count"])
    return vecnorm


# ---------------------------------------------------------------------------------------------
# models without unpickling


def pickled_files(root: str | Path) -> list[Path]:
    """The pickle files (*.pkl) anywhere under a run directory."""
    return sorted(Path(root).rglob("*.pkl"))


def refuse_pickles(root: str | Path, trusted: bool) -> None:
    """ValueError when the run holds pickles and the caller has not said trusted=True."""
    found = pickled_files(root)
    if found and not trusted:
        names = [str(p.relative_to(root)) for p in found]
        raise ValueError(f"run_dir={str(root)!r} holds pickles {names}: unpickling runs any code they name. Load it "
                         "with trusted=True only if you trust who wrote it, or convert it once with "
                         f"`python -m agents.run_files convert {root}`")


def _data_entries(path: Path) -> dict[str, Any]:
    """The JSON `data` entry of an SB3 model zip, checked; ValueError naming the file."""
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            for needed in ("data", "policy.pth"):
                if needed not in names:
                    raise ValueError(f"{str(path)!r} is not a valid SB3 model: no {needed!r} entry (truncated, or not "
                                     f"saved by SB3? it holds {len(names)} entries: {names[:4]}...)")
            broken = archive.testzip()
            if broken is not None:
                raise ValueError(f"{str(path)!r} is not a valid SB3 model: entry {broken!r} is corrupt")
            data = json.loads(archive.read("data").decode())
    except zipfile.BadZipFile as exc:
        raise ValueError(f"{str(path)!r} is not a valid SB3 model: not a zip file ({exc}); truncated?") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{str(path)!r} is not a valid SB3 model: its data entry is not JSON ({exc})") from None
    except OSError as exc:
        raise ValueError(f"{str(path)!r} cannot be read: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{str(path)!r} is not a valid SB3 model: its data entry is not a JSON object")
    return data


def custom_objects_for(path: Path, hp: Mapping[str, Any], observation_space, action_space) -> dict[str, Any]:
    """SB3 `custom_objects` that replace every cloudpickled entry of the model's `data` by this
    harness's own object (from the run's hyperparameters and the env's spaces)."""
    from .config import algorithm, policy_class, ppo_kwargs

    data = _data_entries(path)
    kw = ppo_kwargs(hp)
    policy = policy_class(hp)
    algo = algorithm(hp)
    ours = {
        "policy_class": algo.policy_aliases.get(policy, policy) if isinstance(policy, str) else policy,
        "policy_kwargs": kw.get("policy_kwargs") or {},
        "learning_rate": kw.get("learning_rate", 3e-4),
        "clip_range": kw.get("clip_range", 0.2),
        "clip_range_vf": kw.get("clip_range_vf"),
        "observation_space": observation_space,
        "action_space": action_space,
        **_REBUILT,
    }
    pickled = [k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v]
    unknown = sorted(set(pickled) - set(ours))
    if unknown:
        raise ValueError(f"{str(path)!r} holds pickled entries {unknown} that this harness does not rebuild: load it "
                         "with trusted=True only if you trust who wrote it")
    if isinstance(ours["policy_class"], str):
        raise ValueError(f"policy={policy!r} is invalid: expected one of {list(algo.policy_aliases)}")
    return {k: ours[k] for k in pickled}


def load_model(path: str | Path, hp: Mapping[str, Any], observation_space, action_space, env=None,
               device: str = "cpu", trusted: bool = False):
    """PPO.load (RecurrentPPO.load for an LSTM policy) of `path`; unless `trusted`, with nothing from the
    archive unpickled (see module doc)."""
    from .config import algorithm

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{str(path)!r} is not a valid SB3 model: no such file")
    custom = None if trusted else custom_objects_for(path, hp, observation_space, action_space)
    if trusted:
        _data_entries(path)
    try:
        return algorithm(hp).load(path, env=env, device=device, custom_objects=custom)
    except (RuntimeError, KeyError, AssertionError) as exc:  # wrong shapes, missing tensors
        raise ValueError(f"{str(path)!r} does not load as this run's PPO model: {exc}") from None
    except pickle.UnpicklingError as exc:
        raise ValueError(f"{str(path)!r} holds a tensor file that is not plain weights: {exc}") from None


# ---------------------------------------------------------------------------------------------
# converting a trusted run's pickles


def _unpickle_trusted(path: Path):
    with open(path, "rb") as f:
        try:
            return pickle.load(f)
        except Exception as exc:  # noqa: BLE001 - any unpickling failure is a corrupt file
            raise ValueError(f"{str(path)!r} is not a valid VecNormalize pickle: {type(exc).__name__}: {exc}") from None


def statistics_venv(config: Mapping[str, Any]):
    """A one-env SB3 VecEnv of the run's agent-side env (what its VecNormalize wraps): for applying
    statistics outside training."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv

    import flexlink_gym  # noqa: F401

    from .config import AgentSettings

    agent = AgentSettings.from_hyperparams(config.get("hyperparams", {}))
    env_kwargs = dict(config.get("env_kwargs", {}))
    return DummyVecEnv([lambda: agent.wrap_env(gym.make("FlexLink-v0", **env_kwargs))])


def convert_run(root: str | Path, check_samples: int = 4096, seed: int = 0, verbose: bool = True) -> list[Path]:
    """Replace every VecNormalize pickle of a TRUSTED run by its JSON twin (X.pkl -> X.json), after
    checking that both normalise `check_samples` observations bit for bit (drawn around the stored
    mean, up to 8 standard deviations out, so that clipping is exercised too). Returns the JSON files."""
    from .run_dir import read_config

    root = Path(root)
    venv = statistics_venv(read_config(root))
    written = []
    rng = np.random.default_rng(seed)
    for pkl in pickled_files(root):
        vecnorm = _unpickle_trusted(pkl)
        for attr in ("obs_rms", "ret_rms", "norm_obs", "normalize_obs"):
            if not hasattr(vecnorm, attr):
                raise ValueError(f"{str(pkl)!r} is not a VecNormalize pickle: no {attr}")
        out = pkl.with_suffix(".json")
        save_statistics(vecnorm, out)
        clone = load_statistics(out, venv)
        mean, std = np.asarray(vecnorm.obs_rms.mean), np.sqrt(np.asarray(vecnorm.obs_rms.var))
        obs = (mean + std * rng.uniform(-8, 8, size=(check_samples, mean.size))).astype(np.float32)
        same = np.array_equal(vecnorm.normalize_obs(obs), clone.normalize_obs(obs)) and all(
            np.array_equal(getattr(getattr(vecnorm, n), k), getattr(getattr(clone, n), k))
            for n in ("obs_rms", "ret_rms") for k in ("mean", "var", "count"))
        if not same:
            out.unlink()
            raise ValueError(f"{str(pkl)!r}: the converted statistics do not normalise bit for bit; kept the pickle")
        pkl.unlink()
        written.append(out)
        if verbose:
            print(f"{pkl.relative_to(root)} -> {out.relative_to(root)} (statistics equal, {check_samples} "
                  "observations normalise bit-identically)")
    venv.close()
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agents.run_files", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    conv = sub.add_parser("convert", help="replace a trusted run's VecNormalize pickles by JSON (checked bit for bit)")
    conv.add_argument("run_dir")
    args = parser.parse_args(argv)
    if not Path(args.run_dir).is_dir():
        parser.error(f"run_dir={args.run_dir!r} is invalid: not a directory")
    try:
        written = convert_run(args.run_dir)
    except ValueError as exc:
        parser.error(str(exc))
    print(f"converted {len(written)} file(s); no pickles left in {args.run_dir}" if written else "no pickles found")
    return 0


if __name__ == "__main__":
    sys.exit(main())
