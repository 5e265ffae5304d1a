"""The layout of a training run directory, named once for training, callbacks, `load_policy`,
evaluation and the sweep.

    RUN/config.yml          resolved hyperparameters, env kwargs, seed (what `--resume` reads back)
    RUN/args.yml            the parsed command-line arguments (args_<k>.yml for the k-th resumed session)
    RUN/command.txt         the command line (one line per session)
    RUN/model.zip           the final (or interrupted) model; with final_model: best, the best evaluation
    RUN/vecnormalize.json   its VecNormalize statistics (plain JSON: `agents.run_files`)
    RUN/last_model.zip      with final_model: best, the end of training (+ last_vecnormalize.json)
    RUN/state.json          num_timesteps of model.zip and whether training finished
    RUN/demonstrations.npz  with a warm start: the min_cost plans it trained from and the inputs that keyed them
    RUN/warm_start.json     with a warm start: its demonstrations, the expert's returns, the fit's losses
    RUN/checkpoints/        rl_model_{steps}_steps.zip + rl_model_vecnormalize_{steps}_steps.json
                            (by env steps and at least every `checkpoint_seconds` of wall-clock time)
    RUN/eval/               evaluations.json over training, best_model.zip + best_vecnormalize.json
    RUN/logs/<session>/     progress.csv and TensorBoard events (one folder per training session)
    RUN/evaluation/         evaluation.json, evaluation.md and plots of the final evaluation

Every model has its normaliser statistics beside it (`RunDir.stats_for`), so any of them loads
with `load_policy(run, model_file=...)`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

_CHECKPOINT = re.compile(r"rl_model_(\d+)_steps\.zip")
CHECKPOINT_PREFIX = "rl_model"  # SB3 CheckpointCallback's name_prefix


class _At:
    """A path inside the run directory, as a read-only attribute of `RunDir`."""

    def __init__(self, *parts: str):
        self.parts = parts

    def __get__(self, run, owner=None):
        return self if run is None else run.root.joinpath(*self.parts)


@dataclass(frozen=True, init=False)
class RunDir:
    """The files of one run directory (paths; nothing is created or read)."""

    root: Path

    MODEL = "model.zip"
    VECNORMALIZE = "vecnormalize.json"
    LAST_MODEL = "last_model.zip"
    LAST_VECNORMALIZE = "last_vecnormalize.json"
    BEST_MODEL = "best_model.zip"
    BEST_VECNORMALIZE = "best_vecnormalize.json"
    CONFIG = "config.yml"
    COMMAND = "command.txt"
    STATE = "state.json"
    WARM_START = "warm_start.json"
    DEMONSTRATIONS = "demonstrations.npz"
    EVALUATIONS = "evaluations.json"
    EVALUATION = "evaluation.json"

    def __init__(self, root: str | Path):
        object.__setattr__(self, "root", Path(root))

    # the models and their statistics
    model = _At(MODEL)
    vecnormalize = _At(VECNORMALIZE)
    last_model = _At(LAST_MODEL)  # with final_model: best, the end of training
    last_vecnormalize = _At(LAST_VECNORMALIZE)
    best_model = _At("eval", BEST_MODEL)  # the best evaluation during training
    best_vecnormalize = _At("eval", BEST_VECNORMALIZE)
    # the record of the run
    config = _At(CONFIG)
    command = _At(COMMAND)
    state = _At(STATE)
    warm_start = _At(WARM_START)
    demonstrations = _At(DEMONSTRATIONS)  # the warm start's plans as plain data
    checkpoints = _At("checkpoints")
    eval = _At("eval")  # the evaluations during training (evaluations.json, best_model.zip)
    evaluations = _At("eval", EVALUATIONS)
    logs = _At("logs")
    evaluation = _At("evaluation")  # the final evaluation (evaluation.json, evaluation.md, plots)
    evaluation_json = _At("evaluation", EVALUATION)

    def checkpoint(self, steps: int) -> tuple[Path, Path]:
        """(model, VecNormalize statistics) of the checkpoint at `steps` env steps."""
        return (self.checkpoints / f"{CHECKPOINT_PREFIX}_{int(steps)}_steps.zip",
                self.checkpoints / f"{CHECKPOINT_PREFIX}_vecnormalize_{int(steps)}_steps.json")

    def saved_checkpoints(self) -> list[tuple[int, Path]]:
        """[(steps, model)] of the checkpoints on disk, by steps."""
        found = [(int(m.group(1)), p) for p in self.checkpoints.glob(f"{CHECKPOINT_PREFIX}_*_steps.zip")
                 if (m := _CHECKPOINT.fullmatch(p.name))]
        return sorted(found)

    def stats_for(self, model: Path) -> Path:
        """The VecNormalize statistics saved with `model`: vecnormalize.json for model.zip, the
        checkpoint's own for a checkpoint, <prefix>vecnormalize.json for <prefix>model.zip, X.json for X.zip."""
        model = Path(model)
        if model.parent == self.checkpoints and (m := _CHECKPOINT.fullmatch(model.name)):
            return self.checkpoint(int(m.group(1)))[1]
        pairs = {self.model: self.vecnormalize, self.last_model: self.last_vecnormalize,
                 self.best_model: self.best_vecnormalize}
        if model in pairs:
            return pairs[model]
        if model.stem.endswith("model"):  # <prefix>model.zip -> <prefix>vecnormalize.json beside it
            return model.with_name(model.stem.removesuffix("model") + "vecnormalize.json")
        return model.with_suffix(".json")

    def model_path(self, model_file: str | None = None) -> Path:
        """The model file `model_file` names: a path relative to the run ("eval/best_model.zip",
        "checkpoints/rl_model_512_steps.zip") or a bare name found in the run, eval/ or checkpoints/
        ("best_model.zip"); default model.zip. Raises ValueError naming what the run holds."""
        if model_file is None:
            return self.model
        name = Path(model_file)
        candidates = [self.root / name]
        if len(name.parts) == 1:
            candidates += [self.eval / name, self.checkpoints / name]
        for path in candidates:
            if path.is_file():
                return path
        held = [str(p.relative_to(self.root)) for p in self.models()]
        raise ValueError(f"model_file={model_file!r} is invalid: no such model in {str(self.root)!r}; it holds {held}")

    def models(self) -> list[Path]:
        """Every model file of the run on disk."""
        fixed = [p for p in (self.model, self.last_model, self.best_model) if p.is_file()]
        return fixed + [p for _, p in self.saved_checkpoints()]

    def args(self, session: int = 0) -> Path:
        """The parsed arguments of training session `session` (0: the first)."""
        return self.root / ("args.yml" if session == 0 else f"args_{session}.yml")


def read_config(run_dir: str | Path) -> dict:
    """The run's config.yml as plain data; ValueError when the run has none."""
    import yaml

    path = RunDir(run_dir).config
    if not path.is_file():
        raise ValueError(f"run_dir={str(run_dir)!r} is invalid: no {path.name} in it")
    with open(path) as f:
        return yaml.safe_load(f) or {}
