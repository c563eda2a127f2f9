r"""Matplotlib figures of closed-loop runs (PNG, headless backend).

Superposed laws get a colour, a dash pattern and a marker every few samples each, so that
curves that coincide (the stacked and constrained laws often do, see the README's
conventions) stay visible; figures say which curves coincide, from
:func:`coinciding_pairs`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from itertools import combinations
from pathlib import Path
from typing import Any, NamedTuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from numpy.typing import ArrayLike

from .._types import FloatArray
from ..geometry.epipolar import epipolar_gradient_rows, epipolar_residual
from ..geometry.stereo import StereoRig
from ..loops.metrics import rms_pixel_error
from ..loops.simulation import Trace

COLORS = plt.rcParams["axes.prop_cycle"].by_key()["color"]
#: Dash patterns and markers of superposed laws, in turn.
DASHES: tuple[Any, ...] = ("-", (0, (5, 2)), (0, (1, 1.5)), (0, (6, 2, 1, 2)), (0, (3, 3)))
MARKERS = ("o", "s", "^", "D", "v")
#: Markers per curve (spread along it).
MARKS_PER_CURVE = 8
#: Two curves whose largest difference is below this fraction of their range coincide.
COINCIDE_RTOL = 1e-3
CAMERA_COLORS = {"left": "#0b3d91", "right": "#7a1f9e"}


def _style(j: int, n_samples: int, offset: bool = True) -> dict[str, Any]:
    """Colour, dash and sparse markers of the j-th superposed curve (markers staggered)."""
    every = max(1, n_samples // MARKS_PER_CURVE)
    start = (j * every // 4) % every if offset else 0
    return {
        "color": COLORS[j % len(COLORS)],
        "linestyle": DASHES[j % len(DASHES)],
        "marker": MARKERS[j % len(MARKERS)],
        "markevery": (start, every),
        "ms": 4.5,
        "markerfacecolor": "none",
    }


class Coincidence(NamedTuple):
    """Two curves that coincide."""

    a: str
    b: str
    max_difference: float
    """Largest absolute difference of the compared series [their unit]."""


def coinciding_pairs(
    series: Mapping[str, ArrayLike], rtol: float = COINCIDE_RTOL
) -> list[Coincidence]:
    """Pairs of equal-shaped series whose largest difference is at most ``rtol`` of their range."""
    arrs = {k: np.asarray(v, dtype=np.float64) for k, v in series.items()}
    out = []
    for a, b in combinations(arrs, 2):
        x, y = arrs[a], arrs[b]
        if x.shape != y.shape or x.size == 0:
            continue
        scale = max(float(np.ptp(x)), float(np.ptp(y)), 1e-300)
        d = float(np.max(np.abs(x - y)))
        if d <= rtol * scale:
            out.append(Coincidence(a, b, d))
    return out


def _coincidence_note(series: Mapping[str, ArrayLike], unit: str) -> str:
    pairs = coinciding_pairs(series)
    return "; ".join(
        f"{p.a} and {p.b} coincide (max difference {p.max_difference:.2g} {unit})" for p in pairs
    )


def _note(fig: plt.Figure, text: str) -> None:
    if text:
        import textwrap

        wrapped = textwrap.fill(text, 130)
        fig.text(0.5, 0.005, wrapped, ha="center", va="bottom", fontsize=8, style="italic")
        # [in], kept clear by _save (an attribute of ours on the figure, unknown to its type)
        fig.cs_note_height = (wrapped.count("\n") + 1) * 0.14  # type: ignore[attr-defined]


def _epipolar_segments(line: FloatArray, width: float, height: float) -> FloatArray | None:
    """Two image points (2, 2) [px] on the line a u + b v + c = 0 spanning the image width
    (or height for a steep line); matplotlib clips them to the axes."""
    a, b, c = line
    if abs(b) >= abs(a) and abs(b) > 1e-15:
        u = np.array([0.0, width])
        return np.column_stack([u, -(a * u + c) / b])
    if abs(a) > 1e-15:
        v = np.array([0.0, height])
        return np.column_stack([-(b * v + c) / a, v])
    return None


def plot_image_trajectories(traces: Mapping[str, Trace], rig: StereoRig, path: Path) -> Path:
    r"""Image trajectories of every point in both images, one style per law, with the
    epipolar lines of the goal points (left: :math:`F \tilde s_r^*`, right:
    :math:`F^\top \tilde s_l^*`)."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.0))
    first = next(iter(traces.values()))
    goal = first.goal_features.reshape(-1, 2, 2)  # (m, camera, uv)
    F = rig.F
    for c, (ax, cam) in enumerate(zip(axes, (rig.left, rig.right))):
        for i in range(len(goal)):
            hom_other = np.append(goal[i, 1 - c], 1.0)
            line = F @ hom_other if c == 0 else F.T @ hom_other
            seg = _epipolar_segments(line, cam.width, cam.height)
            if seg is not None:
                ax.plot(
                    seg[:, 0],
                    seg[:, 1],
                    color="0.6",
                    lw=0.8,
                    zorder=0,
                    label="epipolar lines of the goal" if i == 0 else None,
                )
        for j, (name, tr) in enumerate(traces.items()):
            f = tr.features.reshape(len(tr.features), -1, 2, 2)[:, :, c, :]
            style = _style(j, len(f))
            for i in range(f.shape[1]):
                ax.plot(f[:, i, 0], f[:, i, 1], lw=1.2, label=name if i == 0 else None, **style)
            ax.plot(f[0, :, 0], f[0, :, 1], "o", color="0.3", ms=4)
        ax.plot(goal[:, c, 0], goal[:, c, 1], "x", color="k", ms=8, mew=1.5, label="goal")
        ax.set_xlim(0, cam.width)
        ax.set_ylim(cam.height, 0)
        ax.set_aspect("equal")
        ax.set_title(f"{'left' if c == 0 else 'right'} image (o start, x goal)")
        ax.set_xlabel("u [px]")
        ax.set_ylabel("v [px]")
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle(
        "Image trajectories of every control point, one style per law (each camera's pixel "
        "frame, v down); grey: the goal's epipolar lines"
    )
    _note(fig, _coincidence_note({k: t.features for k, t in traces.items()}, "px"))
    return _save(fig, path)


