"""The sensor baseline `lqg` against the full-state `lqr`: metrics, estimation error, figure and step rates.

    python -m agents.sensor_report                          # the table (about 10 s on one core)
    python -m agents.sensor_report --json out/sensors.json --figure agents/reports/lqg_estimate.png
    python -m agents.sensor_report --speed                  # also the sensor env's step rate against the state env's
    python -m agents.sensor_report --policy agents/pretrained_sensors --noise-draws 20   # settling over noise draws

**Table.** On every evaluation manoeuvre (`flexlink_gym.manoeuvres.EVALUATION_MANOEUVRES`), each
controller runs one deterministic episode of the manoeuvre's horizon through `agents.rollout.rollout`
(the project's one episode loop: randomisation off, reset seed 0, metrics of `flexlink_gym.metrics`
on the true state): `lqr` on the state observation, and `lqg` (`agents.baselines.LQGPolicy`, default
`KalmanNoise`) on `observation="sensors"` with each of VARIANTS, the same sensor settings for the
env and the filter:

- `lqg`: the default sensors (8192 counts/rev encoder, root strain gauge with 1 µε noise, 16-bit ADC);
- `lqg_accelerometer`: plus the tip accelerometer;
- `lqg_4096_counts`: the standard 4096 counts/rev encoder;
- `lqg_delay_1`: every reading one control step late.

The sensor noise is drawn from the env's generator, so each row repeats bit for bit.

**Estimation error.** For `lqg`, the filter's estimate x̂_k after the observation of step k
(`SensorKalmanFilter.estimate` of the recurrent state, predicted through the delay) against the
true state `info["state"]` of that observation, for k = 0..K−1 (the K control steps):
`estimate_rms_theta` [rad], `estimate_rms_tip_deflection` (v_t = φ(L)·a) [m] and
`estimate_rms_theta_dot` [rad/s], RMS over the episode, and `estimate_rms_error`, the RMS of each state
component [θ, a_1..a_n, θ̇, ȧ_1..ȧ_n] (rad, m, rad/s, m/s).

**Figure** (`--figure PNG`): the true and the estimated tip deflection v_t of `lqg` (default
sensors) over the paper manoeuvre, and their difference; with `--policy RUN`, also the true v_t
under the learned sensor policy (it keeps no explicit estimate: its memory is its history).

**A learned policy** (`--policy RUN`, e.g. agents/pretrained_sensors): `load_policy(RUN)` runs the
same episodes as the row `ppo`, through the same loop, in the run's own env kwargs (its sensor
settings) with randomisation off.

**A full-state policy on the Kalman estimate** (`--on-estimate RUN`, e.g. agents/pretrained): the
row `ppo_kf` is `load_policy(RUN, sensors={})`: the run fed `lqg`'s estimate x̂ in place of the state it was
trained on (`agents.baselines.EstimatedStatePolicy`, certainty equivalence: the same filter as `lqg`, default
sensors), in the run's env kwargs with the sensor observation. Its settling times are set beside
those of the same run on the state observation: `--on-estimate` adds the row `ppo_state` too. The table
also runs it on the estimate of each further lqg variant, with those sensors (`ppo_kf_accelerometer`,
`ppo_kf_4096_counts`, `ppo_kf_delay_1`); the noise draws run `ppo_kf` alone.

**Noise draws** (`--noise-draws N`): `lqg` (default sensors) and, with `--policy` and `--on-estimate`, the
learned rows on
every manoeuvre of the evaluation, held-out ones included (`agents.evaluate.suite.ALL_MANOEUVRES`), once for
each reset seed 0..N−1: each seed draws another sensor noise sequence. The table gives the
settling time's median and range over the draws, the draws that never settle, the largest residual and, for a
learned row, the draws on which it is ahead of `lqg` on both settling and residual (`ahead_of_lqg`). Draw 0
is the table's own episode on the four manoeuvres both have.

**Step rates** (`--speed`): FlexLink-v0 with the state observation, the sensor observation and
the sensor observation with the accelerometer, single env (`gym.make`) and native vector env at
N = 1024: `flexlink_gym.bench.sensor_rates` (also printed by `python -m flexlink_gym.bench`).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from flexlink_gym import FlexibleLink, LinkParams
from flexlink_gym.manoeuvres import EVALUATION_MANOEUVRES, Manoeuvre
from flexlink_gym.task import ObservationLayout

from flexlink_gym.bench import SENSOR_CASES as SPEED_CASES  # noqa: F401  (the cases of --speed)
from flexlink_gym.bench import SENSOR_N as SPEED_N
from flexlink_gym.bench import sensor_rates as speed
from flexlink_gym.bench import sensor_table as speed_table

from .baselines import EstimatedStatePolicy, LQGPolicy, LQRPolicy
from .evaluate.suite import ALL_MANOEUVRES
from .rollout import Rollout, rollout
from .run_files import write_json

#: lqg variants: {name: sensor settings of both the env and the filter}
VARIANTS: dict[str, dict[str, Any]] = {
    "lqg": {},
    "lqg_accelerometer": {"accelerometer": True},
    "lqg_4096_counts": {"encoder_counts": 4096},
    "lqg_delay_1": {"delay_steps": 1},
}
LABELS = {"lqr": "lqr (full state)", "lqg": "lqg", "lqg_accelerometer": "lqg + accelerometer",
          "lqg_4096_counts": "lqg, 4096 counts", "lqg_delay_1": "lqg, 1 step delay", "ppo": "ppo (--policy)",
          "ppo_kf": "ppo on the lqg estimate (--on-estimate)", "ppo_state": "ppo on the state (--on-estimate)",
          "ppo_kf_accelerometer": "ppo on the lqg + accelerometer estimate", "ppo_kf_4096_counts":
          "ppo on the lqg, 4096 counts estimate", "ppo_kf_delay_1": "ppo on the lqg, 1 step delay estimate"}
ESTIMATE_METRICS = ("estimate_rms_theta", "estimate_rms_tip_deflection", "estimate_rms_theta_dot")
#: the metrics `noise_draws` keeps of every draw
DRAW_METRICS = ("settling_time", "residual_tip_amplitude", "final_angle_error", "torque_variation")


class EstimateRecorder:
    """Passes `predict()` of an `EstimatedStatePolicy` (e.g. `LQGPolicy`) through and records the filter's
    estimate x̂_k (2+2n,) after each observation (the first row of a batch); its `env_kwargs` are the policy's."""

    def __init__(self, policy: EstimatedStatePolicy):
        self.policy, self.estimates = policy, []
        self.env_kwargs = policy.env_kwargs

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        action, state = self.policy.predict(obs, state, episode_start, deterministic)
        filter_state = state[0] if self.policy.has_memory else state
        obs = np.asarray(obs, dtype=np.float64).reshape(-1, self.policy.layout.size)
        kf = self.policy.kalman_filter(float(obs[0, self.policy.layout.target]))
        self.estimates.append(kf.estimate(np.asarray(filter_state)[:1])[0])
        return action, state


