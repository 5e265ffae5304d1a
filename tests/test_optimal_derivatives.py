"""flexlink_gym.optimal.derivatives against CasADi's own derivatives of the same NLP, and the solves
with hessian="objective" against hessian="exact" (CasADi's Hessian of the whole Lagrangian, the
reference), each computed in the test."""

import numpy as np
import pytest

ca = pytest.importorskip("casadi")

from flexlink_gym import optimal
from flexlink_gym.optimal import derivatives
from flexlink_gym.optimal.min_cost import _min_cost_problem, _min_cost_solver
from flexlink_gym.optimal.transcription import _rigid_torques, _scale, _setup, _Transcription

COARSE = dict(control_dt=0.01, sim_dt=0.002)  # 10 ms steps keep the solves small


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FLEXLINK_CACHE_DIR", str(tmp_path / "cache"))


def _transcription(params=None, N=30, theta0=0.0, target=0.5):
    s = _setup(params, theta0, target, 50.0, 0.005, 0.001)
    return _Transcription(s, N, _scale(s, s.simulate(_rigid_torques(s, N))))


@pytest.mark.parametrize("params", [None, {"payload_mass": 0.43, "damping_ratio": 0.02}])
def test_constraint_jacobian_equals_casadis_jacobian(params):
    # g and ∂g/∂w from the mapped step Jacobian (compiled) against CasADi's own, at a random point
    tr = _transcription(params)
    g = ca.vertcat(*tr.g)
    ref = ca.Function("ref", [tr.w], [g, ca.jacobian(g, tr.w)])
    w = np.random.default_rng(0).normal(size=tr.w.numel()) * 0.3
    g_ref, J_ref = (ca.DM(v) for v in ref(w))
    g_new, J_new = (ca.DM(v) for v in derivatives.constraint_jacobian(tr)(w, []))
    scale = float(ca.mmax(ca.fabs(J_ref)))
    assert float(ca.mmax(ca.fabs(g_new - g_ref))) <= 1e-13
    assert float(ca.mmax(ca.fabs(ca.densify(J_new) - ca.densify(J_ref)))) <= 1e-13 * scale


def test_objective_hessian_is_the_lagrangian_hessian_without_the_constraints():
    # λ_f·∇²f: with λ_g = 0 it equals CasADi's Hessian of the Lagrangian; with λ_g ≠ 0 CasADi's
    # adds the dynamics' curvature, which must be nonzero (else the approximation would be exact)
    tr = _transcription()
    f = ca.sumsqr(tr.U[1:] - tr.U[:-1]) + ca.sum2(ca.cos(tr.X[0, :]) * tr.X[1, :] ** 2)
    ng = int(ca.vertcat(*tr.g).numel())
    solver = ca.nlpsol("ref", "ipopt", {"x": tr.w, "f": f, "g": ca.vertcat(*tr.g)}, {"print_time": False})
    exact = solver.get_function("nlp_hess_l")
    approx = derivatives.objective_hessian(tr.w, f, ng)
    rng = np.random.default_rng(1)
    w, lam_g = rng.normal(size=tr.w.numel()) * 0.3, rng.normal(size=ng)
    H0 = ca.densify(ca.triu(ca.DM(exact(w, [], 0.7, np.zeros(ng)))))
    assert float(ca.mmax(ca.fabs(ca.densify(ca.DM(approx(w, [], 0.7, lam_g))) - H0))) <= 1e-12 * float(ca.mmax(ca.fabs(H0)))
    H1 = ca.densify(ca.triu(ca.DM(exact(w, [], 0.7, lam_g))))
    assert float(ca.mmax(ca.fabs(H1 - H0))) > 1e-3


@pytest.mark.parametrize("bound", [None, 0.05])
def test_time_optimal_with_the_objective_hessian_finds_the_reference_step_count(bound):
    new = optimal.time_optimal(max_tip_deflection=bound, hessian="objective", **COARSE)
    ref = optimal.time_optimal(max_tip_deflection=bound, hessian="exact", search="bisect", **COARSE)
    assert new.steps == ref.steps
    assert new.info["bracket"] == (new.steps - 1, new.steps) == ref.info["bracket"]


def test_min_cost_with_the_objective_hessian_converges_to_the_reference_kkt_point():
    # the same KKT conditions: started from the reference optimum, the objective-Hessian solve stays
    # there (its return to 1e-7) in a few iterations
    s, K, cost, w, starts, _ = _min_cost_problem(None, 0.0, 0.5, {"episode_duration": 0.3, **COARSE}, None, None,
                                                 None, 400, (0.2,))
    ref, ref_info = _min_cost_solver(s, K, cost, w, 400, False, hessian="exact")(starts[0])
    again, info = _min_cost_solver(s, K, cost, w, 400, False, hessian="objective")(ref.torques)
    assert ref_info["status"] == info["status"] == "Solve_Succeeded"
    assert again.ret == pytest.approx(ref.ret, rel=1e-7)
    assert info["iters"] < ref_info["iters"]
    assert np.max(np.abs(again.torques - ref.torques)) < 1e-3 * s.max_torque


def test_hessian_is_validated_before_any_solve():
    for call in (lambda: optimal.min_cost(hessian="gauss"), lambda: optimal.time_optimal(hessian=None),
                 lambda: optimal.frontier(hessian="approx")):
        with pytest.raises(ValueError, match="hessian=.*'objective', 'exact'"):
            call()