def _frustum_world(cam: Any, depth: float) -> FloatArray:
    """(5, 3) world points: optical centre and the image corners at ``depth`` [m]."""
    corners = np.array([[0, 0], [cam.width, 0], [cam.width, cam.height], [0, cam.height]], float)
    rays = np.column_stack([corners, np.ones(4)]) @ cam.K_inv.T * depth
    return np.vstack([cam.center, rays @ cam.rotation.T + cam.center])


def _draw_camera(ax: Any, cam: Any, name: str, depth: float) -> None:
    p = _frustum_world(cam, depth)
    color = CAMERA_COLORS.get(name, "0.3")
    for k in range(1, 5):
        ax.plot(*np.stack([p[0], p[k]]).T, color=color, lw=1.0)
        ax.plot(*np.stack([p[k], p[k % 4 + 1]]).T, color=color, lw=1.0)
    ax.text(*p[0], f" {name} camera", color=color, fontsize=8)


def plot_tool_paths(traces: Mapping[str, Trace], path: Path, rig: StereoRig | None = None) -> Path:
    """3-D path of the tool origin per law; with ``rig``, a second panel shows the paths
    among the cameras (frusta at 0.25 m) and the robot base."""
    panels = 2 if rig is not None else 1
    fig = plt.figure(figsize=(6.4 * panels, 5.8))
    first = next(iter(traces.values()))
    for k in range(panels):
        ax = fig.add_subplot(1, panels, k + 1, projection="3d")
        for j, (name, tr) in enumerate(traces.items()):
            p = tr.tool_position
            ax.plot(p[:, 0], p[:, 1], p[:, 2], label=name, lw=1.3, **_style(j, len(p)))
        ax.scatter(*first.tool_position[0], color="0.3", label="start")
        ax.scatter(*first.goal_tool_position, color="k", marker="x", s=50, label="goal")
        if k == 1 and rig is not None:
            for name, cam in (("left", rig.left), ("right", rig.right)):
                _draw_camera(ax, cam, name, 0.25)
            ax.scatter(0, 0, 0, color="0.2", marker="^", s=40, label="robot base")
            pts = np.vstack([first.tool_position, rig.left.center, rig.right.center, np.zeros(3)])
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            ax.set_box_aspect(tuple(np.maximum(hi - lo, 0.05)))
            ax.set_title("in the scene: cameras and robot base")
        else:
            ax.set_title("tool path")
        ax.legend(fontsize=8, loc="upper left")  # the scene panel's has the robot base
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
    fig.suptitle("Tool origin path per law, in the world frame (the robot base at the origin)")
    _note(fig, _coincidence_note({k: t.tool_position for k, t in traces.items()}, "m"))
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
    axes[0, 0].set_title("linear velocity v of the tool origin", fontsize=9)
    axes[0, 1].set_title("angular velocity w", fontsize=9)
    fig.suptitle(
        "Commanded tool screw per law, in LOCAL_WORLD_ALIGNED at the tool origin "
        "(world axes, tool origin)"
    )
    return _save(fig, path)


