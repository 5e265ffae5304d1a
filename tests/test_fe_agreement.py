"""The paper's validation: the 2-mode assumed-modes model against the finite-element model.

Reference: a Hermite-cubic FE beam (10 elements, 20 dofs) on the same hub, driven by the same
bang-bang torque on the paper manoeuvre (0 → 0.5 rad in 0.2 s, gravity on), over 0..0.2 s.
Measured (RK4 at 1 ms): max |v_t^AM2 − v_t^FE10| = 1.04e-4 m = 0.079 % of max |v_t| (0.131 m);
3 modes: 0.018 %; FE10 vs FE20: 0.0025 %, FE5 vs FE20: 0.020 %.
The tolerance 0.3 % is about 4× the measured 2-mode figure: what is left is the truncation to two
modes (it shrinks with a third mode, asserted), far below the ~30 % deflection the model is used at.
"""

import numpy as np
import pytest

from flexlink_gym import FiniteElementLink, FlexibleLink, LinkParams
from flexlink_gym.manoeuvres import PAPER_MANOEUVRE
from flexlink_gym.profiles import bang_bang
from flexlink_gym.reproduction import simulate_profile

AM_FE_TOLERANCE = 3e-3  # relative max tip-deflection difference over the manoeuvre


@pytest.fixture(scope="module")
def runs():
    p, man = LinkParams(), PAPER_MANOEUVRE
    profile = bang_bang(man.theta0, man.target, man.duration, p)
    models = {"am2": FlexibleLink(p), "am3": FlexibleLink(p.replace(n_modes=3)), "fe5": FiniteElementLink(p, 5),
              "fe10": FiniteElementLink(p, 10), "fe20": FiniteElementLink(p, 20)}
    return {k: simulate_profile(m, profile, man) for k, m in models.items()}


def _rel(runs, a, b):
    move = runs[a].t <= PAPER_MANOEUVRE.duration + 1e-12
    scale = np.max(np.abs(runs["fe20"].tip_deflection[move]))
    return float(np.max(np.abs(runs[a].tip_deflection - runs[b].tip_deflection)[move]) / scale)


def test_two_mode_model_agrees_with_fe_over_the_manoeuvre(runs):
    move = runs["am2"].t <= PAPER_MANOEUVRE.duration + 1e-12
    rel2, rel3 = _rel(runs, "am2", "fe10"), _rel(runs, "am3", "fe10")
    dtheta = np.max(np.abs(runs["am2"].theta - runs["fe10"].theta)[move])
    print(f"AM2 vs FE10: {100 * rel2:.3f} % of max |v_t|, max |Δθ| {dtheta:.2e} rad; AM3 vs FE10: {100 * rel3:.3f} %")
    assert np.max(np.abs(runs["fe10"].tip_deflection[move])) > 0.1  # a large manoeuvre, not a trivial one
    assert rel2 < AM_FE_TOLERANCE
    assert dtheta < 1e-4  # [rad]
    assert rel3 < rel2 / 2  # the difference is modal truncation: a third mode removes most of it


def test_fe_model_converges_in_elements(runs):
    d10, d5 = _rel(runs, "fe10", "fe20"), _rel(runs, "fe5", "fe20")
    print(f"FE10 vs FE20: {100 * d10:.4f} %, FE5 vs FE20: {100 * d5:.4f} %")
    assert d10 < 1e-4
    assert d5 > 4 * d10  # cubic elements: halving h cuts the error several-fold
