"""RL Zoo hyperparameters: one yml per algorithm, keyed by env id, resolved into PPO arguments.

`agents/hyperparams/ppo.yml` is a valid RL Zoo file: the env id's entry is what
`python -m rl_zoo3.train --algo ppo --env FlexLink-v0 --gym-packages flexlink_gym --conf-file
agents/hyperparams/ppo.yml` reads, and the settings of this harness alone sit under the top-level
key `harness` (the zoo reads only the env id's entry):

    FlexLink-v0:
      n_envs: 32
      n_timesteps: !!float 1.2e6
      normalize: {norm_obs: true, norm_reward: true}
      learning_rate: lin_3e-4          # linear schedule from 3e-4 to 0 (RL Zoo's `lin_` prefix)
      policy_kwargs: "dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=nn.Tanh, log_std_init=-1.0)"
      env_kwargs: {payload_mass_range: [0.0, 0.5]}
      env_wrapper:                     # the agent-side transforms (flexlink_gym.wrappers)
        - flexlink_gym.wrappers.TorqueRateAction: {max_torque_rate: 15.0}
        - flexlink_gym.wrappers.AgentObservation: {drop: [time], angle_error: true}
    harness:
      FlexLink-v0: {eval_freq: 250000, checkpoint_freq: 500000, torch_threads: 1}

`load_hyperparams` merges the two into one flat mapping. The agent-side settings (the action's
form, dropped features, angle error) are carried by one frozen `AgentSettings`, built from that
mapping's `env_wrapper` by `AgentSettings.from_hyperparams`; its fields are spelled as the
wrappers' kwargs are. Everything here is plain data so that the resolved config can be written
to `config.yml` and read back.
"""

from __future__ import annotations

import ast
import copy
import inspect
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import yaml

from flexlink_gym.physics.checks import check_integer

ENV_ID = "FlexLink-v0"
DEFAULT_HYPERPARAMS = Path(__file__).with_name("hyperparams") / "ppo.yml"
HARNESS_SECTION = "harness"  # top-level key of the yml that RL Zoo ignores

#: Settings of the harness rather than arguments of `PPO(...)`.
HARNESS_KEYS = {
    "n_envs": "number of parallel envs in the native vector env",
    "n_timesteps": "total env steps of training",
    "policy": "SB3 policy class name",
    "normalize": "False, True or kwargs of VecNormalize (norm_obs, norm_reward, clip_obs, clip_reward, gamma)",
    "env_kwargs": "kwargs of gymnasium.make / make_vec for FlexLink-v0",
    "eval_freq": "env steps between evaluations on the fixed manoeuvres",
    "checkpoint_freq": "env steps between checkpoints",
    "checkpoint_seconds": "wall-clock seconds between checkpoints (at most; null: by steps only), so a kill loses at most that",
    "stop_on_target": "mapping of eval metric -> threshold; training stops once all are met (or null)",
    "torch_threads": "torch intra-op threads",
    "reward_shaping": "training-only precision terms (flexlink_gym.wrappers.PrecisionReward kwargs) or null",
    "warm_start": "behaviour-cloning warm start from the optimum (agents.demonstrations.WarmStart fields) or null",
    "final_model": "last (the end of training) or best (the best evaluation of training) as model.zip",
    "eval_plants": "list of [payload_ratio, damping_ratio] plants every evaluation also runs on (the best model is "
                   "then chosen over them and the nominal link) or null",
    "env_wrapper": "RL Zoo's list of flexlink_gym.wrappers with their kwargs (the agent-side transforms)",
}
#: the largest n_timesteps accepted: 1e9 env steps is about a day of training on 2 cores (the default run is 5e6)
MAX_TIMESTEPS = 10**9
#: the wall-clock checkpoint interval when the config names none [s]
CHECKPOINT_SECONDS = 60.0
#: the keys of HARNESS_KEYS that RL Zoo reads too (they stay in the env id's entry)
ZOO_KEYS = ("n_envs", "n_timesteps", "policy", "normalize", "env_kwargs", "env_wrapper")

_ACTIVATIONS = {"tanh": "Tanh", "relu": "ReLU", "elu": "ELU", "leaky_relu": "LeakyReLU", "gelu": "GELU", "silu": "SiLU"}
_SCHEDULE_KEYS = ("learning_rate", "clip_range", "clip_range_vf")


