"""flexlink_gym.optimal: the CasADi transcription against the numba core, the time-optimal move
against the rigid bang-bang closed form and the paper manoeuvre's frontier (0.155 s unconstrained,
about 227 mm peak), and min_cost against the env."""

import math

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("casadi")

import flexlink_gym  # noqa: F401  (registers FlexLink-v0)
from flexlink_gym import objective, optimal
from flexlink_gym.optimal import cache as optimal_cache
from flexlink_gym.optimal import transcription
from flexlink_gym.physics import core
from flexlink_gym.physics.link import FlexibleLink
from flexlink_gym.task import FlexLinkTask


@pytest.fixture(autouse=True, scope="module")
def _private_cache(tmp_path_factory):
    """A private optimal-control cache for this module (never the user's home)."""
    mp = pytest.MonkeyPatch()
    mp.setenv("FLEXLINK_CACHE_DIR", str(tmp_path_factory.mktemp("optimal-cache")))
    yield
    mp.undo()


@pytest.mark.parametrize("n, sim_dt", [(2, 0.001), (3, 0.0005)])
def test_casadi_step_equals_core_step(n, sim_dt):
    # a damped link with a payload, so every coefficient block (M_c, C, Minv, ...) is exercised
    link = FlexibleLink({"n_modes": n, "damping_ratio": 0.03, "payload_mass": 0.2})
    F = optimal.step_function(link.coef[0], 0.005, sim_dt)
    substeps = round(0.005 / sim_dt)
    rng = np.random.default_rng(n)
    x = link.static_state(0.2)
    worst = 0.0
    for _ in range(60):
        tau = rng.uniform(-50, 50)
        x_ca = np.asarray(F(x, tau)).ravel()
        x_nb = core.step(x, tau, 0.005, substeps, link.coef)
        worst = max(worst, float(np.max(np.abs(x_ca - x_nb))))
        x = x_nb
    assert np.max(np.abs(x[n + 1:])) > 1.0  # the trajectory really moves (rates of order rad/s)
    assert worst < 1e-10


def test_row_derivative_equals_core_derivative():
    link = FlexibleLink({"n_modes": 3, "damping_ratio": 0.05, "payload_mass": 0.3})
    x = np.array([0.3, 0.01, -0.002, 0.0005, 2.0, -0.3, 0.1, 0.02])
    got = np.array(optimal.row_derivative(list(x), 7.0, link.coef[0], 3))
    assert np.allclose(got, core.derivative(x, 7.0, link.coef), rtol=1e-13, atol=1e-12)


def test_stiff_link_tends_to_rigid_bang_bang():
    # 100x the Young's modulus (first clamped mode 10x the nominal 28 rad/s), no gravity: the rigid
    # bang-bang time 2·sqrt(Δθ·J0/τ_max) = 0.1232 s; on the 5 ms grid the move needs 25 steps.
    p = {"youngs_modulus": 2e13, "gravity": 0.0, "n_modes": 1}
    plan = optimal.time_optimal(p, 0.0, 0.5)
    rigid = 2.0 * math.sqrt(0.5 * FlexibleLink(p).model.J0 / 50.0)
    assert rigid == pytest.approx(0.12324, abs=1e-5)
    assert rigid <= plan.duration <= rigid + 0.005
    assert plan.info["bracket"] == (24, 25)


def test_very_stiff_link_tends_to_rigid_bang_bang_as_the_control_step_shrinks():
    # 1e4x the Young's modulus (free-hub mode ~5300 rad/s): the move must still leave that mode
    # exactly at rest, with torque switches only on the control grid, which costs a few steps at
    # 5 ms (27 steps, 0.135 s) but tends to the rigid 2·sqrt(Δθ·J0/τ_max) as the step shrinks.
    p = {"youngs_modulus": 2e15, "gravity": 0.0, "n_modes": 1}
    rigid = 2.0 * math.sqrt(0.5 * FlexibleLink(p).model.J0 / 50.0)
    plan = optimal.time_optimal(p, 0.0, 0.5, control_dt=0.001, sim_dt=0.00025)
    assert rigid <= plan.duration <= rigid + 2 * 0.001


