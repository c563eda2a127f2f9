"""Print the tag plate and the calibration board at true size (``constrained-servo print``).

Both are vector PDFs drawn with matplotlib's PDF backend on a figure of the paper's size, in
axes whose unit is the millimetre (origin at the page's top-left corner, y down): every
black cell of a tag or a board is a filled rectangle at its exact place, so the print is as
sharp as the printer and, printed at 100 % ("actual size", no "fit to page"), as large as
the robot file or the board spec says. A 10 cm scale bar on each page checks the printer's
scale with a ruler.

* The plate (:func:`write_plate_pdf`) is the one the simulated world textures on the tool
  (:func:`constrained_servo.world.plate.tag_plate`: the ``[tags]`` family, ids and size,
  tag ``ids[i]`` centred on control point i, white quiet zones and the plate margin), seen
  from its tagged face. Beside it: each tag's id, cut marks at the plate's corners, ticks
  on the plate's centre lines (the plate frame's origin), the plate frame's axes and where
  that frame sits in the tool frame (how to mount the plate).
* The board (:func:`write_board_pdf`) is a ChArUco board or a chessboard from the same spec
  ``calibrate --board`` parses, with its spec and square size written under it.

Every input is checked before anything is drawn: the spec, the paper name, that the plate or
the board with its marks fits on the paper (portrait or landscape, whichever fits).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from ..exceptions import InvalidInputError, UnknownNameError
from ..robot.setup import RobotSetup
from ..vision.calibration import BoardSpec, parse_board_spec
from ..vision.tags import dictionary

FloatArray = NDArray[np.float64]

#: Paper sizes (width, height) in portrait [mm].
PAPERS: dict[str, tuple[float, float]] = {
    "a4": (210.0, 297.0),
    "letter": (215.9, 279.4),
    "a3": (297.0, 420.0),
}
#: Blank border of the page (most printers cannot print closer to the edge) [mm].
PAGE_MARGIN_MM = 5.0
#: Gap between a drawn item and its cut marks, and the marks' length [mm].
CUT_GAP_MM = 1.0
CUT_LENGTH_MM = 3.0
#: Length of the scale bar [mm] and its height [mm].
SCALE_BAR_MM = 100.0
SCALE_BAR_HEIGHT_MM = 3.0
#: Room under the drawn item for the scale bar and the notes [mm].
NOTES_MM = 42.0
#: Room above it for the title [mm].
TITLE_MM = 10.0
#: Millimetres per inch (matplotlib figure sizes are in inches).
_MM_PER_INCH = 25.4


class PrintLayout(NamedTuple):
    """Where things are on a printed page (all in mm, page origin top-left, y down)."""

    paper: str
    page_mm: tuple[float, float]
    """(width, height) of the page as printed (landscape when that is what fits) [mm]."""
    item_mm: tuple[float, float, float, float]
    """The plate or the board: (left, top, width, height) [mm]."""
    scale_bar_mm: tuple[float, float, float, float]
    """The scale bar's black bar: (left, top, width, height) [mm]."""
    elapsed_s: float
    """Time spent writing the PDF [s]."""


def paper_size(paper: str) -> tuple[float, float]:
    """(width, height) in portrait of a paper name [mm].

    Raises:
        UnknownNameError: an unknown name, listing the valid ones.
    """
    key = str(paper).strip().lower()
    if key not in PAPERS:
        raise UnknownNameError(
            f"--paper: unknown paper {paper!r}; valid choices: {', '.join(PAPERS)}"
        )
    return PAPERS[key]


def _page_for(paper: str, need_w: float, need_h: float, what: str) -> tuple[float, float]:
    """The page (portrait, else landscape) on which ``need_w x need_h`` mm fit in the margins."""
    w, h = paper_size(paper)
    for pw, ph in ((w, h), (h, w)):
        if need_w <= pw - 2 * PAGE_MARGIN_MM and need_h <= ph - 2 * PAGE_MARGIN_MM:
            return pw, ph
    raise InvalidInputError(
        f"--paper: {what} needs {need_w:.0f} x {need_h:.0f} mm with its marks and notes, more "
        f"than {paper} ({w:g} x {h:g} mm, {PAGE_MARGIN_MM:g} mm margins) gives in either "
        f"orientation; choose a larger paper ({', '.join(PAPERS)}) or a smaller size"
    )


