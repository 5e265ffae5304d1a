"""Videos of the paper manoeuvre: controllers side by side, the link's deflection at true scale.

    python -m agents.video agents/pretrained --out agents/pretrained/evaluation   # paper_manoeuvre.mp4 + .gif

    from agents import load_policy
    from agents.video import render_paper_manoeuvre_video
    policy = load_policy("agents/pretrained")
    render_paper_manoeuvre_video(policy, policy.env_kwargs, "out/video")   # paper_manoeuvre.mp4 (+ .gif)

Each panel draws one controller's link in the vertical plane: the hub at the origin, the rigid
(undeformed) link in light grey and the deflected link, a point x along it at

    x·(cos θ, sin θ) + w(x)·(−sin θ, cos θ),      w(x) = Σ ψ_i(x) a_i   (FlexibleLink.deflection)

at TRUE scale (no exaggeration: the paper's open-loop profiles bend the tip by up to ~30 % of L,
a vibration of a millimetre is not visible, so the tip deflection is also printed), with the
target direction dashed and a time readout.

Frame rate: the env runs at 200 Hz (control_dt = 5 ms; `render_fps` = 200). 200 fps troubles
common players and GIF viewers, so the video samples the trajectories at `fps` (default 50 fps,
every 4th control step) and plays in real time; `slow_motion=4` shows every control step at
50 fps, four times slower than real time. Frames are drawn with matplotlib (Agg) and encoded
with imageio: mp4 through its ffmpeg plugin (imageio-ffmpeg), gif through Pillow.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from flexlink_gym import FlexibleLink, LinkParams
from flexlink_gym.defaults import CONTROL_DT, MAX_TORQUE
from flexlink_gym.manoeuvres import PAPER_MANOEUVRE, Manoeuvre
from flexlink_gym.profiles import PAPER_PROFILES  # the video shows the one with the least residual vibration

from .rollout import rollout
_COLOURS = {"ppo": "tab:red", "lqr": "tab:blue"}
_POINTS = 41  # points along the link


@dataclass
class Motion:
    """One controller's run: t (K+1,) [s], θ (K+1,) [rad], a (K+1, n) modal coordinates [m], the target [rad]."""

    t: np.ndarray
    theta: np.ndarray
    a: np.ndarray
    target: float
    tip_deflection: np.ndarray | None = None  # v_t (K+1,) [m]; computed from a when None

    @classmethod
    def from_states(cls, t, states, target: float) -> "Motion":
        """From states (K+1, 2+2n) [θ, a, θ̇, ȧ] (e.g. info["state"] of each step)."""
        states = np.asarray(states, dtype=np.float64)
        n = (states.shape[1] - 2) // 2
        return cls(np.asarray(t, dtype=np.float64), states[:, 0], states[:, 1:n + 1], float(target))


def _motion(value: Motion | Mapping[str, Any]) -> Motion:
    if isinstance(value, Motion):
        return value
    if "state" in value:
        return Motion.from_states(value["t"], value["state"], value.get("target", np.nan))
    return Motion(np.asarray(value["t"], float), np.asarray(value["theta"], float), np.atleast_2d(np.asarray(value["a"], float)),
                  float(value.get("target", np.nan)), value.get("tip_deflection"))


def frame_indices(t: np.ndarray, fps: float, slow_motion: float = 1.0) -> np.ndarray:
    """Sample indices of t (K+1,) for frames at `fps` playing `slow_motion` times slower than real time."""
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps={fps!r} is invalid: expected a finite number > 0")
    if not (np.isfinite(slow_motion) and slow_motion > 0):
        raise ValueError(f"slow_motion={slow_motion!r} is invalid: expected a finite number > 0")
    times = np.arange(0.0, t[-1] + 1e-9, 1.0 / (fps * slow_motion))
    idx = np.clip(np.searchsorted(t, times - 1e-9), 0, len(t) - 1)
    return idx


