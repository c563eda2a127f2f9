"""One image-in-the-loop run, put together: world, believed rig, F, controller, loop.

What ``constrained-servo run --world mujoco`` and ``demo --world mujoco`` do, callable from
Python. The world renders with the setup's (true) rig; the controller believes the rig of
``rig_file`` (default: the same, i.e. a perfect calibration) and takes F from that rig or
estimates it from the tag correspondences of a short calibration run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._types import FloatArray
from ..exceptions import InvalidInputError, UnknownNameError, VisibilityError
from ..geometry.perturb import RigError, apply_rig_error
from ..geometry.stereo import StereoRig
from ..geometry.target_goal import GoalMode
from ..robot.joints import velocity_position_limits
from ..robot.setup import RobotSetup
from ..robot.target import TargetMotion, TargetSpec
from ..servo import TargetGoalSource
from ..servo.target import fit_bound
from .image_loop import DEFAULT_WORLD_DT, CameraTiming, simulate_images
from .simulation import Trace, make_controller

if TYPE_CHECKING:
    from ..controller.controller import StereoServoController

if TYPE_CHECKING:
    from ..runtime.interfaces import World

FUNDAMENTAL_SOURCES: tuple[str, ...] = ("rig", "estimated")


@dataclass(frozen=True)
class WorldRun:
    """Settings of an image-in-the-loop run (the CLI's ``--world mujoco`` options)."""

    camera_rate_hz: float = 30.0
    latency_s: float | None = None
    predict: bool = False
    rig_file: Path | None = None
    fundamental: str = "rig"
    noise_std: float = 0.0
    seed: int = 0
    calibration_views: int = 12
    detector: str | None = None
    gate: bool = True
    """Gate the measured features (:class:`~constrained_servo.controller.gating.MeasurementGate`
    with its default thresholds): on in image loops, where a tracker can return a tag at a
    wrong place; the controller's own default (off) is for callers who know their noise."""
    rig_error: RigError | None = None
    """Perturb the believed rig's extrinsics (``--rig-error``,
    :func:`~constrained_servo.geometry.perturb.apply_rig_error`); the world's stay true."""

    def __post_init__(self) -> None:
        if self.fundamental not in FUNDAMENTAL_SOURCES:
            raise UnknownNameError(
                f"unknown fundamental source {self.fundamental!r}; valid choices: "
                f"{', '.join(FUNDAMENTAL_SOURCES)}"
            )

    @property
    def timing(self) -> CameraTiming:
        """The camera timing of the run."""
        return CameraTiming(self.camera_rate_hz, self.latency_s, self.predict)


def believed_rig(
    setup: RobotSetup, rig_file: Path | None, rig_error: RigError | None = None
) -> StereoRig:
    """The rig the controller believes: from ``rig_file`` (a calibration), or the setup's,
    perturbed by ``rig_error`` when given."""
    if rig_file is None:
        rig = setup.rig
    else:
        from ..robot.setup import load_rig

        rig = load_rig(rig_file)
    return rig if rig_error is None else apply_rig_error(rig, rig_error)


def correspondences(
    world: World,
    setup: RobotSetup,
    views: int,
    seed: int,
    detector: str | None = None,
    rig: StereoRig | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Tag-corner correspondences (N, 2) in both images, over random arm poses near the path.

    The arm visits ``views`` configurations between start and goal (plus a seeded
    perturbation); every tag corner seen in both images is one correspondence. With ``rig``,
    the corners are undistorted with its cameras' lenses (pinhole pixels, as F relates).
    """
    from ..vision import detect_tags, undistort_pixels

    rng = np.random.default_rng(seed)
    family = setup.tags.family if setup.tags is not None else "tag36h11"
    left: list[FloatArray] = []
    right: list[FloatArray] = []
    for a in np.linspace(0.0, 1.0, views):
        qs, qg = setup.angles(setup.q_start), setup.angles(setup.q_goal)
        q = (1 - a) * qs + a * qg + rng.normal(scale=0.05, size=setup.model.nv)
        q = np.clip(q, *velocity_position_limits(setup.model))
        world.reset(setup.configuration(q))
        frame = world.render()
        tl = detect_tags(frame.left, family, backend=detector)
        tr = detect_tags(frame.right, family, backend=detector)
        for tag_id in sorted(set(tl) & set(tr)):
            left.append(tl[tag_id])
            right.append(tr[tag_id])
    if not left:
        raise InvalidInputError("no tag was seen in both images during the calibration run")
    pl, pr = np.concatenate(left), np.concatenate(right)
    if rig is not None:
        pl, pr = undistort_pixels(pl, rig.left), undistort_pixels(pr, rig.right)
    return pl, pr


def run_in_world(
    setup: RobotSetup,
    law: str,
    steps: int,
    settings: WorldRun | None = None,
    q_start: FloatArray | None = None,
    q_goal: FloatArray | None = None,
    gain: float | None = None,
    dt: float | None = None,
    controller_options: dict[str, Any] | None = None,
    world: World | None = None,
    progress: bool = False,
    on_step: Any = None,
    on_frame: Any = None,
    target: TargetSpec | None = None,
    motion: TargetMotion | None = None,
    target_goal: GoalMode = "live",
    feedforward: bool = True,
) -> Trace:
    """Servo ``setup``'s arm in the MuJoCo world from its rendered images.

    Args:
        setup: The robot setup; its rig is the world's true rig.
        law: The control law name.
        steps: Control cycles.
        settings: Camera timing, believed rig, source of F, sensor noise.
        q_start: Start configuration [rad].
        q_goal: Goal configuration [rad], where the goal images are rendered.
        gain: Task gain [1/s] (the setup's unless given).
        dt: Control period [s] (default 2 ms).
        controller_options: More keyword arguments of :func:`make_controller`
            (``jacobian``, ``posture_gain``, ``qp``, ``accelerate``; a ``gate`` here
            overrides ``settings.gate``).
        world: A world to reuse (built from ``setup`` otherwise, and closed at the end).
        progress: Show a progress bar.
        on_step: Called after each cycle with (k, q, output), e.g. a live viewer.
        on_frame: Called with each frame (see :func:`simulate_images`).
        target: Servo to this target (placed in the world, moved by ``motion``) instead of
            the goal images of ``q_goal``: s* from its tags in every frame
            (:class:`~constrained_servo.servo.TargetGoalSource`); a ``world`` given must
            hold it.
        motion: How the target moves (default: it stays put).
        target_goal: ``"live"`` (s* from every frame) or ``"once"`` (from the first).
        feedforward: Feed the goal's image velocity forward (``live``).
    """
    from ..world import MujocoWorld, WorldOptions

    settings = settings or WorldRun()
    rig = believed_rig(setup, settings.rig_file, settings.rig_error)
    own: MujocoWorld | None = None  # a world built here, closed here
    if world is None:
        own = MujocoWorld(
            setup,
            options=WorldOptions(noise_std=settings.noise_std, seed=settings.seed),
            target=target,
            motion=motion,
        )
        world = own
    try:
        if settings.fundamental == "estimated":
            rig = rig.with_fundamental(_estimated_fundamental(world, setup, settings, rig))
        believed = with_rig(setup, rig)
        options = {"gate": settings.gate, **(controller_options or {})}
        controller = make_controller(
            believed, law, gain, DEFAULT_WORLD_DT if dt is None else dt, **options
        )
        from .image_loop import Measurement

        source = None
        if target is not None:
            source = TargetGoalSource(
                target,
                rig,
                setup.points_tool,
                mode=target_goal,
                feedforward=feedforward,
                max_rms_m=fit_bound(settings.rig_error),
            )
        try:
            measure = Measurement(
                setup,
                settings.detector,
                rig=rig,
                target_ids=() if target is None else target.ids,
                target_family=None if target is None else target.family,
            )
            trace = simulate_images(
                setup,
                controller,
                world,
                steps,
                q_start,
                q_goal,
                settings.timing,
                on_step=on_step,
                on_frame=on_frame,
                progress=progress,
                measure=measure,
                goal_source=source,
            )
        except VisibilityError as e:
            if "goal images" not in str(e):
                raise
            from ..setup.setup_check import goal_views_error

            raise goal_views_error(
                setup, world, setup.q_goal if q_goal is None else q_goal, e, settings.detector
            ) from e
    finally:
        if own is not None:
            own.close()
    trace.extra["fundamental"] = settings.fundamental
    trace.extra["detector"] = measure.detector
    trace.extra["gate_on"] = controller.gate is not None  # "gate" is the per-cycle reasons
    trace.extra["rig_file"] = None if settings.rig_file is None else str(settings.rig_file)
    trace.extra["rig_error"] = None if settings.rig_error is None else list(settings.rig_error)
    return trace


def run_kinematic_target(
    setup: RobotSetup,
    controller: StereoServoController,
    steps: int,
    target: TargetSpec,
    motion: TargetMotion | None = None,
    target_goal: GoalMode = "live",
    feedforward: bool = True,
    q_start: FloatArray | None = None,
    q_goal: FloatArray | None = None,
    noise_px: float = 0.0,
    seed: int = 0,
    on_step: Any = None,
    rig_error: RigError | None = None,
) -> Trace:
    """Servo to a target in the kinematic world: exact projections plus noise, a frame every
    control cycle with no latency (as :func:`~constrained_servo.simulate`), through the image
    loop and its servo cycle (the goal from the target's tags in every frame).

    The world projects with ``setup.rig`` (the truth); the controller's rig is the one it
    believes (e.g. perturbed by ``--rig-error``, given as ``rig_error`` so that the target's
    fit tolerates the distortion it causes: :func:`~constrained_servo.servo.target.fit_bound`),
    and so is the goal's.
    """
    from ..world.kinematic import KinematicWorld

    world = KinematicWorld(setup, noise_px=noise_px, seed=seed, target=target, motion=motion)
    source = TargetGoalSource(
        target,
        controller.rig,
        setup.points_tool,
        mode=target_goal,
        feedforward=feedforward,
        max_rms_m=fit_bound(rig_error),
    )
    timing = CameraTiming(rate_hz=1.0 / controller.dt, latency_s=0.0)
    return simulate_images(
        setup,
        controller,
        world,
        steps,
        q_start,
        q_goal,
        timing,
        on_step=on_step,
        goal_source=source,
    )


def _estimated_fundamental(
    world: World, setup: RobotSetup, settings: WorldRun, rig: StereoRig | None = None
) -> FloatArray:
    """F from correspondences alone: the rig file's ``[fundamental] F_estimated`` (written
    by ``calibrate`` from the board corners) when it has one, else the tag corners of a
    short calibration run of ``settings.calibration_views`` poses."""
    from ..exceptions import RobotConfigError
    from ..vision import estimate_fundamental

    if settings.rig_file is not None:
        from ..setup.calibration import read_fundamental

        try:
            return read_fundamental(settings.rig_file, "F_estimated")
        except RobotConfigError:
            pass  # a rig file without it: estimate here
    pl, pr = correspondences(
        world, setup, settings.calibration_views, settings.seed, settings.detector, rig=rig
    )
    return estimate_fundamental(pl, pr)


def with_rig(setup: RobotSetup, rig: StereoRig) -> RobotSetup:
    """The setup with ``rig`` in place of its own (the rig a controller believes)."""
    import dataclasses

    return dataclasses.replace(setup, rig=rig)


class FrameRecorder:
    """Keeps the first and last stereo frames of a run and a subsampled left-camera movie."""

    def __init__(self, every: int = 3) -> None:
        self.every = every
        self.first: tuple[Any, FloatArray] | None = None
        self.last: tuple[Any, FloatArray] | None = None
        self.movie: list[NDArray[np.uint8]] = []

    def __call__(self, index: int, frame: Any, s: FloatArray, valid: NDArray[np.bool_]) -> None:
        if self.first is None:
            self.first = (frame, s)
        self.last = (frame, s)
        if index % self.every == 0:
            self.movie.append(frame.left)


def write_frames(
    recorder: FrameRecorder,
    rig: StereoRig,
    s_goal: FloatArray,
    family: str,
    out: Path,
    fps: float,
    detector: str | None = None,
) -> list[Path]:
    """PNG frames (start and end, both cameras, annotated) and a GIF of the left camera."""
    import imageio.v2 as imageio

    from ..vision import detect_tags
    from ..vision.overlay import annotate_frame

    written: list[Path] = []
    for name, item in (("start", recorder.first), ("end", recorder.last)):
        if item is None:
            continue
        frame, s = item
        for cam in ("left", "right"):
            img = getattr(frame, cam)
            ann = annotate_frame(
                img, cam, rig.F, s_goal, detect_tags(img, family, backend=detector), s, legend=True
            )
            path = out / f"frame_{name}_{cam}.png"
            imageio.imwrite(path, ann)
            written.append(path)
    if recorder.movie:
        path = out / "left_camera.gif"
        movie = cast(list[ArrayLike], recorder.movie)  # imageio types its frames as a list
        imageio.mimsave(path, movie, duration=1.0 / fps, loop=0)
        written.append(path)
    return written
