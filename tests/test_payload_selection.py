"""Choosing the model of a payload run by how it carries payloads: the harness's `eval_plants`.

Every evaluation during training also runs its manoeuvres on the listed payload plants
(`agents.callbacks.ManoeuvreEvalCallback(plants=...)`), and `final_model: best` then ships the
evaluation with the best mean return over every episode, nominal and payload (`selection_return`).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flexlink_gym import LinkParams

from agents import config as cfg
from agents.callbacks import selection_return
from agents.run_dir import RunDir

ROOT = Path(__file__).resolve().parents[1]


def test_eval_plants_are_the_nominal_link_with_the_payload_ratio_of_its_mass():
    nominal = LinkParams()
    plants = cfg.eval_plants([[0.25, 0.02], [0.0, 0.0]], nominal)
    assert list(plants) == ["mp0.25_xi0.02", "mp0_xi0"]
    # payload = ratio × the link's mass ρ·A·L (Table 1: 7836.63 kg/m³ × 2.42e-4 m² × 0.762 m = 1.445 kg)
    assert plants["mp0.25_xi0.02"].payload_mass == pytest.approx(0.25 * 7836.63 * 2.42e-4 * 0.762, rel=1e-12)
    assert plants["mp0.25_xi0.02"].damping_ratio == 0.02
    assert plants["mp0_xi0"] == nominal.replace(damping_ratio=0.0)
    assert cfg.eval_plants(None, nominal) == {} and cfg.eval_plants([], nominal) == {}


@pytest.mark.parametrize("value, match", [
    (0.3, r"eval_plants=0.3 is invalid: expected a list"),
    ([[0.3]], r"eval_plants\[0\]=\[0.3\] is invalid: expected \[payload_ratio, damping_ratio\]"),
    ([[0.1, 0.0], [-0.1, 0.0]], r"eval_plants\[1\] payload_ratio=-0.1 is invalid: expected a finite number in \[0, 5\]"),
    ([[0.1, 1.0]], r"eval_plants\[0\] damping_ratio=1.0 is invalid: expected a finite number in \[0, 1\)"),
    ([[float("nan"), 0.0]], r"eval_plants\[0\] payload_ratio=nan is invalid"),
])
def test_bad_eval_plants_name_the_entry_the_value_and_the_range(value, match):
    with pytest.raises(ValueError, match=match):
        cfg.validate_hyperparams({"eval_plants": value})


def test_selection_return_prefers_every_episode_and_falls_back_to_the_nominal_mean():
    assert selection_return({"mean": {"return": -50.0}, "selection_return": -80.0}) == -80.0
    assert selection_return({"mean": {"return": -50.0}}) == -50.0
    assert selection_return({"mean": {"return": None}}) == -math.inf


def test_final_model_best_picks_by_the_payload_plants_too(tmp_path):
    """A tiny run with two payload plants: each evaluation's entries are the episodes of those plants
    (a rollout of the saved best model on a plant repeats its recorded return), selection_return is
    their mean with the nominal ones, and model.zip is the evaluation that maximises it."""
    from agents.policy import load_policy
    from agents.rollout import rollout
    from flexlink_gym.manoeuvres import EVALUATION_MANOEUVRES

    run = tmp_path / "run"
    args = ["--timesteps", "1024", "--out", str(run), "--eval-freq", "256", "--no-eval", "--n-envs", "4",
            "--env-kwargs", "payload_mass_range=0,0.72", "--hyperparams", "n_steps=64", "batch_size=128", "n_epochs=2",
            "policy_kwargs={net_arch: [16]}", "warm_start=null", "final_model=best",
            "eval_plants=[[0.1, 0.02], [0.4, 0.0]]", "--no-progress-bar"]
    res = subprocess.run([sys.executable, str(ROOT / "train.py"), *args], cwd=ROOT, capture_output=True, text=True,
                         timeout=300, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert res.returncode == 0, res.stderr[-3000:]
    history = json.loads(RunDir(run).evaluations.read_text())
    assert len(history) == 4
    for entry in history:
        assert set(entry["plants"]) == {"mp0.1_xi0.02", "mp0.4_xi0"}
        every = [m["return"] for m in entry["manoeuvres"].values()]
        every += [m["return"] for by_man in entry["plants"].values() for m in by_man.values()]
        assert len(every) == 3 * len(EVALUATION_MANOEUVRES)
        assert entry["selection_return"] == pytest.approx(np.mean(every), rel=1e-12)
        on_plants = [m["return"] for by_man in entry["plants"].values() for m in by_man.values()]
        assert entry["payload_mean"]["return"] == pytest.approx(np.mean(on_plants), rel=1e-12)
    best = max(history, key=lambda e: e["selection_return"])
    state = json.loads(RunDir(run).state.read_text())
    assert state["best_timesteps"] == best["timesteps"] and state["best_selection_return"] == best["selection_return"]
    assert (run / "model.zip").read_bytes() == RunDir(run).best_model.read_bytes()

    policy = load_policy(run)  # the best evaluation's model and statistics
    heavy = LinkParams().replace(payload_mass=0.4 * LinkParams().link_mass, damping_ratio=0.0)
    for name, man in EVALUATION_MANOEUVRES.items():
        again = rollout(policy, man, policy.env_kwargs, heavy).metrics
        assert again["return"] == pytest.approx(best["plants"]["mp0.4_xi0"][name]["return"], rel=1e-9, abs=1e-9)
        # the payload plant is not the nominal link: its hold and motion cost differently
        assert again["return"] != pytest.approx(best["manoeuvres"][name]["return"], rel=1e-6)


def test_freeze_normalization_keeps_the_warm_starts_statistics_through_ppo_and_resume(tmp_path):
    """warm_start.freeze_normalization: VecNormalize's statistics after PPO (and after a resume) are
    those the warm start set from its demonstrations: their count stays the demonstrations' sample
    count (updating them would add every training step to it)."""
    run = tmp_path / "run"
    common = ["--no-eval", "--no-progress-bar"]
    res = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--timesteps", "1024", "--n-envs", "4", "--out", str(run),
         "--checkpoint-freq", "512", *common, "--env-kwargs", "episode_duration=0.4", "--hyperparams", "n_steps=128",
         "batch_size=128", "n_epochs=2", "policy_kwargs={net_arch: [16]}",
         "warm_start={manoeuvres: 2, rollouts: 2, epochs: 2, freeze_normalization: true}"],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    samples = json.loads(RunDir(run).warm_start.read_text())["samples"]
    first = json.loads(RunDir(run).vecnormalize.read_text())
    assert first["obs_rms"]["count"] == samples
    assert first["obs_rms"] == json.loads(RunDir(run).checkpoint(512)[1].read_text())["obs_rms"]
    res = subprocess.run([sys.executable, str(ROOT / "train.py"), "--resume", str(run), "--timesteps", "1536", *common],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    again = json.loads(RunDir(run).vecnormalize.read_text())
    assert json.loads(RunDir(run).state.read_text())["num_timesteps"] == 1536
    assert again["obs_rms"] == first["obs_rms"] and again["ret_rms"] == first["ret_rms"]
