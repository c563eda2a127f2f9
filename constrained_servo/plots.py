"""Matplotlib figures of closed-loop runs (PNG, headless backend)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .metrics import rms_pixel_error
from .simulation import Trace
from .stereo import StereoRig

COLORS = plt.rcParams["axes.prop_cycle"].by_key()["color"]
# Distinct dashes too: the stacked and constrained laws often superpose exactly.
STYLES = ("-", "--", "-.", ":")


def _style(j: int) -> dict[str, str]:
    return {"color": COLORS[j % len(COLORS)], "linestyle": STYLES[j % len(STYLES)]}


def plot_image_trajectories(traces: Mapping[str, Trace], rig: StereoRig, path: Path) -> Path:
    """Image trajectories of every point in both images, one colour per law."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    for c, (ax, cam) in enumerate(zip(axes, (rig.left, rig.right))):
        for j, (name, tr) in enumerate(traces.items()):
            f = tr.features.reshape(len(tr.features), -1, 2, 2)[:, :, c, :]
            for i in range(f.shape[1]):
                ax.plot(f[:, i, 0], f[:, i, 1], lw=1.2, label=name if i == 0 else None, **_style(j))
            g = tr.goal_features.reshape(-1, 2, 2)[:, c, :]
            ax.plot(g[:, 0], g[:, 1], "x", color="k", ms=7)
            ax.plot(f[0, :, 0], f[0, :, 1], "o", color="0.4", ms=4)
        ax.set_xlim(0, cam.width)
        ax.set_ylim(cam.height, 0)
        ax.set_aspect("equal")
        ax.set_title(f"{'left' if c == 0 else 'right'} image (o start, x goal)")
        ax.set_xlabel("u [px]")
        ax.set_ylabel("v [px]")
    axes[0].legend(loc="best", fontsize=8)
    return _save(fig, path)


def plot_tool_paths(traces: Mapping[str, Trace], path: Path) -> Path:
    """3-D path of the tool origin per law."""
    fig = plt.figure(figsize=(6.4, 5.6))
    ax = fig.add_subplot(projection="3d")
    for j, (name, tr) in enumerate(traces.items()):
        p = tr.tool_position
        ax.plot(p[:, 0], p[:, 1], p[:, 2], label=name, **_style(j))
    first = next(iter(traces.values()))
    ax.scatter(*first.tool_position[0], color="0.4", label="start")
    ax.scatter(*first.goal_tool_position, color="k", marker="x", label="goal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(fontsize=8)
    ax.set_title("tool path")
    return _save(fig, path)


def plot_screws(traces: Mapping[str, Trace], path: Path) -> Path:
    """Translational [m/s] and rotational [deg/s] screw components over time, per law."""
    n = len(traces)
    fig, axes = plt.subplots(n, 2, figsize=(11, 2.4 * n), squeeze=False, sharex=True)
    for row, (name, tr) in enumerate(traces.items()):
        t = np.arange(len(tr.screw)) * tr.dt
        for k, lab in enumerate("xyz"):
            axes[row, 0].plot(t, tr.screw[:, k], label=f"v{lab}")
            axes[row, 1].plot(t, np.degrees(tr.screw[:, 3 + k]), label=f"w{lab}")
        axes[row, 0].set_ylabel(f"{name}\n[m/s]")
        axes[row, 1].set_ylabel("[deg/s]")
    axes[0, 0].legend(fontsize=7, ncol=3)
    axes[0, 1].legend(fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 1].set_xlabel("time [s]")
    return _save(fig, path)


def plot_errors(traces: Mapping[str, Trace], path: Path) -> Path:
    """RMS image error [px] and 3-D point error [m] over time (log scale)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for j, (name, tr) in enumerate(traces.items()):
        t = np.arange(len(tr.features)) * tr.dt
        e2 = [rms_pixel_error(f - tr.goal_features) for f in tr.features]
        e3 = np.linalg.norm(tr.points_world - tr.goal_points_world, axis=2).mean(axis=1)
        axes[0].semilogy(t, np.maximum(e2, 1e-6), label=name, **_style(j))
        axes[1].semilogy(t, np.maximum(e3, 1e-9), label=name, **_style(j))
    axes[0].set_ylabel("RMS image error [px]")
    axes[1].set_ylabel("mean 3-D point error [m]")
    for ax in axes:
        ax.set_xlabel("time [s]")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    return _save(fig, path)


def plot_all(traces: Mapping[str, Trace], rig: StereoRig, out: Path) -> Sequence[Path]:
    """The four standard figures of a comparison, written into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    return [
        plot_image_trajectories(traces, rig, out / "image_trajectories.png"),
        plot_tool_paths(traces, out / "tool_paths.png"),
        plot_screws(traces, out / "screws.png"),
        plot_errors(traces, out / "errors.png"),
    ]


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