#: the `policy` of a run with an LSTM memory: sb3-contrib's RecurrentPPO (RL Zoo's `--algo ppo_lstm`)
RECURRENT_POLICY = "MlpLstmPolicy"


def algorithm(hp: Mapping[str, Any]):
    """The SB3 algorithm class of `hp`: sb3-contrib's `RecurrentPPO` for `policy: MlpLstmPolicy`, else `PPO`."""
    if hp.get("policy") == RECURRENT_POLICY:
        from sb3_contrib import RecurrentPPO

        return RecurrentPPO
    from stable_baselines3 import PPO

    return PPO


def ppo_argument_names() -> set[str]:
    from stable_baselines3 import PPO

    return {n for n in inspect.signature(PPO.__init__).parameters if n not in ("self", "policy", "env")}


def load_hyperparams(path: str | Path | None = None, env_id: str = ENV_ID) -> dict[str, Any]:
    """The flat mapping for `env_id` in an RL Zoo yml (default: agents/hyperparams/ppo.yml):
    its entry, updated with `harness: {env_id: {...}}` when present."""
    path = Path(path) if path is not None else DEFAULT_HYPERPARAMS
    if not path.is_file():
        raise ValueError(f"--config={str(path)!r} is invalid: no such file")
    with open(path) as f:
        data = yaml.safe_load(f)
    if not isinstance(data, dict):
        raise ValueError(f"--config={str(path)!r} is invalid: expected a mapping keyed by env id")
    if env_id not in data:
        raise ValueError(f"--config={str(path)!r} has no entry for env id {env_id!r} (found {sorted(data)})")
    hp = copy.deepcopy(data[env_id])
    harness = (data.get(HARNESS_SECTION) or {}).get(env_id) or {}
    if not isinstance(hp, dict) or not isinstance(harness, dict):
        raise ValueError(f"--config={str(path)!r} is invalid: {env_id!r} and {HARNESS_SECTION}.{env_id} must be mappings")
    hp.update(copy.deepcopy(harness))
    validate_hyperparams(hp, source=str(path))
    return hp


def validate_hyperparams(hp: Mapping[str, Any], source: str = "config") -> None:
    """Fail fast on unknown keys and bad values, naming the key and the value."""
    allowed = set(HARNESS_KEYS) | ppo_argument_names()
    unknown = sorted(set(hp) - allowed)
    if unknown:
        raise ValueError(f"{source}: unknown hyperparameter(s) {unknown}; expected PPO arguments or {sorted(HARNESS_KEYS)}")
    for key in ("n_envs", "n_steps", "batch_size", "n_epochs"):
        if key in hp:
            value = hp[key]
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{source}: {key}={value!r} is invalid: expected an integer >= 1")
    if "n_timesteps" in hp:
        value = hp["n_timesteps"]
        if (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 1
                or value > MAX_TIMESTEPS):
            raise ValueError(f"{source}: n_timesteps={value!r} is invalid: expected an integer in [1, {MAX_TIMESTEPS:.0e}]")
    if hp.get("checkpoint_seconds") is not None:
        value = hp["checkpoint_seconds"]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ValueError(f"{source}: checkpoint_seconds={value!r} is invalid: expected a number > 0 [s] or null")
    for key in _SCHEDULE_KEYS:
        if key in hp and hp[key] is not None:
            parse_schedule(hp[key], key)
    eval_plants(hp.get("eval_plants"), None)
    if "env_kwargs" in hp and not isinstance(hp["env_kwargs"] or {}, dict):
        raise ValueError(f"{source}: env_kwargs={hp['env_kwargs']!r} is invalid: expected a mapping")
    AgentSettings.from_hyperparams(hp)


def parse_schedule(value: Any, name: str = "learning_rate") -> float | Callable[[float], float]:
    """A float, or RL Zoo's `lin_X` (X·progress_remaining, from X down to 0)."""
    if isinstance(value, str):
        if value.startswith("lin_"):
            try:
                start = float(value[4:])
            except ValueError:
                raise ValueError(f"{name}={value!r} is invalid: expected lin_<float>, e.g. lin_3e-4") from None
            return LinearSchedule(start)
        try:
            value = float(value)
        except ValueError:
            raise ValueError(f"{name}={value!r} is invalid: expected a float or lin_<float>") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name}={value!r} is invalid: expected a finite float >= 0 or lin_<float>")
    return float(value)


