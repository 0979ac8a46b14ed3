"""Pictures of environment states: coin rooms side by side, or the LBF field, as RGB arrays.

Drawn with matplotlib on the Agg canvas (no pyplot state). Used by `ppdac render`
and by the gymnasium and PettingZoo adapters' `render_mode="rgb_array"`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ppdac_core.config import CoinEnvConfig, EnvConfig

COLOURS = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#000000", "#F0E442")
"""Okabe-Ito, one per agent."""


class Picture:
    """A figure for one environment's states: its grid, rooms and legend built once, its pieces redrawn per state.

    Building a matplotlib figure costs twice what drawing it does (about 70 ms against 30), so an animation
    draws every frame on one `Picture`.
    """

    def __init__(self, config: EnvConfig, agents: int) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.config = config
        if isinstance(config, CoinEnvConfig):
            fig = Figure(figsize=(max(4.0, 0.6 + 0.75 * agents * config.width), 1.6 + 0.42 * config.height), dpi=100)
            self.axes = list(fig.subplots(1, agents, squeeze=False)[0])
            for i, ax in enumerate(self.axes):
                _grid(ax, config.width, config.height)
                ax.axhspan(config.height // 2 - 0.5, config.height // 2 + 0.5, color="#f2f2f2", zorder=0)
                ax.set_title(f"room {i}", fontsize=8)
            legend = "disc with black rim: the room's agent   yellow: coin   X: bomb   blue star: star"
        else:
            fig = Figure(figsize=(4.6, 5.2), dpi=100)
            self.axes = [fig.subplots()]
            _grid(self.axes[0], config.size, config.size)
            legend = "discs: players   green squares: food   numbers: levels"
        fig.text(0.5, 0.01, legend, ha="center", va="bottom", fontsize=7, color="#444444")
        self.figure = fig
        self.canvas = FigureCanvasAgg(fig)
        self.pieces: list[Any] = []

    def draw(self, state: Mapping[str, np.ndarray], returns: Sequence[float], title: str) -> np.ndarray:
        """One copy's state (its arrays, agents first) with each agent's return so far: an (H, W, 3) uint8 image."""
        for piece in self.pieces:
            piece.remove()
        if isinstance(self.config, CoinEnvConfig):
            self.pieces = [p for i, ax in enumerate(self.axes) for p in _coin_pieces(ax, state, i, self.config)]
        else:
            self.pieces = _lbf_pieces(self.axes[0], state, self.config.size)
        scores = "  ".join(f"agent {i}: {r:+.2f}" for i, r in enumerate(returns))
        self.figure.suptitle(f"{title}\n{scores}", fontsize=9)
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()


def _grid(ax: Any, width: int, height: int) -> None:
    ax.set_xlim(-0.5, width - 0.5)
    ax.set_ylim(height - 0.5, -0.5)
    ax.set_xticks(np.arange(-0.5, width), labels=[])
    ax.set_yticks(np.arange(-0.5, height), labels=[])
    ax.tick_params(length=0)
    ax.grid(color="#cccccc", linewidth=0.8)
    ax.set_aspect("equal")


def _coin_pieces(ax: Any, state: Mapping[str, np.ndarray], i: int, config: CoinEnvConfig) -> list[Any]:
    """Room i's agent, coin, star and middle-row bombs."""
    middle = config.height // 2
    pieces = [ax.scatter([x], [middle], marker="X", s=260, color="#222222", zorder=2)
              for x in np.flatnonzero(state["bombs"][i])]
    if state["coin"][i]:
        pieces.append(ax.scatter(*state["coin_pos"][i], marker="o", s=230, color="#F0E442", edgecolors="#8a7d00",
                                 zorder=2))
    if state["star"][i]:
        pieces.append(ax.scatter(*state["star_pos"][i], marker="*", s=330, color="#56B4E9", zorder=2))
    pieces.append(ax.scatter(*state["pos"][i], marker="o", s=170, color=COLOURS[i % len(COLOURS)],
                             edgecolors="black", zorder=3))
    return pieces


def _lbf_pieces(ax: Any, state: Mapping[str, np.ndarray], size: int) -> list[Any]:
    """The field's foods as squares and players as discs, each with its level."""
    pieces = []
    for cell, level in zip(state["food"], state["food_level"], strict=True):
        if level > 0:
            row, col = divmod(int(cell), size)
            pieces.append(ax.scatter([col], [row], marker="s", s=300, color="#009E73", zorder=2))
            pieces.append(ax.text(col, row, str(int(level)), ha="center", va="center", color="white", fontsize=9,
                                  zorder=3))
    for i, (cell, level) in enumerate(zip(state["pos"], state["level"], strict=True)):
        row, col = divmod(int(cell), size)
        pieces.append(ax.scatter([col], [row], marker="o", s=300, color=COLOURS[i % len(COLOURS)], edgecolors="black",
                                 zorder=3))
        pieces.append(ax.text(col, row, str(int(level)), ha="center", va="center", color="white", fontsize=9,
                              zorder=4))
    return pieces