def plot_errors(traces: Mapping[str, Trace], path: Path) -> Path:
    """RMS image error [px] and 3-D point error [m] over time (log scale)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    e2s = {}
    for j, (name, tr) in enumerate(traces.items()):
        t = np.arange(len(tr.features)) * tr.dt
        e2 = np.array([rms_pixel_error(f - tr.goal_features) for f in tr.features])
        e3 = np.linalg.norm(tr.points_world - tr.goal_points_world, axis=2).mean(axis=1)
        e2s[name] = e2
        style = _style(j, len(t))
        axes[0].semilogy(t, np.maximum(e2, 1e-6), label=name, **style)
        axes[1].semilogy(t, np.maximum(e3, 1e-9), label=name, **style)
    axes[0].set_ylabel("RMS image error [px]")
    axes[1].set_ylabel("mean 3-D point error [m]")
    for ax in axes:
        ax.set_xlabel("time [s]")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[0].set_title("RMS image error to the goal (both images)", fontsize=9)
    axes[1].set_title("mean 3-D distance of the control points to their goal", fontsize=9)
    fig.suptitle("Convergence per law (log scale; 3-D distances in the world frame)")
    _note(fig, _coincidence_note(e2s, "px"))
    return _save(fig, path)


def sampson_distance(F: ArrayLike, s: ArrayLike) -> FloatArray:
    r"""First-order distance of each point's features to the epipolar manifold [px], (m,):
    :math:`|h_i| / \|\nabla h_i\|` with :math:`h_i = \tilde s_{l,i}^\top F \tilde s_{r,i}`
    (``epipolar_residual``) and its gradient (the rows of G); independent of the scale of F."""
    Fa = np.asarray(F, dtype=np.float64)
    sa = np.asarray(s, dtype=np.float64)
    h = epipolar_residual(Fa, sa)
    g = np.linalg.norm(epipolar_gradient_rows(Fa, sa), axis=1)
    return np.abs(h) / np.maximum(g, 1e-300)


def plot_epipolar_residual(traces: Mapping[str, Trace], rig: StereoRig, path: Path) -> Path:
    r"""The epipolar residual over time per law, as the mean Sampson distance
    :math:`|h_i| / \|\nabla h_i\|` [px] (:func:`sampson_distance`) of the features the law
    measured (``extra["measured"]`` if recorded, else the true projections), with that of
    the goal features s* (dashed)."""
    fig, ax = plt.subplots(figsize=(8, 4.4))
    F = rig.F
    first = next(iter(traces.values()))
    goal = float(sampson_distance(F, first.goal_features).mean())
    true_max = 0.0
    series = {}
    for j, (name, tr) in enumerate(traces.items()):
        measured = tr.extra.get("measured")
        feats = np.asarray(measured) if measured else tr.features
        d = np.array([sampson_distance(F, f).mean() for f in feats])
        true_max = max(true_max, max(float(sampson_distance(F, f).max()) for f in tr.features))
        series[name] = d
        t = np.arange(len(d)) * tr.dt
        ax.semilogy(t, np.maximum(d, 1e-16), label=name, lw=1.1, **_style(j, len(t)))
    what = "measured features" if first.extra.get("measured") else "features"
    ax.axhline(max(goal, 1e-16), color="k", ls="--", lw=1.2, label=f"goal s* ({goal:.2g} px)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(r"mean $|h_i| / \|\nabla h_i\|$ [px]")
    ax.set_title(f"epipolar residual of the {what} (Sampson distance)")
    ax.grid(True, which="both", alpha=0.3)
    low, high = ax.get_ylim()
    ax.set_ylim(low, max(high, 15 * max(goal, 1e-16)))  # room for the legend above the goal line
    ax.legend(fontsize=8, loc="upper right", ncol=3)
    note = _coincidence_note(series, "px")
    if first.extra.get("measured") and len(series) > 1:
        arrs = [np.asarray(v) for v in series.values()]
        if len({a.shape for a in arrs}) == 1:
            spread = float(np.max(np.ptp(np.stack(arrs), axis=0)))
            if spread <= 0.05 * max(float(np.ptp(np.concatenate(arrs))), 1e-300):
                note = (
                    f"the {len(arrs)} curves coincide (max difference {spread:.2g} px): the "
                    "points are rigid (h = 0), so this is the residual of the measurement "
                    "noise alone, drawn with the same seed in every run, whatever the law"
                )
    note = (note + "; " if note else "") + (
        f"true projections of the rigid points: at most {true_max:.1g} px (h = 0 up to rounding)"
    )
    _note(fig, note)
    return _save(fig, path)


def plot_joints(
    traces: Mapping[str, Trace], path: Path, names: Sequence[str] | None = None
) -> Path:
    """Joint angles [rad] over time per law, one panel per joint, the region beyond the
    position limits shaded."""
    first = next(iter(traces.values()))
    n = first.q.shape[1]
    cols = 2 if n > 3 else 1
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(
        rows, cols, figsize=(5.6 * cols, 2.0 * rows + 0.6), squeeze=False, sharex=True
    )
    for k in range(n):
        ax = axes[k % rows, k // rows]
        lo, hi = float(first.joint_lower[k]), float(first.joint_upper[k])
        qk = np.concatenate([tr.q[:, k] for tr in traces.values()])
        pad = 0.06 * (hi - lo)
        y0, y1 = min(lo - pad, float(qk.min()) - pad), max(hi + pad, float(qk.max()) + pad)
        for j, (name, tr) in enumerate(traces.items()):
            t = np.arange(len(tr.q)) * tr.dt
            ax.plot(t, tr.q[:, k], lw=1.1, label=name, **_style(j, len(t)))
        ax.axhspan(hi, y1, color="tab:red", alpha=0.18, lw=0, label="beyond the limits")
        ax.axhspan(y0, lo, color="tab:red", alpha=0.18, lw=0)
        ax.set_ylim(y0, y1)
        ax.set_ylabel(f"{names[k] if names else f'q{k + 1}'}\n[rad]", fontsize=8)
        ax.grid(alpha=0.3)
        margin = min(float(np.min(qk - lo)), float(np.min(hi - qk)))
        ax.set_title(f"smallest margin to a limit {margin:.2f} rad", fontsize=7, loc="right")
    for k in range(n, rows * cols):
        axes[k % rows, k // rows].axis("off")
    for c in range(cols):
        last = min(rows, n - c * rows) - 1
        axes[last, c].set_xlabel("time [s]")
        axes[last, c].xaxis.set_tick_params(labelbottom=True)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    if n < rows * cols:
        axes[-1, -1].legend(handles, labels, fontsize=8, loc="center")
    else:
        fig.legend(handles, labels, fontsize=8, loc="upper right")
    fig.suptitle("joint angles over their full range; red: beyond the position limits")
    _note(fig, _coincidence_note({k: t.q for k, t in traces.items()}, "rad"))
    return _save(fig, path)


def plot_all(
    traces: Mapping[str, Trace], rig: StereoRig, out: Path, joint_names: Sequence[str] | None = None
) -> Sequence[Path]:
    """The standard figures of a comparison, written into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    return [
        plot_image_trajectories(traces, rig, out / "image_trajectories.png"),
        plot_tool_paths(traces, out / "tool_paths.png", rig),
        plot_screws(traces, out / "screws.png"),
        plot_errors(traces, out / "errors.png"),
        plot_epipolar_residual(traces, rig, out / "epipolar_residual.png"),
        plot_joints(traces, out / "joints.png", joint_names),
    ]


