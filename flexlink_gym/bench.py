"""Step-rate benchmark of FlexLink-v0 against Gymnasium's own envs, measured in the same run.

    python -m flexlink_gym.bench [--seconds 0.5] [--repeats 5] [--no-threads]
    python -m flexlink_gym.bench --optimal [--workers N] [--compiled-only]
    python -m flexlink_gym.bench --estimation [--repeats 5]

Rows:

- single env, all through `gym.make` (so with the same TimeLimit/OrderEnforcing/checker
  wrappers): FlexLink-v0 against CartPole-v1 and Pendulum-v1; env-steps/s;
- vector env at N = 1, 64, 1024: FlexLink-v0's native `FlexLinkVectorEnv` (through
  `gym.make_vec`) against Gymnasium's `CartPoleVectorEnv`; env-steps/s = N × vector steps/s.

- sensors: FlexLink-v0 with `observation="sensors"` (and with the accelerometer) against the
  state observation, single env and vector env at N = 1024, interleaved windows; target ≥ 0.8;
- threads, at N = 1024: `FlexLinkVectorEnv` with the core's kernel choice left to its
  dispatcher ("auto", the default), forced serial and forced multi-threaded, each with and without
  a competing busy process (a CPU-bound Python loop started by the bench, bounded in time and
  stopped when the section ends) against `CartPoleVectorEnv` under the same condition; the windows
  of the variants are interleaved so that they see the same machine.

Every env is driven by pre-drawn uniform random actions (a random policy, as in early
training), cycled, and resets when an episode ends. Each figure is the best of `--repeats`
timed windows of about `--seconds` each (the machine is shared and noisy). Targets:
single ≥ 0.5 × CartPole-v1; vector at N = 1024 ≥ 0.25 × CartPoleVectorEnv.

`--optimal` times `flexlink_gym.optimal` instead, the reference and the fast solve side by side in
one run, every solve cold (a fresh cache directory each): `min_cost` on the three check
manoeuvres and two payload plants (hessian="exact" with serial starts, as before, against
hessian="objective" through `min_cost_many` with the starts in parallel), the unconstrained and
one bounded time-optimal move and a whole frontier (search="bisect" with the exact Hessian, the
solves of earlier versions, against the defaults "descend" and "objective"), and the warm start's
48-plan batch (measured fast, estimated for the reference from its start times). It prints the
returns and durations beside the timings, so that a reader sees where they match.
`--estimation` times the state estimators of `flexlink_gym.estimation`, one filter step (`update`
then `estimate`, one row) each, replaying the readings and torques of one recorded episode: the
paper manoeuvre of the 0.3-ratio payload plant (ξ 0.01) under its own LQR on the true state, the
default sensors. Rows: `lqg`'s filter of that plant, and the identifying filter (payload unknown)
with one assumed damping or a bank of four, the payload identified once or refined by every
reading; the last row is the refined bank with its gains built ahead (`prepare`) over the
training range of the payload policy. Each row gives the mean and the worst step of the replays
after the first (the filters cached), the worst step of the first replay (cold: gains built as
the estimate moves), the mean against a Pendulum-v1 step (`gym.make`) timed in the same run,
and the mean as a share of the 5 ms control step, a lab's budget for the whole controller.
`--optimal --compiled-only` prints instead `min_cost` uncompiled (the reference) against
`min_cost(compiled=True)` on the check manoeuvres and two payload plants, all served by ONE
compiled library, whose one-time compile is timed on its own row; each row lists every start's
return, so that it shows which start wins and by how much.
"""

from __future__ import annotations

import argparse
import contextlib
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np

import flexlink_gym  # noqa: F401  (registers FlexLink-v0)
from flexlink_gym.physics import core

TARGET_SINGLE = 0.5  # FlexLink-v0 / CartPole-v1
TARGET_VECTOR = 0.25  # FlexLinkVectorEnv / CartPoleVectorEnv at N = 1024
SIZES = (1, 64, 1024)
THREADS_N = 1024
KERNEL_MODES = ("auto", "serial", "parallel")  # core.DISPATCH.mode for the threads section