class LinearSchedule:
    """progress_remaining (1 → 0) ↦ start · progress_remaining; picklable, unlike a closure."""

    def __init__(self, start: float):
        self.start = float(start)

    def __call__(self, progress_remaining: float) -> float:
        return progress_remaining * self.start

    def __repr__(self) -> str:
        return f"lin_{self.start:g}"


def resolve_policy_kwargs(policy_kwargs: Mapping[str, Any] | str | None) -> dict[str, Any]:
    """policy_kwargs with activation_fn given by name ('tanh', 'relu', ...) turned into the torch class.

    A zoo-style string "dict(net_arch=[64, 64], log_std_init=-1)" is accepted too (parsed as a
    literal, never evaluated).
    """
    if policy_kwargs is None:
        return {}
    if isinstance(policy_kwargs, str):
        policy_kwargs = _parse_dict_string(policy_kwargs)
    if not isinstance(policy_kwargs, Mapping):
        raise ValueError(f"policy_kwargs={policy_kwargs!r} is invalid: expected a mapping or a string "
                         "'dict(net_arch=[64, 64], ...)'")
    out = dict(policy_kwargs)
    act = out.get("activation_fn")
    if isinstance(act, str):
        from torch import nn

        name = _ACTIVATIONS.get(act.lower().replace("nn.", ""), act.replace("nn.", ""))
        if not hasattr(nn, name):
            raise ValueError(f"policy_kwargs.activation_fn={act!r} is invalid: expected one of {sorted(_ACTIVATIONS)}")
        out["activation_fn"] = getattr(nn, name)
    return out


def _parse_dict_string(text: str) -> dict[str, Any]:
    tree = ast.parse(text.strip(), mode="eval").body
    if isinstance(tree, ast.Call) and getattr(tree.func, "id", None) == "dict" and not tree.args:
        return {kw.arg: _literal(kw.value) for kw in tree.keywords}
    value = _literal(tree)
    if not isinstance(value, dict):
        raise ValueError(f"policy_kwargs={text!r} is invalid: expected a mapping")
    return value


def _literal(node: ast.AST) -> Any:
    if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "dict" and not node.args:
        return {kw.arg: _literal(kw.value) for kw in node.keywords}
    if isinstance(node, ast.Attribute):  # nn.Tanh -> "Tanh"
        return node.attr
    return ast.literal_eval(node)


#: the largest payload ratio (payload mass / link mass) of an evaluation plant
MAX_EVAL_PAYLOAD_RATIO = 5.0


def eval_plants(value: Any, nominal) -> dict[str, Any]:
    """The harness's `eval_plants` ([[payload_ratio, damping_ratio], ...], payload = ratio × the link's
    mass, ratio in [0, 5], ξ in [0, 1)) as {label: LinkParams} of `nominal` (a `LinkParams`), labelled
    `mp<ratio>_xi<damping>`; None or [] gives {}. With nominal None it only checks the value."""
    from flexlink_gym.physics.checks import check_real

    if value is None:
        return {}
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"eval_plants={value!r} is invalid: expected a list of [payload_ratio, damping_ratio] pairs")
    pairs = []
    for i, pair in enumerate(value):
        if not isinstance(pair, (list, tuple)) or len(pair) != 2:
            raise ValueError(f"eval_plants[{i}]={pair!r} is invalid: expected [payload_ratio, damping_ratio]")
        ratio = check_real(f"eval_plants[{i}] payload_ratio", pair[0], 0.0, MAX_EVAL_PAYLOAD_RATIO)
        damping = check_real(f"eval_plants[{i}] damping_ratio", pair[1], 0.0, 1.0, high_open=True)
        pairs.append((ratio, damping))
    if nominal is None:
        return {}
    from .evaluate.suite import payload_plant

    return {f"mp{ratio:g}_xi{damping:g}": payload_plant(nominal, ratio, damping) for ratio, damping in pairs}