@dataclass
class SensorRun:
    """One episode of the report: the rollout and, for `lqg`, the estimates (K, 2+2n) after each observation."""

    rollout: Rollout
    estimates: np.ndarray | None = None

    @property
    def estimate_error(self) -> np.ndarray:
        """x̂_k − x_k (K, 2+2n) against the true state of the same observation."""
        return self.estimates - self.rollout.state[: len(self.estimates)]

    def metrics(self, link: FlexibleLink) -> dict[str, Any]:
        """The rollout's metrics, with the RMS estimation errors (ESTIMATE_METRICS) for `lqg`."""
        out = dict(self.rollout.metrics)
        if self.estimates is not None:
            err, lay = self.estimate_error, ObservationLayout(link.n)
            rms = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
            out["estimate_rms_theta"] = rms(err[:, lay.theta])
            out["estimate_rms_tip_deflection"] = rms(link.tip_deflection(err))
            out["estimate_rms_theta_dot"] = rms(err[:, lay.theta_dot])
            out["estimate_rms_error"] = np.sqrt(np.mean(np.square(err), axis=0)).tolist()
        return out


def run_controller(name: str, manoeuvre: Manoeuvre, params: LinkParams | None = None) -> SensorRun:
    """One episode of `lqr` (state observation) or an lqg variant of VARIANTS (sensor observation)."""
    params = LinkParams.coerce(params)
    if name == "lqr":
        return SensorRun(rollout(LQRPolicy(params), manoeuvre, {"params": params}))
    if name not in VARIANTS:
        raise ValueError(f"controller={name!r} is invalid: expected 'lqr' or one of {list(VARIANTS)}")
    sensors = VARIANTS[name]
    recorder = EstimateRecorder(LQGPolicy(params, sensors=sensors))
    run = rollout(recorder, manoeuvre, {"params": params, "observation": "sensors", "sensors": sensors})
    return SensorRun(run, np.array(recorder.estimates))


