"""Replay: recorded runs as a self-contained, animated meshcat HTML page (the compare view)."""

from __future__ import annotations

import html
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..exceptions import InvalidInputError
from ..loops.simulation import Trace
from ..robot.setup import RobotSetup
from ..robot.target import pose_matrix
from ._meshcat import Animation, RecordingWindow, meshcat, scene_html
from .scene import (
    GOAL_COLOR,
    TARGET_NODE,
    SceneBuilder,
    css_color,
    image_law_path,
    law_colors,
    law_path,
)

#: Default frame rate of the replay animation [1/s]; runs are subsampled to about this.
REPLAY_FPS = 25.0


class Replay(NamedTuple):
    """A recorded replay scene and what is needed to check its rendering."""

    window: RecordingWindow
    """The recorded meshcat scene."""
    legend: str
    """The legend overlay's HTML."""
    eye: NDArray[np.float64]
    """Position of the default view [m], world."""
    target: NDArray[np.float64]
    """Point the default view looks at [m], world."""
    robot_law: str
    """The law whose run moves the robot."""
    progressive: list[ProgressivePath]
    """The paths the page reveals as the animation clock advances."""
    duration: float
    """Length of the replay [s] (simulated time)."""


class ProgressivePath(NamedTuple):
    """A path geometry revealed step by step: at replay time t it draws
    ``min(base + per_step * floor(t / dt), total)`` vertices."""

    path: str
    """meshcat node of the path ('/meshcat/constrained_servo/laws/left/tool_path')."""
    dt: float
    """Sample period of the path [s]."""
    base: int
    """Vertices drawn at t = 0 (1 for a line strip, 0 for segments)."""
    per_step: int
    """Vertices added per sample."""
    total: int
    """All its vertices."""


def progressive_paths(traces: Mapping[str, Trace]) -> list[ProgressivePath]:
    """The tool path (line strip), point paths and image trajectories (segments in time
    order, see :func:`~constrained_servo.viz.geometry.tracks_segments`) of every law."""
    out = []
    for name, tr in traces.items():
        n, m = tr.points_world.shape[:2]
        out.append(ProgressivePath(f"/meshcat/{law_path(name)}/tool_path", tr.dt, 1, 1, n))
        seg = ProgressivePath(
            f"/meshcat/{law_path(name)}/point_paths", tr.dt, 0, 2 * m, 2 * m * (n - 1)
        )
        out.append(seg)
        for cam in ("left", "right"):
            out.append(seg._replace(path=f"/meshcat/{image_law_path(cam, name)}/trajectory"))
    return out


def primary_law(traces: Mapping[str, Trace]) -> str:
    """The law whose run moves the robot: 'constrained' if present, else the last one."""
    if not traces:
        raise InvalidInputError("write_replay_html needs at least one trace")
    return "constrained" if "constrained" in traces else list(traces)[-1]


def frame_indices(n_samples: int, dt: float, fps: float = REPLAY_FPS) -> np.ndarray:
    """Indices of the samples a replay of about ``fps`` [1/s] shows, of a run of ``n_samples``
    samples every ``dt`` [s].

    The last sample is always included so the replay ends on the final state. Key them at their
    sample times (:func:`sample_animation`), not at a uniform frame rate: the last step may be
    shorter than the others.
    """
    if n_samples < 1 or not dt > 0 or not fps > 0:
        raise InvalidInputError(
            f"need n_samples >= 1, dt > 0, fps > 0; got {n_samples}, {dt}, {fps}"
        )
    stride = max(1, round(1.0 / (dt * fps)))
    idx = np.arange(0, n_samples, stride)
    if idx[-1] != n_samples - 1:
        idx = np.append(idx, n_samples - 1)
    return idx


def sample_animation(dt: float) -> Animation:
    """A meshcat animation whose frame ``k`` is the run's sample ``k``, at ``k dt`` [s]."""
    return Animation(default_framerate=1.0 / dt)


