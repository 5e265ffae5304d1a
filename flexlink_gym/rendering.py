"""rgb_array frames of the flexible link: hub, deflected link, payload, target direction.

The deflected shape is drawn from the mode shapes, w(x) = Σ ψ_i(x) a_i (`FlexibleLink.deflection`),
in the hub frame: a point x along the link sits at x·(cos θ, sin θ) + k·w(x)·(−sin θ, cos θ),
with k = `exaggeration`. The default k = 3 makes a vibration of a few centimetres visible; the
undeformed (rigid) link is drawn in light grey, so the bending is the gap between the two. Set
`exaggeration=1.0` for true scale.

pygame is imported lazily, on the first frame; `human` rendering comes from Gymnasium's
`HumanRendering` wrapper (`gym.make(..., render_mode="human")`).
"""

from __future__ import annotations

import math
import os

import numpy as np

from .physics.link import FlexibleLink
from .task import EP_TARGET


def _pygame():
    try:
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import pygame
    except ImportError as exc:
        from gymnasium.error import DependencyNotInstalled

        raise DependencyNotInstalled(
            "pygame is needed for render_mode='rgb_array': run `pip install pygame` "
            "(or `pip install \"gymnasium[classic_control]\"`)"
        ) from exc
    return pygame


def check_render_mode(render_mode, render_modes) -> None:
    if render_mode is not None and render_mode not in render_modes:
        raise ValueError(f"render_mode={render_mode!r} is invalid: expected None or one of {list(render_modes)}")


class BatchRendering:
    """Lazy rgb_array rendering of one row of an env's `TaskBatch` (`_batch`, `task`, `max_torque`).

    The renderer is made on the first frame and dropped when pickling (pygame surfaces do not
    pickle); it is rebuilt on demand.
    """

    _renderer: "LinkRenderer | None" = None

    def _frame(self, row: int) -> np.ndarray:
        if self._renderer is None:
            self._renderer = LinkRenderer(self.task.link)
        return self._renderer.frame_row(self._batch, row, self.max_torque)

    def _close_renderer(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state


class LinkRenderer:
    """Draws frames (height, width, 3) uint8 of a link; `frame(x, target, ...)` for one state x."""

    background = (255, 255, 255)
    link_colour = (40, 70, 160)
    rigid_colour = (200, 200, 200)
    target_colour = (30, 150, 60)
    hub_colour = (60, 60, 60)
    payload_colour = (190, 60, 40)
    torque_colour = (230, 140, 0)

    def __init__(self, link: FlexibleLink, width: int = 500, height: int = 500, exaggeration: float = 3.0,
                 points: int = 41):
        self.link = link
        self.width, self.height = int(width), int(height)
        self.exaggeration = float(exaggeration)  # drawn deflection = exaggeration · w(x)
        self.x_points = np.linspace(0.0, link.params.length, points)  # [m] along the link
        self.scale = 0.38 * min(self.width, self.height) / link.params.length  # [px/m]
        self._surface = None

    def _to_px(self, px: np.ndarray, py: np.ndarray) -> list[tuple[float, float]]:
        cx, cy = self.width / 2, self.height / 2  # hub at the centre; screen y points down
        return list(zip((cx + self.scale * px).tolist(), (cy - self.scale * py).tolist()))

    def frame(self, x: np.ndarray, target: float, payload_mass: float = 0.0, torque: float = 0.0,
              max_torque: float = 1.0) -> np.ndarray:
        """One frame for state x (2+2n,) [θ, a, θ̇, ȧ], target angle [rad], payload [kg], torque [N·m]."""
        pg = _pygame()
        if self._surface is None:
            self._surface = pg.Surface((self.width, self.height))
        surf = self._surface
        surf.fill(self.background)
        n, L = self.link.n, self.link.params.length
        theta = float(x[0])
        c, s = math.cos(theta), math.sin(theta)
        reach = 1.15 * L
        # target direction: a thin ray from the hub
        pg.draw.line(surf, self.target_colour, *self._to_px(np.array([0.0, reach * math.cos(target)]),
                                                            np.array([0.0, reach * math.sin(target)])), 2)
        # rigid (undeformed) link
        pg.draw.line(surf, self.rigid_colour, *self._to_px(np.array([0.0, L * c]), np.array([0.0, L * s])), 3)
        # deflected link
        w = self.exaggeration * np.asarray(self.link.deflection(self.x_points, np.asarray(x[1:n + 1])))
        px = self.x_points * c - w * s
        py = self.x_points * s + w * c
        points = self._to_px(px, py)
        pg.draw.lines(surf, self.link_colour, False, points, 5)
        # payload (radius grows with its mass) or a tip marker
        tip = points[-1]
        radius = 5 + int(round(6 * math.sqrt(max(payload_mass, 0.0))))
        pg.draw.circle(surf, self.payload_colour if payload_mass > 0 else self.link_colour, tip, radius)
        # hub, with an arc showing the torque (length ∝ |τ|/max_torque, direction its sign)
        hub = self._to_px(np.array([0.0]), np.array([0.0]))[0]
        frac = max(-1.0, min(1.0, torque / max_torque)) if max_torque > 0 else 0.0
        if abs(frac) > 1e-3:
            r = 26
            start, stop = (0.0, frac * math.pi) if frac > 0 else (frac * math.pi, 0.0)
            rect = pg.Rect(hub[0] - r, hub[1] - r, 2 * r, 2 * r)
            pg.draw.arc(surf, self.torque_colour, rect, theta + start, theta + stop, 4)
        pg.draw.circle(surf, self.hub_colour, hub, 14)
        return np.ascontiguousarray(np.transpose(pg.surfarray.array3d(surf), (1, 0, 2)), dtype=np.uint8)

    def frame_row(self, batch, row: int, max_torque: float) -> np.ndarray:
        """The frame of row `row` of a `task.TaskBatch` (its state, target, payload and torque)."""
        return self.frame(batch.x[row], target=float(batch.ep[row, EP_TARGET]), payload_mass=float(batch.payload_mass[row]),
                          torque=float(batch.tau[row]), max_torque=max_torque)

    def close(self) -> None:
        self._surface = None
