"""The studies on reduced grids (the claims and their verdicts, the files), the CLI's argument errors,
and the metrics on hand-computed arrays."""

import csv
import os

import numpy as np
import pytest

from flexlink_gym import reproduction, studies
from flexlink_gym.profiles import PAPER_PROFILES
from flexlink_gym.reproduction import FAILS, HOLDS, Claim
from flexlink_gym.metrics import METRIC_NAMES, episode_metrics


# --- metrics ----------------------------------------------------------------------------------
def synthetic():
    """1.0 s at 0.1 s: θ reaches 0.5 at 0.3 s; vibration |v_t − v_s| 2 mm until 0.6 s, then 0.5 mm."""
    t = np.linspace(0.0, 1.0, 11)
    theta = np.array([0.0, 0.2, 0.4, 0.5, 0.51, 0.499, 0.5, 0.5, 0.5, 0.5, 0.5])
    vs = np.full(11, -0.01)
    vib = np.array([0.0, 0.03, -0.04, 0.02, -0.002, 0.002, 0.0005, -0.0005, 0.0005, -0.0005, 0.0005])
    torque = np.array([10.0, 10.0, -10.0, 0, 0, 0, 0, 0, 0, 0])  # held over each 0.1 s step
    return t, theta, vs + vib, vs, torque


def test_metrics_against_hand_computed_values():
    t, theta, vt, vs, torque = synthetic()
    m = episode_metrics(t, theta, vt, vs, torque, target=0.5, theta0=0.0, reward=[1.0, -0.5, 0.25])
    assert tuple(m) == METRIC_NAMES
    assert m["final_angle_error"] == 0.0
    # window: t ≥ 0.5 → |vib| over samples 5..10 = max(0.002, 0.0005) = 0.002
    assert m["residual_tip_amplitude"] == pytest.approx(0.002)
    assert m["max_tip_deflection"] == pytest.approx(0.05)  # |−0.01 − 0.04|
    # |θ − 0.5| < 0.005 from 0.5 s on (0.51 at 0.4 s fails), |vib| < 1 mm from 0.6 s on → 0.6
    assert m["settling_time"] == pytest.approx(0.6)
    assert m["peak_torque"] == 10.0
    assert m["control_effort"] == pytest.approx(3 * 100 * 0.1)
    assert m["return"] == pytest.approx(0.75)


def test_metrics_edge_cases():
    t, theta, vt, vs, torque = synthetic()
    theta2 = theta.copy()
    theta2[-1] = 0.52  # off target at the end: never settled
    m = episode_metrics(t, theta2, vt, vs, torque, 0.5, 0.0)
    assert m["settling_time"] is None and m["return"] is None
    assert m["final_angle_error"] == pytest.approx(0.02)
    # per-sample torque (K+1 values): trapezoidal rule ∫τ² of a constant 2 N·m over 1 s = 4
    assert episode_metrics(t, theta, vt, vs, np.full(11, 2.0), 0.5, 0.0)["control_effort"] == pytest.approx(4.0)
    assert episode_metrics(t, np.full(11, 0.5), vs, vs, torque, 0.5, 0.5)["settling_time"] == 0.0
    with pytest.raises(ValueError, match="theta has 10 samples"):
        episode_metrics(t, theta[:-1], vt, vs, torque, 0.5, 0.0)
    with pytest.raises(ValueError, match="torque has 5 values"):
        episode_metrics(t, theta, vt, vs, torque[:5], 0.5, 0.0)
    with pytest.raises(ValueError, match="residual_window=0"):
        episode_metrics(t, theta, vt, vs, torque, 0.5, 0.0, residual_window=0)


# --- the CLI ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def quick_results(tmp_path_factory):
    out = tmp_path_factory.mktemp("studies")
    return out, studies.run_all(str(out), quick=True)


@pytest.fixture(scope="module")
def quick_run(quick_results):
    return quick_results[0]


#: this model's verdict on each of the paper's claims (the same on the full grids)
VERDICTS = {"mode_dominance": HOLDS, "three_periods": HOLDS, "damping": HOLDS, "payload": HOLDS,
            "triangular_least": FAILS, "similar_maxima": FAILS}


