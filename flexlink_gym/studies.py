"""The paper's studies reproduced: the CLI that writes figures, CSV data and a claims report.

    python -m flexlink_gym.studies --out DIR [--quick] [--jobs N]

The cases, grids and claims are the library `flexlink_gym.reproduction`; this module runs them,
plots them and renders the claims.

All runs are the paper manoeuvre (`manoeuvres.PAPER_MANOEUVRE`: θ 0 → 0.5 rad in T = 0.2 s,
1.0 s horizon) on the default `LinkParams` (hub inertia 0.1 kg·m² assumed, gravity on) unless a
study varies a parameter, simulated by `FlexibleLink.simulate` at dt = 1 ms with the per-step
averages of the profile as the torque array (switches on step boundaries). The open-loop
profiles are re-sized for every payload; the studies do not apply the env's torque limit (the
peak torque is in the CSV). The LQR runs closed loop at the env's 5 ms control step, clipped to
the env's 50 N·m as it would be in FlexLink-v0.

Outputs in DIR (one PNG and one CSV per study) and `report.md` with the paper's claims, the
numbers this model gives and a verdict for each:

    validation           θ flexible vs rigid; 2-mode model vs FE (10 elements)     (Figs. 3-4)
    time_histories       a1, a2, v_t, φ_t, Δθ = θ_R − θ_F under bang-bang           (Figs. 5-9)
    damping              maxima against the damping ratio ξ                         (Fig. 10)
    payload              maxima against m_p/m, profile re-sized per payload          (Fig. 11)
    profiles             θ flexible vs rigid, triangular and trapezoidal            (Figs. 12-15)
    collective           max |v_t|, |φ_t| over payload × damping, three profiles     (Figs. 16-18)
    shaped               the comparison with ZV, ZVD and the LQR; metrics of every controller
    claim_conditions     where the profile-ranking claims hold: T and hub inertia sweeps
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys
import time
from typing import Iterable, Sequence

import numpy as np

from .manoeuvres import PAPER_MANOEUVRE
from .metrics import episode_metrics
from .physics.checks import check_writable_dir
from .physics.fem import FiniteElementLink
from .physics.link import FlexibleLink
from .physics.params import LinkParams
from .profiles import PAPER_PROFILES, make_profile
from .reproduction import (CONTROLLERS, FULL, PERIODS, QUICK, SIMILAR_SPREAD, Claim, Grids, claims, paper_params,
                           run_cases, simulate_controller, simulate_profile, summarise)

# --------------------------------------------------------------------------------------------
# output helpers
# --------------------------------------------------------------------------------------------
def write_csv(path: str, rows: Iterable[dict]) -> None:
    rows = list(rows)
    fields: list[str] = []
    for r in rows:
        fields += [k for k in r if k not in fields]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k)) for k in fields})


def write_columns(path: str, columns: dict[str, np.ndarray]) -> None:
    names = list(columns)
    data = np.column_stack([np.asarray(columns[k], float) for k in names])
    np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt="%.9g")


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.9g}"
    return v


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)


# --------------------------------------------------------------------------------------------
# the studies
# --------------------------------------------------------------------------------------------
def study_validation(out: str, fe_elements: int = 10) -> dict:
    """θ flexible vs rigid, and the 2-mode model vs the FE model, under bang-bang (Figs. 3-4)."""
    params, man = LinkParams(), PAPER_MANOEUVRE
    profile = make_profile("bang_bang", man.theta0, man.target, man.duration, params, max_torque=None)
    am = simulate_profile(FlexibleLink(params), profile, man)
    fe = simulate_profile(FiniteElementLink(params, fe_elements), profile, man)
    rigid = profile.reference(am.t)[0]
    move = am.t <= man.duration + 1e-12
    res = {
        "max_dtheta_flex_rigid_move": float(np.max(np.abs(am.theta - rigid)[move])),
        "max_dtheta_am_fe_move": float(np.max(np.abs(am.theta - fe.theta)[move])),
        "max_dtip_am_fe_move": float(np.max(np.abs(am.tip_deflection - fe.tip_deflection)[move])),
        "max_tip_am_move": float(np.max(np.abs(am.tip_deflection[move]))),
        "max_tip_fe_move": float(np.max(np.abs(fe.tip_deflection[move]))),
        "max_dtip_am_fe": float(np.max(np.abs(am.tip_deflection - fe.tip_deflection))),
        "fe_elements": fe_elements,
    }
    res["relative_dtip_am_fe_move"] = res["max_dtip_am_fe_move"] / res["max_tip_fe_move"]
    print(f"  validation over 0..{man.duration} s: max |θ_F − θ_R| = {res['max_dtheta_flex_rigid_move']:.4f} rad; "
          f"2-mode vs FE({fe_elements}): max |Δθ| = {res['max_dtheta_am_fe_move']:.2e} rad, "
          f"max |Δv_t| = {res['max_dtip_am_fe_move']:.2e} m "
          f"({100 * res['relative_dtip_am_fe_move']:.2f} % of max |v_t|)", flush=True)
    write_columns(os.path.join(out, "validation.csv"), {
        "t": am.t, "theta_rigid": rigid, "theta_flexible": am.theta, "theta_fe": fe.theta,
        "tip_deflection_flexible": am.tip_deflection, "tip_deflection_fe": fe.tip_deflection,
    })
    plt = _pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    ax[0].plot(am.t, rigid, "k--", label="rigid")
    ax[0].plot(am.t, am.theta, label="flexible (2 modes)")
    ax[0].plot(fe.t, fe.theta, ":", label=f"FE ({fe_elements} elements)")
    ax[0].set(xlabel="t [s]", ylabel="θ [rad]", title="Hub angle, bang-bang (Figs. 3-4)")
    ax[1].plot(am.t, am.tip_deflection, label="2 modes")
    ax[1].plot(fe.t, fe.tip_deflection, ":", label=f"FE ({fe_elements})")
    ax[1].set(xlabel="t [s]", ylabel="v_t [m]", title="Tip deflection")
    for a in ax:
        a.axvline(man.duration, color="0.7", lw=0.8)
        a.legend()
    _save(fig, os.path.join(out, "validation.png"))
    return res


def study_time_histories(out: str) -> dict:
    """a1, a2, v_t, φ_t and Δθ under bang-bang, undamped (Figs. 5-9)."""
    params, man = LinkParams(), PAPER_MANOEUVRE
    link = FlexibleLink(params)
    profile = make_profile("bang_bang", man.theta0, man.target, man.duration, params, max_torque=None)
    tr = simulate_profile(link, profile, man)
    dtheta = profile.reference(tr.t)[0] - tr.theta
    vib = tr.tip_deflection - tr.static_tip_deflection
    cols = {"t": tr.t, "dtheta": dtheta, "tip_deflection": tr.tip_deflection, "tip_slope": tr.tip_slope,
            "static_tip_deflection": tr.static_tip_deflection}
    for i in range(link.n):
        cols[f"a{i + 1}"] = tr.a[:, i]
    write_columns(os.path.join(out, "time_histories.csv"), cols)
    plt = _pyplot()
    fig, ax = plt.subplots(2, 3, figsize=(12, 6))
    panels = [("a1 [m]", tr.a[:, 0]), ("a2 [m]", tr.a[:, 1] if link.n > 1 else 0 * tr.t),
              ("v_t [m]", tr.tip_deflection), ("φ_t [rad]", tr.tip_slope), ("Δθ = θ_R − θ_F [rad]", dtheta),
              ("v_t − v_s [m]", vib)]
    for a, (lab, y) in zip(ax.ravel(), panels):
        a.plot(tr.t, y)
        a.set(xlabel="t [s]", ylabel=lab)
        for tt in (0.1, 0.2):
            a.axvline(tt, color="0.7", lw=0.8)
    fig.suptitle("Bang-bang, 0 → 0.5 rad in 0.2 s, ξ = 0 (Figs. 5-9)")
    _save(fig, os.path.join(out, "time_histories.png"))
    # mode contributions to the tip and the three periods of the manoeuvre
    contrib = np.abs(tr.a * link.model.tip[None, :]).max(0)
    res = {"tip_contribution_mode1": float(contrib[0]),
           "tip_contribution_mode2": float(contrib[1]) if link.n > 1 else 0.0}
    for name, (lo, hi) in PERIODS.items():
        hi = man.horizon if hi is None else hi
        sel = (tr.t >= lo) & (tr.t <= hi)
        res[f"{name}_mean_vibration"] = float(np.mean(vib[sel]))
        res[f"{name}_max_vibration"] = float(np.max(np.abs(vib[sel])))
        res[f"{name}_mean_dtheta"] = float(np.mean(dtheta[sel]))
    res["max_tip_deflection"] = float(np.max(np.abs(tr.tip_deflection)))
    res["max_tip_deflection_over_L"] = res["max_tip_deflection"] / params.length
    return res


def _sweep_plot(rows, xkey, xlabel, title, path):
    plt = _pyplot()
    x = [r[xkey] for r in rows]
    fig, ax = plt.subplots(1, 4, figsize=(14, 3.6))
    for a, (key, lab) in zip(ax, [("max_dtheta_move", "max |Δθ| [rad]"), ("max_tip_deflection_move", "max |v_t| [m]"),
                                  ("max_tip_slope_move", "max |φ_t| [rad]"),
                                  ("residual_tip_amplitude", "residual |v_t − v_s| [m]")]):
        a.plot(x, [r[key] for r in rows], "o-")
        a.set(xlabel=xlabel, ylabel=lab)
    ax[0].set_title(title, loc="left")
    _save(fig, path)


def study_damping(out: str, grids: Grids, jobs: int) -> list[dict]:
    """Maxima over the manoeuvre and residual vibration against ξ, bang-bang (Fig. 10)."""
    rows = run_cases([{"controller": "bang_bang", "damping": xi} for xi in grids.damping], jobs, "damping")
    write_csv(os.path.join(out, "damping.csv"), rows)
    _sweep_plot(rows, "damping", "ξ [-]", "Damping sweep, bang-bang (Fig. 10)", os.path.join(out, "damping.png"))
    return rows


def study_payload(out: str, grids: Grids, jobs: int) -> list[dict]:
    """Maxima against m_p/m, bang-bang re-sized per payload (Fig. 11)."""
    rows = run_cases([{"controller": "bang_bang", "payload_ratio": r} for r in grids.payload], jobs, "payload")
    write_csv(os.path.join(out, "payload.csv"), rows)
    _sweep_plot(rows, "payload_ratio", "m_p / m [-]", "Payload sweep, bang-bang (Fig. 11)",
                os.path.join(out, "payload.png"))
    return rows


def study_profiles(out: str) -> list[dict]:
    """θ flexible vs rigid and v_t for the three open-loop profiles (Figs. 12-15)."""
    params, man = LinkParams(), PAPER_MANOEUVRE
    plt = _pyplot()
    fig, ax = plt.subplots(1, 3, figsize=(14, 3.8))
    cols, rows = {}, []
    for name in PAPER_PROFILES:
        tr, profile = simulate_controller(name, params, man)
        rigid = profile.reference(tr.t)[0]
        cols.setdefault("t", tr.t)
        cols[f"theta_rigid_{name}"], cols[f"theta_flexible_{name}"] = rigid, tr.theta
        cols[f"tip_deflection_{name}"] = tr.tip_deflection
        cols[f"torque_{name}"] = profile(tr.t)
        line, = ax[0].plot(tr.t, tr.theta, label=f"{name} flexible")
        ax[0].plot(tr.t, rigid, "--", color=line.get_color(), label=f"{name} rigid")
        ax[1].plot(tr.t, tr.tip_deflection, label=name)
        ax[2].plot(tr.t, profile(tr.t), label=name)
        rows.append({"controller": name, "peak_torque": profile.peak_torque,
                     **summarise(tr, params, man, profile)})
    ax[0].set(xlabel="t [s]", ylabel="θ [rad]", title="Flexible vs rigid (Figs. 12-15)")
    ax[1].set(xlabel="t [s]", ylabel="v_t [m]", title="Tip deflection")
    ax[2].set(xlabel="t [s]", ylabel="τ [N·m]", title="Torque")
    for a in ax:
        a.legend(fontsize=7)
    _save(fig, os.path.join(out, "profiles.png"))
    write_columns(os.path.join(out, "profiles.csv"), cols)
    write_csv(os.path.join(out, "profiles_summary.csv"), rows)
    return rows


def study_collective(out: str, grids: Grids, jobs: int) -> list[dict]:
    """max |v_t| and |φ_t| over payload × damping for the three profiles (Figs. 16-18)."""
    cases = [{"controller": c, "payload_ratio": r, "damping": xi}
             for c in PAPER_PROFILES for r in grids.collective_payload for xi in grids.collective_damping]
    rows = run_cases(cases, jobs, "collective")
    write_csv(os.path.join(out, "collective.csv"), rows)
    plt = _pyplot()
    fig, ax = plt.subplots(2, 3, figsize=(13, 7), squeeze=False)
    P, D = grids.collective_payload, grids.collective_damping
    for j, c in enumerate(PAPER_PROFILES):
        for i, key in enumerate(("max_tip_deflection_move", "max_tip_slope_move")):
            Z = np.array([[next(r[key] for r in rows if r["controller"] == c and r["payload_ratio"] == p
                                and r["damping"] == d) for d in D] for p in P])
            im = ax[i, j].imshow(Z, origin="lower", aspect="auto", cmap="viridis",
                                 extent=(-0.5, len(D) - 0.5, -0.5, len(P) - 0.5))
            ax[i, j].set_xticks(range(len(D)), [f"{d:g}" for d in D], fontsize=7)
            ax[i, j].set_yticks(range(len(P)), [f"{p:g}" for p in P], fontsize=7)
            ax[i, j].set(xlabel="ξ", ylabel="m_p/m", title=f"{c}: {'max |v_t| [m]' if i == 0 else 'max |φ_t| [rad]'}")
            fig.colorbar(im, ax=ax[i, j])
    fig.suptitle("Collective study, maxima over the manoeuvre (Figs. 16-18)")
    _save(fig, os.path.join(out, "collective.png"))
    return rows


def study_shaped(out: str, grids: Grids, jobs: int) -> list[dict]:
    """All controllers on the paper manoeuvre, undamped and with ξ = 0.05: metrics and maxima."""
    cases = [{"controller": c, "damping": xi} for xi in (0.0, 0.05) for c in CONTROLLERS]
    rows = run_cases(cases, jobs, "shaped")
    write_csv(os.path.join(out, "shaped.csv"), rows)
    plt = _pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    params, man = LinkParams(), PAPER_MANOEUVRE
    for name in CONTROLLERS:
        tr, _ = simulate_controller(name, params, man)
        ax[0].plot(tr.t, tr.theta, label=name)
        ax[1].plot(tr.t, tr.tip_deflection - tr.static_tip_deflection, label=name)
    ax[0].set(xlabel="t [s]", ylabel="θ [rad]", title="All controllers, ξ = 0")
    ax[1].set(xlabel="t [s]", ylabel="v_t − v_s [m]", title="Vibration about static sag")
    for a in ax:
        a.legend(fontsize=7)
    _save(fig, os.path.join(out, "shaped.png"))
    return rows


def study_claim_conditions(out: str, grids: Grids, jobs: int) -> list[dict]:
    """Residual vibration and manoeuvre maxima of the three profiles against T and hub inertia."""
    cases = [{"controller": c, "duration": T} for T in grids.durations for c in PAPER_PROFILES]
    cases += [{"controller": c, "hub_inertia": J} for J in grids.hub_inertias for c in PAPER_PROFILES]
    rows = run_cases(cases, jobs, "claim conditions")
    for r in rows:
        p = paper_params(hub_inertia=r.get("hub_inertia", LinkParams().hub_inertia))
        f1 = FlexibleLink(p).linearize(PAPER_MANOEUVRE.target).frequencies[0] / (2 * math.pi)
        r["free_hub_frequency_hz"] = f1
        r["periods_in_move"] = f1 * r.get("duration", PAPER_MANOEUVRE.duration)
    write_csv(os.path.join(out, "claim_conditions.csv"), rows)
    plt = _pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    for a, key, xl in ((ax[0], "duration", "T [s] (hub 0.1 kg·m²)"), (ax[1], "hub_inertia", "I_r [kg·m²] (T = 0.2 s)")):
        for c in PAPER_PROFILES:
            sel = [r for r in rows if r["controller"] == c and key in r]
            a.plot([r[key] for r in sel], [r["residual_tip_amplitude"] for r in sel], "o-", label=c)
        a.set(xlabel=xl, ylabel="residual |v_t − v_s| [m]", yscale="log")
        a.legend(fontsize=7)
    ax[1].set_xscale("log")
    fig.suptitle("Where the profile ranking holds")
    _save(fig, os.path.join(out, "claim_conditions.png"))
    return rows


def study_frontier(out: str, shaped_rows: list[dict]) -> dict:
    """The time-optimal frontier on the paper manoeuvre (minimum rest-to-rest time against the bound
    on peak |v_t|, `optimal.frontier`, cached on disk) with every controller's (max |v_t|, settling
    time): the undamped runs of `study_shaped` and the `min_cost` optimum of FlexLink-v0's reward."""
    from .optimal import frontier, min_cost, plot_frontier, write_frontier_csv

    man = PAPER_MANOEUVRE
    front = frontier(theta0=man.theta0, target=man.target, cache=True)
    points = {r["controller"]: (r["max_tip_deflection"], r["settling_time"]) for r in shaped_rows if r["damping"] == 0}
    plan = min_cost(theta0=man.theta0, target=man.target, cache=True)
    m = episode_metrics(plan.t, plan.states[:, 0], plan.tip_deflection, plan.static_tip_deflection, plan.torques,
                        man.target, man.theta0, residual_window=man.residual_window)
    points["optimal (min_cost)"] = (m["max_tip_deflection"], m["settling_time"])
    write_frontier_csv(front, os.path.join(out, "frontier.csv"), points)
    plot_frontier(front, points, os.path.join(out, "frontier.png"))
    return {"rows": front.rows(), "points": points}