def plot_target_tracks(trace: Trace, rig: StereoRig, path: Path) -> Path:
    """A run to a target (``run --target``): the target's and the tool's tracks in 3-D, and in
    both images the tool's features against the goal s* the target gave each cycle.

    Raises:
        InvalidInputError: the trace has no target (no ``target_track``).
    """
    from ..exceptions import InvalidInputError

    if "target_track" not in trace.extra:
        raise InvalidInputError("the trace has no target (a run with --target records one)")
    target = np.asarray(trace.extra["target_track"], float)[:, :3]
    m4 = trace.features.shape[1]
    goals = np.array(
        [np.full(m4, np.nan) if g is None else g for g in trace.extra["target_goal_features"]],
        float,
    ).reshape(-1, m4 // 4, 2, 2)
    feats = trace.features.reshape(len(trace.features), -1, 2, 2)
    fig = plt.figure(figsize=(17, 5.2))
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    tool = trace.tool_position
    ax.plot(*tool.T, color=COLORS[0], lw=1.3, label="tool origin")
    ax.plot(*target.T, color=COLORS[1], lw=1.3, label="target origin")
    ax.scatter(*tool[0], color="0.3", label="start")
    ax.scatter(*target[0], color=COLORS[1], marker="s", s=30, label="target at the start")
    ax.set_title("3-D: the tool and the target")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(fontsize=8, loc="upper left")
    for c, cam in enumerate((rig.left, rig.right)):
        ax = fig.add_subplot(1, 3, c + 2)
        for i in range(feats.shape[1]):
            ax.plot(
                feats[:, i, c, 0],
                feats[:, i, c, 1],
                color=COLORS[0],
                lw=1.2,
                label="tool's points" if i == 0 else None,
            )
            ax.plot(
                goals[:, i, c, 0],
                goals[:, i, c, 1],
                color=COLORS[1],
                lw=1.0,
                ls="--",
                label="goal s* from the target" if i == 0 else None,
            )
        ax.plot(feats[0, :, c, 0], feats[0, :, c, 1], "o", color="0.3", ms=4)
        ax.set_xlim(0, cam.width)
        ax.set_ylim(cam.height, 0)
        ax.set_aspect("equal")
        ax.set_title(f"{'left' if c == 0 else 'right'} image (o start)")
        ax.set_xlabel("u [px]")
        ax.set_ylabel("v [px]")
        ax.legend(fontsize=8, loc="best")
    err = trace.extra.get("final_target_error_3d_m")
    if err is not None:
        _note(fig, f"final error to the target's placement {1000 * float(err):.3g} mm")
    return _save(fig, path)


def _save(fig: plt.Figure, path: Path) -> Path:
    bottom = max(0.03, getattr(fig, "cs_note_height", 0.0) / fig.get_figheight() + 0.01)
    fig.tight_layout(rect=(0, bottom, 1, 1))
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
