"""`agents.sensor_report`: its numbers are those of a direct rollout and of a hand-stepped sensor env."""

import gymnasium as gym
import numpy as np
import pytest

import flexlink_gym  # noqa: F401
from agents import sensor_report
from agents.baselines import LQGPolicy, LQRPolicy
from agents.rollout import rollout
from flexlink_gym import FlexibleLink
from flexlink_gym.manoeuvres import Manoeuvre

SHORT = Manoeuvre(theta0=0.0, target=0.2, duration=0.1, horizon=0.3, residual_window=0.1)  # 60 control steps


def test_report_numbers_equal_a_direct_rollout(tmp_path):
    """`lqg_delay_1` on a short move: the metrics are those of `agents.rollout.rollout` with the same
    policy and env kwargs, the final error is that of the true θ (the delayed, quantised encoder
    reads another), and the RMS estimation errors are those of the filter stepped by hand against
    info["state"] of each observation."""
    name, sensors = "lqg_delay_1", sensor_report.VARIANTS["lqg_delay_1"]
    run = sensor_report.run_controller(name, SHORT)
    link = FlexibleLink()
    got = run.metrics(link)
    direct = rollout(LQGPolicy(sensors=sensors), SHORT, {"observation": "sensors", "sensors": sensors}).metrics
    assert {k: got[k] for k in direct} == direct

    env = gym.make("FlexLink-v0", observation="sensors", sensors=sensors, episode_duration=SHORT.horizon)
    obs, info = env.reset(seed=0, options={"theta0": SHORT.theta0, "target": SHORT.target})
    policy, state, start, done, err = LQGPolicy(sensors=sensors), None, True, False, []
    while not done:
        action, state = policy.predict(obs, state=state, episode_start=np.array([start]))
        err.append(policy.kalman_filter(SHORT.target).estimate(state)[0] - info["state"])
        start = False
        obs, _, terminated, truncated, info = env.step(np.asarray(action, np.float32).reshape(1))
        done = terminated or truncated
    err = np.array(err)
    assert err.shape == (60, 2 + 2 * link.n)
    assert got["final_angle_error"] == pytest.approx(abs(info["state"][0] - SHORT.target), rel=1e-12)
    assert abs(abs(obs[0] - SHORT.target) - got["final_angle_error"]) > 1e-5  # the encoder is not θ here
    n = link.n
    assert got["estimate_rms_theta"] == pytest.approx(np.sqrt(np.mean(err[:, 0] ** 2)), rel=1e-12)
    assert got["estimate_rms_theta_dot"] == pytest.approx(np.sqrt(np.mean(err[:, n + 1] ** 2)), rel=1e-12)
    tip = err[:, 1:n + 1] @ link.model.tip
    assert got["estimate_rms_tip_deflection"] == pytest.approx(np.sqrt(np.mean(tip**2)), rel=1e-12)
    assert 0 < got["estimate_rms_tip_deflection"] < 1e-3  # [m]: the filter tracks v_t to under a millimetre

    png = tmp_path / "estimate.png"
    sensor_report.plot_estimate(run, png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_lqr_row_has_no_estimate_and_the_table_names_every_row():
    runs = {"short": {"lqr": sensor_report.run_controller("lqr", SHORT)}}
    result = sensor_report.report(runs)
    m = result["manoeuvres"]["short"]["lqr"]
    assert not set(sensor_report.ESTIMATE_METRICS) & set(m)
    assert m == rollout(LQRPolicy(), SHORT, {}).metrics
    rows = sensor_report.table(result).splitlines()
    assert len(rows) == 3 and rows[2].startswith("| short | lqr (full state) |") and rows[2].endswith("– | – | – |")


def test_speed_table_gives_ratios_to_the_state_env():
    rates = {"single": {"state": 1000.0, "sensors": 820.0, "sensors+accelerometer": 750.0},
             "vector": {"state": 2.0e6, "sensors": 1.7e6, "sensors+accelerometer": 1.5e6}}
    lines = sensor_report.speed_table(rates).splitlines()
    assert lines[2] == "| single (gym.make) | 1,000 | 1.00 | 820 | 0.82 | 750 | 0.75 | >= 0.8 |"
    assert lines[3] == "| vector N=1024 | 2,000,000 | 1.00 | 1,700,000 | 0.85 | 1,500,000 | 0.75 | >= 0.8 |"


@pytest.mark.parametrize("argv, match", [
    (["--figure", "out/estimate.jpg"], "--figure out/estimate.jpg: expected a .png file"),
    (["--speed", "--repeats", "0"], "--repeats=0 is invalid"),
    (["--speed", "--seconds", "-1"], "--seconds=-1.0 is invalid"),
    (["--noise-draws", "-2"], "--noise-draws=-2 is invalid"),
])
def test_bad_cli_arguments_are_refused(argv, match, capsys):
    with pytest.raises(SystemExit):
        sensor_report.main(argv)
    assert match in capsys.readouterr().err


def test_unknown_controller_is_refused():
    with pytest.raises(ValueError, match=r"controller='lqg_fast' is invalid: expected 'lqr' or one of \['lqg'"):
        sensor_report.run_controller("lqg_fast", SHORT)


def test_a_learned_sensor_policy_runs_as_the_row_ppo_with_the_shipped_evaluations_numbers(tmp_path, committed):
    """`--policy agents/pretrained_sensors`: its row on the paper manoeuvre is the one its own evaluation
    (agents.evaluate, the same loop and reset seed) recorded, and the figure draws it."""
    import json
    from pathlib import Path

    from agents.policy import load_policy
    from flexlink_gym.manoeuvres import PAPER_MANOEUVRE

    run_dir = Path(__file__).resolve().parents[1] / "agents" / "pretrained_sensors"
    runs = sensor_report.run_all({"paper_manoeuvre": PAPER_MANOEUVRE}, ("lqg",), learned=load_policy(run_dir))
    got = sensor_report.report(runs)["manoeuvres"]["paper_manoeuvre"]["ppo"]
    shipped = json.loads((run_dir / "evaluation" / "evaluation.json").read_text())["paper_manoeuvre"]["ppo"]
    for key in ("return", "settling_time", "residual_tip_amplitude", "final_angle_error", "torque_variation"):
        assert got[key] == committed(shipped[key]), key
    png = tmp_path / "both.png"
    sensor_report.plot_estimate(runs["paper_manoeuvre"]["lqg"], png, learned=runs["paper_manoeuvre"]["ppo"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_noise_draws_repeat_the_table_at_reset_seed_0_and_differ_after_it():
    """`noise_draws`: draw 0 is the table's own episode (reset seed 0) bit for bit; the other reset seeds
    draw other encoder/strain noise, so the residual differs; the table names every draw."""
    draws = sensor_report.noise_draws(3, {"short": SHORT})
    d = draws["short"]["lqg"]
    table_run = sensor_report.run_controller("lqg", SHORT).rollout.metrics
    assert d["settling_time"][0] == table_run["settling_time"]
    assert d["residual_tip_amplitude"][0] == table_run["residual_tip_amplitude"]
    assert len(set(d["residual_tip_amplitude"])) == 3
    seed2 = rollout(LQGPolicy(), SHORT, {"observation": "sensors", "sensors": {}}, seed=2).metrics
    assert d["residual_tip_amplitude"][2] == seed2["residual_tip_amplitude"]
    rows = sensor_report.noise_table(draws).splitlines()
    assert len(rows) == 3 and rows[2].startswith("| short | lqg | 3 | ")
    assert rows[2].endswith(f" | {max(d['residual_tip_amplitude']) * 1e3:.3f} | – |")


@pytest.mark.parametrize("draws", [0, -1, 2.5, True])
def test_bad_noise_draws_are_refused(draws):
    with pytest.raises(ValueError, match=rf"draws={draws!r} is invalid: expected an integer >= 1"):
        sensor_report.noise_draws(draws, {"short": SHORT})