# -- drawing ---------------------------------------------------------------------------------
def _figure(page: tuple[float, float]) -> tuple[Any, Any]:
    from matplotlib.figure import Figure

    w, h = page
    fig = Figure(figsize=(w / _MM_PER_INCH, h / _MM_PER_INCH))
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_xlim(0.0, w)
    ax.set_ylim(h, 0.0)  # y down, like an image: mm from the top-left corner
    ax.set_axis_off()
    return fig, ax


def _rectangles(ax: Any, rects: list[tuple[float, float, float, float]], colour: str) -> None:
    """Fill rectangles (left, top, width, height) [mm] as one path (no seams between them)."""
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MplPath

    if not rects:
        return
    verts, codes = [], []
    for x, y, w, h in rects:
        verts += [(x, y), (x + w, y), (x + w, y + h), (x, y + h), (x, y)]
        codes += [MplPath.MOVETO, MplPath.LINETO, MplPath.LINETO, MplPath.LINETO, MplPath.CLOSEPOLY]
    ax.add_patch(
        PathPatch(MplPath(verts, codes), facecolor=colour, edgecolor="none", linewidth=0.0)
    )


def _bitmap_rects(
    black: NDArray[np.bool_], left: float, top: float, pitch: float
) -> list[tuple[float, float, float, float]]:
    """Rectangles of the black pixels of a bitmap drawn at ``pitch`` mm per pixel, one per
    horizontal run of black pixels."""
    out = []
    for r, row in enumerate(np.asarray(black, bool)):
        padded = np.concatenate([[False], row, [False]])
        edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
        for a, b in zip(edges[::2], edges[1::2]):
            out.append((left + a * pitch, top + r * pitch, (b - a) * pitch, pitch))
    return out


def _line(ax: Any, xs: list[float], ys: list[float], width_pt: float = 0.5, colour: str = "k"):
    ax.plot(xs, ys, color=colour, linewidth=width_pt, solid_capstyle="butt")


def _cut_marks(ax: Any, left: float, top: float, w: float, h: float) -> None:
    """L-shaped marks outside each corner of a rectangle, ``CUT_GAP_MM`` away from it."""
    g, n = CUT_GAP_MM, CUT_LENGTH_MM
    for x, sx in ((left, -1.0), (left + w, 1.0)):
        for y, sy in ((top, -1.0), (top + h, 1.0)):
            _line(ax, [x + sx * g, x + sx * (g + n)], [y, y])  # along the edge's line
            _line(ax, [x, x], [y + sy * g, y + sy * (g + n)])


def _centre_ticks(ax: Any, left: float, top: float, w: float, h: float) -> None:
    """Ticks on the centre lines outside each edge: where the plate frame's axes cross it."""
    g, n = CUT_GAP_MM, CUT_LENGTH_MM
    cx, cy = left + w / 2, top + h / 2
    _line(ax, [cx, cx], [top - g, top - g - n])
    _line(ax, [cx, cx], [top + h + g, top + h + g + n])
    _line(ax, [left - g, left - g - n], [cy, cy])
    _line(ax, [left + w + g, left + w + g + n], [cy, cy])


def _scale_bar(ax: Any, left: float, top: float) -> tuple[float, float, float, float]:
    """The 10 cm bar, with a tick every centimetre above it; returns its (l, t, w, h) [mm]."""
    bar = (left, top, SCALE_BAR_MM, SCALE_BAR_HEIGHT_MM)
    _rectangles(ax, [bar], "black")
    for k in range(11):
        x = left + 10.0 * k
        _line(ax, [x, x], [top, top - (2.5 if k % 5 == 0 else 1.5)], width_pt=0.4)
    ax.text(
        left + SCALE_BAR_MM + 3.0,
        top + SCALE_BAR_HEIGHT_MM / 2,
        "100 mm: measure it; print at 100 % (actual size), not 'fit to page'",
        fontsize=7,
        va="center",
        ha="left",
    )
    return bar


