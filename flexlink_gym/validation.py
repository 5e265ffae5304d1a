"""Validation of the physics against closed forms and the FE model: `python -m flexlink_gym.validation`.

Prints the table the README shows. Every number is computed in the run; the references are
Euler-Bernoulli closed forms (named beside each row) and the finite-element model.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from scipy.optimize import brentq

from .physics.fem import FiniteElementLink
from .physics.link import FlexibleLink
from .physics.params import LinkParams


def frequency_scale(p: LinkParams) -> float:
    """sqrt(EI / ρAL⁴) [rad/s]: ω_i = λ_i² times this."""
    return float(np.sqrt(p.flexural_rigidity / (p.mass_per_length * p.length**4)))


def cantilever_sag(p: LinkParams) -> float:
    """Static tip deflection of the horizontal cantilever under gravity: −ρAgL⁴/8EI − m_p g L³/3EI [m]."""
    EI = p.flexural_rigidity
    return -(p.mass_per_length * p.gravity * p.length**4 / (8 * EI) + p.payload_mass * p.gravity * p.length**3 / (3 * EI))


def _hub_beam_determinant(lam: float, r: float) -> float:
    ch, sh, c, s = np.cosh(lam), np.sinh(lam), np.cos(lam), np.sin(lam)
    m = np.array([[2.0, r, r], [ch + c, sh, -s], [sh - s, ch, -c]])
    return float(np.linalg.det(m) / ch)


def free_hub_frequency(p: LinkParams) -> float:
    """First flexible frequency [rad/s] of the continuum beam on a free hub of inertia I_r, no payload.

    Inertial-frame shape Y = A cosh βx + B sinh βx + C cos βx + D sin βx with Y(0) = 0 (C = −A), the hub
    equation EI Y''(0) = −ω² I_r Y'(0) (2A + r(B + D) = 0, r = I_r λ³/ρAL³) and a free tip
    Y''(L) = Y'''(L) = 0. λ lies between the clamped-free 1.875 (I_r → ∞) and pinned-free 3.927 (I_r → 0).
    """
    if p.payload_mass or p.payload_inertia:
        raise ValueError("free_hub_frequency is the closed form without payload: payload_mass must be 0")
    r_of = lambda lam: p.hub_inertia * lam**3 / (p.mass_per_length * p.length**3)
    lam = brentq(lambda lam: _hub_beam_determinant(lam, r_of(lam)), 1.87, 3.93)
    return lam**2 * frequency_scale(p)


def switching_torque(dt: float, t_final: float = 0.4) -> np.ndarray:
    """Piecewise-constant test torque [N·m] (25, −15, then 5) with switches at 0.1 s and 0.2 s on step boundaries."""
    k = int(round(t_final / dt))
    tau = np.full(k, 5.0)
    tau[: int(round(0.1 / dt))] = 25.0
    tau[int(round(0.1 / dt)) : int(round(0.2 / dt))] = -15.0
    return tau


def rk4_error_ratios(params: LinkParams, dts=(1e-3, 5e-4, 2.5e-4)) -> np.ndarray:
    """Ratios of the final-state error of RK4 between successive halvings of dt (16 for 4th order)."""
    link = FlexibleLink(params)
    ref = link.simulate(switching_torque(dts[-1] / 16), 0.4, dts[-1] / 16, substeps=1).x[-1]
    errors = [np.max(np.abs(link.simulate(switching_torque(dt), 0.4, dt, substeps=1).x[-1] - ref)) for dt in dts]
    return np.array(errors[:-1]) / np.array(errors[1:])


def energy_drift(params: LinkParams, dt: float = 2e-4, t_final: float = 3.0) -> float:
    """Max |E − E0| / max|E| of an undamped torque-free swing under gravity with vibration."""
    link = FlexibleLink(params.replace(damping_ratio=0.0))
    x0 = link.static_state(0.2)
    x0[1] += 0.02
    x0[link.n + 1] = 1.0
    E = link.simulate(np.zeros(int(round(t_final / dt))), t_final, dt, x0=x0).energy
    return float(np.max(np.abs(E - E[0])) / np.max(np.abs(E)))


def rows(fe_elements: int = 20) -> list[tuple[str, str, str, str]]:
    """(quantity, FlexLink, reference, relative difference) rows of the validation table."""
    p = LinkParams()
    out = []
    link = FlexibleLink(p.replace(n_modes=5))
    tab = [1.87510407, 4.69409113, 7.85475744]
    for i in range(3):
        lam = link.modes.roots[i]
        out.append((f"clamped-free λ{i + 1} (Blevins)", f"{lam:.8f}", f"{tab[i]:.8f}", f"{abs(lam / tab[i] - 1):.1e}"))
    w1 = link.natural_frequencies[0] / (2 * np.pi)
    out.append(("clamped-free f1 [Hz] (λ1²·sqrt(EI/ρAL⁴))", f"{w1:.4f}", f"{tab[0]**2 * frequency_scale(p) / (2 * np.pi):.4f}", "—"))
    exact = free_hub_frequency(p.replace(gravity=0.0))
    for n in (2, 6):
        f = FlexibleLink(p.replace(n_modes=n, gravity=0.0)).linearize(0.0).frequencies[0]
        out.append((f"free-hub f1 [Hz], {n} modes (hub-beam frequency equation)", f"{f / (2 * np.pi):.5f}",
                    f"{exact / (2 * np.pi):.5f}", f"{abs(f / exact - 1):.1e}"))
    sag = cantilever_sag(p)
    for n in (2, 6):
        v = FlexibleLink(p.replace(n_modes=n)).static_tip_deflection(0.0)
        out.append((f"static tip sag [mm], {n} modes (−ρAgL⁴/8EI)", f"{1e3 * v:.4f}", f"{1e3 * sag:.4f}", f"{abs(v / sag - 1):.1e}"))
    for n in (2, 3):
        out.append((f"energy drift, undamped swing 3 s, dt 0.2 ms, {n} modes", f"{energy_drift(p.replace(n_modes=n)):.1e}", "0", "—"))
    ratios = rk4_error_ratios(p)
    out.append(("RK4 error ratio per halving of dt (1 → 0.5 → 0.25 ms)", ", ".join(f"{r:.1f}" for r in ratios), "16", "—"))
    dt = 1e-4
    fe = FiniteElementLink(p, fe_elements).simulate(switching_torque(dt), 0.4, dt).tip_deflection
    for n in (2, 4, 6):
        v = FlexibleLink(p.replace(n_modes=n)).simulate(switching_torque(dt), 0.4, dt).tip_deflection
        out.append((f"tip deflection vs FE ({fe_elements} el.), {n} modes, switching torque 0.4 s",
                    f"max Δv = {1e3 * np.max(np.abs(v - fe)):.3f} mm", f"peak {1e3 * np.max(np.abs(fe)):.2f} mm",
                    f"{np.max(np.abs(v - fe)) / np.max(np.abs(fe)):.1e}"))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m flexlink_gym.validation", description=__doc__.splitlines()[0])
    parser.add_argument("--fe-elements", type=int, default=20, help="elements of the FE reference (default 20)")
    args = parser.parse_args(argv)
    if not 1 <= args.fe_elements <= 200:
        parser.error(f"--fe-elements={args.fe_elements} is invalid: expected an integer in 1..200")
    start = time.perf_counter()
    table = rows(args.fe_elements)
    print("| quantity | FlexLink | reference | rel. difference |")
    print("|---|---|---|---|")
    for r in table:
        print("| " + " | ".join(r) + " |")
    print(f"\n({time.perf_counter() - start:.1f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
