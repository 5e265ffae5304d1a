"""The evaluation suite (agents.evaluate): who each controller is designed on, the sensor run of
lqg, the limits of each plant and the summaries of the grid.

References: the limits are recomputed here by independent calls of `flexlink_gym.optimal`
(`min_cost`, `time_optimal` without the cache) on the true plant; the open-loop optimum of a
deterministic plant bounds the return of every controller on it (cost_ratio >= 1); a heavier tip
payload raises J0 = I_r + ρAL³/3 + m_pL², so the time-optimal move of the payload plant is slower
than the nominal link's.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents.baselines import (BASELINE_NAMES, MEMORY_NAMES, SENSOR_BASELINES, LQRPolicy, OracleLQRPolicy,
                              make_baselines)
from agents.evaluate import (CONTROLLERS, NOMINAL_CONTROLLERS, PlantCase, add_plant_limits, controller_env_kwargs,
                             controller_summary, make_controllers, payload_plant)
from agents.evaluate.figures import payload_points, plot_payload_robustness
from agents.evaluate.report import markdown_report
from agents.rollout import eval_env_kwargs, rollout
from flexlink_gym import FlexibleLink, LinkParams
from flexlink_gym.manoeuvres import PAPER_MANOEUVRE, Manoeuvre
from flexlink_gym.profiles import make_profile

COARSE = {"control_dt": 0.01, "sim_dt": 0.002}  # 10 ms steps keep the solves small
SHORT = Manoeuvre(theta0=0.0, target=0.3, duration=0.2, horizon=0.6, residual_window=0.2)


def test_make_controllers_designs_on_the_nominal_link_except_the_oracle_and_the_profiles():
    """On a payload plant: the nominal controllers keep the nominal design, oracle_lqr is the true
    plant's LQR, the open-loop profiles are re-sized to the plant (the paper's practice)."""
    nominal = LinkParams()
    plant = payload_plant(nominal, 0.3, 0.01)
    assert plant.payload_mass == pytest.approx(0.3 * 1.445, rel=1e-3)  # m = ρAL = 1.445 kg for Table 1
    policy = LQRPolicy(nominal)
    ctrls = make_controllers(policy, plant, PAPER_MANOEUVRE, {}, nominal=nominal)
    assert tuple(ctrls) == CONTROLLERS and ctrls["ppo"] is policy
    for name in ("lqr", "lqi", "adaptive_lqr", "lqg"):
        assert ctrls[name].params == nominal, name
    assert LinkParams.coerce(ctrls["nmpc"].env_kwargs["params"]) == nominal
    assert ctrls["oracle_lqr"].params == plant
    x = FlexibleLink(plant).static_state(0.5)
    hold = FlexibleLink(plant).holding_torque(0.5)
    obs = np.concatenate([x, [0.5, 0.0, 0.5, hold]]).astype(np.float32)
    # at rest at the target the oracle holds the true plant (its payload's gravity torque), the nominal LQR does not
    assert float(ctrls["oracle_lqr"].predict(obs)[0][0]) == pytest.approx(hold, abs=1e-3 * abs(hold))
    assert abs(float(ctrls["lqr"].predict(obs)[0][0]) - hold) > 0.1
    resized = make_profile("zv", 0.0, 0.5, 0.2, plant)
    np.testing.assert_allclose(ctrls["zv"].profile(0.0, 0.5).average(0.0, 0.2), resized.average(0.0, 0.2), rtol=1e-12)
    assert set(NOMINAL_CONTROLLERS) <= set(BASELINE_NAMES)


def test_every_baseline_is_built_and_the_memory_ones_thread_a_state():
    baselines = make_baselines(LinkParams())
    assert tuple(baselines) == BASELINE_NAMES
    for name in ("lqi", "adaptive_lqr", "oracle_lqr", "nmpc", "lqg"):
        assert name in BASELINE_NAMES
    assert set(MEMORY_NAMES) <= set(BASELINE_NAMES) and set(SENSOR_BASELINES) <= set(BASELINE_NAMES)
    assert controller_env_kwargs("lqg", {"sensors": {"delay_steps": 2}, "w_failure": 0.1}) == {
        "observation": "sensors", "w_failure": 0.1}
    assert controller_env_kwargs("lqr", {"observation": "sensors"}) == {"observation": "state"}
    assert controller_env_kwargs("ppo", {"observation": "sensors"}) == {"observation": "sensors"}


def test_lqg_reads_the_sensors_and_is_scored_on_the_true_state():
    """lqg through the one rollout on the sensor observation: θ(t) of the metrics is the true hub
    angle (info["state"]), not the encoder's quantised reading, and it settles on the nominal link."""
    lqg = make_baselines(LinkParams())["lqg"]
    run = rollout(lqg, SHORT, controller_env_kwargs("lqg", {}))
    np.testing.assert_array_equal(run.theta, run.state[:, 0])
    assert run.metrics["final_angle_error"] == pytest.approx(abs(run.state[-1, 0] - SHORT.target), rel=1e-12)
    q = 2 * np.pi / 8192  # the default encoder step [rad]
    assert np.any(np.abs(run.theta / q - np.round(run.theta / q)) > 1e-3)  # not on the encoder's grid
    assert run.metrics["settling_time"] is not None  # within 1 % of the move and 1 mm, on the true state


