"""The evaluation's extra metrics beside `METRIC_NAMES`: torque_variation and time_optimal_ratio
(their definitions: the table of `flexlink_gym.metrics`' docstring)."""

import numpy as np
import pytest

from flexlink_gym import metrics
from flexlink_gym.metrics import episode_metrics, time_optimal_ratio, torque_variation


def test_torque_variation_counts_from_the_holding_torque():
    # from τ_hold = 5 to 50, down to -50, back to 5: 45 + 100 + 55 = 200 N·m
    assert torque_variation([50.0, -50.0, 5.0], 5.0) == pytest.approx(200.0)
    # holding still costs nothing; chatter between the limits costs 2·τ_max a step
    assert torque_variation(np.full(10, 5.4), 5.4) == 0.0
    chatter = np.tile([50.0, -50.0], 10)
    assert torque_variation(chatter, 50.0) == pytest.approx(19 * 100.0)


def test_torque_variation_rejects_bad_input():
    with pytest.raises(ValueError, match="initial_torque"):
        torque_variation([1.0], float("nan"))
    with pytest.raises(ValueError, match="torque"):
        torque_variation([1.0, np.inf], 0.0)


def test_episode_metrics_adds_torque_variation_when_given_the_initial_torque():
    t = np.linspace(0, 0.05, 11)
    theta = np.linspace(0, 0.5, 11)
    vt = np.zeros(11)
    tau = np.array([10.0, 20, 20, 20, 0, -10, -10, 0, 0, 5.0])
    m = episode_metrics(t, theta, vt, vt, tau, 0.5, 0.0, initial_torque=5.0)
    assert m["torque_variation"] == pytest.approx(5 + 10 + 20 + 10 + 10 + 5)
    assert "torque_variation" not in episode_metrics(t, theta, vt, vt, tau, 0.5, 0.0)


def test_time_optimal_ratio():
    assert time_optimal_ratio(0.455, 0.225) == pytest.approx(2.0222, abs=1e-4)
    assert time_optimal_ratio(0.155, 0.155) == 1.0
    assert time_optimal_ratio(None, 0.2) is None
    with pytest.raises(ValueError, match="time_optimal_duration"):
        time_optimal_ratio(0.3, 0.0)
    with pytest.raises(ValueError, match="settling_time"):
        time_optimal_ratio(-1.0, 0.2)


def test_the_metric_names_are_the_keys_episode_metrics_returns():
    """Every name the evaluation reports is one episode_metrics computes (time_optimal_ratio is added by the
    evaluation from settling_time), so a renamed key cannot leave a column of nulls."""
    t = np.linspace(0, 0.05, 11)
    m = episode_metrics(t, np.linspace(0, 0.5, 11), np.zeros(11), np.zeros(11), np.ones(10), 0.5, 0.0,
                        np.full(10, -0.5), initial_torque=0.0)
    assert list(m) == list(metrics.METRIC_NAMES) + ["torque_variation"]
    assert metrics.EXTRA_METRIC_NAMES[0] == "torque_variation" and len(metrics.EXTRA_METRIC_NAMES) == 2
    assert m["return"] == pytest.approx(-5.0) and m["control_effort"] == pytest.approx(0.05)  # Σr, Σ τ² dt


def test_metrics_module_does_not_import_casadi():
    import subprocess
    import sys

    code = "import sys, flexlink_gym.metrics; print('casadi' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"