@pytest.fixture(scope="module")
def paper_plan():
    return optimal.time_optimal()  # the paper manoeuvre 0 -> 0.5 rad, |τ| <= 50 N·m, no deflection bound


def test_paper_time_optimal_matches_design(paper_plan):
    # the paper manoeuvre's frontier: 0.155 s at an unconstrained peak of about 227 mm
    assert paper_plan.duration == pytest.approx(0.155, abs=1e-9)
    assert 0.20 < paper_plan.max_tip_deflection < 0.26
    assert np.max(np.abs(paper_plan.torques)) <= 50.0
    assert np.sum(np.abs(paper_plan.torques) > 49.9) >= 6  # at the limits for much of the move


def test_time_optimal_plan_replays_through_env_to_rest(paper_plan):
    env = gym.make("FlexLink-v0")
    env.reset(options={"theta0": 0.0, "target": 0.5})
    taus = paper_plan.padded_torques(60)
    states = []
    for tau in taus:
        _, _, term, _, info = env.step(np.array([tau]))
        assert not term
        states.append(info["state"])
    states = np.array(states)
    N = paper_plan.steps
    n = (states.shape[1] - 2) // 2
    link = FlexibleLink()
    rest = link.static_state(0.5)
    for x in (states[N - 1], states[-1]):  # at the end of the move and 0.15 s later, holding
        assert abs(x[0] - 0.5) < 1e-6
        assert np.max(np.abs(x[n + 1:])) < 1e-5
        assert np.max(np.abs(x[1:n + 1] - rest[1:n + 1])) < 1e-7
    assert np.allclose(states[:N], paper_plan.states[1:], atol=1e-12)


def test_tighter_deflection_bound_is_never_faster():
    # a coarser grid (10 ms steps) keeps the solves small
    kw = dict(control_dt=0.01, sim_dt=0.002)
    free = optimal.time_optimal(**kw)
    d = [free.duration] + [optimal.time_optimal(max_tip_deflection=b, **kw).duration for b in (0.1, 0.05)]
    assert d[0] <= d[1] <= d[2]
    assert d[2] > d[0] + 0.02  # the 50 mm bound really binds


def test_frontier_cache_and_duration(tmp_path):
    kw = dict(control_dt=0.01, sim_dt=0.002, cache=tmp_path)
    front = optimal.frontier(bounds=(None, 0.06), **kw)
    assert front.durations[0] < front.durations[1]
    assert front.peaks[1] <= 0.06 + 1e-7
    again = optimal.frontier(bounds=(None, 0.06), **kw)
    assert np.array_equal(again.durations, front.durations) and all(again.cached) and not any(front.cached)
    # a bound above the unconstrained peak is the unconstrained duration; no new solve
    assert optimal.time_optimal_duration(max_tip_deflection=0.5, **kw) == front.durations[0]
    # a bound between two cached ones is bracketed by them
    plan = optimal.time_optimal(max_tip_deflection=0.1, **kw)
    assert front.durations[0] <= plan.duration <= front.durations[1]
    # the metric: settling time over the frontier at the run's own peak
    assert optimal.time_optimal_ratio(2 * front.durations[1], 0.06, **kw) == pytest.approx(2.0)
    assert optimal.time_optimal_ratio(None, 0.06, **kw) is None
    csv = tmp_path / "f.csv"
    optimal.write_frontier_csv(front, csv, {"lqr": (0.065, 0.455), "ppo": (0.2, None)})
    lines = csv.read_text().splitlines()
    assert len(lines) == 1 + 2 + 2 and lines[-1].startswith("controller,ppo,")