def _notes(ax: Any, left: float, top: float, lines: list[str]) -> None:
    ax.text(left, top, "\n".join(lines), fontsize=7, va="top", ha="left", linespacing=1.5)


def _title(ax: Any, left: float, top: float, text: str) -> None:
    ax.text(left, top, text, fontsize=10, va="top", ha="left", weight="bold")


def _save(fig: Any, out: Path) -> None:
    from matplotlib.backends.backend_pdf import FigureCanvasPdf

    out.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasPdf(fig)
    fig.savefig(out, format="pdf", metadata={"Creator": "constrained-servo print"})


def _vec(v: FloatArray, digits: int = 3) -> str:
    """``(+0.600, +0.000, -0.800)``: no negative zeros."""
    r = np.round(np.asarray(v, float), digits) + 0.0
    return "(" + ", ".join(f"{x:+.{digits}f}" for x in r) + ")"


# -- the plate -------------------------------------------------------------------------------
class PlateDrawing(NamedTuple):
    """The printed plate: tags at their exact places (not rounded to a texel grid)."""

    size_mm: tuple[float, float]
    """(width, height) of the plate [mm]."""
    centres_mm: FloatArray
    """(m, 2) tag centres in the plate frame (x right, y up, origin at its centre) [mm]."""
    cell_mm: float
    """One tag cell [mm] (the black square is ``TAG_CELLS`` cells)."""
    tool_T_plate: Any
    """pin.SE3: the plate frame in the tool frame."""


def plate_drawing(setup: RobotSetup) -> PlateDrawing:
    """The plate of ``setup.tags`` as printed: the plate frame of the simulated world's plate
    (:func:`~constrained_servo.world.plate.tag_plate`: ``+z`` along ``tags.normal``, ``+y``
    along ``tags.up``, origin at the plate's centre), each tag centred exactly on its control
    point, white quiet zones of ``QUIET_CELLS`` cells and the ``[tags]`` margin around them.

    Raises:
        RobotConfigError: no ``[tags]``, points not coplanar, or tags that overlap.
    """
    import pinocchio as pin

    from ..world.plate import QUIET_CELLS, TAG_CELLS, tag_plate

    tag_plate(setup, cell_px=1)  # the world's checks: [tags] present, coplanar, no overlap
    tags = setup.tags
    assert tags is not None
    R = np.column_stack([np.cross(tags.up, tags.normal), tags.up, tags.normal])
    centroid = np.asarray(setup.points_tool, float).mean(axis=0)
    local = (np.asarray(setup.points_tool, float) - centroid) @ R
    cell = 1e3 * tags.size_m / TAG_CELLS
    half = (TAG_CELLS / 2 + QUIET_CELLS) * cell + 1e3 * tags.margin_m
    lo = 1e3 * local[:, :2].min(axis=0) - half
    hi = 1e3 * local[:, :2].max(axis=0) + half
    mid = 0.5 * (lo + hi)
    tool_T_plate = pin.SE3(R, centroid + R[:, :2] @ (1e-3 * mid))
    centres = 1e3 * local[:, :2] - mid
    size = hi - lo
    return PlateDrawing((float(size[0]), float(size[1])), centres, cell, tool_T_plate)


