"""Study ``images`` (paper, section 5.2 from rendered images): mono vs stereo on detected tags.

The MuJoCo world renders the arm's tag plate with the true rig; the controller servos from
the tags the AprilTag library (``pupil-apriltags``) detects in those images
(:func:`~constrained_servo.loops.image_loop.simulate_images`: goal images rendered at the goal
configuration and detected, frames at ``--camera-rate`` held between frames, one camera
period of latency). ``--positions`` rig positions (the mono-vs-stereo generation, keeping rigs
that see every tag with a margin at start and goal) times ``--seeds`` seeds of the sensor
noise (Gaussian grey levels on every pixel). Every run lasts until it settles (the control
points' net speed over ``--settle-window`` below ``--settle-speed``) or the cap
``--duration``; each run is classified reached (at the goal: <= 5 mm and <= 2 px), stalled
(the controller's 'stalled' report), settled elsewhere or unsettled (moving at
the cap).

Conditions: **detected** (the features as detected) and **paper** (the paper's error model:
the detected s* plus ``--goal-noise`` px of seeded Gaussian error), laws left, right and
stereo; extras at the first ``--extra-positions`` positions, one seed (``--extras``): the
constrained law, OpenCV's detector, the pose re-estimated from the detections every cycle
(screw peaks), higher sensor noise, the adaptive gain, dim light. Units of every interval are
rig positions: the seeds of one position share its rig and goal, so they are correlated, and
the bootstrap resamples positions (each carrying all its runs), never runs; no interval is
given for fewer than :data:`~constrained_servo.studies.verdicts.MIN_BOOTSTRAP_N` positions.
Positions whose mean error is more than ``OUTLIER_MADS`` scaled MADs from the median are
listed, and the ratios are given with and without them.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray
from ..exceptions import ConstrainedServoError, InvalidInputError, LoopAbortedError
from ..geometry.stereo import StereoRig
from ..laws.output import ControlStatus
from ..laws.reference import AdaptiveGain
from ..laws.registry import rows_of
from ..loops.metrics import rms_pixel_error
from ..loops.simulation import REACHED_3D_M, REACHED_PX
from ..robot.kinematics import KinematicState
from ..vision import BACKENDS
from . import figures, stats
from .common import robot
from .framework import CHECK_KIND, Claim, Context, Option, declare
from .mono_vs_stereo import (
    DEFAULT_GEOMETRY,
    PAPER,
    PAPER_RATIO,
    paper_ratio_band,
    paper_ratio_text,
)
from .outcomes import SETTLING_OUTCOMES, Outcome, classify
from .report import Report
from .rigs import generate_rigs, with_rig
from .smoothness import screw_measures
from .verdicts import (
    CONTRADICTED,
    MIN_BOOTSTRAP_N,
    NOT_TESTABLE,
    QUALITATIVE,
    Ruling,
    check_verdict,
    direction_verdict,
    relative_band,
    value_verdict,
)

if TYPE_CHECKING:
    from ..runtime.interfaces import World

NAME = "images"
LAWS = ("left", "right", "stereo", "constrained")
#: Laws of the two main conditions (the claims are about them).
MAIN_LAWS = ("left", "right", "stereo")
SMOOTH_LAWS = ("left", "right", "stereo")
MONO = ("left", "right")
#: Paper: right / left mean 3-D error.
PAPER_RIGHT_LEFT = PAPER["right"][0] / PAPER["left"][0]
#: Brightness of the dim-light condition (a factor of the default scene's lights).
DIM_LIGHT = 0.25
#: Sensor noise of the 'noisy' extra [grey levels].
HIGH_NOISE = 6.0
#: Main conditions: key -> what the report calls them.
CONDITIONS = {
    "detected": "detected features",
    "paper": "paper's error model (detected s* + Gaussian error)",
}
#: Extra conditions at the first ``--extra-positions`` positions: key -> description.
EXTRAS = {
    "constrained": "constrained law, detected features",
    "opencv": "OpenCV's detector (cv2.aruco, AprilTag refinement)",
    "estimated": "pose re-estimated from the detections every cycle",
    "noisy": f"sensor noise {HIGH_NOISE:g} grey levels",
    "adaptive": "adaptive gain shared by the laws",
    "dim": f"dim light ({DIM_LIGHT:g} of the default)",
}
#: Outcome of a run, in the order they are decided (:func:`~.outcomes.classify`).
OUTCOMES = SETTLING_OUTCOMES
#: Tags must stay this far inside both images at start and goal [px] (tags are ~50 px wide).
TAG_MARGIN_PX = 40.0
#: A position is an outlier when its mean error is this many scaled MADs from the median.
OUTLIER_MADS = 3.0
#: MAD to a normal standard deviation.
MAD_SCALE = 1.4826
#: Equivalence band of the predicted 2-D ratio under the paper's error model.
CHECK_BAND = 0.25
#: Practical margin of "the right camera is worse": a ratio within 1 ± 0.1 is no difference.
CAMERA_RATIO_MARGIN = 0.1
#: Practical margin of "several times stereo's variance": the ratio must exceed 1 + 1 = 2.
SEVERAL_MARGIN = 1.0
#: Practical margin of "mono shows peaks, stereo does not" [peaks per run].
PEAKS_MARGIN = 0.5


@dataclasses.dataclass(frozen=True)
class ImageTask:
    """One rig position, one seed, one condition: its laws in one rendered world.

    Attributes:
        position: Rig position index.
        replicate: Seed index at this position (0 .. ``--seeds`` - 1).
        robot: Robot name or TOML path.
        rig: The true (and believed) rig.
        condition: A key of :data:`CONDITIONS` or :data:`EXTRAS`.
        laws: The laws run.
        noise_std: Sensor noise [grey levels].
        goal_noise_px: Gaussian error added to the detected s* [px] (0: none).
        gain: Fixed gain [1/s] or adaptive-gain parameters (g0, g_inf, slope).
        jacobian: ``current`` or ``estimated``.
        steps: Cap on the control cycles.
        dt: Control period [s].
        rate_hz: Camera rate [Hz].
        settle_speed: Settled below this net speed of every point [m/s] ...
        settle_window: ... over this window [s].
        seed: Seed of the sensor noise and of the goal error.
        keep_traces: Run to the cap and return the traces (figures); the numbers are taken at
            the settling cycle all the same (the run up to it is the same).
        light: Brightness of the scene's lights (1: the default scene).
        detector: Tag detector, one of :data:`~constrained_servo.vision.BACKENDS`.
    """

    position: int
    replicate: int
    robot: str
    rig: StereoRig
    condition: str
    laws: tuple[str, ...]
    noise_std: float
    goal_noise_px: float
    gain: float | tuple[float, float, float]
    jacobian: str
    steps: int
    dt: float
    rate_hz: float
    settle_speed: float
    settle_window: float
    seed: int
    keep_traces: bool = False
    light: float = 1.0
    detector: str = "apriltag"


class RunOutcome(NamedTuple):
    """What one law reached from detected features (at its settling cycle or the cap)."""

    error_3d_m: float
    error_px: float
    """RMS image distance to s* in the law's own camera(s) [px] (true features)."""
    outcome: str
    settled: bool
    duration_s: float
    stalled: bool
    stall_time_s: float | None
    detected_fraction: float
    peaks: int
    total_variation_v: float