def ppo_kwargs(hp: Mapping[str, Any]) -> dict[str, Any]:
    """The subset of `hp` that goes to PPO(...), with schedules and policy_kwargs resolved."""
    names = ppo_argument_names()
    out = {k: copy.deepcopy(v) for k, v in hp.items() if k in names}
    for key in _SCHEDULE_KEYS:
        if key in out and out[key] is not None:
            out[key] = parse_schedule(out[key], key)
    if "policy_kwargs" in out:
        out["policy_kwargs"] = resolve_policy_kwargs(out["policy_kwargs"])
    return out


def policy_class(hp: Mapping[str, Any]):
    """The `policy` argument of PPO for `hp`: its name (an SB3 alias such as MlpPolicy), or the class
    `agents.privileged.PrivilegedCriticPolicy` for PRIVILEGED_POLICY (which needs `CriticState`)."""
    name = hp.get("policy", "MlpPolicy")
    if name == RECURRENT_POLICY and AgentSettings.from_hyperparams(hp).critic_state:
        raise ValueError(f"policy={name!r} is invalid with {_CRITIC} in env_wrapper: its critic is an LSTM on what the "
                         f"actor sees (a privileged critic is {PRIVILEGED_POLICY!r}, an MLP)")
    if name != PRIVILEGED_POLICY:
        return name
    if not AgentSettings.from_hyperparams(hp).critic_state:
        raise ValueError(f"policy={name!r} is invalid without {_CRITIC} last in env_wrapper: its critic reads the "
                         "true state appended there")
    from flexlink_gym import LinkParams
    from flexlink_gym.wrappers import PLANT_ENTRIES

    from .privileged import PrivilegedCriticPolicy

    state_size = 2 + 2 * LinkParams.coerce((hp.get("env_kwargs") or {}).get("params")).n_modes
    plant = AgentSettings.from_hyperparams(hp).critic_plant
    expected = state_size + (PLANT_ENTRIES if plant else 0)
    given = resolve_policy_kwargs(hp.get("policy_kwargs")).get("critic_inputs")
    if given != expected:
        what = "the 2+2n entries of the true state" + (" and the plant's payload and damping" if plant else "")
        raise ValueError(f"policy_kwargs.critic_inputs={given!r} is invalid: expected {expected}, {what} that "
                         f"{_CRITIC} appends")

    return PrivilegedCriticPolicy


def normalize_kwargs(hp: Mapping[str, Any]) -> dict[str, Any] | None:
    """VecNormalize kwargs, or None when normalisation is off. The reward's gamma follows PPO's."""
    norm = hp.get("normalize", False)
    if norm is False or norm is None:
        return None
    if norm is True:
        norm = {}
    if isinstance(norm, str):
        norm = _parse_dict_string(norm)
    if not isinstance(norm, dict):
        raise ValueError(f"normalize={norm!r} is invalid: expected a bool or a mapping of VecNormalize kwargs")
    out = {"norm_obs": True, "norm_reward": True, "gamma": hp.get("gamma", 0.99)}
    out.update(norm)
    return out


# ---------------------------------------------------------------------------------------------
# Command-line values: env kwargs and hyperparameter overrides given as KEY=VALUE


def parse_value(text: str) -> Any:
    """'0,0.5' -> [0.0, 0.5]; '1e-3' -> 0.001; 'true' -> True; 'none' -> None; 'dict(a=1, b=2)' stays a
    string (a zoo-style policy_kwargs); YAML otherwise."""
    text = text.strip()
    if re.match(r"^[A-Za-z_]\w*\(", text):
        return text
    if "," in text and not text.startswith(("[", "{", "(")):
        return [parse_value(part) for part in text.split(",")]
    if text.startswith("(") and text.endswith(")"):
        text = "[" + text[1:-1] + "]"
    if text.lower() in ("none", "null"):
        return None
    value = yaml.safe_load(text)
    if isinstance(value, str):
        try:
            return float(value)  # YAML 1.1 reads '1e-3' as a string
        except ValueError:
            return value
    return value


