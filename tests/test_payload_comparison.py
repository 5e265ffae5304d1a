"""agents.payload_report: the counts of the learned row against the classical payload answers, and the
limits of each point solved on that point's own manoeuvre and plant."""

from __future__ import annotations

import pytest

from agents.payload_report import add_limits, comparison, limits_table, main, plant


def _m(settling, residual, final=1e-3, tip=0.1, variation=100.0):
    return {"settling_time": settling, "residual_tip_amplitude": residual, "final_angle_error": final,
            "max_tip_deflection": tip, "torque_variation": variation}


def test_ahead_needs_both_settling_and_residual_against_both_rivals():
    points = [
        # ahead of both on both: counts
        {"controllers": {"ppo": _m(0.3, 1e-4), "lqi": _m(0.5, 2e-4), "adaptive_lqr": _m(0.4, 3e-4)}},
        # faster but a larger residual than adaptive_lqr: does not count
        {"controllers": {"ppo": _m(0.3, 5e-4), "lqi": _m(0.5, 9e-4), "adaptive_lqr": _m(0.4, 3e-4)}},
        # the rivals never settle; ppo settles with a smaller residual: counts; its final error misses 2 mrad
        {"controllers": {"ppo": _m(0.9, 1e-4, final=3e-3), "lqi": _m(None, 2e-3), "adaptive_lqr": _m(None, 2e-3)}},
        # ppo never settles: not ahead, not settled; its tip and torque variation miss their bounds
        {"controllers": {"ppo": _m(None, 1e-4, tip=0.2, variation=400.0), "lqi": _m(None, 2e-3),
                         "adaptive_lqr": _m(0.4, 3e-4)}},
    ]
    row = comparison(points, "ppo").splitlines()[-1]
    assert row == "| points | 2/4 | 3/4 | 3/4 | 4/4 | 3/4 | 3/4 |"


def test_with_limits_the_comparison_counts_the_frontier_and_cost_targets():
    def run(frontier, cost):  # ahead of both rivals, every other target met
        return {**_m(0.3, 1e-4), "time_optimal_ratio": frontier, "cost_ratio": cost}

    rivals = {"lqi": _m(0.5, 2e-4), "adaptive_lqr": _m(0.4, 3e-4)}
    points = [{"controllers": {"ppo": run(f, c), **rivals}}
              for f, c in [(1.5, 1.3), (1.51, 1.2), (None, 1.31), (1.2, None)]]  # on the bound counts; None misses
    head, _, row = comparison(points, "ppo").splitlines()
    assert head.endswith("| settling ≤ 1.5× the frontier | cost ≤ 1.3× the optimum |")
    assert row == "| points | 4/4 | 4/4 | 4/4 | 4/4 | 4/4 | 4/4 | 2/4 | 2/4 |"
    points[0]["controllers"]["ppo"].pop("cost_ratio")  # a point without limits: no ratio columns
    assert comparison(points, "ppo").splitlines()[-1] == "| points | 4/4 | 4/4 | 4/4 | 4/4 | 4/4 | 4/4 |"


def test_model_file_needs_a_policy(capsys):
    with pytest.raises(SystemExit):
        main(["--model-file", "last_model.zip"])
    assert "--model-file='last_model.zip' is invalid without --policy" in capsys.readouterr().err


def test_policy_must_be_a_run_directory(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--policy", str(tmp_path / "missing")])
    assert "is invalid: not a directory" in capsys.readouterr().err


def test_limits_are_the_evaluations_on_each_points_own_manoeuvre_and_plant(monkeypatch):
    from agents.evaluate import suite
    from flexlink_gym.manoeuvres import HELDOUT_MANOEUVRES

    solved = []

    def add_plant_limits(cases, env_kwargs, workers=None):  # the evaluation's limits, stubbed
        for c in cases:
            solved.append((c.manoeuvre, c.params, env_kwargs))
            c.limits["min_cost_return"] = -50.0
            for m in c.controllers.values():
                m["cost_ratio"], m["time_optimal_ratio"] = m["return"] / -50.0, m["settling_time"] / 0.32

    monkeypatch.setattr(suite, "add_plant_limits", add_plant_limits)
    points = [{"payload_ratio": 0.5, "damping_ratio": 0.02, "manoeuvre": "heldout_down",
               "controllers": {"ppo": {**_m(0.4, 1e-4), "return": -75.0}, "lqi": {**_m(0.6, 2e-4), "return": -100.0}}}]
    add_limits(points, log=lambda *_: None)
    assert solved == [(HELDOUT_MANOEUVRES["heldout_down"], plant(0.5, 0.02), {})]  # the env's default reward
    assert limits_table(points).splitlines()[-1] == "| heldout_down | 0.5 | 0.02 | -50.00 | 1.50 / 1.25 | 2.00 / 1.88 |"