class ImageOutcome(NamedTuple):
    """Every law of one task."""

    position: int
    replicate: int
    condition: str
    outcomes: dict[str, RunOutcome]
    failures: dict[str, str]
    traces: dict[str, Any] | None
    cpu_s: float = 0.0
    """CPU time of the task [s], every thread of its process (rendering included)."""


class _Settled(Exception):
    """Raised by the step callback to end a run that has settled."""


class _GreyNoise:
    """The world with its frames turned grey and seeded Gaussian noise added to them.

    The world adds one draw per pixel to all three channels, so this is the same noise on
    the grey image the detector sees. The draw is OpenCV's (``cv2.randn``, about four times
    faster than numpy's on 640x480 frames), reseeded for every image from this world's own
    seeded generator, so a frame's noise depends on the seed and the frame's index only."""

    def __init__(self, world: World, std: float, seed: int) -> None:
        self._world = world
        self._std = float(std)
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6E0]))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._world, name)

    def render(self) -> Any:
        import cv2

        from ..vision.tags import as_grey_image

        frame = self._world.render()
        out = []
        for img in (frame.left, frame.right):
            g = as_grey_image(img)
            if self._std > 0:
                noise = np.empty(g.shape, np.float32)
                cv2.setRNGSeed(int(self._rng.integers(1, 2**31 - 1)))
                cv2.randn(noise, 0.0, self._std)  # type: ignore[call-overload]
                out.append(cv2.add(g, noise, dtype=cv2.CV_8U))  # rounded, saturated 0..255
            else:
                out.append(g)
        return frame._replace(left=out[0], right=out[1])


def measurement(setup: Any, detector: str) -> Any:
    """The loop's tag tracker, with no time budget on its whole-image searches: the detections
    then depend on the images only, not on how loaded the machine is."""
    from ..loops.image_loop import Measurement

    return Measurement(setup, detector, full_budget_s=math.inf)


class _GoalError:
    """The loop's measurement, with seeded Gaussian error on its first result (the goal); the
    same seed gives the same error (every law of a task gets the same s* error)."""

    def __init__(self, inner: Any, std: float, seed: int) -> None:
        self.inner = inner
        self.std = float(std)
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0x60A1]))
        self.goal: FloatArray | None = None
        self.fractions: list[float] = []

    @property
    def ambiguous_ids(self) -> list[int]:
        return list(self.inner.ambiguous_ids)

    def reset(self) -> None:
        self.inner.reset()

    def __call__(self, frame: Any) -> tuple[FloatArray, NDArray[np.bool_]]:
        s, valid = self.inner(frame)
        if self.goal is None:
            if self.std > 0:
                s = s + self.rng.normal(0.0, self.std, s.shape)
            self.goal = np.array(s, dtype=float)
        else:
            self.fractions.append(float(np.mean(valid)))
        return s, valid


class _Watch:
    """Per cycle: the true points, the status and the screw; settles the run (early stop)."""

    def __init__(self, world: World, dt: float, speed: float, window: float, stop: bool) -> None:
        self.world, self.dt, self.speed, self.stop = world, dt, speed, stop
        self.window = max(1, int(round(window / dt)))
        self.points: list[FloatArray] = []
        self.status: list[str] = []
        self.screw: list[FloatArray] = []
        self.settled_at: int | None = None  # cycles run when it settled

    def __call__(self, k: int, q: FloatArray, out: Any) -> None:
        self.points.append(self.world.points_world())  # the state after cycle k
        self.status.append(str(out.status))
        self.screw.append(np.array(out.screw, dtype=float))
        n = len(self.points)
        if self.settled_at is None and n > self.window:
            moved = np.linalg.norm(self.points[-1] - self.points[-1 - self.window], axis=1)
            if float(moved.max()) / (self.window * self.dt) < self.speed:
                self.settled_at = n
                if self.stop:
                    raise _Settled


def _gain(g: float | tuple[float, float, float]) -> float | AdaptiveGain:
    return AdaptiveGain(*g) if isinstance(g, tuple) else float(g)


def own_features(law: str, m: int) -> NDArray[np.intp]:
    """Indices of a law's camera(s) in the (4m,) feature vector (m points of (ul, vl, ur, vr))."""
    rows = rows_of(law, m)
    return np.arange(4 * m) if rows is None else rows


def run_law(
    task: ImageTask, setup: Any, believed: Any, world: World, law: str, goal_points: FloatArray
) -> tuple[RunOutcome, Any]:
    """One law until it settles or the cap; its outcome and (``keep_traces``) its trace."""
    from ..loops.image_loop import CameraTiming, simulate_images
    from ..loops.simulation import make_controller

    ctrl = make_controller(believed, law, gain=_gain(task.gain), dt=task.dt, jacobian=task.jacobian)
    # the same error on s* for every law of the task: one s*, as in the paper
    measure = _GoalError(measurement(setup, task.detector), task.goal_noise_px, task.seed)
    watch = _Watch(world, task.dt, task.settle_speed, task.settle_window, stop=not task.keep_traces)
    trace = None
    try:
        trace = simulate_images(
            setup,
            ctrl,
            world,
            task.steps,
            timing=CameraTiming(task.rate_hz),
            measure=measure,
            on_step=watch,
        )
    except LoopAbortedError as e:
        if not isinstance(e.__cause__, _Settled):
            raise
    n = watch.settled_at or len(watch.points)
    if n < 1 or measure.goal is None:
        raise LoopAbortedError(f"the {law} law ran no cycle")
    pts = watch.points[n - 1]
    idx = own_features(law, len(pts))
    s_true = world.rig.features(pts, check=False)
    status = watch.status[:n]
    stalled = status[-1] == ControlStatus.STALLED
    stall_k = n - 1
    while stalled and stall_k > 0 and status[stall_k - 1] == ControlStatus.STALLED:
        stall_k -= 1
    err3 = float(np.linalg.norm(pts - goal_points, axis=1).mean())
    reached = bool(err3 <= REACHED_3D_M and rms_pixel_error(s_true - measure.goal) <= REACHED_PX)
    settled = watch.settled_at is not None
    outcome = classify(reached, bool(stalled), settled)
    screws = np.array(watch.screw[:n])
    # the screw only changes when a frame arrives: measure it at the camera rate
    # and from the first command (no features before the first frame arrives)
    per_frame = max(1, round(1.0 / (task.rate_hz * task.dt)))
    moving = np.flatnonzero(np.linalg.norm(screws, axis=1) > 0)
    screw = screws[moving[0] :: per_frame] if len(moving) else screws[:1]
    sm = screw_measures(screw, 0.25)
    frac = float(np.mean(measure.fractions)) if measure.fractions else 0.0
    return RunOutcome(
        err3,
        rms_pixel_error((s_true - measure.goal)[idx]),
        outcome,
        settled,
        n * task.dt,
        stalled,
        stall_k * task.dt if stalled else None,
        frac,
        sm.peaks,
        sm.total_variation_v,
    ), trace


