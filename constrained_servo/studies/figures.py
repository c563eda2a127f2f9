"""Figures shared by the studies (matplotlib, headless)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from numpy.typing import NDArray
from scipy import stats

from .fitting import ErrorFits

COLORS = plt.rcParams["axes.prop_cycle"].by_key()["color"]


def error_histograms(
    samples: Mapping[str, NDArray[np.float64]], fits: Mapping[str, ErrorFits], title: str
) -> plt.Figure:
    """Per sample: histogram of |e| [mm] with Maxwell and chi2(3)-on-norm fits (top),
    histogram of |e|^2 [mm^2] with the chi2(3) fit (bottom). The samples and fits are in
    metres; the axes are scaled for reading (mm, mm^2: no 1e-7 tick labels)."""
    n = len(samples)
    fig, axes = plt.subplots(2, n, figsize=(3.8 * n, 6.4), squeeze=False)
    mm, mm2 = 1e3, 1e6
    for j, (name, x) in enumerate(samples.items()):
        f = fits[name]
        ax = axes[0, j]
        ax.hist(mm * x, bins="auto", density=True, color="0.8", edgecolor="0.5", label="runs")
        grid = np.linspace(0.0, x.max() * 1.1, 300)
        ax.plot(
            mm * grid,
            f.maxwell_norm.pdf(grid) / mm,
            color=COLORS[0],
            label=f"Maxwell (D={f.maxwell_norm.ks_statistic:.2f})",
        )
        ax.plot(
            mm * grid,
            f.chi2_norm.pdf(grid) / mm,
            color=COLORS[1],
            ls="--",
            label=f"chi2(3) on |e| (D={f.chi2_norm.ks_statistic:.2f})",
        )
        ax.plot(
            mm * grid,
            f.chi_free_norm.pdf(grid) / mm,
            color=COLORS[2],
            ls=":",
            label=f"chi df={f.chi_free_norm.params[0]:.1f} (D={f.chi_free_norm.ks_statistic:.2f})",
        )
        ax.set_title(f"{name}: mean {mm * x.mean():.2f} mm", fontsize=10)
        ax.set_xlabel("3-D error |e| [mm]")
        ax.legend(fontsize=7)
        ax = axes[1, j]
        x2 = x * x
        ax.hist(mm2 * x2, bins="auto", density=True, color="0.8", edgecolor="0.5", label="runs")
        grid2 = np.linspace(1e-12, x2.max() * 1.1, 300)
        ax.plot(
            mm2 * grid2,
            f.chi2_squared.pdf(grid2) / mm2,
            color=COLORS[3],
            label=f"chi2(3) (D={f.chi2_squared.ks_statistic:.2f})",
        )
        ax.set_xlabel("squared error |e|^2 [mm^2]")
        ax.legend(fontsize=7)
    axes[0, 0].set_ylabel("density [1/mm]")
    axes[1, 0].set_ylabel("density [1/mm^2]")
    fig.suptitle(title)
    return fig


def residual_densities(panels: Mapping[str, NDArray[np.float64]], title: str) -> plt.Figure:
    """Gaussian-KDE densities of image residuals (du, dv) [px], one panel per sample (Figure 5).

    Every panel has the same axis limits and colour scale (densities [1/px^2]), the density
    fills the whole panel (levels start at 0) and the samples are drawn on top."""
    n = len(panels)
    fig, axes = plt.subplots(
        1,
        n,
        figsize=(3.3 * n + 1.0, 3.9),
        squeeze=False,
        sharex=True,
        sharey=True,
        layout="constrained",
    )
    lim = max(float(np.percentile(np.abs(v), 99.5)) for v in panels.values()) * 1.1
    g = np.linspace(-lim, lim, 120)
    X, Y = np.meshgrid(g, g)
    dens = {
        name: stats.gaussian_kde(r.T)(np.vstack([X.ravel(), Y.ravel()])).reshape(X.shape)
        for name, r in panels.items()
    }
    top = max(float(d.max()) for d in dens.values())
    levels = np.linspace(0.0, top, 13)
    cs = None
    for ax, (name, r) in zip(axes[0], panels.items()):
        cs = ax.contourf(X, Y, dens[name], levels=levels, cmap="viridis", extend="max")
        ax.plot(r[:, 0], r[:, 1], ".", color="w", ms=1.5, alpha=0.5)
        rms = float(np.sqrt(np.mean(np.sum(r * r, axis=1))))
        ax.set_title(f"{name}\nRMS {rms:.2f} px, n={len(r)}", fontsize=9)
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.set_xlabel("du [px]")
    axes[0, 0].set_ylabel("dv [px]")
    if cs is not None:
        fig.colorbar(cs, ax=axes[0, :].tolist(), shrink=0.8, label="density [1/px$^2$]")
    fig.suptitle(title)
    return fig


def image_paths_per_law(traces: Mapping[str, Any], rig: Any, title: str) -> plt.Figure:
    """Image paths of the control points, one column per law, one row per image (Figure 4).

    Each panel is zoomed on the paths (same limits along a row) and names the mean
    straightness S (chord / length) of the paths in that image; o start, x goal."""
    from ..loops.metrics import image_straightness

    laws = list(traces)
    fig, axes = plt.subplots(
        2, len(laws), figsize=(3.6 * len(laws), 6.4), squeeze=False, layout="constrained"
    )
    for c, cam_name in enumerate(("left", "right")):
        tracks = {
            k: t.features.reshape(len(t.features), -1, 2, 2)[:, :, c, :] for k, t in traces.items()
        }
        goals = {k: t.goal_features.reshape(-1, 2, 2)[:, c, :] for k, t in traces.items()}
        pts = np.vstack([np.vstack([v.reshape(-1, 2), goals[k]]) for k, v in tracks.items()])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        pad = 0.08 * float(np.max(hi - lo))
        for j, law in enumerate(laws):
            ax = axes[c, j]
            f = tracks[law]
            for i in range(f.shape[1]):
                ax.plot(f[:, i, 0], f[:, i, 1], color=COLORS[i % len(COLORS)], lw=1.3)
            ax.plot(f[0, :, 0], f[0, :, 1], "o", color="0.3", ms=4)
            ax.plot(goals[law][:, 0], goals[law][:, 1], "x", color="k", ms=7, mew=1.4)
            S = float(image_straightness(traces[law].features)[:, c].mean())
            ax.set_title(f"{law} law, {cam_name} image\nS = {S:.4f}", fontsize=9)
            ax.set_xlim(lo[0] - pad, hi[0] + pad)
            ax.set_ylim(hi[1] + pad, lo[1] - pad)
            ax.set_aspect("equal")
            ax.set_xlabel("u [px]", fontsize=8)
            if j == 0:
                ax.set_ylabel("v [px]", fontsize=8)
            ax.tick_params(labelsize=7)
    fig.suptitle(title)
    return fig


def sweep_plot(
    sweeps: Mapping[str, Sequence[tuple[float, ...]]],
    units: Mapping[str, str],
    reference: float,
    default: Mapping[str, float],
) -> plt.Figure:
    """Ratio mono / stereo against each swept parameter, with the paper's value.

    Each point is ``(x, ratio)`` or ``(x, ratio, low, high)``: with its 95 % interval drawn
    as an error bar."""
    n = len(sweeps)
    fig, axes = plt.subplots(1, n, figsize=(4 * n, 3.4), squeeze=False)
    for ax, (name, pts) in zip(axes[0], sweeps.items()):
        x, y = [p[0] for p in pts], [p[1] for p in pts]
        if all(len(p) >= 4 for p in pts):
            lo = np.array([p[2] for p in pts], dtype=float)
            hi = np.array([p[3] for p in pts], dtype=float)
            yerr = np.vstack([np.maximum(np.asarray(y) - lo, 0), np.maximum(hi - np.asarray(y), 0)])
            ax.errorbar(
                x,
                y,
                yerr=yerr,
                fmt="o-",
                color=COLORS[0],
                capsize=3,
                label="mono / stereo, 95 % CI",
            )
        else:
            ax.plot(x, y, "o-", color=COLORS[0])
        ax.axhline(reference, color="k", ls="--", lw=1, label=f"paper {reference:.2f}")
        ax.axvline(default[name], color="0.6", ls=":", lw=1, label="default")
        ax.set_xlabel(f"{name} [{units[name]}]")
        ax.set_ylabel("mono / stereo mean 3-D error")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    return fig


def per_position(
    values: Mapping[str, NDArray[np.float64]],
    ylabel: str,
    title: str,
    difference: tuple[str, str] | None = None,
    scale: float = 1.0,
    diff_unit: str = "m",
) -> plt.Figure:
    """Per-position values per law, each series its own line style and hollow markers so
    that coinciding curves stay visible; optionally their difference in a second panel
    (Fig. 9), where curves that overlay each other are told apart.

    Args:
        values: Series per law (in SI units).
        ylabel: The left panel's axis label (with the displayed unit).
        title: The left panel's title.
        difference: ``(a, b)``: plot ``a - b`` in a second panel.
        scale: Factor from the series' units to the displayed ones (1e3: m to mm).
        diff_unit: The displayed unit of the difference.
    """
    ncols = 2 if difference else 1
    fig, axes = plt.subplots(1, ncols, figsize=(6 * ncols, 3.8), squeeze=False)
    styles = (("-", "o", 2.2), ("--", "s", 1.2), (":", "^", 1.0), ("-.", "D", 1.0))
    for j, (name, v) in enumerate(values.items()):
        ls, mk, lw = styles[j % len(styles)]
        axes[0, 0].plot(
            np.arange(len(v)),
            scale * np.asarray(v),
            ls=ls,
            marker=mk if len(v) < 40 else None,
            ms=6 - 1.5 * (j % 3),
            mfc="none" if j else None,
            color=COLORS[j % len(COLORS)],
            label=name,
            lw=lw,
        )
    axes[0, 0].set_xlabel("rig position")
    axes[0, 0].set_ylabel(ylabel)
    axes[0, 0].legend(fontsize=8, title="law" if difference else None, title_fontsize=8)
    axes[0, 0].set_title(title, fontsize=10)
    if difference:
        a, b = difference
        d = scale * (values[a] - values[b])
        ax = axes[0, 1]
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.plot(np.arange(len(d)), d, "o-", color="k", ms=3, lw=1, label=f"{a} - {b}")
        ax.set_xlabel("rig position")
        ax.set_ylabel(f"{a} - {b} [{diff_unit}]")
        ax.set_title(
            f"difference (the curves on the left overlay: max |d| = {np.abs(d).max():.2g} "
            f"{diff_unit})",
            fontsize=9,
        )
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 3))
        ax.legend(fontsize=8)
    return fig


def screws(
    series: Mapping[str, NDArray[np.float64]], dt: float, title: str, overlay: bool = False
) -> plt.Figure:
    """Translational [m/s] and rotational [deg/s] screw over time (Figures 8 and 10).

    With ``overlay`` every series goes on the same two panels (solid / dashed).
    """
    rows = 1 if overlay else len(series)
    fig, axes = plt.subplots(rows, 2, figsize=(11, 2.5 * rows + 0.6), squeeze=False, sharex=True)
    for r, (name, T) in enumerate(series.items()):
        row = 0 if overlay else r
        t = np.arange(len(T)) * dt
        ls = ("-", "--", ":", "-.")[r % 4] if overlay else "-"
        for k, lab in enumerate("xyz"):
            pre = f"{name} " if overlay else ""
            axes[row, 0].plot(
                t,
                T[:, k],
                ls=ls,
                color=COLORS[k],
                lw=1.1,
                label=f"{pre}v{lab}" if overlay or r == 0 else None,
            )
            axes[row, 1].plot(
                t,
                np.degrees(T[:, 3 + k]),
                ls=ls,
                color=COLORS[k],
                lw=1.1,
                label=f"{pre}w{lab}" if overlay or r == 0 else None,
            )
        if not overlay:
            axes[row, 0].set_ylabel(f"{name}\n[m/s]")
            axes[row, 1].set_ylabel("[deg/s]")
    if overlay:
        axes[0, 0].set_ylabel("[m/s]")
        axes[0, 1].set_ylabel("[deg/s]")
    axes[0, 0].legend(fontsize=7, ncol=2)
    axes[0, 1].legend(fontsize=7, ncol=2)
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 1].set_xlabel("time [s]")
    fig.suptitle(title)
    return fig


def boxes(
    samples: Mapping[str, NDArray[np.float64]],
    ylabel: str,
    title: str,
    reference: float | None = None,
    log: bool = True,
) -> plt.Figure:
    """One box per sample (e.g. |difference| per variant), optional reference line."""
    fig, ax = plt.subplots(figsize=(1.6 * len(samples) + 2, 4))
    data = [np.maximum(v, 1e-12) if log else v for v in samples.values()]
    ax.boxplot(data, showfliers=True)
    ax.set_xticks(range(1, len(samples) + 1), list(samples), rotation=25, ha="right", fontsize=8)
    if log:
        ax.set_yscale("log")
    if reference is not None:
        ax.axhline(reference, color="r", ls="--", lw=1, label=f"{reference:g}")
        ax.legend(fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    return fig


def grouped_bars(
    groups: Mapping[str, Sequence[float]],
    labels: Sequence[str],
    ylabel: str,
    title: str,
    log: bool = True,
) -> plt.Figure:
    """One group of bars per key of ``groups``, one bar per label."""
    fig, ax = plt.subplots(figsize=(2.6 * len(groups) + 2.5, 4))
    width = 0.8 / len(labels)
    for j, lab in enumerate(labels):
        vals = [max(float(v[j]), 1e-12) if log else float(v[j]) for v in groups.values()]
        ax.bar(
            np.arange(len(groups)) + (j - (len(labels) - 1) / 2) * width,
            vals,
            width,
            label=lab,
            color=COLORS[j % len(COLORS)],
        )
    ax.set_xticks(range(len(groups)), list(groups))
    if log:
        ax.set_yscale("log")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y", which="both")
    return fig
