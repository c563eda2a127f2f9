"""Figures of statistics with their 95 % intervals (matplotlib, headless)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

COLORS = plt.rcParams["axes.prop_cycle"].by_key()["color"]
DASHES = ["-", "--", ":", "-."]


def curves_with_ci(
    panels: Mapping[str, Mapping[str, Sequence[tuple[float, float, float, float]]]],
    xlabels: Mapping[str, str],
    ylabel: str,
    title: str,
    *,
    logy: bool = False,
    ncols: int = 3,
    interval: str = "bootstrap CI",
) -> plt.Figure:
    """One panel per key; per series a line through (x, value) with [low, high] error bars.

    Args:
        panels: panel -> series -> [(x, value, low, high), ...].
        xlabels: panel -> x-axis label.
        ylabel: y-axis label.
        title: Figure title.
        logy: Logarithmic y axis.
        ncols: Panels per row.
        interval: What the bars are, named in the title ("bootstrap CI", "Wilson interval").
    """
    n = len(panels)
    cols = min(ncols, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    for ax, (name, series) in zip(axes.flat, panels.items()):
        for j, (label, pts) in enumerate(series.items()):
            if not pts:
                continue
            a = np.array(pts, dtype=float)
            err = np.vstack([a[:, 1] - a[:, 2], a[:, 3] - a[:, 1]])
            ax.errorbar(
                a[:, 0],
                a[:, 1],
                yerr=np.clip(np.nan_to_num(err), 0, None),
                color=COLORS[j % len(COLORS)],
                ls=DASHES[j % len(DASHES)],
                marker="o",
                ms=3,
                capsize=2,
                label=label,
            )
        ax.set_title(name)
        ax.set_xlabel(xlabels.get(name, ""))
        ax.set_ylabel(ylabel)
        if logy:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    fig.suptitle(f"{title} (bars: 95 % {interval})")
    return fig