def run_images(task: ImageTask) -> ImageOutcome:
    """Render the world with the task's rig and servo every law from its detections."""
    from ..world import MujocoWorld, WorldOptions

    cpu = time.process_time()
    setup = robot(task.robot)
    believed = with_rig(setup, task.rig)
    inner = MujocoWorld(setup, rig=task.rig, options=WorldOptions(light=task.light))
    world = _GreyNoise(inner, task.noise_std, task.seed)
    outcomes: dict[str, RunOutcome] = {}
    failures: dict[str, str] = {}
    traces: dict[str, Any] = {}
    try:
        inner.reset(setup.q_goal)
        goal_points = inner.points_world()
        for law in task.laws:
            try:
                outcomes[law], tr = run_law(task, setup, believed, world, law, goal_points)
            except ConstrainedServoError as e:
                failures[law] = f"{type(e).__name__}: {e}"
                continue
            if task.keep_traces and tr is not None:
                traces[law] = tr
    finally:
        inner.close()
    return ImageOutcome(
        task.position,
        task.replicate,
        task.condition,
        outcomes,
        failures,
        traces if task.keep_traces else None,
        time.process_time() - cpu,
    )


def visible_rigs(ctx: Context) -> list[StereoRig]:
    """The first ``--positions`` generated rigs that see every tag at start and goal."""
    setup = robot(ctx.robot)
    geo = dataclasses.replace(DEFAULT_GEOMETRY, distance_m=ctx.distance, baseline_m=ctx.baseline)
    kin = KinematicState(setup.model, setup.tool_frame)
    pts = []
    for q in (setup.q_start, setup.q_goal):
        kin.update(q)
        pts.append(kin.points_world(setup.points_tool))
    out = []
    for cand in generate_rigs(setup, 4 * ctx.positions, ctx.seed, geo):
        if all(
            cand.rig.in_images(cand.rig.features(p, check=False), TAG_MARGIN_PX).all() for p in pts
        ):
            out.append(cand.rig)
        if len(out) == ctx.positions:
            break
    return out


def tasks(ctx: Context) -> list[ImageTask]:
    """Both main conditions at every position and seed; the extras at the first positions."""
    if ctx.detector == "apriltag" and importlib.util.find_spec("pupil_apriltags") is None:
        raise InvalidInputError(
            "images: --detector apriltag needs the AprilTag library "
            "(pip install pupil-apriltags), or use --detector opencv"
        )
    steps = int(round(ctx.duration / ctx.dt))
    out = []
    base = dict(
        robot=ctx.robot,
        noise_std=float(ctx.noise),
        goal_noise_px=0.0,
        gain=ctx.gain,
        jacobian="current",
        steps=steps,
        dt=ctx.dt,
        rate_hz=ctx.camera_rate,
        settle_speed=1e-3 * ctx.settle_speed,
        settle_window=ctx.settle_window,
        detector=ctx.detector,
    )
    extras = _extras(ctx)
    for i, rig in enumerate(visible_rigs(ctx)):

        def task(
            condition: str,
            key: int,
            laws: tuple[str, ...],
            j: int = 0,
            i: int = i,
            rig: StereoRig = rig,
            **kw: Any,
        ) -> ImageTask:
            fields = {**base, **kw}
            return ImageTask(
                i, j, rig=rig, condition=condition, laws=laws, seed=ctx.seed_of(i, key, j), **fields
            )

        for j in range(ctx.seeds):
            out.append(task("detected", 0, MAIN_LAWS, j, keep_traces=(i == 0 and j == 0)))
        for j in range(ctx.paper_seeds):
            out.append(task("paper", 1, MAIN_LAWS, j, goal_noise_px=float(ctx.goal_noise)))
        if i >= ctx.extra_positions:
            continue
        for x in extras:
            if x == "constrained":
                out.append(task(x, 0, ("constrained",)))  # the seed of 'detected', replicate 0
            elif x == "opencv":
                out.append(task(x, 300, MAIN_LAWS, detector="opencv"))
            elif x == "estimated":
                out.append(task(x, 200, SMOOTH_LAWS, jacobian="estimated", keep_traces=(i == 0)))
            elif x == "noisy":
                out.append(task(x, 400, MAIN_LAWS, noise_std=HIGH_NOISE))
            elif x == "adaptive":
                out.append(task(x, 100, MAIN_LAWS, gain=tuple(ctx.adaptive_gain)))
            elif x == "dim":
                out.append(task(x, 500, MAIN_LAWS, light=DIM_LIGHT))
    return out


def _extras(ctx: Context) -> list[str]:
    return [x for x in dict.fromkeys(ctx.extras) if x != "none"]


# -- statistics over positions (clusters of runs) -------------------------------------------


class Clusters(NamedTuple):
    """Per rig position (rows) the sum, sum of squares and count of a law's run values."""

    positions: list[int]
    s1: FloatArray
    s2: FloatArray
    nruns: FloatArray

    @property
    def means(self) -> FloatArray:
        """Mean per position (NaN where no run)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.s1 / self.nruns


def clusters(values: dict[int, list[float]], positions: Sequence[int]) -> Clusters:
    """:class:`Clusters` of ``values`` (position -> run values) over ``positions``."""
    rows = [np.asarray(values.get(p, []), float) for p in positions]
    return Clusters(
        list(positions),
        np.array([r.sum() for r in rows]),
        np.array([(r * r).sum() for r in rows]),
        np.array([float(len(r)) for r in rows]),
    )


def _mean_of(s1: Any, c: Any, axis: int = -1) -> Any:
    return np.sum(s1, axis=axis) / np.sum(c, axis=axis)


def _var_of(s1: Any, s2: Any, c: Any, axis: int = -1) -> Any:
    """Sample variance (ddof 1) of the runs from their per-position sums; NaN below 2 runs."""
    n = np.sum(c, axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        m = np.sum(s1, axis=axis) / n
        v = np.maximum(np.sum(s2, axis=axis) / n - m * m, 0.0) * n / np.maximum(n - 1, 1)
    return np.where(n >= 2, v, np.nan)


def _cluster_ci(
    arrays: Sequence[FloatArray], statistic: Callable[..., Any], n: int, seed: int
) -> stats.Interval:
    """The statistic over all runs and its interval by resampling positions (paired rows);
    no interval (NaN bounds) below :data:`MIN_BOOTSTRAP_N` positions."""
    value = float(statistic(*arrays))
    if n < MIN_BOOTSTRAP_N:
        return stats.Interval(value, math.nan, math.nan)
    iv = stats.bootstrap_ci(arrays, statistic, seed, paired=True)
    return stats.Interval(value, iv.low, iv.high)


def _put(d: dict[str, Any], key: str, iv: stats.Interval) -> None:
    d[key] = iv.value
    d[key + "_ci95"] = [iv.low, iv.high] if np.isfinite(iv.low) and np.isfinite(iv.high) else None


def outliers(means: FloatArray, k: float = OUTLIER_MADS) -> tuple[NDArray[np.bool_], FloatArray]:
    """Which values lie more than ``k`` scaled MADs (1.4826 MAD) from the median, and each
    value's robust z score; none when the MAD is 0 (at least half the values are equal)."""
    x = np.asarray(means, float)
    med = float(np.median(x)) if x.size else math.nan
    mad = MAD_SCALE * float(np.median(np.abs(x - med))) if x.size else 0.0
    if not mad > 0:
        return np.zeros(x.shape, bool), np.zeros(x.shape)
    z = (x - med) / mad
    return np.abs(z) > k, z


