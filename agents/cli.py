"""Train PPO on FlexLink-v0, then evaluate it against the baselines.

    python train.py                                  # the default run (5-13 min on 2 cores)
    python train.py --timesteps 200000 --n-envs 32 --out runs/short
    python train.py --env-kwargs payload_mass_range=0,0.5 damping_ratio_range=0,0.05
    python train.py --hyperparams learning_rate=lin_1e-3 n_epochs=5
    python train.py --resume runs/short --timesteps 400000
    python train.py --seed 4 --demonstrations agents/pretrained    # its recorded plans, not solved again

Every run directory holds model.zip, vecnormalize.json, config.yml, args.yml, command.txt,
checkpoints/ (by steps and at least every 60 s), eval/ and, at the end, evaluation/ (see
agents/run_dir.py). Ctrl-C says what it saved; during training it saves the model and its statistics.

The hyperparameter file is an RL Zoo file: the same experiment (with the zoo's own vector env,
evaluation and logging) runs with

    python -m rl_zoo3.train --algo ppo --env FlexLink-v0 --gym-packages flexlink_gym \\
        --conf-file agents/hyperparams/ppo.yml
"""

from __future__ import annotations

import argparse
import math
import sys

from .config import MAX_TIMESTEPS, parse_assignments
from .training import TrainArgs, resolve, train


def number_flag(flag: str, low: float, integer: bool = True, strict: bool = False, high: float | None = None):
    """An argparse type: an integer (1e6 and 2.0 are accepted) or a number, >= low (> low with
    `strict`) and <= high when given; the error names the flag, the value and the range."""
    kind, op = ("an integer" if integer else "a number"), (">" if strict else ">=")
    allowed = f"{kind} {op} {low:g}" + (f" and <= {high:g}" if high is not None else "")

    def parse(text: str):
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if (not math.isfinite(value) or (integer and value != int(value))
                or (value <= low if strict else value < low) or (high is not None and value > high)):
            raise argparse.ArgumentTypeError(f"{flag}={text!r} is invalid: expected {allowed}")
        return int(value) if integer else value

    return parse


def integer_at_least(flag: str, low: int, high: int | None = None):
    """An argparse type: an integer >= low (and <= high); the error names the flag."""
    return number_flag(flag, low, high=high)


def timesteps_flag(flag: str = "--timesteps"):
    """An argparse type: total env steps, an integer in [1, MAX_TIMESTEPS]."""
    return integer_at_least(flag, 1, MAX_TIMESTEPS)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train.py", description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--timesteps", type=timesteps_flag(), help="total env steps (default: the config's n_timesteps)")
    p.add_argument("--seed", type=integer_at_least("--seed", 0), default=0, help="random seed (default 0)")
    p.add_argument("--n-envs", type=integer_at_least("--n-envs", 1), help="parallel envs (default: the config's n_envs)")
    p.add_argument("--out", help="run directory (default runs/FlexLink-v0_<k>)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue this run from its latest checkpoint (to --timesteps in total)")
    p.add_argument("--config", help="zoo-style hyperparameter yml keyed by env id (default agents/hyperparams/ppo.yml)")
    p.add_argument("--env-kwargs", nargs="+", metavar="KEY=VALUE", default=[],
                   help="gymnasium.make kwargs over the config's, e.g. payload_mass_range=0,0.5 max_torque=40")
    p.add_argument("--hyperparams", nargs="+", metavar="KEY=VALUE", default=[],
                   help="hyperparameter overrides, e.g. learning_rate=lin_1e-3 n_steps=128 "
                        "policy_kwargs=\"{net_arch: [16]}\"")
    p.add_argument("--eval-freq", type=integer_at_least("--eval-freq", 1), help="env steps between evaluations during training")
    p.add_argument("--checkpoint-freq", type=integer_at_least("--checkpoint-freq", 1), help="env steps between checkpoints")
    p.add_argument("--checkpoint-seconds", type=number_flag("--checkpoint-seconds", 0, integer=False, strict=True),
                   help="wall-clock seconds between checkpoints at most (default: the config's checkpoint_seconds, 60)")
    p.add_argument("--demonstrations", metavar="RUN_OR_NPZ",
                   help="warm-start from the plans recorded in this run's demonstrations.npz (or this .npz) instead of "
                        "solving them")
    p.add_argument("--no-progress-bar", dest="progress_bar", action="store_false", help="no progress bar")
    p.add_argument("--no-eval", dest="evaluate", action="store_false", help="skip the final evaluation")
    p.add_argument("--quick-eval", action="store_true", help="final evaluation on the paper manoeuvre only")
    p.add_argument("--overwrite", action="store_true", help="allow --out to name an existing run")
    p.add_argument("-v", "--verbose", type=int, default=1, choices=(0, 1, 2), help="0 quiet, 1 evaluations, 2 SB3 logs")
    return p


def parse_args(argv: list[str] | None = None) -> TrainArgs:
    parser = build_parser()
    ns = parser.parse_args(argv)
    try:
        ns.env_kwargs = parse_assignments(ns.env_kwargs, "--env-kwargs")
        ns.hyperparams = parse_assignments(ns.hyperparams, "--hyperparams")
    except ValueError as exc:
        parser.error(str(exc))
    return TrainArgs(**vars(ns))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        resolved = resolve(args)  # every argument is checked before anything is written or trained
    except ValueError as exc:
        build_parser().error(str(exc))
    try:
        train(args, resolved)
    except KeyboardInterrupt:
        return 130  # train() has said what was saved at the stage it was interrupted
    return 0


if __name__ == "__main__":
    sys.exit(main())
