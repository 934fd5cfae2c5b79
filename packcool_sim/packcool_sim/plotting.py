"""The one plotting module of packcool: trajectory figures, overlays and reward curves.

Uses matplotlib's Agg backend through explicit Figure objects (no pyplot state), so it works
headless, in threads and in ROS nodes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def trajectory_figure(t: np.ndarray, x: np.ndarray, sigma: np.ndarray, u: np.ndarray, w: np.ndarray,
                      title: str = "") -> Figure:
    """The paper's trajectory figure: sigma(t) line over u(x,t) and w(x,t) heatmaps with colorbars.

    t: (T+1,) times of the states; sigma: (T,) applied per step; u, w: (T+1, nx).
    """
    figure = Figure(figsize=(8, 9), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(3, 1, sharex=True, height_ratios=[1, 2, 2])
    if len(sigma):
        axes[0].step(t[: len(sigma)], sigma, where="post", color="tab:blue", lw=1.0)
    axes[0].set_ylim(-0.05, 1.05)
    axes[0].set_ylabel(r"$\sigma(t)$")
    extent = (float(t[0]), float(t[-1]) if len(t) > 1 else float(t[0]) + 1e-9, float(x[0]), float(x[-1]))
    for axis, field, name, cmap in ((axes[1], u, "u(x,t)  pack", "coolwarm"), (axes[2], w, "w(x,t)  coolant", "viridis")):
        field = np.asarray(field)
        limits = {}
        if cmap == "coolwarm":   # pack temperature: symmetric around the set point 0
            bound = float(np.max(np.abs(field))) if field.size else 1.0
            limits = {"vmin": -bound, "vmax": bound}
        image = axis.imshow(field.T, origin="lower", aspect="auto", extent=extent, cmap=cmap,
                            interpolation="nearest", **limits)
        axis.set_ylabel("x")
        figure.colorbar(image, ax=axis, label=name)
    axes[2].set_xlabel("t [s]")
    if title:
        figure.suptitle(title)
    return figure


def figure_to_rgb(figure: Figure) -> np.ndarray:
    """Render a figure to an (H, W, 3) uint8 array (gymnasium's rgb_array)."""
    canvas = figure.canvas
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def save_figure(figure: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Write a figure to PNG or PDF (by suffix), creating the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=dpi)
    return path


def reward_curves_figure(curves: dict[str, np.ndarray], episodes_per_point: int = 20,
                         std_scale: float = 0.2, title: str = "") -> Figure:
    """Mean over seeds of moving-average episode rewards, shaded +- std_scale * std (paper fig. reward).

    curves: name -> (seeds, episodes) cumulative rewards per episode.
    """
    figure = Figure(figsize=(8, 5), layout="constrained")
    FigureCanvasAgg(figure)
    axis = figure.subplots()
    for name, rewards in curves.items():
        rewards = np.atleast_2d(np.asarray(rewards, dtype=float))
        if rewards.shape[1] < episodes_per_point:
            continue
        kernel = np.ones(episodes_per_point) / episodes_per_point
        smoothed = np.stack([np.convolve(r, kernel, mode="valid") for r in rewards])
        mean, std = smoothed.mean(axis=0), smoothed.std(axis=0)
        episodes = np.arange(episodes_per_point, rewards.shape[1] + 1)
        line, = axis.plot(episodes, mean, label=name)
        axis.fill_between(episodes, mean - std_scale * std, mean + std_scale * std, color=line.get_color(), alpha=0.25)
    axis.set_xlabel("episode")
    axis.set_ylabel(f"cumulative reward ({episodes_per_point}-episode average)")
    axis.grid(alpha=0.3)
    axis.legend()
    if title:
        axis.set_title(title)
    return figure


def validation_curves_figure(curves: dict[str, tuple[np.ndarray, np.ndarray]], references: dict[str, float],
                             title: str = "") -> Figure:
    """Score of the deterministic policy over training, mean over seeds with the min-max band, beside
    horizontal reference lines (classical controllers on the same ICs).

    curves: name -> (timesteps (K,), scores (seeds, K)).
    """
    figure = Figure(figsize=(8, 5), layout="constrained")
    FigureCanvasAgg(figure)
    axis = figure.subplots()
    for name, (timesteps, scores) in curves.items():
        scores = np.atleast_2d(np.asarray(scores, dtype=float))
        seeds = f"{scores.shape[0]} seed{'s' if scores.shape[0] != 1 else ''}"
        line, = axis.plot(timesteps, scores.mean(axis=0), label=f"{name} ({seeds})")
        axis.fill_between(timesteps, scores.min(axis=0), scores.max(axis=0), color=line.get_color(), alpha=0.2)
    for (name, value), style in zip(references.items(), ["--", ":", "-.", (0, (5, 5))]):
        axis.axhline(value, color="0.3", linestyle=style, linewidth=1.0, label=f"{name} ({value:.0f})")
    axis.set_xlabel("training timesteps")
    axis.set_ylabel("cumulative reward on the validation ICs")
    axis.grid(alpha=0.3)
    axis.legend(fontsize="small")
    if title:
        axis.set_title(title)
    return figure


def overlay_figure(series: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray]], title: str = "") -> Figure:
    """Several runs side by side: cumulative reward over time and sigma(t) overlaid.

    series: (label, t (T,), sigma (T,), reward (T,)) per run.
    """
    figure = Figure(figsize=(8, 6), layout="constrained")
    FigureCanvasAgg(figure)
    top, bottom = figure.subplots(2, 1, sharex=True)
    for label, t, sigma, reward in series:
        top.plot(t, np.cumsum(reward), label=f"{label} ({np.sum(reward):.1f})")
        bottom.step(t, sigma, where="post", lw=0.8, label=label)
    top.set_ylabel("cumulative reward")
    top.legend()
    top.grid(alpha=0.3)
    bottom.set_ylabel(r"$\sigma(t)$")
    bottom.set_xlabel("t [s]")
    if title:
        figure.suptitle(title)
    return figure