def test_min_cost_return_replays_through_env(tmp_path):
    env_kwargs = {"episode_duration": 0.4}
    plan = optimal.min_cost(theta0=0.0, target=0.5, env_kwargs=env_kwargs, cache=tmp_path)
    assert plan.torques.shape == (80,) and not plan.info["cached"]
    again = optimal.min_cost(theta0=0.0, target=0.5, env_kwargs=env_kwargs, cache=tmp_path)  # from the cache
    assert again.info["cached"] and np.array_equal(again.torques, plan.torques) and again.ret == plan.ret
    other = optimal.min_cost(theta0=0.0, target=0.4, env_kwargs=env_kwargs, cache=tmp_path)  # another key
    assert not other.info["cached"]
    env = gym.make("FlexLink-v0", **env_kwargs)
    env.reset(options={"theta0": 0.0, "target": 0.5})
    ret = 0.0
    for tau in plan.torques:
        _, r, term, trunc, _ = env.step(np.array([tau]))
        ret += r
        assert not term
    assert trunc
    assert ret == pytest.approx(plan.ret, rel=1e-6)
    # it beats its own warm start (a rigid bang-bang move over 0.3 s) by a wide margin
    s = transcription._setup(None, 0.0, 0.5, 50.0, 0.005, 0.001)
    warm = np.concatenate([transcription._rigid_torques(s, 60), np.full(20, s.hold_f)])
    cost, w, _ = optimal.env_stage_cost(env_kwargs)
    xs = s.simulate(warm)
    warm_ret = -optimal.stage_costs(cost, w, s, xs, warm, 0.0, 0.5, s.hold0, s.hold_f, s.link.model.tip,
                                    float(s.link.model.tip @ s.link.model.static_coordinates)).sum()
    assert plan.ret > warm_ret + 1.0


def test_stage_costs_compile_in_numba_and_agree():
    from numba import njit

    band = njit(objective.band_cost)
    w_b = FlexLinkTask().reward_weights
    args = (0.02, 0.003, 1.5, -0.05, 12.0, -4.0, 0.5)
    assert band(*args, w_b, objective.nb_exp) == pytest.approx(objective.band_cost(*args, w_b, math.exp), rel=1e-14)
    # at rest on target with the holding torque, every term vanishes
    assert objective.band_cost(0.0, 0.0, 0.0, -0.017, 0.0, 0.0, 0.5, w_b, math.exp) == 0.0


def test_band_cost_optimum_meets_the_objective_bars():
    # the env's objective's open-loop optimum on the paper manoeuvre (a 0.4 s episode keeps it small):
    # within 1.3x of the frontier, peak <= 100 mm, torque variation <= 300 N·m, no residual. The
    # frontier at any peak <= 100 mm is >= 0.185 s (time_optimal at 100 mm), so settling by 0.24 s is
    # within 1.3x of it at the optimum's own peak.
    plan = optimal.min_cost(theta0=0.0, target=0.5, env_kwargs={"episode_duration": 0.4},
                            stage_cost=objective.band_cost, rigid_durations=(0.25,))
    from flexlink_gym import metrics

    m = metrics.episode_metrics(plan.t, plan.states[:, 0], plan.tip_deflection, plan.static_tip_deflection,
                                plan.torques, 0.5, 0.0, initial_torque=plan.initial_torque, residual_window=0.1)
    assert m["settling_time"] is not None and m["settling_time"] <= 1.3 * 0.185
    assert m["max_tip_deflection"] <= 0.1
    assert m["torque_variation"] <= 300.0
    assert m["residual_tip_amplitude"] < 1e-4


def test_band_worst_bounds_every_live_step():
    w = FlexLinkTask().reward_weights
    worst = objective.band_worst(w, 3 * math.pi, 0.4)
    assert worst == pytest.approx(1 + 0.0125 * (6 * math.pi) ** 2 + 0.02 + 20 + 0.125 * 16 + 256, rel=1e-12)
    rng = np.random.default_rng(1)
    for _ in range(200):  # any state inside the failure limits costs less
        e, vib = rng.uniform(-3 * math.pi, 3 * math.pi), rng.uniform(-0.4, 0.4)
        tau_rel, dtau = rng.uniform(-100, 100, 2)
        assert objective.band_cost(e, vib, 0.0, vib, tau_rel, dtau, 0.5, w, math.exp) <= worst
