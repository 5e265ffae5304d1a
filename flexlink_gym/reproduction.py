"""The paper's studies as a library: the sweep grids, one simulated case and its summary, and the
paper's claims as data (numbers, a verdict, the thresholds named). `flexlink_gym.studies` is the
CLI that runs them and writes the figures, tables and report.

Every case is the paper manoeuvre (`manoeuvres.PAPER_MANOEUVRE`) on the default `LinkParams`
unless it varies a parameter: open-loop profiles as per-step averages at dt = 1 ms (switches on
step boundaries, re-sized for every payload, no torque limit), the LQR closed loop at the env's
control step, clipped to the env's torque limit; both through `LinkSimulator.rollout`.
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from .defaults import CONTROL_DT, MAX_TORQUE
from .lqr import LQRController
from .manoeuvres import PAPER_MANOEUVRE, Manoeuvre
from .metrics import episode_metrics
from .physics.link import FlexibleLink, LinkSimulator, Trajectory
from .physics.params import LinkParams
from .profiles import OPEN_LOOP, PAPER_PROFILES, TorqueProfile, make_profile

SIM_DT = 1e-3  # [s] RK4 step of the studies
#: the controllers of the comparison: every open-loop profile and the LQR
CONTROLLERS = OPEN_LOOP + ("lqr",)


@dataclass(frozen=True)
class Grids:
    """Parameter grids of the sweeps."""

    damping: tuple[float, ...]
    payload: tuple[float, ...]  # m_p / m
    collective_damping: tuple[float, ...]
    collective_payload: tuple[float, ...]
    durations: tuple[float, ...]  # [s], claim conditions
    hub_inertias: tuple[float, ...]  # [kg·m²], claim conditions


FULL = Grids(
    damping=(0.0, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2),
    payload=(0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0),
    collective_damping=(0.0, 0.01, 0.02, 0.05, 0.1, 0.15, 0.2),
    collective_payload=(0.0, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0),
    durations=(0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5, 0.6),
    hub_inertias=(0.02, 0.05, 0.1, 0.2, 0.5, 1.0),
)
QUICK = Grids(
    damping=(0.0, 0.05, 0.2), payload=(0.0, 0.5, 1.0), collective_damping=(0.0, 0.1),
    collective_payload=(0.0, 1.0), durations=(0.2, 0.4), hub_inertias=(0.02, 0.1),
)


# --------------------------------------------------------------------------------------------
# simulation of one case
# --------------------------------------------------------------------------------------------
def simulate_profile(link: LinkSimulator, profile: TorqueProfile, manoeuvre: Manoeuvre = PAPER_MANOEUVRE,
                     dt: float = SIM_DT) -> Trajectory:
    """Open-loop run: per-step averages of `profile` as the torque array, from rest at θ0."""
    return link.simulate(profile.step_torques(dt, manoeuvre.horizon), manoeuvre.horizon, dt, manoeuvre.theta0)


def simulate_closed_loop(link: LinkSimulator, controller: Callable[[np.ndarray], float],
                         manoeuvre: Manoeuvre = PAPER_MANOEUVRE, control_dt: float = CONTROL_DT,
                         dt: float = SIM_DT) -> Trajectory:
    """State feedback τ = controller(x) held over each control step (zero-order hold), RK4 at dt."""
    return link.rollout(lambda k, x: controller(x), manoeuvre.horizon, control_dt, dt=dt, theta0=manoeuvre.theta0)


def paper_params(payload_ratio: float = 0.0, damping: float = 0.0, **changes) -> LinkParams:
    """Default LinkParams with the payload given as m_p/m and one damping ratio for all modes."""
    base = LinkParams(**changes)
    return base.replace(payload_mass=payload_ratio * base.link_mass, damping_ratio=damping)


def run_case(case: dict) -> dict:
    """One run: case = {controller, payload_ratio, damping, [duration], [hub_inertia]} → summary row.

    Maxima are over the manoeuvre (0 ≤ t ≤ T, suffix `_move`) and over the whole episode; the
    metrics of `metrics.episode_metrics` are added. Module-level so that a process pool can run it.
    """
    params = paper_params(case.get("payload_ratio", 0.0), case.get("damping", 0.0),
                          hub_inertia=case.get("hub_inertia", LinkParams().hub_inertia))
    man = PAPER_MANOEUVRE
    duration = case.get("duration", man.duration)
    man = Manoeuvre(man.theta0, man.target, duration, man.horizon, man.residual_window)
    traj, profile = simulate_controller(case["controller"], params, man)
    row = dict(case)
    row.update(summarise(traj, params, man, profile))
    return row


def simulate_controller(name: str, params: LinkParams, man: Manoeuvre = PAPER_MANOEUVRE):
    """(Trajectory, profile or None) of controller `name` (CONTROLLERS) on the flexible link."""
    link = FlexibleLink(params)
    if name == "lqr":
        return simulate_closed_loop(link, LQRController(params, man.target, max_torque=MAX_TORQUE), man), None
    profile = make_profile(name, man.theta0, man.target, man.duration, params, max_torque=None)
    return simulate_profile(link, profile, man), profile


def summarise(traj: Trajectory, params: LinkParams, man: Manoeuvre, profile: TorqueProfile | None) -> dict:
    move = traj.t <= man.duration + 1e-12
    vib = traj.tip_deflection - traj.static_tip_deflection
    out = {
        "max_tip_deflection_move": float(np.max(np.abs(traj.tip_deflection[move]))),
        "max_tip_slope_move": float(np.max(np.abs(traj.tip_slope[move]))),
        "max_tip_slope": float(np.max(np.abs(traj.tip_slope))),
        "max_vibration_move": float(np.max(np.abs(vib[move]))),
    }
    if profile is not None:
        dtheta = profile.reference(traj.t)[0] - traj.theta
        out["max_dtheta_move"] = float(np.max(np.abs(dtheta[move])))
        out["max_dtheta"] = float(np.max(np.abs(dtheta)))
        out["profile_duration"] = profile.duration
    m = episode_metrics(traj.t, traj.theta, traj.tip_deflection, traj.static_tip_deflection, traj.torque,
                        man.target, man.theta0, residual_window=man.residual_window)
    m.pop("return")
    out.update(m)
    out["max_tip_deflection_over_L"] = out["max_tip_deflection"] / params.length
    return out


def run_cases(cases: Sequence[dict], jobs: int, label: str) -> list[dict]:
    """run_case over cases, in a process pool when jobs > 1, with console progress."""
    t0 = time.perf_counter()
    total = len(cases)
    rows: list[dict] = []
    every = max(1, total // 5)
    if jobs > 1 and total > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for row in pool.map(run_case, cases, chunksize=max(1, total // (4 * jobs))):
                rows.append(row)
                _progress(label, len(rows), total, every, t0)
    else:
        for case in cases:
            rows.append(run_case(case))
            _progress(label, len(rows), total, every, t0)
    return rows


def _progress(label, done, total, every, t0):
    if done % every == 0 or done == total:
        print(f"  {label}: {done}/{total} runs ({time.perf_counter() - t0:.1f} s)", flush=True)




# --------------------------------------------------------------------------------------------
# the paper's claims as data
# --------------------------------------------------------------------------------------------
HOLDS, PARTLY, FAILS = "holds", "holds only partly", "does not hold"

MODE_DOMINANCE_RATIO = 0.1  # mode 1 dominates: max |φ2(L)a2| < 0.1 · max |φ1(L)a1|
FREE_VIBRATION_MEAN = 0.1  # after T the vibration is about the target: |mean| < 0.1 · max |v_t − v_s|
DAMPING_REFERENCE = 0.05  # [-] the damping ratio compared with ξ = 0
RESIDUAL_OVER_MOVE = 2.0  # "strongly" vs "slightly": the residual falls at least twice as much (relative) ...
RESIDUAL_REDUCTION = 0.5  # ... and by at least 50 %
SIMILAR_SPREAD = 0.25  # "similar maxima": max/min − 1 of the three profiles' max |v_t| within 25 %
PERIODS = {"p1": (0.0, 0.1), "p2": (0.1, 0.2), "p3": (0.2, None)}  # [s] the manoeuvre's three periods


@dataclass(frozen=True)
class Claim:
    """One claim of the paper: this model's numbers (SI units) and the verdict they give.

    `key` names the claim; `verdict` is HOLDS, PARTLY or FAILS, `reason` says why not where it fails.
    """

    key: str
    statement: str
    verdict: str
    numbers: dict[str, Any] = field(default_factory=dict)
    reason: str = ""


def claims(res: dict, grids: Grids) -> list[Claim]:
    """The paper's qualitative claims with this model's numbers and verdicts (see the thresholds above)."""
    out = []
    f1, T = res["f1_hz"], PAPER_MANOEUVRE.duration  # first free-hub frequency [Hz], move time [s]
    th = res["time_histories"]
    ratio = th["tip_contribution_mode2"] / th["tip_contribution_mode1"]
    out.append(Claim("mode_dominance", "The first mode dominates the response",
                     HOLDS if ratio < MODE_DOMINANCE_RATIO else FAILS,
                     {"tip_mode1": th["tip_contribution_mode1"], "tip_mode2": th["tip_contribution_mode2"],
                      "ratio": ratio}))

    mean = [th[f"{p}_mean_vibration"] for p in PERIODS]
    holds = mean[0] < 0 < mean[1] and abs(mean[2]) < FREE_VIBRATION_MEAN * th["p3_max_vibration"]
    out.append(Claim("three_periods", "Three periods: 0-0.1 s (accelerating, the tip lags), 0.1-0.2 s "
                     "(decelerating, the tip leads), > 0.2 s (free vibration about the target)",
                     HOLDS if holds else PARTLY,
                     {"mean_vibration": mean, "max_vibration": [th[f"{p}_max_vibration"] for p in PERIODS],
                      "mean_dtheta": [th[f"{p}_mean_dtheta"] for p in PERIODS], "free_hub_period": 1 / f1,
                      "half_duration": T / 2}))

    dmp = res["damping"]
    d0, dmax = dmp[0], dmp[-1]
    dref = min(dmp, key=lambda r: abs(r["damping"] - DAMPING_REFERENCE))
    red_move = 1 - dref["max_tip_deflection_move"] / d0["max_tip_deflection_move"]
    red_res = 1 - dref["residual_tip_amplitude"] / d0["residual_tip_amplitude"]
    out.append(Claim("damping", "Damping slightly reduces the manoeuvre maxima and strongly reduces the residual "
                     "vibration", HOLDS if red_res > RESIDUAL_OVER_MOVE * red_move and red_res > RESIDUAL_REDUCTION
                     else FAILS,
                     {"damping": [d0["damping"], dref["damping"], dmax["damping"]],
                      "max_tip_move": [d0["max_tip_deflection_move"], dref["max_tip_deflection_move"],
                                       dmax["max_tip_deflection_move"]],
                      "residual": [d0["residual_tip_amplitude"], dref["residual_tip_amplitude"],
                                   dmax["residual_tip_amplitude"]],
                      "reduction_move": red_move, "reduction_residual": red_res}))

    pay = res["payload"]
    vals = [r["max_tip_deflection_move"] for r in pay]
    mono = all(b > a for a, b in zip(vals, vals[1:]))
    out.append(Claim("payload", "The deflection grows with the payload", HOLDS if mono else FAILS,
                     {"payload_ratio": [r["payload_ratio"] for r in pay], "max_tip_move": vals,
                      "last_max_tip_over_L": pay[-1]["max_tip_deflection"] / LinkParams().length,
                      "last_peak_torque": pay[-1]["peak_torque"]},
                     "" if mono else "not monotonic"))

    prof = {r["controller"]: r for r in res["profiles"]}
    resid = {c: prof[c]["residual_tip_amplitude"] for c in PAPER_PROFILES}
    best = min(resid, key=resid.get)
    cond = res["claim_conditions"]
    out.append(Claim("triangular_least", "The triangular profile gives the least sustained vibration",
                     HOLDS if best == "triangular" else FAILS,
                     {"residual": resid, "least": best,
                      "triangular_least_at_duration": _triangular_least(cond, "duration"),
                      "durations": list(grids.durations),
                      "triangular_least_at_hub_inertia": _triangular_least(cond, "hub_inertia"),
                      "hub_inertias": list(grids.hub_inertias), "f1_hz": f1, "duration": T},
                     "" if best == "triangular" else f"{best} is least"))

    mx = {c: prof[c]["max_tip_deflection_move"] for c in PAPER_PROFILES}
    spread = max(mx.values()) / min(mx.values()) - 1
    out.append(Claim("similar_maxima", "The three profiles give similar maxima during the manoeuvre",
                     HOLDS if spread <= SIMILAR_SPREAD else FAILS,
                     {"max_tip_move": mx, "max_tip_move_over_L": {c: v / LinkParams().length for c, v in mx.items()},
                      "spread": spread, "peak_torque": {c: prof[c]["peak_torque"] for c in PAPER_PROFILES},
                      "spread_at_duration": _spreads(cond, "duration"),
                      "spread_at_hub_inertia": _spreads(cond, "hub_inertia")},
                     "" if spread <= SIMILAR_SPREAD else f"spread > {100 * SIMILAR_SPREAD:.0f} %"))
    return out


def _triangular_least(rows, key) -> list[float]:
    """Values of `key` at which the triangular profile has the least residual of the three."""
    return [r[key] for r in rows if key in r and r["controller"] == "triangular"
            and r["residual_tip_amplitude"] <= min(x["residual_tip_amplitude"] for x in rows if x.get(key) == r[key])]


def _spreads(rows, key) -> dict:
    """max/min − 1 of the three profiles' max |v_t| over the manoeuvre, per value of `key`."""
    out = {}
    for v in sorted({r[key] for r in rows if key in r}):
        mx = [r["max_tip_deflection_move"] for r in rows if r.get(key) == v]
        out[v] = max(mx) / min(mx) - 1
    return out