# --------------------------------------------------------------------------------------------
# the claims report
# --------------------------------------------------------------------------------------------
def _listing(values, unit: str) -> str:
    return ", ".join(f"{v:g}" for v in values) + f" {unit}" if len(values) else "none"


def render_claim(c: Claim) -> dict[str, str]:
    """The report row of a claim: {claim, numbers, verdict, where} as text."""
    n = c.numbers
    verdict = f"{c.verdict} ({c.reason})" if c.reason else c.verdict
    if c.key == "mode_dominance":
        numbers = (f"max |φ1(L)a1| = {n['tip_mode1']:.4f} m, max |φ2(L)a2| = {n['tip_mode2']:.4f} m "
                   f"(ratio {n['ratio']:.3f})")
        where = "paper manoeuvre"
    elif c.key == "three_periods":
        mv, xv, md = n["mean_vibration"], n["max_vibration"], n["mean_dtheta"]
        numbers = (f"mean v_t − v_s: {mv[0] * 1e3:+.1f} mm, {mv[1] * 1e3:+.1f} mm, {mv[2] * 1e3:+.1f} mm; "
                   f"max |v_t − v_s|: {xv[0] * 1e3:.0f}, {xv[1] * 1e3:.0f}, {xv[2] * 1e3:.0f} mm; "
                   f"mean Δθ: {md[0]:+.3f}, {md[1]:+.3f}, {md[2]:+.3f} rad")
        where = (f"bang-bang, ξ = 0. The free-hub period ({n['free_hub_period']:.3f} s) is shorter than each "
                 f"{n['half_duration']:g} s half, so the tip oscillates within each period; the signs are those of "
                 "the means")
    elif c.key == "damping":
        xi, mx, res = n["damping"], n["max_tip_move"], n["residual"]
        numbers = (f"ξ = {xi[0]:g} → {xi[1]:g}: max |v_t| over 0..T {mx[0]:.4f} → {mx[1]:.4f} m "
                   f"(−{100 * n['reduction_move']:.0f} %), residual {res[0]:.4f} → {res[1]:.4f} m "
                   f"(−{100 * n['reduction_residual']:.0f} %); ξ = {xi[2]:g}: {mx[2]:.4f} m, residual {res[2]:.4f} m")
        where = "bang-bang; residual = max |v_t − v_s| over 0.5-1.0 s"
    elif c.key == "payload":
        numbers = ("max |v_t| over 0..T: " + ", ".join(f"{r:g}: {v:.3f} m" for r, v in
                                                       zip(n["payload_ratio"], n["max_tip_move"]))
                   + f" (m_p/m = {n['payload_ratio'][-1]:g}: {n['last_max_tip_over_L']:.0%} of L"
                     f", peak torque {n['last_peak_torque']:.0f} N·m)")
        where = "bang-bang re-sized per payload (J0, G grow with m_p); no torque limit"
    elif c.key == "triangular_least":
        f1, T = n["f1_hz"], n["duration"]
        numbers = "residual: " + ", ".join(f"{k} {v:.4f} m" for k, v in n["residual"].items())
        where = ("triangular least at T = " + _listing(n["triangular_least_at_duration"], "s") + " (of "
                 + _listing(n["durations"], "s") + ", I_r = 0.1 kg·m²) and at I_r = "
                 + _listing(n["triangular_least_at_hub_inertia"], "kg·m²") + " (of "
                 + _listing(n["hub_inertias"], "kg·m²") + ", T = 0.2 s). It needs the move to span "
                 "enough free-hub periods: in linear theory the triangle/bang-bang residual ratio is "
                 f"|2 tan(ωT/8)/(ωT/4)|, > 1 for ωT < 4π; here f1·T = {f1 * T:.2f} ({f1:.2f} Hz × {T:g} s)")
    elif c.key == "similar_maxima":
        mx = n["max_tip_move"]
        numbers = ("max |v_t| over 0..T: " + ", ".join(f"{k} {v:.3f} m ({n['max_tip_move_over_L'][k]:.0%} of L)"
                                                       for k, v in mx.items())
                   + f"; spread {100 * n['spread']:.0f} %; peak torque "
                   + ", ".join(f"{k} {v:.1f}" for k, v in n["peak_torque"].items()) + " N·m")
        where = (f"similar = max/min − 1 ≤ {100 * SIMILAR_SPREAD:.0f} %; spread at T = "
                 + ", ".join(f"{k:g} s: {100 * v:.0f} %" for k, v in n["spread_at_duration"].items())
                 + "; at I_r = " + ", ".join(f"{k:g}: {100 * v:.0f} %" for k, v in n["spread_at_hub_inertia"].items())
                 + " kg·m². The triangle's peak acceleration is twice bang-bang's")
    else:
        raise ValueError(f"claim key={c.key!r} is invalid: expected one the renderer knows")
    return {"claim": c.statement, "numbers": numbers, "verdict": verdict, "where": where}