def identification_figure(series: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                          title: str = "") -> Figure:
    """Measured against predicted temperatures of recorded runs: mean and max of u over t (measured solid,
    model dashed) above the recorded sigma; series: (t (T+1,), measured u, predicted u (T+1, nx), sigma (T,))."""
    figure = Figure(figsize=(9, 2.6 * len(series) + 0.6), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(len(series), 2, squeeze=False)
    for row, (t, measured, predicted, sigma) in enumerate(series):
        left, right = axes[row]
        for statistic, label, color in ((np.mean, "mean u", "tab:blue"), (np.max, "max u", "tab:red")):
            left.plot(t, statistic(measured, axis=1), color=color, lw=1.2, label=f"{label} recorded")
            left.plot(t, statistic(predicted, axis=1), color=color, lw=1.2, ls="--", label=f"{label} model")
        left.set_ylabel(f"run {row}: u")
        right.step(t[: len(sigma)], sigma, where="post", color="tab:gray", lw=0.8)
        right.set_ylim(-0.05, 1.05)
        right.set_ylabel(r"$\sigma$ (recorded)")
        if row == 0:
            left.legend(fontsize=7, ncol=2)
    axes[-1, 0].set_xlabel("t [s]")
    axes[-1, 1].set_xlabel("t [s]")
    if title:
        figure.suptitle(title)
    return figure


def plants_figure(plants: Sequence[str], against_pi: dict[str, np.ndarray], title: str = "",
                  limit: float = 30.0) -> Figure:
    """How much better than PI (%) each policy is on each plant, one group of horizontal bars a plant (right of 0:
    better than PI built for that plant). Bars beyond +-``limit`` % stop at the edge with their value written
    there (HJB-VI is 100s of % worse, and would leave the rest unreadable).

    against_pi: policy name -> (len(plants),) percentages; NaN where a policy was not scored.
    """
    figure = Figure(figsize=(8, 0.18 * len(plants) * max(2, len(against_pi)) + 1.2), layout="constrained")
    FigureCanvasAgg(figure)
    axis = figure.subplots()
    height = 0.8 / max(1, len(against_pi))
    rows = np.arange(len(plants))
    for number, (name, values) in enumerate(against_pi.items()):
        values = np.asarray(values, dtype=float)
        offsets = rows + (number - (len(against_pi) - 1) / 2) * height
        axis.barh(offsets, np.clip(values, -limit, limit), height, label=name)
        for offset, value in zip(offsets, values):
            if abs(value) > limit:
                axis.text(np.sign(value) * limit, offset, f" {value:.0f}% ", va="center", fontsize="x-small",
                          ha="left" if value < 0 else "right")
    axis.axvline(0.0, color="0.2", linewidth=1.0)
    axis.set_xlim(-limit, limit)
    axis.set_yticks(rows, plants, fontsize="small")
    axis.invert_yaxis()
    axis.set_xlabel("better than PI on the plant (%)")
    axis.grid(axis="x", alpha=0.3)
    axis.legend(fontsize="small", loc="upper right")
    if title:
        axis.set_title(title)
    return figure