def _ratio_mono(ll: Any, lc: Any, rl: Any, rc: Any, sl: Any, sc: Any, axis: int = -1) -> Any:
    return (_mean_of(ll, lc, axis) + _mean_of(rl, rc, axis)) / 2 / _mean_of(sl, sc, axis)


def _ratio(a1: Any, ac: Any, b1: Any, bc: Any, axis: int = -1) -> Any:
    return _mean_of(a1, ac, axis) / _mean_of(b1, bc, axis)


def _var_ratio(a1: Any, a2: Any, ac: Any, b1: Any, b2: Any, bc: Any, axis: int = -1) -> Any:
    return _var_of(a1, a2, ac, axis) / np.maximum(_var_of(b1, b2, bc, axis), 1e-300)


def _mono_var_ratio(
    l1: Any, l2: Any, lc: Any, r1: Any, r2: Any, rc: Any, s1: Any, s2: Any, sc: Any, axis: int = -1
) -> Any:
    pooled = _var_of(
        np.concatenate([l1, r1], axis=axis),
        np.concatenate([l2, r2], axis=axis),
        np.concatenate([lc, rc], axis=axis),
        axis,
    )
    return pooled / np.maximum(_var_of(s1, s2, sc, axis), 1e-300)


def _values(
    rs: Sequence[ImageOutcome],
    law: str,
    field: str,
    keep: Callable[[RunOutcome], bool] = lambda o: True,
) -> dict[int, list[float]]:
    out: dict[int, list[float]] = {}
    for r in rs:
        o = r.outcomes.get(law)
        if o is not None and keep(o):
            out.setdefault(r.position, []).append(float(getattr(o, field)))
    return out


def condition_summary(rs: Sequence[ImageOutcome], laws: Sequence[str], seed: int) -> dict[str, Any]:
    """One condition: per law the outcomes and the errors of all and of reached runs; the
    ratios (all runs, reached runs, without outliers); the outlier positions."""
    positions = sorted({r.position for r in rs if all(law in r.outcomes for law in laws)})
    rs = [r for r in rs if r.position in positions]
    n = len(positions)
    d: dict[str, Any] = {
        "positions": n,
        "runs": len(rs),
        "units": "rig positions",
        "position_ids": positions,
        "laws": {},
    }
    cl: dict[str, Clusters] = {}
    cl_reached: dict[str, Clusters] = {}
    for k, law in enumerate(laws):
        runs = [r.outcomes[law] for r in rs]
        e: dict[str, Any] = {"runs": len(runs)}
        e["outcomes"] = {
            o: float(np.mean([x.outcome == o for x in runs])) if runs else math.nan
            for o in OUTCOMES
        }
        e["settled_fraction"] = float(np.mean([x.settled for x in runs])) if runs else math.nan
        e["mean_duration_s"] = float(np.mean([x.duration_s for x in runs])) if runs else math.nan
        e["detected_fraction"] = (
            float(np.mean([x.detected_fraction for x in runs])) if runs else math.nan
        )
        c = cl[law] = clusters(_values(rs, law, "error_3d_m"), positions)
        cr = cl_reached[law] = clusters(
            _values(rs, law, "error_3d_m", lambda o: o.outcome == Outcome.REACHED), positions
        )
        s = seed + 10 * k
        _put(e, "mean_3d_error_m", _cluster_ci([c.s1, c.nruns], _mean_of, n, s))
        _put(e, "var_3d_error_m2", _cluster_ci([c.s1, c.s2, c.nruns], _var_of, n, s + 1))
        e["errors_3d_m"] = [float(x) for x in c.means]  # per position, mean over its seeds
        nr = int(np.count_nonzero(cr.nruns))
        e["reached_runs"] = int(cr.nruns.sum())
        e["reached_positions"] = nr
        keep = cr.nruns > 0
        if nr:
            _put(
                e,
                "reached_mean_3d_error_m",
                _cluster_ci([cr.s1[keep], cr.nruns[keep]], _mean_of, nr, s + 2),
            )
        cpx = clusters(_values(rs, law, "error_px"), positions)
        _put(e, "mean_error_px", _cluster_ci([cpx.s1, cpx.nruns], _mean_of, n, s + 3))
        cpk = clusters(_values(rs, law, "peaks"), positions)
        _put(e, "mean_peaks", _cluster_ci([cpk.s1, cpk.nruns], _mean_of, n, s + 4))
        tv = clusters(_values(rs, law, "total_variation_v"), positions)
        _put(e, "mean_total_variation_v_m_s", _cluster_ci([tv.s1, tv.nruns], _mean_of, n, s + 5))
        flag, z = outliers(c.means)
        e["outliers"] = [
            {"position": positions[i], "error_3d_m": float(c.means[i]), "robust_z": float(z[i])}
            for i in np.flatnonzero(flag)
        ]
        d["laws"][law] = e
    if not n or not all(law in laws for law in MAIN_LAWS):
        return d
    peaks = {law: clusters(_values(rs, law, "peaks"), positions) for law in MAIN_LAWS}
    for k, law in enumerate(MONO):
        a, b = peaks[law], peaks["stereo"]
        _put(
            d["laws"][law],
            "peaks_minus_stereo",
            _cluster_ci(
                [a.s1, a.nruns, b.s1, b.nruns],
                lambda w, x, y, z, axis=-1: _mean_of(w, x, axis) - _mean_of(y, z, axis),
                n,
                seed + 90 + k,
            ),
        )
    lft, rgt, st = cl["left"], cl["right"], cl["stereo"]
    _put(
        d,
        "ratio_mono_over_stereo",
        _cluster_ci(
            [lft.s1, lft.nruns, rgt.s1, rgt.nruns, st.s1, st.nruns], _ratio_mono, n, seed + 100
        ),
    )
    _put(
        d,
        "ratio_right_over_left",
        _cluster_ci([rgt.s1, rgt.nruns, lft.s1, lft.nruns], _ratio, n, seed + 101),
    )
    for law in MONO:
        mo = cl[law]
        _put(
            d["laws"][law],
            "var_ratio_to_stereo",
            _cluster_ci(
                [mo.s1, mo.s2, mo.nruns, st.s1, st.s2, st.nruns], _var_ratio, n, seed + 102
            ),
        )
    _put(
        d,
        "var_ratio_mono_over_stereo",
        _cluster_ci(
            [lft.s1, lft.s2, lft.nruns, rgt.s1, rgt.s2, rgt.nruns, st.s1, st.s2, st.nruns],
            _mono_var_ratio,
            n,
            seed + 103,
        ),
    )
    both = [cl_reached[law].nruns > 0 for law in MAIN_LAWS]
    keep = np.logical_and.reduce(both)
    nr = int(np.count_nonzero(keep))
    d["reached_ratio_positions"] = nr
    if nr:
        lr, rr, sr = (cl_reached[law] for law in MAIN_LAWS)
        _put(
            d,
            "reached_ratio_mono_over_stereo",
            _cluster_ci(
                [
                    lr.s1[keep],
                    lr.nruns[keep],
                    rr.s1[keep],
                    rr.nruns[keep],
                    sr.s1[keep],
                    sr.nruns[keep],
                ],
                _ratio_mono,
                nr,
                seed + 104,
            ),
        )
    flagged = sorted({o["position"] for law in MAIN_LAWS for o in d["laws"][law]["outliers"]})
    d["outlier_positions"] = flagged
    keep = np.array([p not in flagged for p in positions])
    nk = int(np.count_nonzero(keep))
    d["positions_without_outliers"] = nk
    if nk:
        _put(
            d,
            "ratio_mono_over_stereo_without_outliers",
            _cluster_ci(
                [
                    lft.s1[keep],
                    lft.nruns[keep],
                    rgt.s1[keep],
                    rgt.nruns[keep],
                    st.s1[keep],
                    st.nruns[keep],
                ],
                _ratio_mono,
                nk,
                seed + 105,
            ),
        )
        _put(
            d,
            "ratio_right_over_left_without_outliers",
            _cluster_ci(
                [rgt.s1[keep], rgt.nruns[keep], lft.s1[keep], lft.nruns[keep]],
                _ratio,
                nk,
                seed + 106,
            ),
        )
    pix = {law: clusters(_values(rs, law, "error_px"), positions) for law in MAIN_LAWS}
    pl, pr, ps = pix["left"], pix["right"], pix["stereo"]
    _put(
        d,
        "ratio_2d_stereo_over_mono",
        _cluster_ci(
            [ps.s1, ps.nruns, pl.s1, pl.nruns, pr.s1, pr.nruns],
            lambda a, b, c, e, f, g, axis=-1: 1.0 / _ratio_mono(c, e, f, g, a, b, axis),
            n,
            seed + 107,
        ),
    )
    return d


