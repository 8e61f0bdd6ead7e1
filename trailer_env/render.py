"""Headless rendering with Pillow (rgb_array) and an optional matplotlib window (human).

Draws the workspace, obstacles, goal disc, lidar rays, the trailer's trace,
the robot's shapes and any overlays (e.g. a follow set's boxes, later).
Nothing here needs a display: "human" falls back to logging a warning once
when matplotlib has no interactive backend.
"""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw

from followset.mapspec import MapSpec

__all__ = ["Renderer"]

logger = logging.getLogger(__name__)

_BG = (245, 245, 240)
_OBSTACLE = (110, 110, 120)
_GOAL = (60, 180, 75)
_GOAL_OTHER = (190, 225, 190)
_TANK = (40, 90, 200)
_TRAILER = (230, 130, 20)
_HITCH = (20, 20, 20)
_RAY = (235, 120, 120)
_TRACE = (200, 60, 160)
_MARK = (220, 20, 20)


class Renderer:
    """Maps world metres to pixels (y up) and draws one frame."""

    def __init__(self, spec: MapSpec, width: int = 600, margin: int = 10):
        (x0, x1), (y0, y1) = spec.workspace
        self.spec = spec
        self.scale = (width - 2 * margin) / (x1 - x0)       # [px/m]
        self.width = int(width)
        self.height = int(round((y1 - y0) * self.scale)) + 2 * margin
        self.margin = margin
        self._origin = (x0, y1)
        self.overlays: list[tuple[np.ndarray, tuple]] = []   # (boxes (K, 2, 2), RGBA)
        self._background = self._draw_background()
        self._fig = None
        self._warned = False

    # ------------------------------------------------------------ transforms
    def px(self, pts) -> list[tuple[float, float]]:
        p = np.asarray(pts, dtype=float).reshape(-1, 2)
        u = self.margin + (p[:, 0] - self._origin[0]) * self.scale
        v = self.margin + (self._origin[1] - p[:, 1]) * self.scale
        return list(zip(u.tolist(), v.tolist()))

    def add_overlay(self, boxes: np.ndarray, color: Sequence[int] = (0, 200, 0, 80)) -> None:
        """Boxes ((K, 2, 2): [[xlo, xhi], [ylo, yhi]]) drawn translucent under the robot (e.g. a follow set)."""
        self.overlays.append((np.asarray(boxes, dtype=float).reshape(-1, 2, 2), tuple(color)))
        self._background = self._draw_background()

    def _draw_background(self) -> Image.Image:
        img = Image.new("RGB", (self.width, self.height), _BG)
        if self.overlays:
            layer = Image.new("RGBA", img.size, (0, 0, 0, 0))
            d = ImageDraw.Draw(layer)
            for boxes, color in self.overlays:
                for b in boxes:
                    (u0, v1), (u1, v0) = self.px([[b[0, 0], b[1, 0]], [b[0, 1], b[1, 1]]])
                    d.rectangle([u0, v0, u1, v1], fill=color)
            img = Image.alpha_composite(img.convert("RGBA"), layer).convert("RGB")
        d = ImageDraw.Draw(img)
        (x0, x1), (y0, y1) = self.spec.workspace
        d.rectangle([*self.px([[x0, y1]])[0], *self.px([[x1, y0]])[0]], outline=(0, 0, 0), width=2)
        for p in self.spec.obstacles:
            d.polygon(self.px(p), fill=_OBSTACLE, outline=(60, 60, 60))
        return img

    # ------------------------------------------------------------ frame
    def frame(self, parts: dict, goal_index: int, rays: np.ndarray | None, trace: np.ndarray | None,
              marks: np.ndarray | None = None, alert: bool = False) -> np.ndarray:
        """RGB frame (H, W, 3) uint8. ``marks`` (K, 2): points drawn as red crosses (shield interventions);
        ``alert``: a red border (the shield overrode this step)."""
        img = self._background.copy()
        d = ImageDraw.Draw(img)
        for i, g in enumerate(self.spec.goals):
            (u, v), = self.px([g.center])
            r = g.radius * self.scale
            d.ellipse([u - r, v - r, u + r, v + r], outline=_GOAL if i == goal_index else _GOAL_OTHER,
                      width=3 if i == goal_index else 1)
        if rays is not None:
            for seg in rays:
                d.line(self.px(seg), fill=_RAY, width=1)
        if trace is not None and len(trace) > 1:
            d.line(self.px(trace), fill=_TRACE, width=2)
        if marks is not None and len(marks):
            for u, v in self.px(marks):
                d.line([u - 3, v - 3, u + 3, v + 3], fill=_MARK, width=2)
                d.line([u - 3, v + 3, u + 3, v - 3], fill=_MARK, width=2)
        if alert:
            d.rectangle([0, 0, self.width - 1, self.height - 1], outline=_MARK, width=5)
        d.polygon(self.px(parts["trailer"]), fill=_TRAILER, outline=(0, 0, 0))
        d.polygon(self.px(parts["tank"]), fill=_TANK, outline=(0, 0, 0))
        d.line(self.px(parts["hitch"]), fill=_HITCH, width=2)
        return np.asarray(img, dtype=np.uint8)

    def show(self, frame: np.ndarray, fps: int) -> None:
        """Display in a matplotlib window (human mode); warns once and does nothing when headless."""
        import matplotlib
        import matplotlib.pyplot as plt
        backend = matplotlib.get_backend().lower()
        if backend in ("agg", "pdf", "ps", "svg", "cairo", "template") or "inline" in backend:
            if not self._warned:
                logger.warning("render_mode='human': matplotlib backend %r is not interactive; "
                               "frames are not shown", backend)
                self._warned = True
            return
        if self._fig is None:
            self._fig, ax = plt.subplots()
            ax.set_axis_off()
            self._im = ax.imshow(frame)
        else:
            self._im.set_data(frame)
        plt.pause(1.0 / max(fps, 1))

    def close(self) -> None:
        if self._fig is not None:
            import matplotlib.pyplot as plt
            plt.close(self._fig)
            self._fig = None
