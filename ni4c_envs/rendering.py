"""Headless rendering to RGB arrays with matplotlib's Agg canvas (no display needed)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ni4c_envs.system import ControlSystem

__all__ = ["Renderer", "draw_state_bars"]


class Renderer:
    """Owns one off-screen figure; ``renderer(state)`` returns an (H, W, 3) uint8 frame."""

    def __init__(
        self,
        system: ControlSystem,
        draw: Callable[[Any, np.ndarray], None],
        size_px: int = 400,
    ) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.system = system
        self._draw = draw
        self.fig = Figure(figsize=(size_px / 100, size_px / 100), dpi=100)
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_axes((0.02, 0.02, 0.96, 0.96))

    def __call__(self, state: np.ndarray) -> np.ndarray:
        self.ax.clear()
        self._draw(self.ax, np.asarray(state, dtype=np.float64))
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        self.fig.clear()


def draw_state_bars(ax: Any, system: ControlSystem, state: np.ndarray) -> None:
    """Generic picture: each coordinate as a bar, scaled by its bound in X (or pi for angles)."""
    low, high = system.state_bounds
    scale = np.maximum(np.abs(low), np.abs(high))
    for i in system.angle_indices:
        scale[i] = np.pi
    scale = np.where(np.isfinite(scale) & (scale > 0), scale, 1.0)
    values = np.clip(state / scale, -1.0, 1.0)
    names = list(system.state_names)
    ax.barh(range(len(values)), values, color="tab:blue")
    ax.set_xlim(-1.05, 1.05)
    ax.set_yticks(range(len(values)), names)
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_title(system.name)
