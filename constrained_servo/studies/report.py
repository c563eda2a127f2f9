"""Markdown reports: headings, tables, linked figures."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def fmt(v: object, digits: int = 4) -> str:
    """A table cell: floats with ``digits`` significant digits."""
    if isinstance(v, bool) or v is None:
        return "-" if v is None else str(v)
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def md_table(header: Sequence[str], rows: Sequence[Sequence[object]], digits: int = 4) -> str:
    """A GitHub-flavoured Markdown table."""

    def cell(c: object) -> str:
        return fmt(c, digits).replace("|", "\\|")

    lines = ["| " + " | ".join(cell(h) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


class Report:
    """A Markdown document built piece by piece, written into the study folder.

    Args:
        out: The study's output folder (figures are linked relative to it).
        title: First heading.
    """

    def __init__(self, out: Path, title: str) -> None:
        self.out = out
        self.parts: list[str] = [f"# {title}"]
        self.figures: list[Path] = []

    def heading(self, text: str, level: int = 2) -> None:
        """A section heading."""
        self.parts.append("#" * level + " " + text)

    def text(self, text: str) -> None:
        """A paragraph."""
        self.parts.append(text.strip())

    def table(
        self, header: Sequence[str], rows: Sequence[Sequence[object]], digits: int = 4
    ) -> None:
        """A table."""
        self.parts.append(md_table(header, rows, digits))

    def figure(self, fig: plt.Figure, name: str, caption: str) -> Path:
        """Save ``fig`` as ``out/name`` (PNG), close it and link it with a caption."""
        path = self.out / name
        if fig.get_layout_engine() is None:
            fig.tight_layout()
        fig.savefig(path, dpi=100, bbox_inches="tight")  # labels and suptitles never cut
        plt.close(fig)
        self.figures.append(path)
        self.parts.append(f"![{caption}]({name})\n\n*{caption}*")
        return path

    def link(self, path: Path, caption: str) -> None:
        """Link a figure written elsewhere (e.g. by :mod:`constrained_servo.viz.plots`)."""
        self.figures.append(path)
        self.parts.append(f"![{caption}]({path.name})\n\n*{caption}*")

    def write(self) -> Path:
        """Write ``out/report.md``."""
        path = self.out / "report.md"
        path.write_text("\n\n".join(self.parts) + "\n")
        return path
