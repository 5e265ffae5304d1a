"""Reproducibility: a run records the plans it trained from, trains again from them, and
`python -m agents.reproduce` finds every difference.

Tiny runs (a 16-unit network, 512-1024 env steps, one warm-start plan): what is held here is
equality of numbers, not training quality.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ONE_PLAN = "warm_start={manoeuvres: 1, rollouts: 2, epochs: 2, batch_size: 256}"


def tiny(warm_start: str = ONE_PLAN) -> list[str]:
    return ["--n-envs", "4", "--hyperparams", "n_steps=64", "batch_size=128", "n_epochs=2",
            "policy_kwargs={net_arch: [16]}", warm_start, "--no-progress-bar", "--no-eval"]


def _train(*args, env=None):
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})


def _weights(path: Path) -> dict:
    import torch

    with zipfile.ZipFile(path) as z:
        return torch.load(io.BytesIO(z.read("policy.pth")), weights_only=True)


def test_a_run_trained_from_recorded_plans_equals_one_that_solved_them(tmp_path):
    """Run A solves its warm start's plan with an empty optimal-control cache and records it; run B
    trains from A's demonstrations.npz without solving. Same config, same seed: the same bits."""
    from agents.demonstrations import load_plans

    solved, recorded = tmp_path / "solved", tmp_path / "recorded"
    res = _train("--timesteps", "512", "--out", str(solved), *tiny(),
                 env={"FLEXLINK_CACHE_DIR": str(tmp_path / "empty_cache")})
    assert res.returncode == 0, res.stderr[-3000:]
    assert any((tmp_path / "empty_cache").rglob("*.json")), "the plan was not solved afresh"
    plans = load_plans(solved / "demonstrations.npz")
    assert len(plans) == 1 and plans[0].torques.shape == (200,) and np.isfinite(plans[0].ret)
    res = _train("--timesteps", "512", "--out", str(recorded), "--demonstrations", str(solved), *tiny(),
                 env={"FLEXLINK_CACHE_DIR": str(tmp_path / "other_empty_cache")})
    assert res.returncode == 0, res.stderr[-3000:]
    assert not (tmp_path / "other_empty_cache").exists() or not any((tmp_path / "other_empty_cache").rglob("*.json"))
    ws_solved, ws_recorded = (json.loads((d / "warm_start.json").read_text()) for d in (solved, recorded))
    assert ws_recorded["plans_source"].endswith("demonstrations.npz") and ws_solved["plans_source"] == "solved"
    assert ws_recorded["history"] == ws_solved["history"] and ws_recorded["plan_return_mean"] == ws_solved["plan_return_mean"]
    assert (recorded / "vecnormalize.json").read_text() == (solved / "vecnormalize.json").read_text()
    a, b = _weights(solved / "model.zip"), _weights(recorded / "model.zip")
    assert a.keys() == b.keys() and all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a)


def test_recorded_plans_of_another_run_are_refused(tmp_path):
    """--demonstrations from a run with other env kwargs: a ValueError naming the input that differs."""
    solved = tmp_path / "solved"
    assert _train("--timesteps", "256", "--out", str(solved), *tiny()).returncode == 0
    res = _train("--timesteps", "256", "--out", str(tmp_path / "other"), "--demonstrations", str(solved),
                 "--env-kwargs", "w_failure=0.5", *tiny())
    assert res.returncode != 0 and "does not hold this run's plans: env_kwargs" in res.stderr, res.stderr[-2000:]


def test_reproduce_is_bit_for_bit_here_and_reports_a_changed_weight(tmp_path, capsys):
    """A tiny run retrained by `agents.reproduce` equals itself bit for bit on this machine (weights of
    model.zip and of the checkpoints, every evaluation of training); one weight changed by 1e-3 is
    reported by name, with its size, and the verdict becomes `differs`."""
    from agents import reproduce
    from agents.policy import read_config
    from agents.run_files import load_model, statistics_venv

    run, again = tmp_path / "run", tmp_path / "again"
    res = _train("--timesteps", "1024", "--out", str(run), "--eval-freq", "512", "--checkpoint-freq", "512",
                 *tiny("warm_start=null"))
    assert res.returncode == 0, res.stderr[-3000:]
    assert reproduce.main([str(run), "--out", str(again), "--no-eval"]) == 0
    out = capsys.readouterr().out
    assert "verdict: bit for bit" in out, out
    report = json.loads((again / "reproduction.json").read_text())
    assert report["compared"]["models"] == ["model.zip", "last_model.zip",  # final_model: best keeps both
                                            "checkpoints/rl_model_512_steps.zip", "checkpoints/rl_model_1024_steps.zip"]
    assert report["compared"]["evaluation_steps"] == [512, 1024]

    config = read_config(run)
    venv = statistics_venv(config)
    model = load_model(again / "model.zip", config["hyperparams"], venv.observation_space, venv.action_space)
    import torch

    with torch.no_grad():
        model.policy.action_net.weight[0, 3] += 1e-3
    model.save(again / "model.zip")
    assert reproduce.main([str(run), "--against", str(again)]) == 1
    out = capsys.readouterr().out
    assert "weights differ: model.zip action_net.weight: max |Δ| 0.001" in out, out
    assert "verdict: differs" in out