def learned_rows(learned=None, estimated: EstimatedStatePolicy | None = None, variants: bool = False) -> dict[str, Any]:
    """{row: (policy, env kwargs)} of the learned rows: `ppo` (`learned`, e.g. a sensor run, in its own env
    kwargs), and for `estimated` `ppo_kf` (it, on the sensors), with `variants` also `ppo_kf_<variant>` (its
    full-state policy on the estimate of each further lqg variant of VARIANTS, with those sensors), and
    `ppo_state` (its full-state policy on the state)."""
    rows = {}
    if learned is not None:
        rows["ppo"] = (learned, learned.env_kwargs)
    if estimated is not None:
        rows["ppo_kf"] = (estimated, estimated.env_kwargs)
        for name, sensors in VARIANTS.items():
            if variants and name != "lqg":
                policy = EstimatedStatePolicy(estimated.policy, sensors=sensors)
                rows["ppo_kf" + name[len("lqg"):]] = (policy, policy.env_kwargs)
        rows["ppo_state"] = (estimated.policy, dict(getattr(estimated.policy, "env_kwargs", None) or {}))
    return rows


def run_all(manoeuvres: Mapping[str, Manoeuvre] = EVALUATION_MANOEUVRES,
            controllers: tuple[str, ...] = ("lqr",) + tuple(VARIANTS), learned=None,
            estimated: EstimatedStatePolicy | None = None) -> dict[str, dict[str, SensorRun]]:
    """{manoeuvre: {controller: SensorRun}} on the nominal link, with the rows of `learned_rows` (its variants too)."""
    out = {}
    extra = learned_rows(learned, estimated, variants=True)
    for m, man in manoeuvres.items():
        out[m] = {c: run_controller(c, man) for c in controllers}
        for name, (policy, env_kwargs) in extra.items():
            out[m][name] = SensorRun(rollout(policy, man, env_kwargs))
    return out


def noise_draws(draws: int, manoeuvres: Mapping[str, Manoeuvre] = ALL_MANOEUVRES,
                learned=None, estimated: EstimatedStatePolicy | None = None) -> dict[str, dict[str, dict[str, list]]]:
    """{manoeuvre: {controller: {metric: [one value a draw]}}} of DRAW_METRICS: `lqg` (default
    sensors) and the rows of `learned_rows` at reset seeds 0..draws−1 (each another sensor noise sequence;
    `ppo_state` sees no noise, so its draws repeat); a settling time is None where the draw never settles."""
    if isinstance(draws, bool) or not isinstance(draws, (int, np.integer)) or draws < 1:
        raise ValueError(f"draws={draws!r} is invalid: expected an integer >= 1")
    controllers = {"lqg": (LQGPolicy(), {"observation": "sensors", "sensors": VARIANTS["lqg"]}),
                   **learned_rows(learned, estimated)}
    out = {}
    for m, man in manoeuvres.items():
        out[m] = {}
        for name, (policy, env_kwargs) in controllers.items():
            metrics = [rollout(policy, man, env_kwargs, seed=seed).metrics for seed in range(int(draws))]
            out[m][name] = {key: [x[key] for x in metrics] for key in DRAW_METRICS}
    return out