def _mean_chi(k: int) -> float:
    """E[sqrt(X)] for X ~ chi-squared with k degrees of freedom."""
    return math.sqrt(2.0) * math.exp(math.lgamma((k + 1) / 2) - math.lgamma(k / 2))


def predicted_2d_ratio(m: int) -> float:
    """Mean RMS image error of stereo over that of one camera under i.i.d. Gaussian error on
    s*, each law at the least-squares pose of its own error (6 degrees of freedom): the
    residual keeps 4m - 6 of stereo's 4m coordinates' error over 2m point-camera distances,
    2m - 6 of one camera's 2m over m; the mean of each RMS is that of a chi distribution
    (1.74 for m = 4)."""
    return (_mean_chi(4 * m - 6) / math.sqrt(2 * m)) / (_mean_chi(2 * m - 6) / math.sqrt(m))


def summarize(ctx: Context, results: list[ImageOutcome]) -> dict[str, Any]:
    """The main conditions, the extras, the outliers, computed sentences."""
    by: dict[str, list[ImageOutcome]] = {}
    for r in results:
        by.setdefault(r.condition, []).append(r)
    main = {
        key: condition_summary(by.get(key, []), MAIN_LAWS, ctx.seed + 1000 * (k + 1))
        for k, key in enumerate(CONDITIONS)
    }
    extras: dict[str, Any] = {}
    for k, key in enumerate(_extras(ctx)):
        laws = ("constrained",) if key == "constrained" else MAIN_LAWS
        extras[key] = condition_summary(by.get(key, []), laws, ctx.seed + 5000 + 100 * k)
    m = len(robot(ctx.robot).points_tool)
    s: dict[str, Any] = {
        "noise_grey_levels": float(ctx.noise),
        "goal_noise_px": float(ctx.goal_noise),
        "seeds_per_position": ctx.seeds,
        "paper_seeds_per_position": ctx.paper_seeds,
        "trial_cpu_s": float(sum(r.cpu_s for r in results)),
        "trial_cpu_s_per_condition": {
            key: float(sum(r.cpu_s for r in rs)) for key, rs in by.items()
        },
        "extra_positions": min(ctx.extra_positions, ctx.positions),
        "detector": ctx.detector,
        "gain": ctx.gain,
        "adaptive_gain": list(ctx.adaptive_gain),
        "duration_cap_s": ctx.duration,
        "settle": {"speed_mm_s": ctx.settle_speed, "window_s": ctx.settle_window},
        "dt": ctx.dt,
        "camera_rate_hz": ctx.camera_rate,
        "tag_margin_px": TAG_MARGIN_PX,
        "rig_geometry": {"distance_m": ctx.distance, "baseline_m": ctx.baseline},
        "rig_positions_used": len({r.position for r in results}),
        "min_bootstrap_n": MIN_BOOTSTRAP_N,
        "outlier_rule": f"> {OUTLIER_MADS:g} scaled MADs (1.4826 MAD) from the median of the "
        "per-position mean errors",
        "conditions": main,
        "extras": extras,
        "predicted_2d_ratio_stereo_over_mono": predicted_2d_ratio(m),
        "paper": {
            law: {"mean_3d_error_m": mu, "var_3d_error_m2": v} for law, (mu, v) in PAPER.items()
        },
        "paper_ratio_mono_over_stereo": PAPER_RATIO,
        "paper_ratio_right_over_left": PAPER_RIGHT_LEFT,
        "failures": {
            f"{r.condition}/{r.position}/{r.replicate}": r.failures for r in results if r.failures
        },
    }
    s["runs"] = [
        {
            "condition": r.condition,
            "position": r.position,
            "replicate": r.replicate,
            "law": law,
            **o._asdict(),
        }
        for r in results
        for law, o in r.outcomes.items()
    ]
    s["sentences"] = _sentences(s)
    return s


def outcomes_from_runs(runs: Sequence[dict[str, Any]]) -> list[ImageOutcome]:
    """The trial results back from ``summary.json``'s ``runs`` (to summarize them again)."""
    tasks_: dict[tuple[str, int, int], dict[str, RunOutcome]] = {}
    for d in runs:
        key = (str(d["condition"]), int(d["position"]), int(d["replicate"]))
        tasks_.setdefault(key, {})[str(d["law"])] = RunOutcome(
            **{f: d[f] for f in RunOutcome._fields}
        )
    return [ImageOutcome(p, j, c, o, {}, None) for (c, p, j), o in tasks_.items()]


def _iv(d: dict[str, Any], key: str) -> stats.Interval:
    lo, hi = d.get(key + "_ci95") or (math.nan, math.nan)
    return stats.Interval(float(d.get(key, math.nan)), float(lo), float(hi))