def _actions(space: gym.Space, count: int, seed: int = 0) -> list:
    space.seed(seed)
    return [space.sample() for _ in range(count)]


def single_rate(env: gym.Env, seconds: float, repeats: int) -> float:
    """Best env-steps/s of a single env over `repeats` windows."""
    env.reset(seed=0)
    actions = _actions(env.action_space, 1000)
    best, k = 0.0, 0
    for _ in range(repeats):
        steps, start = 0, time.perf_counter()
        while True:
            for _ in range(500):
                _, _, terminated, truncated, _ = env.step(actions[k % 1000])
                k += 1
                if terminated or truncated:
                    env.reset()
            steps += 500
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                break
        best = max(best, steps / elapsed)
    env.close()
    return best


class _VectorWindow:
    """Timed windows of a vector env driven by cycled random actions (it autoresets by itself)."""

    def __init__(self, envs: gym.vector.VectorEnv) -> None:
        self.envs = envs
        envs.reset(seed=0)
        self.actions = _actions(envs.action_space, 64)
        self.k = 0
        self.chunk = max(5, 5000 // envs.num_envs)

    def __call__(self, seconds: float) -> float:
        """env-steps/s (num_envs × steps/s) over one window of about `seconds`."""
        steps, start = 0, time.perf_counter()
        while True:
            for _ in range(self.chunk):
                self.envs.step(self.actions[self.k % 64])
                self.k += 1
            steps += self.chunk
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                return steps * self.envs.num_envs / elapsed


def vector_rate(envs: gym.vector.VectorEnv, seconds: float, repeats: int) -> float:
    """Best env-steps/s (num_envs × steps/s) of a vector env over `repeats` windows."""
    window = _VectorWindow(envs)
    best = max(window(seconds) for _ in range(repeats))
    envs.close()
    return best


@contextlib.contextmanager
def busy_process(limit: float):
    """A competing CPU-bound process for the duration of the block; it also ends by itself after
    `limit` seconds, so that it cannot outlive the bench."""
    code = f"import time\nend = time.monotonic() + {float(limit)!r}\nwhile time.monotonic() < end:\n    pass\n"
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL)
    try:
        time.sleep(0.2)  # let it start and take a core
        yield proc
    finally:
        proc.kill()
        proc.wait()


def threads_rates(seconds: float, repeats: int, n: int = THREADS_N) -> dict:
    """env-steps/s at N = n for each kernel mode and CartPoleVectorEnv, idle and under a busy process.

    The variants' windows are interleaved (round-robin) and the best window of each is kept.
    """
    from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

    flex = gym.make_vec("FlexLink-v0", num_envs=n)
    windows = {"CartPoleVectorEnv": _VectorWindow(CartPoleVectorEnv(num_envs=n)), "flex": _VectorWindow(flex)}
    out = {}
    before = core.DISPATCH.mode
    try:
        for condition in ("idle", "loaded"):
            load = busy_process(10.0 + 2.0 * repeats * (len(KERNEL_MODES) + 1) * seconds) \
                if condition == "loaded" else contextlib.nullcontext()
            best = dict.fromkeys(("CartPoleVectorEnv",) + KERNEL_MODES, 0.0)
            probes = core.DISPATCH.probe_count
            with load:
                for mode in KERNEL_MODES:  # warm-up of each kernel under this condition
                    core.DISPATCH.mode = mode
                    windows["flex"](0.05)
                for _ in range(repeats):
                    best["CartPoleVectorEnv"] = max(best["CartPoleVectorEnv"], windows["CartPoleVectorEnv"](seconds))
                    for mode in KERNEL_MODES:
                        core.DISPATCH.mode = mode
                        best[mode] = max(best[mode], windows["flex"](seconds))
            core.DISPATCH.mode = "auto"
            best["auto choice"] = "/".join(sorted({name for (shape, _), name in core.DISPATCH.choices().items()
                                                   if shape[0] == n})) or "?"
            best["probes"] = core.DISPATCH.probe_count - probes
            out[condition] = best
    finally:
        core.DISPATCH.mode = before
        for w in windows.values():
            w.envs.close()
    return out