def render_frames(rollouts: Mapping[str, Motion | Mapping[str, Any]], params: LinkParams | Mapping | None = None,
                  fps: float = 50.0, slow_motion: float = 1.0, width: int = 960, height: int = 272,
                  title: str | None = None) -> list[np.ndarray]:
    """RGB frames (height, width, 3) uint8 of the runs side by side (see the module docstring).

    rollouts: {name: Motion or a mapping with t, theta, a (or t, state), target}; all on the
    same time grid. params: the link drawn (default Table 1).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rollouts:
        raise ValueError("rollouts={} is invalid: expected at least one run")
    link = FlexibleLink(LinkParams.coerce(params))
    L = link.params.length
    x = np.linspace(0.0, L, _POINTS)
    motions = {name: _motion(v) for name, v in rollouts.items()}
    first = next(iter(motions.values()))
    idx = frame_indices(first.t, fps, slow_motion)

    def shape(m: Motion, k: int) -> tuple[np.ndarray, np.ndarray]:
        w = link.deflection(x, m.a[k])
        c, s = np.cos(m.theta[k]), np.sin(m.theta[k])
        return x * c - w * s, x * s + w * c

    # common limits over every frame of every run
    pts = np.concatenate([np.stack(shape(m, k), 1) for m in motions.values() for k in idx])
    pad = 0.08 * L
    xlim = (min(pts[:, 0].min(), -0.1 * L) - pad, pts[:, 0].max() + pad)
    ylim = (min(pts[:, 1].min(), -0.1 * L) - pad, pts[:, 1].max() + pad)

    dpi = 80
    fs = max(7.0, 10.0 * width / 960)  # font size follows the frame width
    fig, axes = plt.subplots(1, len(motions), figsize=(width / dpi, height / dpi), dpi=dpi, squeeze=False)
    artists = []
    for ax, (name, m) in zip(axes[0], motions.items()):
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(name, fontsize=1.2 * fs)
        if np.isfinite(m.target):
            ax.plot([0, 1.05 * L * np.cos(m.target)], [0, 1.05 * L * np.sin(m.target)], ls="--", lw=1, color="0.6")
        ax.plot([xlim[0], xlim[1]], [0, 0], lw=0.5, color="0.85")
        rigid, = ax.plot([], [], lw=2, color="0.8")
        colour = _COLOURS.get(name, "tab:green")
        flex, = ax.plot([], [], lw=3, color=colour)
        tip, = ax.plot([], [], "o", ms=6, color=colour)
        ax.plot([0], [0], "o", ms=10, color="k")
        text = ax.text(0.03, 0.97, "", transform=ax.transAxes, va="top", fontsize=fs, family="monospace")
        artists.append((m, rigid, flex, tip, text))
    fig.suptitle(title or "paper manoeuvre, deflection at true scale", fontsize=1.1 * fs)
    fig.tight_layout()
    frames = []
    for k in idx:
        for m, rigid, flex, tip, text in artists:
            px, py = shape(m, k)
            c, s = np.cos(m.theta[k]), np.sin(m.theta[k])
            rigid.set_data([0, L * c], [0, L * s])
            flex.set_data(px, py)
            tip.set_data([px[-1]], [py[-1]])
            vt = float(m.tip_deflection[k]) if m.tip_deflection is not None else float(link.tip_deflection(
                np.concatenate([[m.theta[k]], m.a[k], [0.0], np.zeros_like(m.a[k])])))
            text.set_text(f"t   = {m.t[k]:5.3f} s\nθ   = {m.theta[k]:+.3f} rad\nv_t = {vt * 1e3:+6.1f} mm")
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    return frames


def write_video(rollouts: Mapping[str, Motion | Mapping[str, Any]], path: str | Path, fps: float = 50.0,
                params: LinkParams | Mapping | None = None, slow_motion: float = 1.0, width: int = 960,
                height: int = 272, title: str | None = None) -> Path:
    """Renders the runs side by side (`render_frames`) and encodes them: .mp4 (ffmpeg, H.264) or .gif.

    fps: frames per second of the file (the 200 Hz control steps are subsampled to it);
    width, height: pixels (multiples of 16 suit H.264).
    """
    import imageio.v2 as imageio

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise ValueError(f"path={str(path)!r} is invalid: expected a .mp4 or .gif file")
    frames = render_frames(rollouts, params, fps, slow_motion, width, height, title)
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".mp4":
        with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, pixelformat="yuv420p",
                                macro_block_size=16) as writer:
            for frame in frames:
                writer.append_data(frame)
    else:
        from PIL import Image

        images = [Image.fromarray(f).convert("P", palette=Image.ADAPTIVE, colors=32) for f in frames]
        durations = [int(round(1000.0 / fps))] * len(images)
        durations[-1] = 1000  # hold the final rest for a second before looping
        images[0].save(path, save_all=True, append_images=images[1:], duration=durations, loop=0, optimize=True)
    return path


# ---------------------------------------------------------------------------------------------
# the paper manoeuvre, run through FlexLink-v0


def run_motion(controller, env_kwargs: Mapping[str, Any], manoeuvre: Manoeuvre = PAPER_MANOEUVRE,
               seed: int = 0) -> tuple[Motion, float]:
    """One deterministic episode of `controller` (predict() on raw observations, torque out) in
    FlexLink-v0, run by `agents.rollout.rollout`.

    Returns the Motion (from info["state"]) and the run's `residual_tip_amplitude` [m].
    """
    run = rollout(controller, manoeuvre, env_kwargs, seed=seed)
    motion = Motion.from_states(run.t, run.state, manoeuvre.target)
    motion.tip_deflection = run.tip_deflection
    return motion, run.metrics["residual_tip_amplitude"]


def paper_manoeuvre_motions(policy, env_kwargs: Mapping[str, Any], seed: int = 0) -> dict[str, Motion]:
    """{"ppo", best paper profile, "lqr"}: the runs of the video, on the nominal link of env_kwargs."""
    from .baselines import make_baselines

    params = LinkParams.coerce(env_kwargs.get("params"))
    baselines = make_baselines(params, max_torque=float(env_kwargs.get("max_torque", MAX_TORQUE)),
                               duration=PAPER_MANOEUVRE.duration, control_dt=float(env_kwargs.get("control_dt", CONTROL_DT)))
    profiles = {name: run_motion(baselines[name], env_kwargs, seed=seed) for name in PAPER_PROFILES}
    best = min(profiles, key=lambda name: profiles[name][1])
    return {"ppo": run_motion(policy, env_kwargs, seed=seed)[0], best: profiles[best][0],
            "lqr": run_motion(baselines["lqr"], env_kwargs, seed=seed)[0]}


def render_paper_manoeuvre_video(policy, env_kwargs: Mapping[str, Any], out_dir: str | Path, fps: float = 50.0,
                                 seed: int = 0, gif: bool = True) -> dict[str, Path]:
    """OUT/paper_manoeuvre.mp4 (960x272, real time at `fps`) and, with `gif`, a small OUT/paper_manoeuvre.gif
    (640x192, 25 fps): PPO beside the best paper open-loop profile and the LQR. Returns the paths."""
    out_dir = Path(out_dir)
    motions = paper_manoeuvre_motions(policy, env_kwargs, seed)
    params = env_kwargs.get("params")
    title = (f"paper manoeuvre θ: {PAPER_MANOEUVRE.theta0:g} → {PAPER_MANOEUVRE.target:g} rad in "
             f"{PAPER_MANOEUVRE.duration:g} s, deflection at true scale (grey: undeformed link)")
    out = {"mp4": write_video(motions, out_dir / "paper_manoeuvre.mp4", fps=fps, params=params, title=title)}
    if gif:
        out["gif"] = write_video(motions, out_dir / "paper_manoeuvre.gif", fps=25.0, params=params, width=640,
                                 height=192, title="paper manoeuvre, true scale (grey: undeformed link)")
    return out


def main(argv: list[str] | None = None) -> int:
    """python -m agents.video RUN_DIR --out DIR [--fps 50] [--no-gif]: the paper manoeuvre video of a run."""
    import argparse

    from .policy import load_policy

    p = argparse.ArgumentParser(description="Video of the paper manoeuvre: PPO, the best paper profile, the LQR.")
    p.add_argument("run_dir", help="training run directory (e.g. agents/pretrained)")
    p.add_argument("--out", required=True, help="output directory for paper_manoeuvre.mp4 (and .gif)")
    p.add_argument("--fps", type=float, default=50.0, help="frames per second of the mp4 (default 50: every 4th 5 ms step)")
    p.add_argument("--no-gif", dest="gif", action="store_false", help="skip the small gif")
    args = p.parse_args(argv)
    try:
        policy = load_policy(args.run_dir)
        paths = render_paper_manoeuvre_video(policy, policy.env_kwargs, args.out, fps=args.fps, gif=args.gif)
    except ValueError as exc:
        p.error(str(exc))
    for path in paths.values():
        print(f"wrote {path} ({path.stat().st_size / 1e3:.0f} kB)")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