def write_report(out: str, res: dict, grids: Grids, elapsed: float, quick: bool) -> None:
    L = LinkParams().length
    val = res["validation"]
    lines = [
        "# FlexLink: the paper's studies reproduced", "",
        "Generated by `python -m flexlink_gym.studies --out DIR" + (" --quick" if quick else "") + "` "
        f"in {elapsed:.1f} s.", "",
        "Assumptions: the Table-1 link with 2 clamped-free assumed modes, hub inertia I_r = 0.1 kg·m² "
        "(assumed; the paper gives none), the paper manoeuvre θ 0 → 0.5 rad in T = 0.2 s with a 1.0 s "
        "horizon, gravity on (vertical plane), open-loop profiles with rigid gravity feedforward and the "
        "rigid holding torque after T, no torque limit on them (the LQR is clipped to 50 N·m), RK4 at 1 ms. The first free-hub flexible frequency "
        f"is {res['f1_hz']:.2f} Hz (clamped-free: {res['f1_clamped_hz']:.2f} Hz).", "",
        "## Validation (Figs. 3-4)", "",
        f"- max |θ_F − θ_R| over 0..0.2 s: {val['max_dtheta_flex_rigid_move']:.4f} rad",
        f"- 2-mode model vs FE ({val['fe_elements']} elements) over 0..0.2 s: max |Δθ| = "
        f"{val['max_dtheta_am_fe_move']:.2e} rad, max |Δv_t| = {val['max_dtip_am_fe_move']:.2e} m = "
        f"{100 * val['relative_dtip_am_fe_move']:.2f} % of max |v_t| ({val['max_tip_fe_move']:.4f} m)", "",
        "## Claims", "",
        "| claim | this model | verdict | conditions |", "|---|---|---|---|",
    ]
    for c in res["claims"]:
        row = render_claim(c)
        cells = [row[k].replace("|", "\\|") for k in ("claim", "numbers", "verdict", "where")]
        lines.append(f"| {cells[0]} | {cells[1]} | **{cells[2]}** | {cells[3]} |")
    lines += ["", "## Every controller on the paper manoeuvre (ξ = 0 and 0.05)", "",
              "| controller | ξ | max \\|v_t\\| [m] | max \\|v_t\\|/L | residual [m] | final angle error [rad] | "
              "settling [s] | peak τ [N·m] | ∫τ² dt |", "|---|---|---|---|---|---|---|---|---|"]
    for r in res["shaped"]:
        st = "never" if r["settling_time"] is None else f"{r['settling_time']:.3f}"
        lines.append(f"| {r['controller']} | {r['damping']:g} | {r['max_tip_deflection']:.4f} | "
                     f"{r['max_tip_deflection'] / L:.1%} | {r['residual_tip_amplitude']:.4f} | "
                     f"{r['final_angle_error']:.4f} | {st} | {r['peak_torque']:.1f} | {r['control_effort']:.1f} |")
    lines += ["", "## The time-optimal frontier (paper manoeuvre, |τ| ≤ 50 N·m)", "",
              "The shortest move that ends exactly at rest at the target with |v_t| bounded at every control step "
              "(`flexlink_gym.optimal.time_optimal`), against the bound; `frontier.png` puts every controller's "
              "(max |v_t|, settling time) on it.", "",
              "| bound on max \\|v_t\\| [mm] | min. rest-to-rest time [s] | peak \\|v_t\\| of the move [mm] |",
              "|---|---|---|"]
    for r in res["frontier"]["rows"]:
        bound = "none" if r["bound_m"] is None else f"{1e3 * r['bound_m']:.0f}"
        lines.append(f"| {bound} | {r['duration_s']:.3f} | {1e3 * r['peak_tip_deflection_m']:.1f} |")
    lines += ["", "| controller | max \\|v_t\\| [mm] | settling [s] |", "|---|---|---|"]
    for name, (peak, settle) in res["frontier"]["points"].items():
        lines.append(f"| {name} | {1e3 * peak:.1f} | {'never' if settle is None else f'{settle:.3f}'} |")
    worst = max(r["max_tip_deflection"] for r in res["collective"])
    lines += ["", f"Largest tip deflection in the collective study: {worst:.3f} m = {worst / L:.0%} of L "
              "(the model is linear-elastic: read deflections above ~10 % of L as qualitative).", "",
              "Open-loop runs under gravity do not hold the target: the rigid holding torque G cos θf leaves "
              "the flexible link's equilibrium at 0.5 rad unstable (V'' = −G sin θ < 0 for a constant torque), "
              "so θ drifts after T; the final angle errors above include that drift.", "",
              "Files: " + ", ".join(f"`{name}.png`/`.csv`" for name in
                                   ("validation", "time_histories", "damping", "payload", "profiles", "collective",
                                    "shaped", "claim_conditions", "frontier")), ""]
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write("\n".join(lines))


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------
def run_all(out: str, quick: bool = False, jobs: int = 1) -> dict:
    os.makedirs(out, exist_ok=True)
    grids = QUICK if quick else FULL
    t0 = time.perf_counter()
    res: dict = {}
    p = LinkParams()
    res["f1_hz"] = FlexibleLink(p).linearize(PAPER_MANOEUVRE.target).frequencies[0] / (2 * math.pi)
    res["f1_clamped_hz"] = FlexibleLink(p).natural_frequencies[0] / (2 * math.pi)
    steps = [("validation", lambda: study_validation(out)), ("time_histories", lambda: study_time_histories(out)),
             ("damping", lambda: study_damping(out, grids, jobs)), ("payload", lambda: study_payload(out, grids, jobs)),
             ("profiles", lambda: study_profiles(out)), ("collective", lambda: study_collective(out, grids, jobs)),
             ("shaped", lambda: study_shaped(out, grids, jobs)),
             ("claim_conditions", lambda: study_claim_conditions(out, grids, jobs)),
             ("frontier", lambda: study_frontier(out, res["shaped"]))]
    for name, fn in steps:
        print(f"[{time.perf_counter() - t0:6.1f} s] {name}", flush=True)
        res[name] = fn()
    res["claims"] = claims(res, grids)
    elapsed = time.perf_counter() - t0
    write_report(out, res, grids, elapsed, quick)
    print(f"[{elapsed:6.1f} s] wrote {os.path.join(out, 'report.md')}", flush=True)
    return res


def _jobs(value: str) -> int:
    try:
        n = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--jobs={value!r} is invalid: expected an integer >= 1") from None
    cpus = os.cpu_count() or 1
    if not 1 <= n <= cpus:
        raise argparse.ArgumentTypeError(f"--jobs={value!r} is invalid: expected an integer in [1, {cpus}] (this "
                                         "machine's CPUs)")
    return n


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m flexlink_gym.studies", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="output directory (created if missing)")
    parser.add_argument("--quick", action="store_true", help="reduced grids (a few seconds)")
    parser.add_argument("--jobs", type=_jobs, default=1, help="worker processes for the sweeps (default 1)")
    args = parser.parse_args(argv)
    try:
        check_writable_dir("--out", args.out)  # before any study runs
    except ValueError as exc:
        parser.error(str(exc))
    run_all(args.out, quick=args.quick, jobs=args.jobs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
