"""The classical payload baselines (lqi, adaptive_lqr, oracle_lqr) against the nominal LQR: tuning and table.

    python -m agents.payload_report            # the table (about 10 s on one core)
    python -m agents.payload_report --tune     # redo the tuning that chose the defaults (about 3 min)
    python -m agents.payload_report --json out/payload.json
    python -m agents.payload_report --policy runs/payload_s0   # a trained run's policy as the row `ppo`
    python -m agents.payload_report --on-estimate runs/payload_s0   # the run from the sensors (rows ppo_kf*)
    python -m agents.payload_report --tune-filter RUN [RUN ...]    # the identifying filter's damping (tuning set)

**Report.** Each controller runs one deterministic 1 s episode of FlexLink-v0 per point through
`agents.evaluate.rollout` (the evaluation's own loop: `gym.make("FlexLink-v0", params=...)`,
`reset(options={"theta0", "target"})`, metrics by `flexlink_gym.metrics` with the holding torque
at θ0), on the robustness grid (paper manoeuvre, payload_ratio ∈ {0, 0.15, 0.3, 0.45} ×
damping ∈ {0, 0.01, 0.03}, payload = ratio × 1.445 kg) and on held-out points the tuning never
saw (payload ratios 0.2 and 0.5 at ξ = 0.02, on the paper manoeuvre and the two
HELDOUT_MANOEUVRES). `adaptive_lqr` also reports `estimate_time`: the time [s] after which its
payload estimate stays within 10 % of the true payload (`payload_control.convergence_time`).

**A learned policy** (`--policy RUN`, optionally `--model-file last_model.zip`): `load_policy(RUN)`
runs the same episodes as the row `ppo`, through the same loop (its memory, if any, threaded by
SB3's state and episode_start), in the run's own env kwargs with randomisation off and the
point's plant. `comparison` then counts the points where it is ahead of `lqi` and of
`adaptive_lqr` on both settling time and residual, and those meeting the payload targets
(settles, final error ≤ 2 mrad, residual ≤ 1 mm, max tip ≤ 150 mm, torque variation ≤ 300 N·m;
with `--limits` also settling ≤ 1.5× and cost ≤ 1.3× the point's own limits).

**A full-state run from the sensors** (`--on-estimate RUN`, e.g. agents/pretrained_payload): the run is fed
a Kalman estimate of the state from the default sensors (`agents.baselines.EstimatedStatePolicy`,
certainty equivalence) on the same points, in five rows. `ppo_kf` identifies the payload from the
root strain of the episode's first observation, the link at rest, refines it with every later reading,
in motion as at rest (recursive prediction-error identification), and runs a bank of Kalman filters of
that plant at the damping ratios FILTER_BANK, weighed by the likelihood of their innovations
(`flexlink_gym.estimation.PayloadIdentifyingFilter` with `damping_ratios` and `refine_payload`). Each row that
identifies the payload reports its payload at the end (`final_estimate` [kg]) and, in the JSON, the RMS error of
its state estimate against the true state, per component (`estimate_rms_error`).
`ppo_kf_once` is the same without the refinement: the payload of the first reading throughout.
`ppo_kf_fixed` refines the payload too but runs the one filter of that plant with ξ = FILTER_DAMPING.
`ppo_kf_nominal` runs `lqg`'s filter of the
nominal link. `ppo_kf_true` runs the filter of the point's true plant: it knows the payload and the
damping, so it is a reference, never the row to beat.

**The limits of each point's plant** (`--limits`, on the grid and at the held-out points), as the
evaluation solves them (`agents.evaluate.suite.add_plant_limits`): that plant's `min_cost` optimum
of the point's manoeuvre (FlexLink-v0's default reward, disk-cached) gives every controller its
`cost_ratio` (−return over −the optimum's return), and the plant's frontier its
`time_optimal_ratio` (settling time over the plant's time-optimal duration at the run's own peak
|v_t|, `optimal.time_optimal_ratio`).

**Tuning** (`tune`): on its own set, payload ratios {0.1, 0.25, 0.4} × ξ ∈ {0, 0.02} × the paper
and `large_up` manoeuvres (none of them a report point), stepped by `LinkSimulator.rollout`.
Score: the mean settling time (2 s for a run that never settles) subject to a torque variation
≤ 300 N·m and a closed loop stable through the 5 ms hold; ties (within the 5 ms control step)
go to the smoother law (lower max torque variation, to 10 N·m). In turn:

1. the LQR weights of the payload designs (on the oracle design, so that the weights are judged
   without estimation error): angle_scale × tip_scale × rate_scale × tip_rate_scale;
2. the LQI on the nominal link: its own LQR weights (every stable point of the same grid) ×
   integral_scale × integral_band (its best weights are not the oracle's: the integral needs a
   loop that tolerates the payload it does not know);
3. the estimator: forgetting ∈ {0.9, 0.95, 0.98} (below 1, so that a payload change within an
   episode is tracked) × initial_std; ties (to the 5 ms control step) go to the shorter mean
   estimate_time, then to the longer memory (the less noise-sensitive estimate).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from flexlink_gym import FlexibleLink, LinkParams
from flexlink_gym.defaults import CONTROL_DT
from flexlink_gym.lqr import LQRController, LQRWeights
from flexlink_gym.manoeuvres import EVALUATION_MANOEUVRES, HELDOUT_MANOEUVRES, PAPER_MANOEUVRE, Manoeuvre
from flexlink_gym.metrics import trajectory_metrics
from flexlink_gym.payload_control import (LQI_WEIGHTS, PAYLOAD_LQR_WEIGHTS, AdaptiveLQRController, LQIController,
                                          LQISettings, RLSSettings, convergence_time, feedback)

from .baselines import AdaptiveLQRPolicy, EstimatedStatePolicy, LQIPolicy, LQRPolicy, OracleLQRPolicy, damping_bank
from .rollout import rollout
from .evaluate.suite import DAMPING_RATIOS as GRID_DAMPING_RATIOS
from .evaluate.suite import FINAL_ERROR_TARGET, RESIDUAL_TARGET
from .evaluate.suite import PAYLOAD_RATIOS as GRID_PAYLOAD_RATIOS
from .evaluate.suite import payload_plant
from .run_files import write_json
from .sensor_report import EstimateRecorder, SensorRun

CONTROLLERS = ("lqr", "lqi", "adaptive_lqr", "oracle_lqr")
HELDOUT_PAYLOAD_RATIOS = (0.2, 0.5)
HELDOUT_DAMPING = 0.02
TUNING_PAYLOAD_RATIOS = (0.1, 0.25, 0.4)
TUNING_DAMPING_RATIOS = (0.0, 0.02)
TUNING_MANOEUVRES = (PAPER_MANOEUVRE, EVALUATION_MANOEUVRES["large_up"])
TABLE_METRICS = ("final_angle_error", "residual_tip_amplitude", "settling_time", "max_tip_deflection",
                 "torque_variation")
NEVER = 2.0  # [s] the settling time scored for a run that never settles
MAX_TORQUE_VARIATION = 300.0  # [N·m] the tuning's constraint (a payload target of the learned row too)
#: the damping ratio `ppo_kf_fixed`'s identifying filter assumes: the middle of the payload config's range 0 .. 0.03
#: (on the tuning set, `--tune-filter`, 0 and 0.02 meet more cases and the bank more than any one value: the README)
FILTER_DAMPING = 0.015
FILTER_DAMPINGS = (0.0, 0.005, 0.01, 0.015, 0.02, 0.03)  # the fixed candidates of `tune_filter_damping`
#: the damping ratios `ppo_kf`'s bank of filters weighs (`flexlink_gym.estimation.MultipleModelFilter`): the payload
#: config's range 0 .. 0.03, as `load_policy(run, sensors=...)` builds it for a run of that config
FILTER_BANK = damping_bank((0.0, 0.03))


def plant(ratio: float, damping: float) -> LinkParams:
    """The Table-1 link with a payload of `ratio` × its mass and damping ξ (the evaluation's plants)."""
    return payload_plant(LinkParams(), ratio, damping)


class _PayloadEstimateRecorder:
    """Passes predict() through and records the payload estimate (state[:, 0], or the filter state's with a pair)
    of each step."""

    def __init__(self, policy):
        self.policy, self.estimates = policy, []
        self.env_kwargs = getattr(policy, "env_kwargs", {})

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        action, state = self.policy.predict(obs, state, episode_start, deterministic)
        payload_state = state[0] if isinstance(state, tuple) else state
        self.estimates.append(float(np.asarray(payload_state)[0, 0]))
        return action, state


def identified(full_state, damping, refine_payload: bool = True) -> EstimatedStatePolicy:
    """`full_state` on the identifying filter: assuming ξ = `damping`, or weighing the ratios of `damping` (a tuple)
    by a bank of filters; the payload refined by every reading unless `refine_payload` is False."""
    if isinstance(damping, tuple):
        return EstimatedStatePolicy(full_state, params=plant(0.0, FILTER_DAMPING), identify_payload=True,
                                    damping_ratios=damping, refine_payload=refine_payload)
    return EstimatedStatePolicy(full_state, params=plant(0.0, damping), identify_payload=True,
                                refine_payload=refine_payload)


def estimated_rows(full_state) -> dict:
    """`--on-estimate`'s rows for a full-state policy: `ppo_kf` (the payload identified and refined by every reading,
    the damping weighed by the FILTER_BANK filters of that payload), `ppo_kf_once` (the same, the payload of the first
    reading throughout), `ppo_kf_fixed` (the payload identified and refined, ξ = FILTER_DAMPING assumed),
    `ppo_kf_nominal` (the nominal link's filter) and `ppo_kf_true` (a function of the point's plant: that plant's
    filter)."""
    return {"ppo_kf": identified(full_state, FILTER_BANK),
            "ppo_kf_once": identified(full_state, FILTER_BANK, refine_payload=False),
            "ppo_kf_fixed": identified(full_state, FILTER_DAMPING),
            "ppo_kf_nominal": EstimatedStatePolicy(full_state),
            "ppo_kf_true": lambda params: EstimatedStatePolicy(full_state, params=params)}


def tune_filter_damping(full_state_policies: list, dampings=(*FILTER_DAMPINGS, FILTER_BANK),
                        refine_payload: bool = True, true_state: bool = True, reset_seeds=(0,),
                        log=print) -> dict[float | tuple | None, list[int]]:
    """{assumed ξ, or a tuple of ratios for a bank: [cases meeting the settling, ≤ 2 mrad and ≤ 1 mm targets, one
    count per policy]} of the identifying filter (`identified`, with `refine_payload`) on the tuning set (TUNING_*:
    no report point), through `agents.rollout` at each of `reset_seeds` (the sensor noise draws); with
    `true_state`, under the key None the same counts of the policies on the true state."""
    out = {}
    for xi in ((None,) if true_state else ()) + tuple(dampings):
        counts = []
        for full_state in full_state_policies:
            policy = full_state if xi is None else identified(full_state, xi, refine_payload)
            met = 0
            for (params, _, man), seed in itertools.product(_tuning_cases(), reset_seeds):
                m = rollout(policy, man, getattr(policy, "env_kwargs", {}), params, seed=seed).metrics
                met += (m["settling_time"] is not None and m["final_angle_error"] <= FINAL_ERROR_TARGET
                        and m["residual_tip_amplitude"] <= RESIDUAL_TARGET)
            counts.append(met)
        out[xi] = counts
        n = len(counts) * len(list(_tuning_cases())) * len(reset_seeds)
        label = ("on the true state" if xi is None else f"a bank of filters at damping {xi}" if isinstance(xi, tuple)
                 else f"filter damping {xi}")
        label += "" if xi is None or refine_payload else ", the payload identified once"
        log(f"  {label}: {sum(counts)}/{n} cases meet the targets ({', '.join(map(str, counts))} by run)")
    return out


def evaluate_point(params: LinkParams, manoeuvre: Manoeuvre, policies: dict, learned: dict | None = None) -> dict:
    """{controller: metrics} of one plant and manoeuvre; `policies` holds the nominal lqr, lqi, adaptive_lqr;
    `learned` maps further names to policies of trained runs (`FlexLinkPolicy`), run in their own env kwargs,
    or to functions of the plant that return one. A row that identifies the payload also gets its `final_estimate`
    [kg], at the episode's last step, and `estimate_rms_error`: the RMS over the episode of its state estimate's
    error, one per component [θ, a_1..a_n, θ̇, ȧ_1..ȧ_n] (rad, m, rad/s, m/s; `sensor_report.SensorRun`)."""
    out = {}
    for name, policy in (learned or {}).items():
        if not hasattr(policy, "predict"):
            policy = policy(params)
        identifies = getattr(policy, "identify_payload", False)
        if identifies:
            recorder = EstimateRecorder(policy)
            policy = _PayloadEstimateRecorder(recorder)
        run = rollout(policy, manoeuvre, policy.env_kwargs, params)
        out[name] = dict(run.metrics)
        if identifies:
            out[name]["final_estimate"] = policy.estimates[-1]
            estimation = SensorRun(run, np.array(recorder.estimates)).metrics(FlexibleLink(params))
            out[name]["estimate_rms_error"] = estimation["estimate_rms_error"]
    for name in CONTROLLERS:
        policy = OracleLQRPolicy(params) if name == "oracle_lqr" else policies[name]
        if name == "adaptive_lqr":
            policy = _PayloadEstimateRecorder(policy)
        metrics = dict(rollout(policy, manoeuvre, {}, params).metrics)
        if name == "adaptive_lqr":
            metrics["estimate_time"] = convergence_time(policy.estimates, params.payload_mass, params.link_mass)
            metrics["final_estimate"] = policy.estimates[-1]
        out[name] = metrics
    return out


def report(learned: dict | None = None) -> dict:
    """The grid and the held-out points: {"grid": [...], "heldout": [...], "settings": {...}}; `learned`:
    {name: policy} of trained runs evaluated beside the baselines."""
    nominal = LinkParams()
    policies = {"lqr": LQRPolicy(nominal), "lqi": LQIPolicy(nominal), "adaptive_lqr": AdaptiveLQRPolicy(nominal)}
    grid = [{"payload_ratio": r, "damping_ratio": xi, "manoeuvre": "paper_manoeuvre",
             "controllers": evaluate_point(plant(r, xi), PAPER_MANOEUVRE, policies, learned)}
            for r in GRID_PAYLOAD_RATIOS for xi in GRID_DAMPING_RATIOS]
    heldout_moves = {"paper_manoeuvre": PAPER_MANOEUVRE, **HELDOUT_MANOEUVRES}
    heldout = [{"payload_ratio": r, "damping_ratio": HELDOUT_DAMPING, "manoeuvre": name,
                "controllers": evaluate_point(plant(r, HELDOUT_DAMPING), man, policies, learned)}
               for r in HELDOUT_PAYLOAD_RATIOS for name, man in heldout_moves.items()]
    settings = {"weights": asdict(PAYLOAD_LQR_WEIGHTS), "lqi_weights": asdict(LQI_WEIGHTS), "lqi": asdict(LQISettings()),
                "rls": asdict(RLSSettings())}
    return {"grid": grid, "heldout": heldout, "settings": settings}


def add_limits(points: list[dict], log=print) -> None:
    """Each point's `limits` (time_optimal_duration [s], time_optimal_peak [m], min_cost_return) and each
    controller's `cost_ratio` and `time_optimal_ratio`, on that point's plant and manoeuvre: the
    evaluation's own limits (`agents.evaluate.suite.add_plant_limits`, FlexLink-v0's default reward;
    solves are disk-cached)."""
    import time

    from .evaluate.suite import ALL_MANOEUVRES, PlantCase, add_plant_limits

    cases = [PlantCase(ALL_MANOEUVRES[p["manoeuvre"]], plant(p["payload_ratio"], p["damping_ratio"]), p["controllers"],
                       p.setdefault("limits", {})) for p in points]
    start = time.time()
    add_plant_limits(cases, {})
    log(f"  the limits of {len(points)} plants ({time.time() - start:.0f} s)")


def limits_table(points: list[dict]) -> str:
    """Per point: the plant's min_cost return, then each controller's cost ratio / time-optimal ratio."""
    names = list(points[0]["controllers"])
    lines = ["| manoeuvre | m_p/m | ξ | min_cost return | " + " | ".join(names) + " |",
             "|---" * (len(names) + 4) + "|"]
    for p in points:
        ms = [p["controllers"][n] for n in names]
        cells = [f"{_fmt(m.get('cost_ratio'))} / {_fmt(m.get('time_optimal_ratio'))}" for m in ms]
        lines.append(f"| {p['manoeuvre']} | {p['payload_ratio']} | {p['damping_ratio']} | "
                     f"{p['limits']['min_cost_return']:.2f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _fmt(value, scale: float = 1.0, digits: int = 2) -> str:
    return "never" if value is None else f"{value * scale:.{digits}f}"


def table(points: list[dict]) -> str:
    lines = ["| manoeuvre | m_p/m | ξ | controller | final error [mrad] | residual [mm] | settling [s] | "
             "max tip [mm] | torque variation [N·m] | estimate within 10 % [s] | "
             "payload estimate error at the end [g] |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in points:
        true_payload = plant(p["payload_ratio"], p["damping_ratio"]).payload_mass  # [kg]
        for name, m in p["controllers"].items():
            est = _fmt(m["estimate_time"], 1, 3) if "estimate_time" in m else ""
            est += " | " + (f"{1e3 * (m['final_estimate'] - true_payload):+.1f}" if "final_estimate" in m else "")
            lines.append(f"| {p['manoeuvre']} | {p['payload_ratio']} | {p['damping_ratio']} | {name} | "
                         f"{_fmt(m['final_angle_error'], 1e3)} | {_fmt(m['residual_tip_amplitude'], 1e3)} | "
                         f"{_fmt(m['settling_time'], 1, 3)} | {_fmt(m['max_tip_deflection'], 1e3, 1)} | "
                         f"{_fmt(m['torque_variation'], 1, 0)} | {est} |")
    return "\n".join(lines)


def summary(points: list[dict]) -> str:
    """Per controller: points settled, and those meeting the final-error and residual targets."""
    lines = [f"| controller | settled | {TARGET_LABELS['final_angle_error']} | "
             f"{TARGET_LABELS['residual_tip_amplitude']} | all three |", "|---|---|---|---|---|"]
    for name in points[0]["controllers"]:
        ms = [p["controllers"][name] for p in points]
        settled = [m["settling_time"] is not None for m in ms]
        final = [m["final_angle_error"] <= FINAL_ERROR_TARGET for m in ms]
        resid = [m["residual_tip_amplitude"] <= RESIDUAL_TARGET for m in ms]
        both = [a and b and c for a, b, c in zip(settled, final, resid)]
        lines.append(f"| {name} | {sum(settled)}/{len(ms)} | {sum(final)}/{len(ms)} | {sum(resid)}/{len(ms)} | "
                     f"{sum(both)}/{len(ms)} |")
    return "\n".join(lines)


#: the payload targets of a learned controller at every point: metric -> bound (settling: it settles)
PAYLOAD_TARGETS = {"final_angle_error": FINAL_ERROR_TARGET, "residual_tip_amplitude": RESIDUAL_TARGET,
                   "max_tip_deflection": 0.150, "torque_variation": MAX_TORQUE_VARIATION}
#: the targets against each point's own limits (`add_limits`): settling ÷ frontier, cost ÷ optimum; None misses
RATIO_TARGETS = {"time_optimal_ratio": 1.5, "cost_ratio": 1.3}
#: the table headers of the targets, written from their bounds
TARGET_LABELS = {
    "final_angle_error": f"final ≤ {FINAL_ERROR_TARGET * 1e3:g} mrad",
    "residual_tip_amplitude": f"residual ≤ {RESIDUAL_TARGET * 1e3:g} mm",
    "max_tip_deflection": f"max tip ≤ {PAYLOAD_TARGETS['max_tip_deflection'] * 1e3:g} mm",
    "torque_variation": f"torque variation ≤ {PAYLOAD_TARGETS['torque_variation']:g} N·m",
    "time_optimal_ratio": f"settling ≤ {RATIO_TARGETS['time_optimal_ratio']:g}× the frontier",
    "cost_ratio": f"cost ≤ {RATIO_TARGETS['cost_ratio']:g}× the optimum",
}


def comparison(points: list[dict], name: str, rivals=("lqi", "adaptive_lqr")) -> str:
    """For controller `name`: the points where it beats every rival on both settling time (an unsettled
    rival is beaten by any settled run) and residual, and the points meeting each payload target; with
    the points' limits (`add_limits`) also those meeting `RATIO_TARGETS` (settling ÷ frontier, cost ÷ optimum)."""
    ratios = RATIO_TARGETS if all("cost_ratio" in p["controllers"][name] for p in points) else {}
    ahead, met = 0, {key: 0 for key in ("settles", *PAYLOAD_TARGETS, *ratios)}
    for p in points:
        m = p["controllers"][name]
        settle = NEVER if m["settling_time"] is None else m["settling_time"]
        wins = True
        for rival in rivals:
            r = p["controllers"][rival]
            rival_settle = NEVER if r["settling_time"] is None else r["settling_time"]
            wins &= settle < rival_settle and m["residual_tip_amplitude"] < r["residual_tip_amplitude"]
        ahead += bool(wins)
        met["settles"] += m["settling_time"] is not None
        for key, bound in PAYLOAD_TARGETS.items():
            met[key] += m[key] <= bound
        for key, bound in ratios.items():
            met[key] += m.get(key) is not None and m[key] <= bound
    n = len(points)
    keys = (*PAYLOAD_TARGETS, *ratios)
    head = (f"| {name} | ahead of {' and '.join(rivals)} (settling and residual) | settles | "
            + "".join(f"{TARGET_LABELS[k]} | " for k in keys).rstrip())
    return "\n".join([head, "|---" * (len(keys) + 3) + "|",
                      f"| points | {ahead}/{n} | {met['settles']}/{n} | " + " | ".join(f"{met[k]}/{n}" for k in keys)
                      + " |"])


# ---------------------------------------------------------------------------------------------
# tuning


def _tuning_cases():
    for r, xi, man in itertools.product(TUNING_PAYLOAD_RATIOS, TUNING_DAMPING_RATIOS, TUNING_MANOEUVRES):
        params = plant(r, xi)
        yield params, FlexibleLink(params), man


def _score(make_law, cases) -> tuple[float, float, float]:
    """(mean settling time [s] with NEVER for unsettled runs, max torque variation [N·m], mean estimate time [s])."""
    settle, variation, estimate = [], [], []
    for params, link, man in cases:
        trace: list = []
        law = make_law(params, man.target, trace)
        traj = link.rollout(law, man.horizon, CONTROL_DT, 0.001, theta0=man.theta0)
        m = trajectory_metrics(traj, man.target, man.theta0, residual_window=man.residual_window,
                               initial_torque=link.holding_torque(man.theta0))
        settle.append(NEVER if m["settling_time"] is None else m["settling_time"])
        variation.append(m["torque_variation"])
        if trace:
            t = convergence_time([row[0] for row in trace], params.payload_mass, params.link_mass)
            estimate.append(NEVER if t is None else t)
    return float(np.mean(settle)), float(np.max(variation)), float(np.mean(estimate)) if estimate else 0.0


def _best(candidates: dict, cases, log, name: str, tie=lambda key: 0.0):
    """The candidate key of the lowest score: mean settling, then estimate time (both to the control
    step, so that differences below 5 ms count as ties), then max torque variation (to 10 N·m: the
    smoother law), then tie(key)."""
    scored = []
    for key, make_law in candidates.items():
        if make_law is None:
            log(f"  {name} {key}: unstable through the hold")
            continue
        s, tv, est = _score(make_law, cases)
        log(f"  {name} {key}: mean settling {s:.3f} s, max torque variation {tv:.0f} N·m"
            + (f", mean estimate time {est:.3f} s" if name == "rls" else ""))
        if tv <= MAX_TORQUE_VARIATION:
            scored.append((round(s / CONTROL_DT), round(est / CONTROL_DT), round(tv / 10.0), tie(key), key))
    if not scored:
        raise RuntimeError(f"no {name} candidate meets torque variation <= {MAX_TORQUE_VARIATION} N·m")
    return min(scored)[-1]


def tune(log=print) -> dict:
    """Redo the tuning of the module docstring; returns the chosen weights and settings."""
    cases = list(_tuning_cases())
    nominal = LinkParams()

    def oracle(weights):
        def make(params, target, trace):
            ctrl = LQRController(params, target, weights, sample_time=CONTROL_DT)
            return lambda k, x: float(ctrl(x))
        return make

    weight_keys = [key for key in itertools.product((0.1, 0.2, 0.3), (0.02, 0.05), (1.5, 3.0), (1.0, 3.0))
                   if LQRController(nominal, 0.5, LQRWeights(*key), sample_time=CONTROL_DT)
                   .discrete_spectral_radius(CONTROL_DT) < 1]
    log("1. LQR weights (angle_scale, tip_scale, rate_scale, tip_rate_scale), oracle design:")
    best_w = _best({key: oracle(LQRWeights(*key)) for key in weight_keys}, cases, log, "weights")
    weights = LQRWeights(*best_w)

    def lqi(lqi_weights, settings):
        return lambda params, target, trace: feedback(LQIController(nominal, target, lqi_weights, settings))

    log("2. LQI (weights, integral_scale [rad·s], integral_band [rad]), nominal design:")
    lqi_grid = {(w, s, b): lqi(LQRWeights(*w), LQISettings(s, b))
                for w, s, b in itertools.product(weight_keys, (0.03, 0.05, 0.1), (0.1, 0.5))}
    best_i = _best(lqi_grid, cases, log, "lqi")

    controllers: dict = {}

    def adaptive(settings):
        def make(params, target, trace):
            key = (settings, target)
            if key not in controllers:
                controllers[key] = AdaptiveLQRController(nominal, target, weights, settings)
            return feedback(controllers[key], trace)
        return make

    log("3. estimator (forgetting, initial_std [kg]):")
    rls_grid = {(f, s): adaptive(RLSSettings(forgetting=f, initial_std=s))
                for f, s in itertools.product((0.9, 0.95, 0.98), (0.1, 0.5))}
    best_r = _best(rls_grid, cases, log, "rls", tie=lambda key: -key[0])  # on a tie the longer memory (less noise)
    chosen = {"weights": dict(zip(("angle_scale", "tip_scale", "rate_scale", "tip_rate_scale"), best_w)),
              "lqi": {"weights": dict(zip(("angle_scale", "tip_scale", "rate_scale", "tip_rate_scale"), best_i[0])),
                      "integral_scale": best_i[1], "integral_band": best_i[2]},
              "rls": {"forgetting": best_r[0], "initial_std": best_r[1]}}
    log(f"chosen: {json.dumps(chosen)}")
    return chosen


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agents.payload_report", description=__doc__.split("\n\n")[0])
    parser.add_argument("--tune", action="store_true", help="redo the tuning that chose the defaults")
    parser.add_argument("--json", type=Path, default=None, help="also write the report as JSON to this file")
    parser.add_argument("--policy", default=None, metavar="RUN",
                        help="a training run directory: its policy joins the table as the row ppo")
    parser.add_argument("--model-file", default=None,
                        help="with --policy: another model of the run (last_model.zip, best_model.zip, ...)")
    parser.add_argument("--on-estimate", default=None, metavar="RUN",
                        help="a full-state run fed a Kalman estimate from the default sensors: rows ppo_kf (the payload "
                             "identified from the strain at rest and refined by every reading, the damping weighed "
                             "by a bank of filters), ppo_kf_once (the payload of the first reading only), ppo_kf_fixed "
                             "(the damping assumed), ppo_kf_nominal (the nominal link's filter) and ppo_kf_true (a "
                             "filter of the true plant, a reference)")
    parser.add_argument("--tune-filter", nargs="+", default=None, metavar="RUN",
                        help="compare the identifying filter's damping (each fixed candidate and the bank, the payload "
                             "refined; then the bank with the payload identified once) on the tuning set over "
                             "these full-state runs")
    parser.add_argument("--reset-seeds", nargs="+", type=int, default=None, metavar="SEED",
                        help="with --tune-filter: the reset seeds (sensor noise draws) of each tuning case (default 0)")
    parser.add_argument("--limits", action="store_true",
                        help="solve each grid and held-out plant's min_cost optimum and frontier: every row's cost "
                             "ratio and time-optimal ratio, and the learned rows' counts within "
                             f"{RATIO_TARGETS['time_optimal_ratio']:g}x the frontier and "
                             f"{RATIO_TARGETS['cost_ratio']:g}x the cost")
    args = parser.parse_args(argv)
    learned = {}
    if args.policy is not None:
        from .policy import load_policy

        try:
            learned["ppo"] = load_policy(args.policy, model_file=args.model_file)
        except ValueError as exc:
            parser.error(f"--policy {args.policy}: {exc}")
    elif args.model_file is not None:
        parser.error(f"--model-file={args.model_file!r} is invalid without --policy")
    if args.on_estimate is not None:
        from .policy import load_policy

        try:
            full_state = load_policy(args.on_estimate, sensors={}).policy
        except ValueError as exc:
            parser.error(f"--on-estimate {args.on_estimate}: {exc}")
        learned.update(estimated_rows(full_state))
    if args.json is not None and not (args.json.parent.is_dir() or not args.json.parent.exists()):
        parser.error(f"--json {args.json}: its folder is not a directory")
    if args.reset_seeds is not None and (args.tune_filter is None or min(args.reset_seeds) < 0):
        parser.error(f"--reset-seeds={args.reset_seeds} is invalid: expected seeds >= 0, with --tune-filter")
    if args.tune:
        tune()
        return 0
    if args.tune_filter is not None:
        reset_seeds = tuple(args.reset_seeds or (0,))
        from .policy import load_policy

        try:
            runs = [load_policy(run, sensors={}).policy for run in args.tune_filter]
        except ValueError as exc:
            parser.error(f"--tune-filter: {exc}")
        tune_filter_damping(runs, reset_seeds=reset_seeds)
        tune_filter_damping(runs, dampings=(FILTER_BANK,), refine_payload=False, true_state=False,
                            reset_seeds=reset_seeds)
        return 0
    result = report(learned)
    print(f"settings: {json.dumps(result['settings'])}\n")
    print("Robustness grid (paper manoeuvre, 1 s episodes):\n")
    print(table(result["grid"]))
    print("\n" + summary(result["grid"]) + "\n")
    print("Held-out points (never seen by the tuning):\n")
    print(table(result["heldout"]))
    print("\n" + summary(result["heldout"]))
    if args.limits:
        for points, title in ((result["grid"], "grid plant"), (result["heldout"], "held-out point")):
            print(f"\nThe limits of each {title} (cost ratio / time-optimal ratio):\n")
            add_limits(points)
            print("\n" + limits_table(points))
    for name in learned:
        print(f"\n{name} on the grid:\n\n{comparison(result['grid'], name)}")
        print(f"\n{name} on the held-out points:\n\n{comparison(result['heldout'], name)}")
    if args.json is not None:
        write_json(args.json, result, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