def parse_assignments(items: list[str] | None, flag: str) -> dict[str, Any]:
    """['a=1', 'b=0,0.5'] -> {'a': 1, 'b': [0.0, 0.5]}; a malformed item names the flag and the item."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key.isidentifier():
            raise ValueError(f"{flag} {item!r} is invalid: expected KEY=VALUE, e.g. {flag} payload_mass_range=0,0.5")
        try:
            out[key] = parse_value(value)
        except yaml.YAMLError as exc:
            raise ValueError(f"{flag} {item!r} is invalid: cannot parse the value ({exc})") from None
    return out


def to_plain(value: Any) -> Any:
    """Config values as plain YAML data (tuples -> lists, schedules -> lin_ strings, classes -> names)."""
    if isinstance(value, Mapping):
        return {str(k): to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if isinstance(value, LinearSchedule):
        return repr(value)
    if isinstance(value, type):
        return value.__name__
    if hasattr(value, "tolist") and callable(value.tolist):  # numpy arrays and scalars
        return to_plain(value.tolist())
    if dataclass_fields := getattr(value, "__dataclass_fields__", None):
        return {name: to_plain(getattr(value, name)) for name in dataclass_fields}
    return value


# ---------------------------------------------------------------------------------------------
# the agent-side settings

_WRAPPERS = "flexlink_gym.wrappers."
_FEEDFORWARD = _WRAPPERS + "GravityFeedforwardAction"
_RATE = _WRAPPERS + "TorqueRateAction"
_OBSERVATION = _WRAPPERS + "AgentObservation"
_SHAPING = _WRAPPERS + "PrecisionReward"
_METRICS = _WRAPPERS + "EpisodeMetrics"
_HISTORY = _WRAPPERS + "HistoryObservation"
_HISTORY_NAMES = (_HISTORY, "flexlink_gym.history.HistoryObservation")  # re-exported by flexlink_gym.wrappers
_CRITIC = _WRAPPERS + "CriticState"
#: AgentObservation's kwargs that a config may set
_OBSERVATION_KEYS = ("drop", "angle_error", "scale", "fine_error")
#: the `policy` of a run whose critic sees the true state (`critic_state`): agents.privileged
PRIVILEGED_POLICY = "PrivilegedCriticPolicy"


@dataclass(frozen=True)
class AgentSettings:
    """How the agent sees and acts on FlexLink-v0: one object for training, callbacks and the policy.

    The agent acts in [-1, 1]: a torque change through `TorqueRateAction(max_torque_rate)` when
    `max_torque_rate` is set, else a torque through `GravityFeedforwardAction(feedforward=
    gravity_feedforward, params=feedforward_params)` (one of the two is always applied by the
    harness). It sees `AgentObservation(drop=drop, angle_error=angle_error, scale=scale, fine_error=fine_error)`, and with
    `history=k` the last k of those observations and of its [-1, 1] actions through
    `HistoryObservation(k=history, actions=history_actions, first=history_first)`, the outermost wrapper (the last entry
    of `env_wrapper`): the policy's memory. With `critic_state` the true state is appended after all of
    them (`CriticState`, then the very last entry) for a privileged critic (`policy: PrivilegedCriticPolicy`).
    """

    gravity_feedforward: bool = False  # add the nominal link's holding torque τ_hold(θ) to the action
    feedforward_params: Mapping[str, Any] | None = None  # the nominal link of the feedforward (None: the env's)
    max_torque_rate: float | None = None  # the action as a torque rate [N·m per control step] (None: a torque)
    drop: tuple[str, ...] = ()  # task features hidden from the agent: any of target, theta0, time, previous_torque
    angle_error: bool = False  # append θ − target [rad] to what the agent sees
    scale: str | None = None  # AgentObservation's scale: None, "bounds" or "typical"
    fine_error: float | None = None  # AgentObservation's fine_error [rad]: tanh((θ − target) / fine_error) appended
    history: int | None = None  # k of HistoryObservation: observations (and actions) stacked (None: no history)
    history_actions: bool = True  # HistoryObservation's actions: stack the agent's [-1, 1] actions too
    history_first: bool = False  # HistoryObservation's first: the episode's first observation ahead of the history
    critic_state: bool = False  # CriticState: the true state appended (for a privileged critic), outermost
    critic_plant: bool = False  # CriticState's plant: the episode's payload [kg] and damping ratio appended too
    reward_shaping: Mapping[str, float] | None = field(default=None, compare=False)  # training only

    def __post_init__(self):
        if isinstance(self.drop, str) or not isinstance(self.drop, (list, tuple)):
            raise ValueError(f"drop={self.drop!r} is invalid: expected a list among "
                             "['target', 'theta0', 'time', 'previous_torque']")
        object.__setattr__(self, "drop", tuple(self.drop))
        for key in ("gravity_feedforward", "angle_error"):
            if not isinstance(getattr(self, key), bool):
                raise ValueError(f"{key}={getattr(self, key)!r} is invalid: expected true or false")
        if self.history is not None:
            object.__setattr__(self, "history", check_integer("HistoryObservation.k", self.history, low=1))
        if not isinstance(self.history_actions, bool):
            raise ValueError(f"HistoryObservation.actions={self.history_actions!r} is invalid: expected true or false")
        if not isinstance(self.history_first, bool):
            raise ValueError(f"HistoryObservation.first={self.history_first!r} is invalid: expected true or false")
        if not isinstance(self.critic_plant, bool):
            raise ValueError(f"CriticState.plant={self.critic_plant!r} is invalid: expected true or false")
        if self.max_torque_rate is not None and (self.gravity_feedforward or self.feedforward_params is not None):
            raise ValueError(f"gravity_feedforward={self.gravity_feedforward!r} is invalid with max_torque_rate="
                             f"{self.max_torque_rate!r}: the torque-rate action adds no holding torque (expected false)")

    @classmethod
    def from_hyperparams(cls, hp: Mapping[str, Any]) -> "AgentSettings":
        """From `env_wrapper` (RL Zoo syntax), then `reward_shaping`."""
        kw: dict[str, Any] = {}
        entries = _wrapper_entries(hp.get("env_wrapper"))
        last = len(entries) - 1 - int(bool(entries) and entries[-1][0] == _CRITIC)  # the history's place
        for position, (name, kwargs) in enumerate(entries):
            kwargs = dict(kwargs or {})
            if name == _CRITIC:
                _only(name, kwargs, ("plant",))
                if position != len(entries) - 1:
                    raise ValueError(f"env_wrapper entry {name!r} is at position {position} of {len(entries)}: "
                                     "expected it last (the critic's true state follows everything the actor sees)")
                kw["critic_state"] = True
                kw["critic_plant"] = kwargs.get("plant", False)
            elif name in _HISTORY_NAMES:
                _only(name, kwargs, ("k", "actions", "first"))
                if position != last:
                    raise ValueError(f"env_wrapper entry {name!r} is at position {position} of {len(entries)}: "
                                     "expected it last (the history stacks what the agent sees and does)")
                kw["history"] = kwargs.get("k", 4)
                kw["history_actions"] = kwargs.get("actions", True)
                kw["history_first"] = kwargs.get("first", False)
            elif name == _FEEDFORWARD:
                _only(name, kwargs, ("feedforward", "params"))
                kw["gravity_feedforward"] = kwargs.get("feedforward", True)
                kw["feedforward_params"] = kwargs.get("params")
            elif name == _RATE:
                _only(name, kwargs, ("max_torque_rate",))
                if "max_torque_rate" not in kwargs:
                    raise ValueError(f"env_wrapper {name}: max_torque_rate is required (> 0, N·m per control step)")
                kw["max_torque_rate"] = kwargs["max_torque_rate"]
            elif name == _OBSERVATION:
                _only(name, kwargs, _OBSERVATION_KEYS)
                kw.update({k: kwargs[k] for k in _OBSERVATION_KEYS if k in kwargs})
            elif name == _SHAPING:
                kw["reward_shaping"] = kwargs
            elif name == _METRICS:
                pass  # the harness always records the episode metrics
            else:
                raise ValueError(f"env_wrapper entry {name!r} is invalid: the harness applies the vector forms of "
                                 f"{[_FEEDFORWARD, _RATE, _OBSERVATION, _SHAPING, _HISTORY, _CRITIC]} only")
        if hp.get("reward_shaping"):
            kw["reward_shaping"] = dict(hp["reward_shaping"])
        return cls(**kw)

    # --- as RL Zoo names them -------------------------------------------------------------
    def env_wrapper(self) -> list[dict[str, dict[str, Any]]]:
        """The `env_wrapper` list of an RL Zoo yml for these settings (agent-side transforms)."""
        name, action = self.action_wrapper()
        out = [{_WRAPPERS + name: {k: to_plain(v) for k, v in action.items()}}]
        if self.reward_shaping:
            out.append({_SHAPING: dict(self.reward_shaping)})
        obs = self.observation_kwargs()
        if obs:
            out.append({_OBSERVATION: {k: (list(v) if isinstance(v, tuple) else v) for k, v in obs.items()}})
        history = self.history_kwargs()
        if history:
            out.append({_HISTORY: history})
        if self.critic_state:
            out.append({_CRITIC: self.critic_kwargs()})
        return out

    def critic_kwargs(self) -> dict[str, Any]:
        """CriticState's kwargs (only non-default ones)."""
        return {"plant": True} if self.critic_plant else {}

    def history_kwargs(self) -> dict[str, Any]:
        """HistoryObservation's kwargs, or {} without a history."""
        if self.history is None:
            return {}
        out: dict[str, Any] = {"k": int(self.history)}
        if not self.history_actions:
            out["actions"] = False
        if self.history_first:
            out["first"] = True
        return out

    def action_wrapper(self) -> tuple[str, dict[str, Any]]:
        """(name in flexlink_gym.wrappers, kwargs) of the action wrapper; only non-default kwargs."""
        if self.max_torque_rate is not None:
            return "TorqueRateAction", {"max_torque_rate": float(self.max_torque_rate)}
        kw: dict[str, Any] = {} if self.gravity_feedforward else {"feedforward": False}
        if self.feedforward_params is not None:
            kw["params"] = self.feedforward_params
        return "GravityFeedforwardAction", kw

    def observation_kwargs(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.drop:
            out["drop"] = tuple(self.drop)
        if self.angle_error:
            out["angle_error"] = True
        if self.scale is not None:
            out["scale"] = self.scale
        if self.fine_error is not None:
            out["fine_error"] = float(self.fine_error)
        return out

    # --- applied to envs ------------------------------------------------------------------
    def wrap_env(self, env):
        """A single FlexLink-v0 env as the agent sees it (action in [-1, 1], the agent's observation)."""
        from flexlink_gym import wrappers

        name, action = self.action_wrapper()
        env = getattr(wrappers, name)(env, **action)
        obs = self.observation_kwargs()
        env = wrappers.AgentObservation(env, **obs) if obs else env
        history = self.history_kwargs()
        env = wrappers.HistoryObservation(env, **history) if history else env
        return wrappers.CriticState(env, **self.critic_kwargs()) if self.critic_state else env

    def wrap_vector_env(self, venv, training: bool = True, residual_window: float = 0.5):
        """The native vector env as the agent sees it, with the episode metrics and (training) the shaping."""
        from flexlink_gym import wrappers

        name, action = self.action_wrapper()
        venv = wrappers.VECTOR_FORMS[getattr(wrappers, name)](venv, **action)
        venv = wrappers.VectorEpisodeMetrics(venv, residual_window=residual_window)
        if training and self.reward_shaping:
            venv = wrappers.VectorPrecisionReward(venv, **dict(self.reward_shaping))
        obs = self.observation_kwargs()
        venv = wrappers.VectorAgentObservation(venv, **obs) if obs else venv
        history = self.history_kwargs()
        venv = wrappers.VECTOR_FORMS[wrappers.HistoryObservation](venv, **history) if history else venv
        return wrappers.VECTOR_FORMS[wrappers.CriticState](venv, **self.critic_kwargs()) if self.critic_state else venv


def _wrapper_entries(spec: Any) -> list[tuple[str, Mapping[str, Any] | None]]:
    """RL Zoo's env_wrapper value (a name, {name: kwargs}, or a list of them) -> [(name, kwargs)]."""
    if spec is None:
        return []
    items = spec if isinstance(spec, list) else [spec]
    out = []
    for item in items:
        if isinstance(item, str):
            out.append((item, None))
        elif isinstance(item, dict) and len(item) == 1 and isinstance(next(iter(item)), str):
            name, kwargs = next(iter(item.items()))
            if kwargs is not None and not isinstance(kwargs, dict):
                raise ValueError(f"env_wrapper entry {item!r} is invalid: expected {{name: {{kwarg: value}}}}")
            out.append((name, kwargs))
        else:
            raise ValueError(f"env_wrapper entry {item!r} is invalid: expected a wrapper name or {{name: kwargs}}")
    return out


def _only(name: str, kwargs: Mapping[str, Any], allowed: tuple[str, ...]) -> None:
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        raise ValueError(f"env_wrapper {name}: unknown kwarg(s) {unknown}; expected some of {list(allowed)}")