def test_every_claim_has_its_verdict(quick_results):
    _, res = quick_results
    by = {c.key: c for c in res["claims"]}
    assert {k: c.verdict for k, c in by.items()} == VERDICTS
    # the two that do not hold, and why
    tri = by["triangular_least"]
    assert tri.numbers["least"] == "bang_bang" and tri.reason == "bang_bang is least"
    assert tri.numbers["residual"]["bang_bang"] < tri.numbers["residual"]["triangular"]
    sim = by["similar_maxima"]
    assert sim.numbers["spread"] > reproduction.SIMILAR_SPREAD and sim.reason == "spread > 25 %"
    # the ones that hold, by their named thresholds
    assert by["mode_dominance"].numbers["ratio"] < reproduction.MODE_DOMINANCE_RATIO
    d = by["damping"].numbers
    assert d["reduction_residual"] > max(reproduction.RESIDUAL_REDUCTION,
                                         reproduction.RESIDUAL_OVER_MOVE * d["reduction_move"])
    assert np.all(np.diff(by["payload"].numbers["max_tip_move"]) > 0)


def test_report_renders_each_verdict(quick_results):
    out, res = quick_results
    text = (out / "report.md").read_text()
    for c in res["claims"]:
        row = studies.render_claim(c)
        assert f"| **{row['verdict']}** |" in text
    assert "**does not hold (bang_bang is least)**" in text and "**does not hold (spread > 25 %)**" in text


def test_renderer_follows_the_data_not_the_run():
    c = Claim("payload", "The deflection grows with the payload", FAILS,
              {"payload_ratio": [0.0, 1.0], "max_tip_move": [0.2, 0.1], "last_max_tip_over_L": 0.13,
               "last_peak_torque": 40.0}, "not monotonic")
    row = studies.render_claim(c)
    assert row["verdict"] == "does not hold (not monotonic)"
    assert "0: 0.200 m, 1: 0.100 m" in row["numbers"] and "13% of L" in row["numbers"]
    with pytest.raises(ValueError, match="key='unknown'"):
        studies.render_claim(Claim("unknown", "?", HOLDS))


FILES = ("validation", "time_histories", "damping", "payload", "profiles", "collective", "shaped", "claim_conditions")


def test_quick_run_writes_every_figure_and_table(quick_run):
    for name in FILES:
        assert os.path.getsize(quick_run / f"{name}.png") > 5000
        assert os.path.getsize(quick_run / f"{name}.csv") > 100
    with open(quick_run / "collective.csv") as f:
        rows = list(csv.DictReader(f))
    g = reproduction.QUICK
    assert len(rows) == 3 * len(g.collective_payload) * len(g.collective_damping)
    assert {"max_tip_deflection_move", "max_tip_slope_move", "max_tip_deflection_over_L", "residual_tip_amplitude"} <= set(rows[0])
    # the heaviest payload deflects more than none (Fig. 11), for every profile
    for c in PAPER_PROFILES:
        by = {(float(r["payload_ratio"]), float(r["damping"])): float(r["max_tip_deflection_move"])
              for r in rows if r["controller"] == c}
        assert by[(1.0, 0.0)] > 2 * by[(0.0, 0.0)]


def test_report_has_every_claim_with_numbers(quick_run):
    text = (quick_run / "report.md").read_text()
    for claim in ("first mode dominates", "Three periods", "Damping slightly reduces", "grows with the payload",
                  "triangular profile gives the least", "similar maxima"):
        assert claim in text
    assert "8.44 Hz" in text  # the free-hub frequency is the one reported
    for name in reproduction.CONTROLLERS:
        assert f"| {name} |" in text


def test_validation_figures_match_the_fe_model(quick_run):
    data = np.genfromtxt(quick_run / "validation.csv", delimiter=",", names=True)
    move = data["t"] <= 0.2 + 1e-12
    d = np.max(np.abs(data["tip_deflection_flexible"] - data["tip_deflection_fe"])[move])
    assert d / np.max(np.abs(data["tip_deflection_fe"][move])) < 3e-3  # see test_fe_agreement
    assert data["theta_rigid"][-1] == pytest.approx(0.5)


@pytest.mark.parametrize("argv, message", [
    (["--out", "X", "--jobs", "0"], "--jobs='0' is invalid"),
    (["--out", "X", "--jobs", "two"], "--jobs='two' is invalid"),
    ([], "--out"),
    (["--out", "X", "--grid", "big"], "unrecognized arguments"),
])
def test_bad_arguments_give_clear_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        studies.main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_out_must_be_a_directory(tmp_path, capsys):
    f = tmp_path / "file.txt"
    f.write_text("x")
    with pytest.raises(SystemExit):
        studies.main(["--out", str(f), "--quick"])
    assert "is not a directory" in capsys.readouterr().err


def test_closed_loop_rejects_a_bad_control_step():
    from flexlink_gym import FlexibleLink
    with pytest.raises(ValueError, match="control_dt=0.0015"):
        reproduction.simulate_closed_loop(FlexibleLink(), lambda x: 0.0, control_dt=0.0015)