def noise_table(draws: Mapping[str, Mapping[str, Mapping[str, list]]]) -> str:
    lines = ["| manoeuvre | controller | draws | settling median [s] | settling min–max [s] | never settle | "
             "worst residual [mm] | ahead of lqg (draws) |", "|---|---|---|---|---|---|---|---|"]
    for man, rows in draws.items():
        for name, d in rows.items():
            settled = [t for t in d["settling_time"] if t is not None]
            span = (f"{np.median(settled):.3f} | {min(settled):.3f}–{max(settled):.3f}" if settled else "never | –")
            ahead = "–" if name == "lqg" or "lqg" not in rows else str(ahead_of_lqg(d, rows["lqg"]))
            lines.append(f"| {man} | {LABELS.get(name, name)} | {len(d['settling_time'])} | {span} | "
                         f"{len(d['settling_time']) - len(settled)} | {max(d['residual_tip_amplitude']) * 1e3:.3f} | "
                         f"{ahead} |")
    return "\n".join(lines)


def ahead_of_lqg(row: Mapping[str, list], lqg: Mapping[str, list]) -> int:
    """The draws on which `row` settles before `lqg` and leaves less residual than it, draw by draw
    (a draw that never settles is never ahead; one where lqg never settles is ahead on settling)."""
    count = 0
    for t, res, t_lqg, res_lqg in zip(row["settling_time"], row["residual_tip_amplitude"], lqg["settling_time"],
                                      lqg["residual_tip_amplitude"]):
        count += int(t is not None and (t_lqg is None or t < t_lqg) and res < res_lqg)
    return count


def report(runs: Mapping[str, Mapping[str, SensorRun]]) -> dict[str, Any]:
    """{"manoeuvres": {manoeuvre: {controller: metrics}}, "variants": VARIANTS} of `run_all`'s runs."""
    link = FlexibleLink(LinkParams())
    return {"manoeuvres": {m: {c: r.metrics(link) for c, r in rows.items()} for m, rows in runs.items()},
            "variants": VARIANTS}


def _fmt(value, scale: float = 1.0, digits: int = 3) -> str:
    return "never" if value is None else f"{value * scale:.{digits}f}"