def write_plate_pdf(setup: RobotSetup, out: str | Path, paper: str = "a4") -> PrintLayout:
    """Write the robot's tag plate at true size to a PDF.

    Args:
        setup: The robot (its ``[tags]`` and control points).
        out: The PDF to write.
        paper: A key of :data:`PAPERS`.

    Raises:
        RobotConfigError: the robot has no ``[tags]``, or its tags overlap.
        InvalidInputError / UnknownNameError: an unknown paper, or one too small.
    """
    from ..world.plate import QUIET_CELLS, TAG_CELLS, tag_image

    t0 = time.perf_counter()
    paper_size(paper)
    plate = plate_drawing(setup)
    tags = setup.tags
    assert tags is not None
    pw, ph = plate.size_mm
    cell = plate.cell_mm
    marks = CUT_GAP_MM + CUT_LENGTH_MM
    need_w = max(pw + 2 * marks, SCALE_BAR_MM + 60.0)
    page = _page_for(paper, need_w, TITLE_MM + ph + 2 * marks + NOTES_MM, "the plate")
    fig, ax = _figure(page)
    left = (page[0] - pw) / 2
    top = PAGE_MARGIN_MM + TITLE_MM + marks
    _title(
        ax,
        PAGE_MARGIN_MM,
        PAGE_MARGIN_MM,
        f"{setup.name}: tag plate, {tags.family} ids {', '.join(map(str, tags.ids))}, "
        f"tags {1e3 * tags.size_m:g} mm (black square)",
    )
    rects: list[tuple[float, float, float, float]] = []
    cx0, cy0 = left + pw / 2, top + ph / 2  # the plate frame's origin on the page
    half_tag = 0.5 * TAG_CELLS * cell
    for tag_id, (x, y) in zip(tags.ids, plate.centres_mm):
        bits = tag_image(tags.family, int(tag_id), 1) < 128
        rects += _bitmap_rects(bits, cx0 + x - half_tag, cy0 - y - half_tag, cell)
        # The id outside the tag's quiet zone, on the side away from the plate's centre.
        off = half_tag + QUIET_CELLS * cell + 0.4
        ax.text(
            cx0 + x,
            cy0 - y + (off if y <= 0 else -off),
            f"id {tag_id}",
            fontsize=6,
            ha="center",
            va="top" if y <= 0 else "bottom",
            color="0.35",
        )
    _rectangles(ax, rects, "black")
    # A light hairline on the plate's edge (cut along it, or between the cut marks).
    _line(
        ax,
        [left, left + pw, left + pw, left, left],
        [top, top, top + ph, top + ph, top],
        width_pt=0.2,
        colour="0.7",
    )
    _cut_marks(ax, left, top, pw, ph)
    _centre_ticks(ax, left, top, pw, ph)
    below = top + ph + marks + 6.0
    bar = _scale_bar(ax, PAGE_MARGIN_MM + 4.0, below)
    _axes_glyph(ax, PAGE_MARGIN_MM + 10.0, below + 24.0)
    T = plate.tool_T_plate
    _notes(
        ax,
        PAGE_MARGIN_MM + 30.0,
        below + 8.0,
        [
            f"plate {pw:.1f} x {ph:.1f} mm; the ticks beside its edges mark its centre lines "
            "(the plate frame's x and y axes)",
            "plate frame (left): origin at the plate's centre, x to the right, y up, z out of "
            "the page (towards the cameras)",
            f"mount it in the tool frame {setup.tool_frame!r}: plate centre at "
            f"{_vec(1e3 * T.translation, 1)} mm,",
            f"  plate x = tool {_vec(T.rotation[:, 0])}, y = tool {_vec(T.rotation[:, 1])}, "
            f"z = tool {_vec(T.rotation[:, 2])}",
            f"tag ids[i] is centred on control point i; glue it flat (black square "
            f"{1e3 * tags.size_m:g} mm: check it with a ruler)",
        ],
    )
    _save(fig, Path(out))
    return PrintLayout(paper, page, (left, top, pw, ph), bar, time.perf_counter() - t0)


def _axes_glyph(ax: Any, x: float, y: float) -> None:
    """The plate frame's axes, drawn beside the plate: x right, y up, z out of the page."""
    from matplotlib.patches import Circle

    n = 12.0
    kw = {"arrowprops": {"arrowstyle": "-|>", "lw": 0.8, "color": "k"}}
    ax.annotate("", xy=(x + n, y), xytext=(x, y), **kw)
    ax.annotate("", xy=(x, y - n), xytext=(x, y), **kw)
    ax.text(x + n + 1.0, y, "x", fontsize=8, va="center")
    ax.text(x, y - n - 1.0, "y", fontsize=8, ha="center", va="bottom")
    ax.add_patch(Circle((x, y), 1.6, fill=False, lw=0.8))
    ax.add_patch(Circle((x, y), 0.4, color="k"))
    ax.text(x - 2.5, y + 2.5, "z", fontsize=8, ha="right", va="top")


# -- the board -------------------------------------------------------------------------------
def board_mm(spec: BoardSpec) -> tuple[float, float]:
    """(width, height) of a board's drawn squares [mm]."""
    cols, rows = spec.size
    if spec.kind == "chessboard":
        cols, rows = cols + 1, rows + 1
    return 1e3 * cols * spec.square_m, 1e3 * rows * spec.square_m


