"""agents.sweep: a 2-seed Ray Tune sweep of a few thousand steps, its aggregates, resume, search.

One local Ray and one sweep are shared by the module (Ray's start-up dominates the cost)."""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

import ray

from agents import sweep as sw

TINY = ["--timesteps", "2048", "--n-envs", "8", "--hyperparams", "n_steps=128", "batch_size=256",
        "policy_kwargs={net_arch: [16]}", "warm_start=null", "--eval-freq", "1024", "--quick-eval", "--verbose", "0"]
SEEDS = (0, 1)


def _run_files(run_dir: Path) -> dict[str, float]:
    return {name: (run_dir / name).stat().st_mtime_ns
            for name in ("model.zip", "state.json", "config.yml", "evaluation/evaluation.json")}


@pytest.fixture(scope="module")
def local_ray():
    address = os.environ.pop("RAY_ADDRESS", None)  # a local Ray even inside a cluster's shell
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)  # our own Ray
    try:
        yield
    finally:
        ray.shutdown()
        if address is not None:
            os.environ["RAY_ADDRESS"] = address


@pytest.fixture(scope="module")
def sweep_dir(local_ray, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "s"
    rc = sw.main(["--seeds", *map(str, SEEDS), "--out", str(out), "--bootstrap-reps", "500", "--cpus-per-trial", "1", *TINY])
    assert rc == 0
    return out


def test_sweep_json_has_every_seed_and_the_aggregate(sweep_dir):
    data = json.loads((sweep_dir / "sweep.json").read_text())
    assert set(data["seeds"]) == {str(s) for s in SEEDS}
    assert (sweep_dir / sw.TUNE_NAME).is_dir()  # Tune's storage lives under DIR
    for seed in SEEDS:
        entry = data["seeds"][str(seed)]
        run_dir = Path(entry["run_dir"])
        assert run_dir == sweep_dir / f"seed_{seed}"
        evaluation = json.loads((run_dir / "evaluation" / "evaluation.json").read_text())
        assert entry["paper_manoeuvre"] == evaluation["paper_manoeuvre"]["ppo"]
        assert f"--seed {seed} --out {run_dir}" in (run_dir / "command.txt").read_text()
        assert entry["timing"]["num_timesteps"] >= 2048
    agg = data["aggregate"]["paper_manoeuvre"]
    assert set(agg) == set(data["seeds"]["0"]["paper_manoeuvre"])
    for metric, st in agg.items():
        values = [data["seeds"][str(s)]["paper_manoeuvre"][metric] for s in SEEDS]
        finite = [v for v in values if v is not None]
        assert st["n"] == len(finite) and len(st["none_seeds"]) == len(values) - len(finite)
        if not finite:
            assert st["iqm"] is None and st["ci95"] is None
            continue
        lo, hi = st["ci95"]
        assert st["min"] == min(finite) and st["max"] == max(finite)
        assert st["min"] <= lo <= st["iqm"] <= hi <= st["max"]
        assert st["iqm"] == pytest.approx(np.mean(finite))  # the IQM of two values is their mean
    assert agg["final_angle_error"]["iqm"] is not None


def test_sweep_markdown_and_curves(sweep_dir):
    md = (sweep_dir / "sweep.md").read_text()
    assert "IQM [95 % CI]" in md and "| 0 |" in md and "| 1 |" in md
    png = sweep_dir / "sweep_curves.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads((sweep_dir / "sweep.json").read_text())
    assert data["meta"]["curves"] == "sweep_curves.png"


def test_sweep_trial_trains_what_train_py_trains(sweep_dir, tmp_path):
    import torch

    from agents import cli as train

    ref = tmp_path / "ref"
    assert train.main([*TINY, "--no-progress-bar", "--seed", "1", "--out", str(ref)]) == 0

    def weights(path):
        with zipfile.ZipFile(path) as z:
            return torch.load(io.BytesIO(z.read("policy.pth")), weights_only=True)

    a, b = weights(sweep_dir / "seed_1" / "model.zip"), weights(ref / "model.zip")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    ours = json.loads((sweep_dir / "seed_1" / "evaluation" / "evaluation.json").read_text())
    theirs = json.loads((ref / "evaluation" / "evaluation.json").read_text())
    assert ours["paper_manoeuvre"] == theirs["paper_manoeuvre"]


def test_resume_does_not_rerun_finished_trials(sweep_dir):
    before = {s: _run_files(sweep_dir / f"seed_{s}") for s in SEEDS}
    assert sw.main(["--resume", str(sweep_dir), "--bootstrap-reps", "500"]) == 0  # Tuner.restore: all TERMINATED
    assert {s: _run_files(sweep_dir / f"seed_{s}") for s in SEEDS} == before
    # without Tune's state the trials still run, but find their evaluated run directories and only read them
    shutil.rmtree(sweep_dir / sw.TUNE_NAME)
    assert sw.main(["--resume", str(sweep_dir), "--bootstrap-reps", "500", "--cpus-per-trial", "1"]) == 0
    assert {s: _run_files(sweep_dir / f"seed_{s}") for s in SEEDS} == before
    results = [json.loads(line) for p in (sweep_dir / sw.TUNE_NAME).glob("*/result.json")
               for line in p.read_text().splitlines() if line.strip()]
    assert len(results) == len(SEEDS) and all(r["skipped"] for r in results)


def test_search_optuna_on_a_tiny_space(local_ray, tmp_path):
    space = tmp_path / "space.yml"
    space.write_text("objective: {metric: paper_manoeuvre/return, mode: max}\n"
                     "space:\n"
                     "  learning_rate: {loguniform: [1.0e-4, 1.0e-3]}\n"
                     "  n_epochs: {choice: [1, 2]}\n"
                     "  policy_kwargs: {choice: [{net_arch: [8]}, {net_arch: [16]}]}\n")
    out = tmp_path / "search"
    rc = sw.main(["--search", "optuna", "--trials", "2", "--search-space", str(space), "--out", str(out),
                  "--cpus-per-trial", "1", *TINY])
    assert rc == 0
    data = json.loads((out / "search.json").read_text())
    assert data["objective"] == {"metric": "paper_manoeuvre/return", "mode": "max"}
    assert len(data["trials"]) == 2
    for trial in data["trials"]:
        hp = trial["hyperparams"]
        assert 1e-4 <= hp["learning_rate"] <= 1e-3 and hp["n_epochs"] in (1, 2)
        assert hp["policy_kwargs"] in ({"net_arch": [8]}, {"net_arch": [16]})
        evaluation = json.loads((Path(trial["run_dir"]) / "evaluation" / "evaluation.json").read_text())
        assert trial["objective"] == evaluation["paper_manoeuvre"]["ppo"]["return"]
    assert data["best"]["objective"] == max(t["objective"] for t in data["trials"])


def test_aggregate_iqm_interval_and_null_metrics():
    entries = {str(s): {"paper_manoeuvre": {"x": v, "settling_time": t}}
               for s, (v, t) in enumerate([(1.0, 0.4), (2.0, None), (3.0, 0.5), (4.0, 0.6), (100.0, None)])}
    agg = sw.aggregate(entries, reps=2000)["paper_manoeuvre"]
    assert agg["x"]["iqm"] == pytest.approx(3.0)  # the middle half (2, 3, 4) of five values
    assert agg["x"]["min"] == 1.0 and agg["x"]["max"] == 100.0
    lo, hi = agg["x"]["ci95"]
    assert 1.0 <= lo <= 3.0 <= hi <= 100.0 and hi < 100.0  # the IQM ignores the outlier
    st = agg["settling_time"]
    assert st["n"] == 3 and st["none_seeds"] == [1, 4] and st["iqm"] == pytest.approx(0.5)
    assert all(math.isfinite(v) for v in st["ci95"])


@pytest.mark.parametrize("argv, flag", [
    (["--seeds", "0", "x", "--out", "o"], "--seeds"),
    (["--seeds", "0", "0", "--out", "o"], "--seeds"),
    (["--seeds", "0"], "--out"),
    (["--seeds", "0", "--out", "o", "--timesteps", "-5"], "--timesteps"),
    (["--seeds", "0", "--out", "o", "--cpus-per-trial", "0"], "--cpus-per-trial"),
    (["--seeds", "0", "--out", "o", "--trials", "3"], "--trials"),
    (["--search", "optuna", "--out", "o"], "--trials"),
    (["--seeds", "0", "--out", "o", "--no-eval"], "--no-eval"),
])
def test_bad_cli_input_names_the_flag(argv, flag, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        sw.main(argv)
    assert exc.value.code == 2
    assert flag in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_resume_refuses_other_options(sweep_dir, capsys):
    with pytest.raises(SystemExit):
        sw.main(["--resume", str(sweep_dir), "--seeds", "0", "7"])
    assert "--seeds" in capsys.readouterr().err