def table(result: Mapping[str, Any]) -> str:
    lines = ["| manoeuvre | controller | settling [s] | residual [mm] | final error [mrad] | return | "
             "Σ\\|Δτ\\| [N·m] | RMS est. error θ [mrad] | v_t [mm] | θ̇ [mrad/s] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for man, rows in result["manoeuvres"].items():
        for name, m in rows.items():
            est = (f"{_fmt(m['estimate_rms_theta'], 1e3, 2)} | {_fmt(m['estimate_rms_tip_deflection'], 1e3, 3)} | "
                   f"{_fmt(m['estimate_rms_theta_dot'], 1e3, 1)}") if "estimate_rms_theta" in m else "– | – | –"
            lines.append(f"| {man} | {LABELS.get(name, name)} | {_fmt(m['settling_time'])} | "
                         f"{_fmt(m['residual_tip_amplitude'], 1e3)} | {_fmt(m['final_angle_error'], 1e3)} | "
                         f"{m['return']:.2f} | {m['torque_variation']:.0f} | {est} |")
    return "\n".join(lines)


def plot_estimate(run: SensorRun, path: str | Path, title: str = "lqg, default sensors, paper manoeuvre",
                  learned: SensorRun | None = None) -> None:
    """The true and estimated tip deflection v_t [mm] of one lqg run over time, and the error; `learned`: a
    learned policy's run of the same manoeuvre, its true v_t beside them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    link = FlexibleLink(LinkParams())
    r = run.rollout
    k = len(run.estimates)
    true_vt, est_vt = r.tip_deflection[:k] * 1e3, link.tip_deflection(run.estimates) * 1e3
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    axes[0].plot(r.t[:k], true_vt, color="k", lw=1.5, label="lqg: true v_t (info['state'])")
    axes[0].plot(r.t[:k], est_vt, color="tab:orange", lw=1.0, ls="--", label="lqg: Kalman estimate")
    if learned is not None:
        lr = learned.rollout
        axes[0].plot(lr.t, lr.tip_deflection * 1e3, color="tab:blue", lw=1.2,
                     label="learned sensor policy: true v_t")
    axes[0].set_ylabel("tip deflection v_t [mm]")
    axes[0].legend(fontsize=8)
    axes[1].plot(r.t[:k], est_vt - true_vt, color="tab:red", lw=1.0)
    axes[1].set_ylabel("estimate − true [mm]")
    axes[1].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agents.sensor_report", description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, default=None, help="also write the report as JSON to this file")
    parser.add_argument("--figure", type=Path, default=None,
                        help="write the figure of the true and estimated v_t of lqg on the paper manoeuvre (PNG)")
    parser.add_argument("--policy", metavar="RUN", default=None,
                        help="a trained run (e.g. agents/pretrained_sensors) as the row ppo, and in the figure")
    parser.add_argument("--on-estimate", metavar="RUN", default=None,
                        help="a full-state run (e.g. agents/pretrained) fed lqg's Kalman estimate, as the row ppo_kf "
                             "(and on the state, as ppo_state)")
    parser.add_argument("--noise-draws", type=int, default=0, metavar="N",
                        help="also run lqg (and --policy, --on-estimate) on every manoeuvre at reset seeds 0..N-1, one sensor "
                             "noise draw each: the settling time's median and range (>= 1; default 0: off)")
    parser.add_argument("--speed", action="store_true", help="also measure the sensor env's step rate against the state env's")
    parser.add_argument("--seconds", type=float, default=0.5, help="--speed: length of one timed window [s] (> 0)")
    parser.add_argument("--repeats", type=int, default=5, help="--speed: timed windows per figure, the best kept (>= 1)")
    args = parser.parse_args(argv)
    for flag, path in (("--json", args.json), ("--figure", args.figure)):
        if path is not None and path.parent.exists() and not path.parent.is_dir():
            parser.error(f"{flag} {path}: its folder is not a directory")
    if args.figure is not None and args.figure.suffix.lower() != ".png":
        parser.error(f"--figure {args.figure}: expected a .png file")
    if not args.seconds > 0:
        parser.error(f"--seconds={args.seconds!r} is invalid: expected a number > 0")
    if args.noise_draws < 0:
        parser.error(f"--noise-draws={args.noise_draws!r} is invalid: expected an integer >= 1 (0: off)")
    if args.repeats < 1:
        parser.error(f"--repeats={args.repeats!r} is invalid: expected an integer >= 1")
    learned = None
    if args.policy is not None:
        from .policy import load_policy

        try:
            learned = load_policy(args.policy)
        except ValueError as exc:
            parser.error(f"--policy {args.policy}: {exc}")
    estimated = None
    if args.on_estimate is not None:
        from .policy import load_policy

        try:
            estimated = load_policy(args.on_estimate, sensors=VARIANTS["lqg"])
        except ValueError as exc:
            parser.error(f"--on-estimate {args.on_estimate}: {exc}")
    runs = run_all(learned=learned, estimated=estimated)
    result = report(runs)
    print(f"variants (sensor settings): {json.dumps(VARIANTS)}\n")
    print(table(result))
    if args.figure is not None:
        plot_estimate(runs["paper_manoeuvre"]["lqg"], args.figure, learned=runs["paper_manoeuvre"].get("ppo"),
                      title="paper manoeuvre, default sensors: lqg" + (" and the learned sensor policy" if learned else ""))
        print(f"\nfigure: {args.figure}")
    if args.noise_draws:
        result["noise_draws"] = noise_draws(args.noise_draws, learned=learned, estimated=estimated)
        print(f"\nOver {args.noise_draws} sensor noise draws (reset seeds 0..{args.noise_draws - 1}):\n")
        print(noise_table(result["noise_draws"]))
    if args.speed:
        result["speed"] = {"n": SPEED_N, "env_steps_per_s": speed(args.seconds, args.repeats)}
        print("\nStep rates (best of the interleaved windows):\n")
        print(speed_table(result["speed"]["env_steps_per_s"]))
    if args.json is not None:
        write_json(args.json, result, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
