"""Cameras checked without an arm: real frames through the believed rig.

``constrained-servo check-setup ROBOT --images L.png,R.png`` (or ``--camera opencv:L,R``)
calls :func:`check_frames` on one stereo pair of real frames. Without an arm the tool's pose
is unknown, so it is estimated from the frames themselves: the corners of the tags both
cameras see are triangulated through the believed rig and the plate (its tags' corners in the
tool frame, :func:`~constrained_servo.world.plate.tag_corners`) is fitted to them (a rigid
least-squares fit, Kabsch). The report gives, per camera, the tags seen of those expected,
their image sizes and their smallest distance to the image border; the RMS reprojection error
of the tags' corners through each camera at the fitted plate pose; and the pair's epipolar
residual (Sampson distance of the corresponding corners, as the measurement gate measures it).
``problems`` names, one line each, what would stop or degrade a run, as
:func:`~constrained_servo.setup.setup_check.view_problems` does on rendered images.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..exceptions import InvalidInputError
from ..robot.setup import RobotSetup
from .setup_check import CAMERAS, MIN_BORDER_PX, MIN_TAG_PX

FloatArray = NDArray[np.float64]

#: A reprojection RMS above this [px] means the believed rig does not explain the frames.
MAX_REPROJECTION_PX = 2.0
#: An epipolar RMS above this [px] is the measurement gate's threshold: pairs are dropped.
MAX_EPIPOLAR_PX = 3.0


@dataclass(frozen=True)
class FrameView:
    """What one camera's real frame shows of the plate."""

    camera: str
    """'left' or 'right'."""
    expected: tuple[int, ...]
    """Tag ids on the plate."""
    detected: tuple[int, ...]
    """Expected tag ids found in the frame."""
    tag_sizes_px: tuple[float, ...]
    """Mean side of each detected tag [px], in ``detected`` order."""
    border_margin_px: float
    """Smallest distance of a detected corner to the image border [px] (inf: none detected)."""
    reprojection_rms_px: float
    """RMS distance of the detected corners to their reprojection at the fitted plate pose
    [px] (NaN: no pose)."""
    frame: Path | None = None
    """The annotated frame written, if any."""

    @property
    def missing(self) -> tuple[int, ...]:
        """Expected tags not detected."""
        return tuple(i for i in self.expected if i not in self.detected)


@dataclass(frozen=True)
class FramesReport:
    """The result of :func:`check_frames`."""

    robot: str
    views: list[FrameView]
    plate_pose: FloatArray | None
    """(4, 4) fitted base-to-tool pose [m] (None: fewer than 3 tags in both frames)."""
    epipolar_rms_px: float
    """RMS Sampson distance of the corners seen in both frames [px] (NaN: none)."""
    epipolar_max_px: float
    """Largest Sampson distance [px] (NaN: none)."""
    problems: list[str]
    frames: list[Path] = field(default_factory=list)
    elapsed_s: float = 0.0

    @property
    def ok(self) -> bool:
        """No problem: a run can work with these cameras and this rig."""
        return not self.problems

    def table(self) -> str:
        """The report as Markdown tables."""
        lines = [
            "| camera | tags seen | tag size [px] | border margin [px] | reprojection RMS [px] |",
            "|---|---|---|---|---|",
        ]
        for v in self.views:
            seen = f"{len(v.detected)}/{len(v.expected)}"
            if v.missing:
                seen += f" (missing {', '.join(map(str, v.missing))})"
            size = (
                f"{min(v.tag_sizes_px):.1f} - {max(v.tag_sizes_px):.1f}" if v.tag_sizes_px else "-"
            )
            lines.append(
                f"| {v.camera} | {seen} | {size} | {v.border_margin_px:.1f} | "
                f"{v.reprojection_rms_px:.3f} |"
            )
        lines += [
            "",
            "| epipolar RMS [px] | epipolar max [px] | plate pose (base frame) |",
            "|---|---|---|",
        ]
        pose = (
            "not estimated"
            if self.plate_pose is None
            else "at " + ", ".join(f"{x:.3f}" for x in self.plate_pose[:3, 3]) + " m"
        )
        lines.append(f"| {self.epipolar_rms_px:.3f} | {self.epipolar_max_px:.3f} | {pose} |")
        return "\n".join(lines)


def sampson_distances(F: FloatArray, left: FloatArray, right: FloatArray) -> FloatArray:
    r"""Sampson distances :math:`|h_i| / \|\nabla h_i\|` [px] of corresponding pixels
    (k, 2) in the left and right images (paper convention ``s_l^T F s_r = 0``)."""
    zl = np.hstack([left, np.ones((len(left), 1))])
    zr = np.hstack([right, np.ones((len(right), 1))])
    Fr = zr @ F.T  # F z_r
    Fl = zl @ F  # F^T z_l
    h = np.einsum("ki,ki->k", zl, Fr)
    g = np.sqrt(Fr[:, 0] ** 2 + Fr[:, 1] ** 2 + Fl[:, 0] ** 2 + Fl[:, 1] ** 2)
    return np.asarray(np.abs(h) / np.maximum(g, 1e-12), dtype=np.float64)