def test_plant_limits_are_those_of_the_true_plant():
    """time_optimal_ratio and cost_ratio of runs on a payload plant equal independent solves on
    that plant (not the nominal link); the open-loop optimum bounds every return."""
    from flexlink_gym.optimal import min_cost, time_optimal

    nominal = LinkParams()
    plant = payload_plant(nominal, 0.45, 0.01)
    dt = COARSE["control_dt"]  # both LQRs designed at 10 ms (the continuous design is unstable at that hold)
    runs = {"nominal_lqr": rollout(OracleLQRPolicy(nominal, control_dt=dt), SHORT, COARSE, params=plant),
            "oracle_lqr": rollout(OracleLQRPolicy(plant, control_dt=dt), SHORT, COARSE, params=plant)}
    metrics = {name: dict(r.metrics) for name, r in runs.items()}
    case = PlantCase(SHORT, plant, metrics)
    add_plant_limits([case], COARSE, workers=1)
    optimum = min_cost(plant, SHORT.theta0, SHORT.target, env_kwargs=eval_env_kwargs(COARSE, SHORT, plant))
    assert case.limits["min_cost_return"] == pytest.approx(optimum.ret, rel=1e-9)
    to = dict(params=plant, theta0=SHORT.theta0, target=SHORT.target, **COARSE)
    free = time_optimal(**to)
    assert case.limits["time_optimal_duration"] == pytest.approx(free.duration, abs=1e-12)
    assert free.duration > time_optimal(**{**to, "params": nominal}).duration  # the payload slows the move
    oracle = metrics["oracle_lqr"]
    assert oracle["settling_time"] is not None
    bound = time_optimal(max_tip_deflection=oracle["max_tip_deflection"], **to).duration
    assert oracle["time_optimal_ratio"] == pytest.approx(oracle["settling_time"] / bound, rel=1e-12)
    for name, m in metrics.items():
        assert m["cost_ratio"] == pytest.approx(m["return"] / optimum.ret, rel=1e-9), name
        assert m["cost_ratio"] >= 1 - 1e-6, name
        if m["settling_time"] is None:
            assert m["time_optimal_ratio"] is None, name


def _synthetic_point(ratio, xi, settle, residual, error=1e-3, cost=1.5):
    ms = {name: {"final_angle_error": error, "residual_tip_amplitude": residual, "settling_time": settle,
                 "time_optimal_ratio": None if settle is None else settle / 0.2, "cost_ratio": cost,
                 "max_tip_deflection": 0.07, "return": -80.0}
          for name in CONTROLLERS}
    ms["bang_bang"] = {k: None for k in ms["lqr"]}  # infeasible on this plant
    return {"payload_ratio": ratio, "payload_mass": ratio * 1.445, "damping_ratio": xi, "controllers": ms,
            "limits": {"time_optimal_duration": 0.2, "time_optimal_peak": 0.25, "min_cost_return": -50.0}}


def test_controller_summary_counts_the_targets_met(tmp_path):
    points = [_synthetic_point(0.0, 0.01, 0.3, 0.5e-3), _synthetic_point(0.15, 0.01, None, 4e-3, error=0.05, cost=3.0),
              _synthetic_point(0.3, 0.0, 0.5, 0.9e-3, cost=2.0)]
    s = controller_summary(points)["lqr"]
    assert (s["points"], s["runs"], s["settled"], s["final_error_met"], s["residual_met"]) == (3, 3, 2, 2, 2)
    assert s["max_final_angle_error"] == 0.05 and s["max_residual_tip_amplitude"] == 4e-3
    assert s["median_time_optimal_ratio"] == pytest.approx(2.0) and s["max_time_optimal_ratio"] == pytest.approx(2.5)
    assert s["median_cost_ratio"] == 2.0 and s["max_cost_ratio"] == 3.0
    assert controller_summary(points)["bang_bang"]["runs"] == 0
    # the figure's points: the grid's at the sweep's damping and the sweep's, one per ratio, ascending
    sweep = [_synthetic_point(0.2, 0.01, 0.4, 0.7e-3), _synthetic_point(0.0, 0.01, 0.3, 0.5e-3)]
    results = {"paper_manoeuvre": points[0]["controllers"],
               "robustness": {"points": points, "summary": controller_summary(points),
                              "ppo_below_open_loop": {g: {"points_below": 0, "points": 3}
                                                      for g in ("paper_profiles", "all_open_loop")}},
               "payload_sweep": {"payload_ratios": [0.0, 0.2], "damping_ratio": 0.01,
                                 "manoeuvres": {"paper_manoeuvre": sweep}, "summary": controller_summary(sweep)}}
    assert [p["payload_ratio"] for p in payload_points(results)] == [0.0, 0.15, 0.2]
    plot_payload_robustness(results, tmp_path / "payload_robustness.png")
    assert (tmp_path / "payload_robustness.png").stat().st_size > 10_000
    md = markdown_report(results)
    assert "| lqr | 2/3 | 2/3 | 2/3 | 50.00 | 4.00 | 2.00 (2.50) | 2.00 (3.00) |" in md
    assert "payload_robustness.png" in md