def run(seconds: float = 0.5, repeats: int = 5, threads: bool = True) -> dict:
    from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

    # warm-up: numba kernels load from the cache (or compile) outside the timed windows
    single_rate(gym.make("FlexLink-v0"), 0.05, 1)
    vector_rate(gym.make_vec("FlexLink-v0", num_envs=1024), 0.05, 1)
    out = {"single": {}, "vector": {}}
    for env_id in ("FlexLink-v0", "CartPole-v1", "Pendulum-v1"):
        out["single"][env_id] = single_rate(gym.make(env_id), seconds, repeats)
    for n in SIZES:
        out["vector"][n] = {
            "FlexLink-v0": vector_rate(gym.make_vec("FlexLink-v0", num_envs=n), seconds, repeats),
            "CartPoleVectorEnv": vector_rate(CartPoleVectorEnv(num_envs=n), seconds, repeats),
        }
    out["sensors"] = sensor_rates(seconds, repeats)
    if threads:
        out["threads"] = threads_rates(seconds, repeats)
    return out


#: the sensor observation against the state one: {case: env kwargs}
SENSOR_CASES = {"state": {}, "sensors": {"observation": "sensors"},
                "sensors+accelerometer": {"observation": "sensors", "sensors": {"accelerometer": True}}}
SENSOR_N = 1024
TARGET_SENSORS = 0.8  # sensor env / state env, single and vector


def sensor_rates(seconds: float = 0.5, repeats: int = 5, n: int = SENSOR_N) -> dict[str, dict[str, float]]:
    """env-steps/s of SENSOR_CASES, {"single": {case: rate}, "vector": {case: rate}} (vector at N = n),
    the windows of the cases interleaved (each sees the same machine), the best of `repeats` kept."""
    make_single = lambda kw: gym.make("FlexLink-v0", **kw)  # noqa: E731
    make_vector = lambda kw: gym.make_vec("FlexLink-v0", num_envs=n, **kw)  # noqa: E731
    out: dict[str, dict[str, float]] = {}
    for form, make, rate in (("single", make_single, single_rate), ("vector", make_vector, vector_rate)):
        for kw in SENSOR_CASES.values():  # warm-up: numba kernels load outside the timed windows
            rate(make(kw), 0.05, 1)
        best = dict.fromkeys(SENSOR_CASES, 0.0)
        for _ in range(repeats):
            for case, kw in SENSOR_CASES.items():
                best[case] = max(best[case], rate(make(kw), seconds, 1))
        out[form] = best
    return out


def sensor_table(rates: dict, n: int = SENSOR_N) -> str:
    lines = ["| env | " + " | ".join(f"{c} env-steps/s | / state" for c in SENSOR_CASES) + " | target |",
             "|---|" + "---:|---:|" * len(SENSOR_CASES) + "---:|"]
    for form, row in rates.items():
        label = "single (gym.make)" if form == "single" else f"vector N={n}"
        lines.append(f"| {label} | " + " | ".join(f"{row[c]:,.0f} | {row[c] / row['state']:.2f}" for c in SENSOR_CASES)
                     + f" | >= {TARGET_SENSORS} |")
    return "\n".join(lines)