def fit_rigid(src: FloatArray, dst: FloatArray) -> FloatArray:
    """The (4, 4) rigid transform T minimising sum |T src_i - dst_i|^2 (Kabsch)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, cd - R @ cs
    return T


def check_frames(
    setup: RobotSetup,
    left: NDArray[np.uint8],
    right: NDArray[np.uint8],
    out: Path | None = None,
    detector: str | None = "apriltag",
) -> FramesReport:
    """Check one real stereo pair against the believed rig ``setup.rig`` (see the module).

    Args:
        setup: The robot setup whose rig is the believed one (e.g. with a calibrated rig).
        left, right: (H, W, 3) uint8 RGB frames of the two cameras.
        out: Folder for ``frames_left.png`` / ``frames_right.png``, annotated (None: none).
        detector: Tag detector backend.

    Raises:
        InvalidInputError: a frame whose size is not its camera's in the rig, or a robot
            file without ``[tags]``.
    """
    from ..vision import detect_tags
    from ..vision.overlay import annotate_frame
    from ..world.plate import tag_corners

    t0 = time.perf_counter()
    if setup.tags is None:
        raise InvalidInputError(f"{setup.name}: the robot file has no [tags]: nothing to detect")
    rig = setup.rig
    images = {"left": left, "right": right}
    for cam in CAMERAS:
        c, img = rig.camera(cam), images[cam]
        if img.shape[:2] != (c.height, c.width):
            raise InvalidInputError(
                f"the {cam} frame is {img.shape[1]}x{img.shape[0]} px, the rig's {cam} camera "
                f"{c.width}x{c.height} px: another camera, or another rig"
            )
    ids = tuple(int(i) for i in setup.tags.ids)
    found = {
        cam: {
            i: np.asarray(c, float)
            for i, c in detect_tags(images[cam], setup.tags.family, backend=detector).items()
            if i in ids
        }
        for cam in CAMERAS
    }
    both = [i for i in ids if i in found["left"] and i in found["right"]]
    plate = tag_corners(setup)
    pose = None
    epi = np.array([])
    if both:
        L = np.vstack([found["left"][i] for i in both])
        R = np.vstack([found["right"][i] for i in both])
        epi = sampson_distances(rig.F, L, R)
        if len(both) >= 3:
            s = np.hstack([L, R]).reshape(-1)
            pts = rig.triangulate(s)
            pose = fit_rigid(np.vstack([plate[i] for i in both]), pts)
    views, frames, problems = [], [], []
    for cam in CAMERAS:
        c, seen = rig.camera(cam), found[cam]
        sizes = tuple(
            float(np.linalg.norm(np.roll(q, -1, axis=0) - q, axis=1).mean()) for q in seen.values()
        )
        corners = np.vstack(list(seen.values())) if seen else np.empty((0, 2))
        margin = (
            float(
                np.min(
                    np.concatenate(
                        [
                            corners[:, 0],
                            c.width - corners[:, 0],
                            corners[:, 1],
                            c.height - corners[:, 1],
                        ]
                    )
                )
            )
            if seen
            else float("inf")
        )
        rms = float("nan")
        expected_s = None
        if pose is not None:
            Rw, tw = pose[:3, :3], pose[:3, 3]
            if seen:
                world = np.vstack([plate[i] for i in seen]) @ Rw.T + tw
                proj = c.project(world, check=False).pixels
                rms = float(np.sqrt(np.mean(np.sum((proj - corners) ** 2, axis=1))))
            centres = np.array([plate[i].mean(axis=0) for i in ids]) @ Rw.T + tw
            expected_s = rig.features(centres, check=False)
        path = None
        if out is not None:
            import imageio.v2 as imageio

            out.mkdir(parents=True, exist_ok=True)
            path = out / f"frames_{cam}.png"
            goal = expected_s if expected_s is not None else np.full(4 * len(ids), np.nan)
            ann = annotate_frame(
                images[cam], cam, rig.F, goal, seen, legend=True, goal_label="reprojected centre"
            )
            imageio.imwrite(path, ann)
            frames.append(path)
        view = FrameView(cam, ids, tuple(i for i in ids if i in seen), sizes, margin, rms, path)
        views.append(view)
        where = f"{cam} camera"
        if view.missing:
            problems.append(
                f"{where}: tags {', '.join(map(str, view.missing))} not detected "
                f"(expected {', '.join(map(str, ids))})"
            )
        if seen and margin < MIN_BORDER_PX:
            problems.append(
                f"{where}: a tag corner is {margin:.1f} px from the image border "
                f"(want >= {MIN_BORDER_PX:g} px)"
            )
        small = [i for i, size in zip(view.detected, sizes) if size < MIN_TAG_PX]
        if small:
            problems.append(
                f"{where}: tags {', '.join(map(str, small))} are under {MIN_TAG_PX:g} px wide "
                f"(smallest {min(sizes):.1f} px): move the camera closer"
            )
        if rms > MAX_REPROJECTION_PX:
            problems.append(
                f"{where}: the tags' corners reproject {rms:.2f} px RMS off through the "
                f"believed rig (want <= {MAX_REPROJECTION_PX:g} px): calibrate the rig "
                "('constrained-servo calibrate --images') or give it with --rig"
            )
    if pose is None:
        problems.append(
            f"the plate's pose cannot be estimated: {len(both)} tags seen by both cameras "
            "(at least 3 needed)"
        )
    epi_rms = float(np.sqrt(np.mean(epi**2))) if epi.size else float("nan")
    epi_max = float(np.max(epi)) if epi.size else float("nan")
    if epi.size and epi_rms > MAX_EPIPOLAR_PX:
        problems.append(
            f"the pair is {epi_rms:.2f} px RMS off its epipolar lines (max {epi_max:.2f} px; "
            f"the measurement gate drops pairs beyond {MAX_EPIPOLAR_PX:g} px): the rig's F does "
            "not fit these cameras: calibrate them"
        )
    return FramesReport(
        setup.name, views, pose, epi_rms, epi_max, problems, frames, time.perf_counter() - t0
    )