def cell(d: dict[str, Any], key: str, n: int, digits: int = 3, scale: float = 1.0) -> str:
    """``value [low, high]``, or ``value (n = .., n too small for an interval)``."""
    if key not in d:
        return "-"
    iv = _iv(d, key)
    if not np.isfinite(iv.value):
        return "-"
    if n >= MIN_BOOTSTRAP_N and not (np.isfinite(iv.low) and np.isfinite(iv.high)):
        return f"{iv.value * scale:.{digits}g} [-, -]"
    from .verdicts import interval_or_small

    return interval_or_small(iv, n, digits, scale)


def _sentences(s: dict[str, Any]) -> dict[str, str]:
    out: dict[str, str] = {}
    for key, acc in s["conditions"].items():
        if "ratio_mono_over_stereo" not in acc:
            continue
        n = acc["positions"]
        r = _iv(acc, "ratio_mono_over_stereo")
        text = (
            f"{CONDITIONS[key][0].upper()}{CONDITIONS[key][1:]}: pooled mono / stereo 3-D "
            f"error {cell(acc, 'ratio_mono_over_stereo', n)} over {n} positions "
            f"({acc['runs']} runs)"
        )
        if n >= MIN_BOOTSTRAP_N and np.isfinite(r.low):
            text += (
                f"; the paper's {PAPER_RATIO:.2f} is "
                f"{'inside' if r.low <= PAPER_RATIO <= r.high else 'outside'} the interval"
            )
        k = acc.get("positions_without_outliers", n)
        if acc.get("outlier_positions"):
            text += (
                f"; without the outlier positions {acc['outlier_positions']}: "
                f"{cell(acc, 'ratio_mono_over_stereo_without_outliers', k)}"
            )
        else:
            text += "; no outlier position"
        text += (
            f". Right / left {cell(acc, 'ratio_right_over_left', n)} (the paper's "
            f"{PAPER_RIGHT_LEFT:.2f})."
        )
        out[key] = text
    return out


def report(ctx: Context, s: dict[str, Any], results: list[ImageOutcome], rep: Report) -> None:
    """Tables, figures and sentences."""
    det = s["conditions"]["detected"]
    rep.text(
        f"{s['rig_positions_used']} rig positions (mono-vs-stereo generation, seed {s['seed']}, "
        f"distance {s['rig_geometry']['distance_m']:g} m, baseline "
        f"{s['rig_geometry']['baseline_m']:g} m; kept when every tag is {TAG_MARGIN_PX:g} px "
        f"inside both images at start and goal) x {s['seeds_per_position']} seeds of the "
        f"sensor noise ({s['noise_grey_levels']:g} grey levels, Gaussian on every pixel). "
        f"MuJoCo renders 640x480 frames with the true rig; the controller servos from the tags "
        f"the {s['detector']} detector finds in them, camera at {s['camera_rate_hz']:g} Hz, "
        f"features held between frames with one period of latency, goal features detected in "
        f"images rendered at the goal configuration. Control period {1e3 * s['dt']:g} ms, fixed "
        f"gain {s['gain']:g} /s. Every run lasts until it settles (net speed of every control "
        f"point over {s['settle']['window_s']:g} s below {s['settle']['speed_mm_s']:g} mm/s) or "
        f"{s['duration_cap_s']:g} s; its errors are those at that moment. Outcome: reached "
        f"(<= {1e3 * REACHED_3D_M:g} mm and <= {REACHED_PX:g} px), stalled (the controller's "
        f"report), settled elsewhere, unsettled (moving at the cap). Intervals: 95 % bootstrap "
        f"(BCa) over rig positions, each position carrying all its runs (its seeds share the "
        f"rig and the goal: they are correlated, so runs are not resampled); none for fewer "
        f"than {MIN_BOOTSTRAP_N} positions ('n too small'). The paper's error model: the "
        f"detected s* plus {s['goal_noise_px']:g} px of seeded Gaussian error, "
        f"{s['paper_seeds_per_position']} seed(s) per position. Extras at the first "
        f"{s['extra_positions']} positions, one seed. Trial CPU time {s['trial_cpu_s']:.0f} s "
        "(summed over the tasks, rendering threads included; on two idle cores the trials take "
        "about half of it)."
    )
    rep.heading("Outcomes per law")
    rows = []
    for key, acc in _all_conditions(s):
        for law, p in acc["laws"].items():
            o = p["outcomes"]
            rows.append(
                [
                    _name(key),
                    law,
                    p["runs"],
                    f"{100 * p['settled_fraction']:.0f}",
                    *(f"{100 * o[x]:.0f}" for x in OUTCOMES),
                    f"{p['mean_duration_s']:.2f}",
                    f"{p['detected_fraction']:.3f}",
                ]
            )
    rep.table(
        [
            "condition",
            "law",
            "runs",
            "settled [%]",
            *(f"{x} [%]" for x in OUTCOMES),
            "mean run [s]",
            "tags detected",
        ],
        rows,
        3,
    )
    rep.heading("3-D error at convergence: all runs and reached runs")
    rows = []
    for key, acc in _all_conditions(s):
        n = acc["positions"]
        for law, p in acc["laws"].items():
            rows.append(
                [
                    _name(key),
                    law,
                    n,
                    cell(p, "mean_3d_error_m", n, 3, 1e3),
                    cell(p, "var_3d_error_m2", n, 3, 1e6),
                    p["reached_runs"],
                    cell(p, "reached_mean_3d_error_m", p["reached_positions"], 3, 1e3),
                    cell(p, "mean_error_px", n, 3),
                ]
            )
    rep.table(
        [
            "condition",
            "law",
            "positions",
            "mean 3-D error, all runs [mm]",
            "variance, all runs [mm^2]",
            "reached runs",
            "mean 3-D error, reached [mm]",
            "2-D error, own camera(s) [px]",
        ],
        rows,
        3,
    )
    rep.heading("Ratios")
    rows = []
    for key, acc in _all_conditions(s):
        if "ratio_mono_over_stereo" not in acc:
            continue
        n, k = acc["positions"], acc.get("positions_without_outliers", acc["positions"])
        rows.append(
            [
                _name(key),
                n,
                cell(acc, "ratio_mono_over_stereo", n),
                cell(acc, "reached_ratio_mono_over_stereo", acc["reached_ratio_positions"]),
                cell(acc, "ratio_mono_over_stereo_without_outliers", k),
                cell(acc, "ratio_right_over_left", n),
                cell(acc, "var_ratio_mono_over_stereo", n),
                cell(acc, "ratio_2d_stereo_over_mono", n),
            ]
        )
    rep.table(
        [
            "condition",
            "positions",
            "mono / stereo",
            "mono / stereo, reached runs",
            "mono / stereo without outliers",
            "right / left",
            "variance mono / stereo",
            "2-D stereo / mono",
        ],
        rows,
        3,
    )
    rep.text(
        " ".join(s["sentences"].values()) + f" Paper: mono / stereo {PAPER_RATIO:.2f}, "
        f"right / left {PAPER_RIGHT_LEFT:.2f}; predicted 2-D stereo / mono under the "
        f"paper's error model {s['predicted_2d_ratio_stereo_over_mono']:.2f} (least squares "
        "with 6 degrees of freedom on 16 coordinates against 8: the residuals are chi "
        "distributed with 10 and 2 degrees of freedom)."
    )
    rep.heading("Outlier positions")
    rows = [
        [_name(key), law, o["position"], f"{1e3 * o['error_3d_m']:.3g}", f"{o['robust_z']:.1f}"]
        for key, acc in _all_conditions(s)
        for law, p in acc["laws"].items()
        for o in p["outliers"]
    ]
    rep.text(
        f"A position is an outlier for a law when its mean 3-D error (over its seeds) is "
        f"more than {OUTLIER_MADS:g} scaled MADs (1.4826 MAD) from the median over the "
        "positions; the ratios without outliers drop every position flagged for left, "
        "right or stereo."
    )
    if rows:
        rep.table(["condition", "law", "position", "3-D error [mm]", "robust z"], rows, 3)
    else:
        rep.text("No outlier position.")
    rep.heading("Variances beside the paper's table")
    vrows = []
    n = det["positions"]
    for law in ("left", "right", "stereo"):
        p = det["laws"].get(law, {})
        vrows.append(
            [
                law,
                cell(p, "var_3d_error_m2", n, 3, 1e6),
                1e6 * PAPER[law][1],
                cell(p, "var_ratio_to_stereo", n) if law != "stereo" else "1",
                f"{PAPER[law][1] / PAPER['stereo'][1]:.3g}",
            ]
        )
    rep.table(
        [
            "law",
            "variance, detected [mm^2]",
            "paper [mm^2]",
            "variance / stereo's",
            "paper: variance / stereo's",
        ],
        vrows,
        3,
    )
    if "estimated" in s["extras"]:
        sm = s["extras"]["estimated"]
        rep.heading("Smoothness with the pose re-estimated from the detections")
        n = sm["positions"]
        rep.table(
            ["law", "peaks / run", "TV v [m/s]", "3-D error [mm]"],
            [
                [
                    law,
                    cell(p, "mean_peaks", n, 2),
                    cell(p, "mean_total_variation_v_m_s", n),
                    cell(p, "mean_3d_error_m", n, 3, 1e3),
                ]
                for law, p in sm["laws"].items()
            ],
        )
        rep.text(
            "Jacobian from the pose estimated from the detected tags every cycle "
            "(monocular: planar PnP, stereo: triangulation); screws measured at the camera "
            "rate; a peak is a jump above 0.25 of the initial speed."
        )
    positions = det.get("position_ids", [])
    if positions and all(law in det["laws"] for law in MAIN_LAWS):
        rep.figure(
            _per_position_figure(det, s),
            "images_errors_per_position.png",
            "Mean 3-D error per rig position and law (detected features; outliers circled): "
            "look for positions where stereo is not the lowest",
        )
    ex = next((r for r in results if r.traces and r.condition == "estimated"), None)
    if ex is not None and ex.traces:
        rep.figure(
            figures.screws(
                {k: v.screw for k, v in ex.traces.items()},
                s["dt"],
                f"screws at rig position {ex.position}, pose re-estimated from detections",
            ),
            "images_screws_estimated.png",
            "Screws with the pose re-estimated from the "
            "detected tags (left, right, stereo), run to the cap: look for monocular spikes "
            "(pose flips) that stereo lacks",
        )
    ex = next((r for r in results if r.traces and r.condition == "detected"), None)
    if ex is not None and ex.traces:
        rig = next(t.rig for t in tasks(ctx) if t.position == ex.position)
        rep.figure(
            figures.image_paths_per_law(
                dict(ex.traces),
                rig,
                f"image paths at rig position {ex.position}, detected features",
            ),
            "images_paths.png",
            "Image paths of the tags (true projections) per law",
        )
    if s["failures"]:
        rep.heading("Failures")
        rep.text("\n".join(f"- {k}: {v}" for k, v in s["failures"].items()))