def threads_table(rows: dict, n: int = THREADS_N) -> list[str]:
    lines = [
        "",
        f"| FlexLinkVectorEnv N={n} | core kernel | env-steps/s | CartPoleVectorEnv env-steps/s | ratio | "
        "/ serial | target |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for condition, best in rows.items():
        ref = best["CartPoleVectorEnv"]
        label = "idle" if condition == "idle" else "+ 1 busy process"
        for mode in KERNEL_MODES:
            kernel = f"auto (chose {best['auto choice']}, {best['probes']} probes)" if mode == "auto" else mode
            lines.append(f"| {label} | {kernel} | {best[mode]:,.0f} | {ref:,.0f} | {best[mode] / ref:.2f} | "
                         f"{best[mode] / best['serial']:.2f} | >= {TARGET_VECTOR} |")
    return lines


def table(result: dict) -> str:
    s = result["single"]
    flex = s["FlexLink-v0"]
    lines = [
        "| env | N | env-steps/s | reference | reference env-steps/s | ratio | target |",
        "|---|---:|---:|---|---:|---:|---:|",
    ]
    for ref in ("CartPole-v1", "Pendulum-v1"):
        target = f">= {TARGET_SINGLE}" if ref == "CartPole-v1" else ""
        lines.append(f"| FlexLink-v0 (make) | 1 | {flex:,.0f} | {ref} (make) | {s[ref]:,.0f} | "
                     f"{flex / s[ref]:.2f} | {target} |")
    for n, row in result["vector"].items():  # the default kernel choice
        target = f">= {TARGET_VECTOR}" if n == 1024 else ""
        lines.append(f"| FlexLinkVectorEnv | {n} | {row['FlexLink-v0']:,.0f} | CartPoleVectorEnv | "
                     f"{row['CartPoleVectorEnv']:,.0f} | {row['FlexLink-v0'] / row['CartPoleVectorEnv']:.2f} | {target} |")
    single_ok = flex / s["CartPole-v1"] >= TARGET_SINGLE
    big = result["vector"][max(result["vector"])]
    vector_ok = big["FlexLink-v0"] / big["CartPoleVectorEnv"] >= TARGET_VECTOR
    lines.append("")
    lines.append(f"single-env target {'met' if single_ok else 'MISSED'}; "
                 f"vector N={max(result['vector'])} target {'met' if vector_ok else 'MISSED'}")
    if "sensors" in result:
        lines += ["", sensor_table(result["sensors"])]
        ok = all(row[c] / row["state"] >= TARGET_SENSORS for row in result["sensors"].values() for c in SENSOR_CASES)
        lines.append(f"sensor observation target {'met' if ok else 'MISSED'} (every sensor case, single and vector)")
    if "threads" in result:
        lines.extend(threads_table(result["threads"]))
        t = result["threads"]
        worst = min(t[c]["auto"] / t[c]["serial"] for c in t)
        lines.append("")
        lines.append(f"auto kernel choice vs serial-only, worst condition: {worst:.2f} "
                     f"({'not slower' if worst >= 0.95 else 'SLOWER'} than serial, 5 % noise allowed)")
    return "\n".join(lines)


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def _warm_start_manoeuvres(count: int = 48, seed: int = 0) -> list[tuple[float, float]]:
    """(θ0, target) of FlexLink-v0's first `count` resets with the default warm start's move range."""
    from flexlink_gym.task import ObservationLayout
    from flexlink_gym.vector_env import FlexLinkVectorEnv

    envs = FlexLinkVectorEnv(count, move_range=(-0.9, 0.9))
    obs, _ = envs.reset(seed=seed)
    lay = ObservationLayout(envs.task.n)
    envs.close()
    return [(float(a), float(b)) for a, b in zip(obs[:, lay.theta0], obs[:, lay.target])]


def optimal_rows(workers: int | None = None, bound: float = 0.065) -> list[str]:
    """The reference and the fast optimal-control solves side by side (markdown lines).

    reference: CasADi's exact Hessian of the Lagrangian, starts solved one after another, the
    bisection; fast: the objective's Hessian with the compiled constraint Jacobian
    (`flexlink_gym.optimal.derivatives`), starts in parallel, the descending search."""
    import os
    import tempfile

    from flexlink_gym import optimal

    workers = workers or os.cpu_count() or 1
    lines = [f"optimal control, cold, {workers} worker process(es) for the parallel rows", "",
             "| problem | reference | ref. time [s] | fast | fast time [s] | speed-up | match |",
             "|---|---|---:|---|---:|---:|---|"]
    per = lambda p: ", ".join(f"{r:.4f}" for r in p.info["starts"])  # noqa: E731
    start_times = []
    for name, params, (theta0, target) in [(n, None, m) for n, m in optimal.CHECK_MANOEUVRES.items()] + [
            (f"paper, {', '.join(f'{k} {v:g}' for k, v in p.items())}", p, (0.0, 0.5)) for p in COMPILED_PLANTS]:
        ref, t_ref = _timed(lambda: optimal.min_cost(params, theta0, target, hessian="exact"))
        [new], t_new = _timed(lambda: optimal.min_cost_many(
            [{"params": params, "theta0": theta0, "target": target, "hessian": "objective"}], workers=workers))
        start_times.append(t_ref)
        rel = (new.ret - ref.ret) / abs(ref.ret)
        lines.append(f"| min_cost {name} | exact, serial starts: {ref.ret:.6f} ({per(ref)}) | {t_ref:.1f} | "
                     f"objective, parallel starts: {new.ret:.6f} ({per(new)}) | {t_new:.1f} | {t_ref / t_new:.2f} | "
                     f"{rel:+.1e} ({'better' if rel > 1e-4 else 'worse' if rel < -1e-4 else 'equal'}) |")
    with tempfile.TemporaryDirectory() as d:
        ref, t_ref = _timed(lambda: optimal.time_optimal(hessian="exact", search="bisect"))
        new, t_new = _timed(lambda: optimal.time_optimal())
        lines.append(f"| time_optimal unconstrained | bisect, exact: {ref.steps} steps, {len(ref.info['log'])} probes | "
                     f"{t_ref:.1f} | descend, objective: {new.steps} steps, {len(new.info['log'])} probes | "
                     f"{t_new:.1f} | {t_ref / t_new:.2f} | {'equal' if ref.steps == new.steps else 'DIFFERENT'} |")
        ref, t_ref = _timed(lambda: optimal.time_optimal(max_tip_deflection=bound, hessian="exact", search="bisect"))
        new, t_new = _timed(lambda: optimal.time_optimal(max_tip_deflection=bound))
        lines.append(f"| time_optimal {1e3 * bound:g} mm | bisect, exact: {ref.steps} steps, {len(ref.info['log'])} "
                     f"probes | {t_ref:.1f} | descend, objective: {new.steps} steps, {len(new.info['log'])} probes | "
                     f"{t_new:.1f} | {t_ref / t_new:.2f} | {'equal' if ref.steps == new.steps else 'DIFFERENT'} |")
        ref, t_ref = _timed(lambda: optimal.frontier(search="bisect", hessian="exact", cache=os.path.join(d, "ref")))
        new, t_new = _timed(lambda: optimal.frontier(cache=os.path.join(d, "fast")))
        steps = lambda f: "/".join(str(round(x / 0.005)) for x in f.durations)  # noqa: E731
        lines.append(f"| frontier ({len(ref.bounds)} bounds) | bisect, exact: {steps(ref)} steps | {t_ref:.1f} | "
                     f"descend, objective: {steps(new)} steps | {t_new:.1f} | {t_ref / t_new:.2f} | "
                     f"{'equal' if np.array_equal(ref.durations, new.durations) else 'DIFFERENT'} |")
    manoeuvres = _warm_start_manoeuvres()
    problems = [{"theta0": a, "target": b, "rigid_durations": (0.25,)} for a, b in manoeuvres]
    plans, t_batch = _timed(lambda: optimal.min_cost_many([{**p, "hessian": "objective"} for p in problems],
                                                          workers=workers))
    mean = sum(start_times) / len(start_times)
    lines += ["", f"the warm start's 48 plans (one start each, FlexLink-v0's first 48 resets): objective Hessian over "
              f"{workers} processes, measured: {t_batch:.0f} s (mean return {np.mean([p.ret for p in plans]):.4f}); "
              f"exact Hessian, estimated from the min_cost rows above: serial {48 * mean / 3:.0f} s, over {workers} "
              f"processes ~{48 * mean / 3 / workers:.0f} s"]
    return lines


#: the payload plants of the compiled rows (payload_mass [kg], damping_ratio) on the paper manoeuvre
COMPILED_PLANTS = ({"payload_mass": 0.2167}, {"payload_mass": 0.4335, "damping_ratio": 0.01})


def compiled_rows() -> list[str]:
    """`min_cost` uncompiled against compiled, every start in this process (markdown lines); the
    compiled library is built first, in a fresh cache directory, and timed on its own."""
    import os
    import tempfile

    from flexlink_gym import optimal

    cases = [(name, None, theta0, target) for name, (theta0, target) in optimal.CHECK_MANOEUVRES.items()]
    cases += [(f"paper, {', '.join(f'{k} {v:g}' for k, v in p.items())}", p, 0.0, 0.5) for p in COMPILED_PLANTS]
    lines = ["", "min_cost: uncompiled (reference) against compiled (one library for every row), 3 starts each", "",
             "| problem | reference return (per start) | ref. time [s] | compiled return (per start) | "
             "compiled time [s] | speed-up | rel. difference |", "|---|---|---:|---|---:|---:|---:|"]
    previous = os.environ.get("FLEXLINK_CACHE_DIR")
    with tempfile.TemporaryDirectory() as d:
        os.environ["FLEXLINK_CACHE_DIR"] = d
        try:
            _, t_build = _timed(lambda: optimal.min_cost(env_kwargs=None, rigid_durations=(0.25,), max_iter=1,
                                                         compiled=True))
            lines.insert(1, f"one-time compile of the 200-step library (gcc -O1, then one 1-iteration solve): "
                            f"{t_build:.1f} s")
            for name, params, theta0, target in cases:
                ref, t_ref = _timed(lambda: optimal.min_cost(params, theta0, target))
                new, t_new = _timed(lambda: optimal.min_cost(params, theta0, target, compiled=True))
                per = lambda p: ", ".join(f"{r:.4f}" for r in p.info["starts"])  # noqa: E731
                rel = (new.ret - ref.ret) / abs(ref.ret)
                lines.append(f"| {name} | {ref.ret:.6f} ({per(ref)}) | {t_ref:.1f} | {new.ret:.6f} ({per(new)}) | "
                             f"{t_new:.1f} | {t_ref / t_new:.2f} | {rel:+.1e} |")
        finally:
            if previous is None:
                os.environ.pop("FLEXLINK_CACHE_DIR", None)
            else:
                os.environ["FLEXLINK_CACHE_DIR"] = previous
    return lines


def _recorded_episode(params, manoeuvre) -> tuple[np.ndarray, list, list]:
    """(θ0, [(torque (1,), readings (1, 2))] of each step, the first readings (1, 2)) of `manoeuvre` on `params`
    under its own LQR on the true state, default sensors."""
    from .lqr import LQRController
    from .sensors import SensorLayout

    env = gym.make("FlexLink-v0", observation="sensors", params=params)
    layout, lqr = SensorLayout(), LQRController(params, manoeuvre.target)
    obs, info = env.reset(seed=0, options={"theta0": manoeuvre.theta0, "target": manoeuvre.target})
    first, steps, done = obs[None, :2].astype(np.float64), [], False
    while not done:
        torque = float(lqr(np.asarray(info["state"])))  # clipped to the env's limit
        obs, _, terminated, truncated, info = env.step(np.array([torque], np.float32))
        steps.append((np.array([obs[layout.previous_torque]], np.float64), obs[None, :2].astype(np.float64)))
        done = terminated or truncated
    return np.array([manoeuvre.theta0]), steps, first


def _prepared(identifying_filter, high: float):
    """`identifying_filter` with the gains of the payloads [0, high] [kg] built (`prepare`), untimed."""
    identifying_filter.prepare(0.0, high)
    return identifying_filter


def estimation_rows(repeats: int = 5) -> list[str]:
    """The `--estimation` table (see the module docstring)."""
    from .estimation import PayloadIdentifyingFilter, SensorKalmanFilter
    from .manoeuvres import PAPER_MANOEUVRE
    from .physics.params import LinkParams

    true = LinkParams()
    true = true.replace(payload_mass=0.3 * true.link_mass, damping_ratio=0.01)
    theta0, steps, first = _recorded_episode(true, PAPER_MANOEUVRE)
    target, bank = PAPER_MANOEUVRE.target, (0.0, 0.01, 0.02, 0.03)
    unknown = true.replace(payload_mass=0.0, damping_ratio=0.015)  # what the identifying filters are told
    cases = {
        "`lqg`'s filter (knows the plant)": lambda: SensorKalmanFilter(true, target),
        "payload identified once, ξ 0.015 assumed": lambda: PayloadIdentifyingFilter(unknown, target),
        "payload refined, ξ 0.015 assumed": lambda: PayloadIdentifyingFilter(unknown, target, refine_payload=True),
        "payload identified once, a bank of four ξ": lambda: PayloadIdentifyingFilter(unknown, target,
                                                                                    damping_ratios=bank),
        "payload refined, a bank of four ξ": lambda: PayloadIdentifyingFilter(unknown, target, damping_ratios=bank,
                                                                            refine_payload=True),
        "the same, its gains built ahead over m_p/m 0–0.5": lambda: _prepared(
            PayloadIdentifyingFilter(unknown, target, damping_ratios=bank, refine_payload=True), 0.5 * true.link_mass),
    }
    pendulum = single_rate(gym.make("Pendulum-v1"), 0.5, repeats)  # env-steps/s
    lines = [f"Filter steps on one recorded episode ({len(steps)} steps); Pendulum-v1: {1e6 / pendulum:.0f} µs a step",
             "", "| estimator | mean [µs] | worst, cached [µs] | worst, cold [µs] | mean / Pendulum-v1 step | "
             "mean / 5 ms control step |", "|---|---:|---:|---:|---:|---:|"]
    for label, make in cases.items():
        kf = make()
        times = []
        for _ in range(1 + repeats):
            state, per_step = kf.initial_state(theta0, first), []
            for torque, readings in steps:
                start = time.perf_counter()
                state = kf.update(state, torque, readings)
                kf.estimate(state)
                per_step.append(time.perf_counter() - start)
            times.append(per_step)
        cold, warm = np.array(times[0]), np.array(times[1:])
        mean = float(np.mean(warm))
        lines.append(f"| {label} | {1e6 * mean:,.0f} | {1e6 * warm.max():,.0f} | {1e6 * cold.max():,.0f} | "
                     f"{mean * pendulum:.1f} | {mean / 5e-3:.3f} |")
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m flexlink_gym.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=0.5, help="length of one timed window [s] (> 0)")
    parser.add_argument("--repeats", type=int, default=5, help="timed windows per figure; the best is kept (>= 1)")
    parser.add_argument("--no-threads", action="store_true",
                        help="skip the threads section (kernel choice, idle and under a busy process)")
    parser.add_argument("--optimal", action="store_true",
                        help="time the optimal-control solves instead (reference and fast, side by side)")
    parser.add_argument("--workers", type=int, default=None,
                        help="processes of the parallel optimal-control rows (default: the machine's cores)")
    parser.add_argument("--estimation", action="store_true",
                        help="time the state estimators' filter steps instead (one recorded episode, replayed)")
    parser.add_argument("--compiled-only", action="store_true",
                        help="with --optimal: only the uncompiled-against-compiled min_cost rows")
    args = parser.parse_args(argv)
    if args.workers is not None and args.workers < 1:
        parser.error(f"--workers={args.workers!r} is invalid: expected an integer >= 1")
    if args.compiled_only and not args.optimal:
        parser.error("--compiled-only is invalid without --optimal")
    if args.repeats < 1:
        parser.error(f"--repeats={args.repeats!r} is invalid: expected an integer >= 1")
    if args.estimation:
        print("\n".join(estimation_rows(args.repeats)), flush=True)
        return
    if args.optimal:
        print("\n".join(compiled_rows() if args.compiled_only else optimal_rows(args.workers)), flush=True)
        return
    if not args.seconds > 0:
        parser.error(f"--seconds={args.seconds!r} is invalid: expected a number > 0")
    print(table(run(args.seconds, args.repeats, threads=not args.no_threads)))


if __name__ == "__main__":
    main()
