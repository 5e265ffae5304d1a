"""`python -m flexlink_gym.optimal [frontier|objective]` and the check of the objective's optimum
against the frontier.
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any, Mapping, Sequence

from .min_cost import StageCost, _task_kwargs, env_stage_cost, min_cost
from .time_optimal import frontier, time_optimal_duration


#: manoeuvres on which the objective's optimum is checked (θ0, target) [rad]
CHECK_MANOEUVRES = {"paper_manoeuvre": (0.0, 0.5), "reverse": (0.5, 0.0), "large_up": (-0.3, 0.5)}


def optimum_properties(stage_cost: StageCost | None = None, weights=None, manoeuvres=None,
                       env_kwargs: Mapping[str, Any] | None = None, cache: bool | str | os.PathLike = True) -> dict:
    """For each manoeuvre {name: (θ0, target)}: the `min_cost` optimum of the stage cost (default:
    the env's reward) and its settling time, peak |v_t|, torque variation, residual vibration and
    time-optimal ratio (the duration of `time_optimal` at its own peak, from the cached frontier)."""
    from .. import metrics

    kw = _task_kwargs(env_kwargs)
    t = env_stage_cost(kw)[2]
    out = {}
    for name, (theta0, target) in (manoeuvres or CHECK_MANOEUVRES).items():
        plan = min_cost(None, theta0, target, kw, stage_cost, weights)
        m = metrics.episode_metrics(plan.t, plan.states[:, 0], plan.tip_deflection, plan.static_tip_deflection,
                                    plan.torques, target, theta0, initial_torque=plan.initial_torque)
        t0 = time.perf_counter()
        duration = time_optimal_duration(t.params, theta0, target, t.max_torque, m["max_tip_deflection"],
                                         t.control_dt, t.sim_dt, cache=cache)
        out[name] = {"return": plan.ret, "settling_time": m["settling_time"],
                     "max_tip_deflection": m["max_tip_deflection"], "torque_variation": m["torque_variation"],
                     "residual_tip_amplitude": m["residual_tip_amplitude"], "time_optimal_duration": duration,
                     "time_optimal_ratio": metrics.time_optimal_ratio(m["settling_time"], duration),
                     "min_cost_solve_s": plan.solve_time, "time_optimal_solve_s": time.perf_counter() - t0}
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m flexlink_gym.optimal [frontier|objective]`: print the paper manoeuvre's
    time-optimal frontier, or the min-cost optimum of FlexLink-v0's reward on the check manoeuvres,
    against the frontier."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m flexlink_gym.optimal", description=main.__doc__)
    ap.add_argument("what", choices=("frontier", "objective"), nargs="?", default="objective")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    if args.what == "frontier":
        front = frontier()
        for r in front.rows():
            b = "none" if r["bound_m"] is None else f"{1e3 * r['bound_m']:.0f} mm"
            print(f"bound {b:>7}: {r['duration_s']:.3f} s (peak {1e3 * r['peak_tip_deflection_m']:.1f} mm, "
                  f"solve {r['solve_time_s']:.1f} s{', cached' if r['cached'] else ''})")
        return 0
    for name, r in optimum_properties().items():
        st = "never" if r["settling_time"] is None else f"{r['settling_time']:.3f} s"
        ratio = "-" if r["time_optimal_ratio"] is None else f"{r['time_optimal_ratio']:.3f}"
        print(f"{name:>16}: settles {st}, ratio {ratio} (frontier {r['time_optimal_duration']:.3f} s at its peak), "
              f"peak {1e3 * r['max_tip_deflection']:.1f} mm, TV {r['torque_variation']:.0f} N·m, "
              f"residual {1e3 * r['residual_tip_amplitude']:.3f} mm, return {r['return']:.2f}")
    return 0