def _per_position_figure(acc: dict[str, Any], s: dict[str, Any]) -> Any:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6), layout="constrained")
    pos = acc["position_ids"]
    for k, law in enumerate(MAIN_LAWS):
        p = acc["laws"][law]
        y = 1e3 * np.asarray(p["errors_3d_m"])
        ax.plot(np.asarray(pos) + 0.2 * (k - 1), y, "o", ms=4, label=law)
        out = [o["position"] for o in p["outliers"]]
        ix = [pos.index(o) for o in out]
        ax.plot(np.asarray(out) + 0.2 * (k - 1), y[ix], "o", ms=10, mfc="none", color="k")
    ax.set_xlabel("rig position")
    ax.set_ylabel("mean 3-D error [mm]")
    ax.set_title(f"detected features, {s['seeds_per_position']} seeds per position")
    ax.legend(fontsize=8)
    return fig


def _all_conditions(s: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    return list(s["conditions"].items()) + list(s["extras"].items())


def _name(key: str) -> str:
    return CONDITIONS.get(key) or EXTRAS.get(key, key)


def _small(n: int, what: str) -> Ruling | None:
    if n < MIN_BOOTSTRAP_N:
        return Ruling(
            NOT_TESTABLE,
            f"{what}: n = {n} positions, n too small for an interval (at least {MIN_BOOTSTRAP_N})",
            n,
        )
    return None


def _both(rulings: Sequence[Ruling]) -> Ruling:
    """Both monocular laws: reproduced qualitatively only if both are, contradicted if one is."""
    ev = "; ".join(r.evidence for r in rulings)
    verdicts = {r.verdict for r in rulings}
    v = (
        CONTRADICTED
        if CONTRADICTED in verdicts
        else QUALITATIVE
        if verdicts == {QUALITATIVE}
        else NOT_TESTABLE
    )
    return Ruling(v, ev, rulings[0].n)


def claims(s: dict[str, Any]) -> list[Claim]:
    """The image-based claims of section 5.2."""
    out = []
    band = paper_ratio_band("mono")
    for key, acc in s["conditions"].items():
        if "ratio_mono_over_stereo" not in acc:
            continue
        n = acc["positions"]
        r = _iv(acc, "ratio_mono_over_stereo")
        ruling = _small(n, f"mono / stereo {r.value:.3g}") or value_verdict(
            r, PAPER_RATIO, band, null=1.0, n=n
        )
        k = acc.get("positions_without_outliers", n)
        more = (
            f"{acc['runs']} runs; without the outlier positions "
            f"{acc.get('outlier_positions', [])}: "
            f"{cell(acc, 'ratio_mono_over_stereo_without_outliers', k)}"
        )
        out.append(
            Claim.ruled(
                f"Stereo is about 2.3 times more accurate in 3-D than one camera "
                f"({CONDITIONS[key]})",
                ruling,
                more,
                section="5.2.3",
                paper=paper_ratio_text("mono"),
                figure="images_errors_per_position.png",
            )
        )
    acc = s["conditions"]["detected"]
    n = acc["positions"]
    if "ratio_right_over_left" in acc:
        a = _iv(acc, "ratio_right_over_left")
        ruling = _small(n, f"right / left {a.value:.3g}") or direction_verdict(
            a, 1.0, 1, "right / left", margin=CAMERA_RATIO_MARGIN, n=n
        )
        out.append(
            Claim.ruled(
                "The right camera is worse than the left (paper 0.0142 vs "
                "0.0074 m), with detected features",
                ruling,
                "the rendering has no per-camera lighting bias; a difference "
                "comes from the rig geometry",
                section="5.2.3",
                paper=paper_ratio_text("right", "left"),
                figure="images_errors_per_position.png",
            )
        )
    for key, acc in s["conditions"].items():
        if "var_ratio_mono_over_stereo" not in acc:
            continue
        n = acc["positions"]
        v = _iv(acc, "var_ratio_mono_over_stereo")
        ruling = _small(n, f"variance mono / stereo {v.value:.3g}") or direction_verdict(
            v, 1.0, 1, "variance mono / stereo", margin=SEVERAL_MARGIN, n=n
        )
        out.append(
            Claim.ruled(
                f"Monocular variances are several times stereo's (paper: mono "
                f"{PAPER['mono'][1] / PAPER['stereo'][1]:.1f}x; "
                f"{CONDITIONS[key]})",
                ruling,
                section="5.2.3",
                paper=f"{PAPER['mono'][1] / PAPER['stereo'][1]:.2f}",
                figure="images_errors_per_position.png",
            )
        )
    pap = s["conditions"]["paper"]
    if "ratio_2d_stereo_over_mono" in pap:
        n = pap["positions"]
        pred = s["predicted_2d_ratio_stereo_over_mono"]
        iv = _iv(pap, "ratio_2d_stereo_over_mono")
        small = _small(n, f"2-D stereo / mono {iv.value:.3g}")
        ruling = (
            Ruling(NOT_TESTABLE, small.evidence, n)
            if small
            else check_verdict(
                iv,
                pred,
                relative_band(pred, CHECK_BAND),
                "least squares on s* with i.i.d. error",
                n=n,
            )
        )
        out.append(
            Claim.ruled(
                "Under the paper's error model the 2-D error at convergence is "
                "larger for stereo than for one camera",
                ruling,
                kind=CHECK_KIND,
                section="5.2.2",
                why="least squares on s* with i.i.d. error: more equations per DOF, a larger "
                "residual, by the predicted ratio",
            )
        )
    sm = s["extras"].get("estimated")
    if sm and all(law in sm["laws"] for law in SMOOTH_LAWS):
        n = sm["positions"]
        peaks = {law: sm["laws"][law].get("mean_peaks", math.nan) for law in SMOOTH_LAWS}
        ev = ", ".join(f"{law} {v:.2f}" for law, v in peaks.items()) + " peaks per run"
        ruling = _small(n, ev) or _both(
            [
                direction_verdict(
                    _iv(sm["laws"][law], "peaks_minus_stereo"),
                    0.0,
                    1,
                    f"{law} peaks - stereo's",
                    margin=PEAKS_MARGIN,
                    n=n,
                )
                for law in MONO
            ]
        )
        out.append(
            Claim.ruled(
                "With the pose re-estimated from detected features, monocular "
                "screws show sharp peaks, stereo ones do not",
                ruling,
                section="5.2.4",
                paper="peaks (no number)",
                figure="images_screws_estimated.png",
            )
        )
    return out


def headline(s: dict[str, Any]) -> str:
    """Printed at the end."""
    acc = s["conditions"]["detected"]
    n = acc["positions"]
    settled = ", ".join(
        f"{law} {100 * p['settled_fraction']:.0f} %" for law, p in acc["laws"].items()
    )
    pap = s["conditions"]["paper"]
    return (
        f"{n} positions x {s['seeds_per_position']} seeds: mono / stereo "
        f"{cell(acc, 'ratio_mono_over_stereo', n)} (paper model "
        f"{cell(pap, 'ratio_mono_over_stereo', pap['positions'])}), right / left "
        f"{cell(acc, 'ratio_right_over_left', n)}; settled {settled}; outlier positions "
        f"{acc.get('outlier_positions', [])}"
    )


STUDY = declare(
    __name__,
    name=NAME,
    positions=30,
    quick_positions=3,
    trial=run_images,
    title="Mono vs stereo from rendered images: detected tags, the paper's error model, outliers",
    options=(
        Option(
            "--seeds",
            int,
            3,
            "seeds of the sensor noise per rig position",
            low=1,
            high=100,
            quick=1,
        ),
        Option(
            "--paper-seeds",
            int,
            1,
            "seeds of the sensor noise and the goal error per rig "
            "position under the paper's error model",
            low=1,
            high=100,
        ),
        Option("--noise", float, 2.0, "sensor noise [grey levels]", low=0.0, high=100.0),
        Option(
            "--goal-noise",
            float,
            1.0,
            "the paper's error model: Gaussian error on the detected s* [px]",
            low=0.0,
            high=50.0,
        ),
        Option(
            "--detector",
            str,
            "apriltag",
            "tag detector (apriltag: the AprilTag library)",
            choices=BACKENDS,
        ),
        Option(
            "--extras",
            str,
            ["constrained", "opencv", "estimated"],
            "extra conditions at the first --extra-positions positions, one seed (none: 'none')",
            nargs="+",
            choices=(*EXTRAS, "none"),
            quick=["estimated"],
        ),
        Option(
            "--extra-positions",
            int,
            6,
            "rig positions of the extra conditions",
            low=0,
            high=1000,
            quick=1,
        ),
        Option("--gain", float, 6.0, "fixed gain [1/s]", low=1e-3, high=100.0),
        Option(
            "--adaptive-gain",
            float,
            (15.0, 5.0, 5.0),
            "adaptive gain shared by the laws "
            "(extra 'adaptive'): g(0) [1/s], g(inf) [1/s], slope at 0 [1/(s px)]",
            low=1e-3,
            high=1e3,
            nargs=3,
        ),
        Option(
            "--duration",
            float,
            2.0,
            "cap on the simulated time per run [s]",
            low=0.05,
            high=60.0,
            quick=1.2,
        ),
        Option(
            "--settle-speed",
            float,
            1.0,
            "settled below this net speed of every control point [mm/s]",
            low=1e-3,
            high=1000.0,
        ),
        Option(
            "--settle-window", float, 0.3, "window of the settling speed [s]", low=0.01, high=10.0
        ),
        Option("--dt", float, 0.004, "control period [s]", low=1e-4, high=0.05),
        Option("--camera-rate", float, 30.0, "camera rate [Hz]", low=1.0, high=1000.0),
        Option(
            "--distance",
            float,
            DEFAULT_GEOMETRY.distance_m,
            "rig distance [m] (tags are ~50 px at 1 m: much beyond 1.2 m they may not be detected)",
            low=0.3,
            high=3.0,
        ),
        Option(
            "--baseline", float, DEFAULT_GEOMETRY.baseline_m, "rig baseline [m]", low=0.01, high=2.0
        ),
    ),
)
main, build_parser = STUDY.main, STUDY.parser


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