def legend_html(traces: Mapping[str, Trace], colors: Mapping[str, int], robot_law: str) -> str:
    """The legend overlay: one coloured swatch per law, with its final 3D error."""
    rows = ["<b>constrained_servo replay</b>"]
    for law, tr in traces.items():
        err = 1e3 * tr.final_error_3d_m
        rows.append(
            f'<span class="sw" style="background:{css_color(colors[law])}"></span>'
            f"{html.escape(law)} &mdash; final 3D error {err:.2f} mm"
        )
    rows.append(
        f'<span class="sw" style="background:{css_color(GOAL_COLOR)}"></span>'
        "goal (cubes in 3D, + on the image planes)"
    )
    rows.append(f"robot follows: {html.escape(robot_law)}")
    return "<br>".join(rows)


def build_replay(
    setup: RobotSetup,
    traces: Mapping[str, Trace],
    image_depth: float = 0.3,
    fps: float = REPLAY_FPS,
    meshes: str | None = "compact",
) -> Replay:
    """Record the replay scene in memory (arguments as :func:`write_replay_html`).

    Args:
        setup: The robot setup the traces were recorded with.
        traces: Runs by law name.
        image_depth: Distance of the drawn image planes from the optical centres [m].
        fps: Replay frame rate [1/s].
        meshes: Robot mesh embedding (``"compact"``, ``"dae"``), or None for no robot.
    """
    law = primary_law(traces)
    window = RecordingWindow()
    vis = meshcat.Visualizer(window=window)
    scene = SceneBuilder(vis, setup, image_depth=image_depth)
    colors = law_colors(list(traces))
    if meshes is not None:
        scene.add_robot(meshes)
    scene.add_cameras()
    scene.add_floor()
    first = next(iter(traces.values()))
    scene.add_goal(first.goal_points_world, first.goal_features)
    for name, tr in traces.items():
        scene.add_law(name, colors[name], tr.points_world, tr.tool_position, tr.features)
    main = traces[law]
    track = main.extra.get("target_track")  # a run to a target: its part, moving
    if track is not None:
        box = main.extra["target_box"]
        scene.add_target(box["size"], box["center"])
    scene.set_transforms(scene.robot_transforms(main.q[0]))
    workspace = np.vstack(
        [first.goal_points_world, *(tr.points_world.reshape(-1, 3) for tr in traces.values())]
    )
    eye, target = scene.set_view(workspace=workspace)
    scene.set_background()
    scene.hide_grid()

    n = max(len(tr.q) for tr in traces.values())
    anim = sample_animation(main.dt)
    for k in frame_indices(n, main.dt, fps):
        transforms = scene.robot_transforms(main.q[min(k, len(main.q) - 1)])
        if track is not None:
            transforms[TARGET_NODE] = pose_matrix(track[min(k, len(track) - 1)])
        for name, tr in traces.items():
            j = min(k, len(tr.q) - 1)
            transforms.update(scene.law_transforms(name, tr.points_world[j], tr.features[j]))
        with anim.at_frame(vis, int(k)) as fv:
            for path, T in transforms.items():
                fv[path].set_transform(T)
    vis.set_animation(anim, play=True, repetitions=1)
    duration = float((n - 1) * main.dt)
    return Replay(
        window,
        legend_html(traces, colors, law),
        eye,
        target,
        law,
        progressive_paths(traces),
        duration,
    )


def write_replay_html(
    setup: RobotSetup,
    traces: Mapping[str, Trace],
    path: str | Path,
    image_depth: float = 0.3,
    fps: float = REPLAY_FPS,
    meshes: str = "compact",
) -> Path:
    """Write one or more recorded runs as a self-contained animated HTML page.

    With several traces this is the compare view: each law's paths, points and image
    trajectories in its own colour, a legend, the robot following the primary law
    (see :func:`primary_law`). The page opens offline: meshcat's viewer is inlined.

    Args:
        setup: The robot setup the traces were recorded with.
        traces: Runs by law name.
        path: Output ``.html`` file (folders are created).
        image_depth: Distance of the drawn image planes from the optical centres [m].
        fps: Replay frame rate [1/s] (runs are subsampled, real-time playback).
        meshes: Robot mesh embedding, ``"compact"`` or ``"dae"`` (see
            :meth:`SceneBuilder.add_robot`).

    Returns:
        The written path.
    """
    replay = build_replay(setup, traces, image_depth=image_depth, fps=fps, meshes=meshes)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    page = scene_html(
        replay.window,
        f"constrained_servo: {setup.name}",
        replay.legend,
        progressive=[p._asdict() for p in replay.progressive],
        duration=replay.duration,
    )
    out.write_text(page, encoding="utf-8")
    return out