def _board_rects(
    spec: BoardSpec, left: float, top: float
) -> list[tuple[float, float, float, float]]:
    """Black rectangles of the board (board frame: x along the columns, y down the rows)."""
    s = 1e3 * spec.square_m
    out: list[tuple[float, float, float, float]] = []
    if spec.kind == "chessboard":
        cols, rows = spec.size[0] + 1, spec.size[1] + 1
        for r in range(rows):
            for c in range(cols):
                if (r + c) % 2 == 0:  # the top-left square is black
                    out.append((left + c * s, top + r * s, s, s))
        return out
    board = spec.board()
    cols, rows = spec.size
    # The squares' colours as OpenCV draws them (its pattern conventions included): sample
    # each square near its top-left corner, outside the marker.
    pps = 40
    ref = board.generateImage((cols * pps, rows * pps), marginSize=0, borderBits=1)
    for r in range(rows):
        for c in range(cols):
            if ref[r * pps + 2, c * pps + 2] < 128:
                out.append((left + c * s, top + r * s, s, s))
    dic = dictionary(spec.family)
    cells = dic.markerSize + 2
    for corners, mid in zip(board.getObjPoints(), np.asarray(board.getIds()).ravel()):
        p = 1e3 * np.asarray(corners, np.float64).reshape(4, 3)  # TL, TR, BR, BL in the board
        bits = cv2.aruco.generateImageMarker(dic, int(mid), cells, borderBits=1) < 128
        pitch = (p[1, 0] - p[0, 0]) / cells
        out += _bitmap_rects(bits, left + p[0, 0], top + p[0, 1], pitch)
    return out


def write_board_pdf(board: str | BoardSpec, out: str | Path, paper: str = "a4") -> PrintLayout:
    """Write a calibration board at true size to a PDF.

    Args:
        board: A board spec (:func:`~constrained_servo.vision.calibration.parse_board_spec`).
        out: The PDF to write.
        paper: A key of :data:`PAPERS`.

    Raises:
        InvalidInputError / UnknownNameError: a spec that does not parse, an unknown paper,
            or a board larger than the paper.
    """
    t0 = time.perf_counter()
    spec = board if isinstance(board, BoardSpec) else parse_board_spec(board)
    paper_size(paper)
    bw, bh = board_mm(spec)
    marks = CUT_GAP_MM + CUT_LENGTH_MM
    need_w = max(bw + 2 * marks, SCALE_BAR_MM + 100.0)
    strip = 12.0  # under the board: the scale bar, then one line naming the board
    page = _page_for(paper, need_w, bh + 2 * marks + strip, f"the board {spec.text()}")
    fig, ax = _figure(page)
    left = (page[0] - bw) / 2
    top = PAGE_MARGIN_MM + marks
    what = (
        f"ChArUco {spec.size[0]}x{spec.size[1]} squares of {1e3 * spec.square_m:g} mm, markers "
        f"{1e3 * spec.marker_m:g} mm ({spec.family})"
        if spec.kind == "charuco"
        else f"chessboard {spec.size[0]}x{spec.size[1]} inner corners, squares "
        f"{1e3 * spec.square_m:g} mm"
    )
    _rectangles(ax, _board_rects(spec, left, top), "black")
    _cut_marks(ax, left, top, bw, bh)
    below = top + bh + marks + 2.5
    bar = _scale_bar(ax, PAGE_MARGIN_MM + 4.0, below)
    _notes(
        ax,
        PAGE_MARGIN_MM + 4.0,
        below + SCALE_BAR_HEIGHT_MM + 1.5,
        [f"{what}, {bw:g} x {bh:g} mm: calibrate --board {spec.text()}; glue it flat"],
    )
    _save(fig, Path(out))
    return PrintLayout(paper, page, (left, top, bw, bh), bar, time.perf_counter() - t0)


__all__ = [
    "PAPERS",
    "PrintLayout",
    "board_mm",
    "paper_size",
    "PlateDrawing",
    "plate_drawing",
    "write_board_pdf",
    "write_plate_pdf",
]
