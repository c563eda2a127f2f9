"""The results tables the command line prints (and ``comparison.md``)."""

from __future__ import annotations

import textwrap
from typing import Any

from ..loops.simulation import (
    REACHED_3D_M,
    REACHED_PX,
    Trace,
)

COLUMNS = {
    "iterations": "control cycles until every control point stays within 1 % of its "
    "start-to-final distance of its final position (where it settles, at the goal "
    "or not)",
    "settled": "the points' net speed over the last tenth of the run is below 1 mm/s (at the "
    "goal or not; the trace's 'converged' is the same)",
    "reached": f"final 3D error <= {1e3 * REACHED_3D_M:g} mm and final pixel error <= "
    f"{REACHED_PX:g} px",
    "final 3D error": "mean distance of the control points to their goal positions",
    "final pixel error": "RMS image distance to the goal features (with their noise) over the "
    "points and both images",
    "path straightness": "chord / length of the control points' centroid path (1 = straight)",
}


def table_legend(width: int = 88) -> str:
    """The column legend, one wrapped entry per column."""
    pad = max(len(k) for k in COLUMNS) + 2
    lines = []
    for key, text in COLUMNS.items():
        wrapped = textwrap.wrap(text, width - pad) or [""]
        lines.append(f"{key:<{pad}}{wrapped[0]}")
        lines += [" " * pad + w for w in wrapped[1:]]
    return "\n".join(lines)


TABLE_LEGEND = table_legend()


def comparison_rows(traces: dict[str, Trace]) -> list[dict[str, Any]]:
    """One row of comparison measures per law (columns explained by :data:`TABLE_LEGEND`)."""
    rows = []
    for name, tr in traces.items():
        rows.append(
            {
                "law": name,
                "iterations": tr.iterations_to_converge,
                "settled": tr.settled,
                "reached": tr.reached,
                "final 3D error [mm]": 1e3 * tr.final_error_3d_m,
                "final pixel error [px]": tr.final_error_px,
                "path straightness": tr.path_straightness,
            }
        )
    return rows


def markdown_table(traces: dict[str, Trace]) -> str:
    """The comparison table as Markdown (no legend)."""
    rows = comparison_rows(traces)
    head = list(rows[0])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [f"{v:.4g}" if isinstance(v, float) else str(v) for v in r.values()]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_table(traces: dict[str, Trace]) -> str:
    """The comparison table followed by its column legend."""
    return markdown_table(traces) + "\n\n" + TABLE_LEGEND


# -- demo -----------------------------------------------------------------------------
