"""Study ``smoothness`` (paper, section 5.2.4): screws with a re-estimated Jacobian.

Every cycle the image Jacobian is re-estimated from the measured (noisy) images alone
(controller option ``jacobian="estimated"``): monocular laws from the pose of the 4
coplanar points by OpenCV's IPPE PnP in their camera (a planar pose has two
near-equivalent solutions and can flip), stereo laws from triangulation plus a rigid
fit. A variable (adaptive) gain, no filtering. Outputs the screws over time (Figure 8),
peak counts and total variation per law over many rig positions, how often the pose
estimate behind the Jacobian is far off (flips), and the image trajectories (Figure 4) with
their deviation from straight lines. ``claims(summary)`` judges the section 5.2.1 / 5.2.4
claims by direction from paired intervals over positions, each with its sample size.

The mechanism the paper names, the planar pose flipping, is put to work: beside OpenCV's
IPPE (which at low noise almost never flips) each monocular law also runs with a *flipping
estimator*, which returns IPPE's second solution with a declared probability per frame
(:data:`FLIP_PROBABILITY`), as a paper-era estimator did. Peaks are excursions of a screw
component above :data:`PEAK_K` times its *local* noise scale (a robust MAD of the
high-pass residual over :data:`SCALE_WINDOW` cycles, :func:`local_peaks`), so noise jitter
is not counted; the study sweeps the measurement noise (``--noise-levels``, 0.02-1 px) and
judges the claims at ``--noise`` (the paper's 0.05 px) against a declared practical margin
(:data:`PEAKS_MARGIN`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray
from scipy.ndimage import median_filter
from scipy.spatial.transform import Rotation

from .._types import FloatArray
from ..constants import MIN_DEPTH
from ..controller.config import LawConfig
from ..controller.jacobians import ImageJacobian
from ..exceptions import ConstrainedServoError, InvalidInputError
from ..geometry.pose import estimate_tool_pose, estimate_tool_pose_monocular
from ..geometry.stereo import camera_rows
from ..laws.reference import AdaptiveGain
from ..laws.registry import camera_of
from ..loops.metrics import image_deviation, image_straightness
from ..loops.simulation import Trace
from ..robot.kinematics import KinematicState
from . import ci_figures, figures, stats
from .common import STUDY_DT, robot
from .framework import (
    Claim,
    Context,
    Option,
    declare,
    goal_noise_option,
    steps_option,
)
from .loop import servo
from .mono_vs_stereo import DEFAULT_GEOMETRY, DEFAULT_GOAL_NOISE
from .report import Report
from .rigs import generate_rigs
from .trials import LawRun, TrialOutcome, TrialTask, build_controller, run_trial
from .verdicts import direction_verdict, wilson

NAME = "smoothness"
LAWS = ("left", "right", "stereo")
#: A pose estimate whose rotation is this far from the truth counts as a flip [deg].
FLIP_DEG = 20.0
#: Suffix of the control runs (exact Jacobian from the kinematics, same noise).
CONTROL = " (exact J)"
#: Suffix of the Figure 4 runs (Jacobian at the goal, position 0).
DESIRED = " (desired J)"
#: Suffix of the runs whose monocular pose estimator flips (:class:`FlippingPoseJacobian`).
FLIPS = " (flips)"
#: Declared per-frame probability that the flipping estimator returns IPPE's second
#: solution [-]. The paper gives no rate; its Figure 8 shows a handful of isolated sharp
#: peaks over a run of about a hundred cycles, so five in a hundred frames.
FLIP_PROBABILITY = 0.05
#: Measurement noise levels of the sweep [px] (the paper's precise detection is 0.05 px).
NOISE_LEVELS = (0.02, 0.05, 0.1, 0.2, 0.5, 1.0)
#: Largest noise level accepted [px].
MAX_NOISE_PX = 5.0
#: A peak is a residual above this many local noise scales [-] (a Gaussian residual passes
#: 6 sigma about once in 5e8 samples).
PEAK_K = 6.0
#: ... and above this fraction of the run's initial translational (rotational) speed [-],
#: so that a smooth, noiseless screw's tiny curvature is no peak.
PEAK_FLOOR = 0.05
#: Cycles of the window over which the local noise scale (MAD) is taken. On white Gaussian
#: noise (no floor) this window and :data:`PEAK_K` count 0.03 peaks per 100-cycle run
#: (2000 simulated runs; 0.07 with 21 cycles), far below :data:`PEAKS_MARGIN`.
SCALE_WINDOW = 31
#: MAD to standard deviation of a Gaussian.
MAD_TO_SD = 1.482602218505602
#: Practical margin of "mono shows peaks, stereo does not" and of "the peaks come from the
#: re-estimation" [peaks per run]: fewer than one extra peak every two runs is no visible
#: difference.
PEAKS_MARGIN = 0.5
#: Practical margin of a ratio's direction (image-path deviation mono / stereo; exact /
#: re-estimated peaks against 0.5): within ± 0.1 of the null is no difference.
RATIO_MARGIN = 0.1


class ScrewMeasures(NamedTuple):
    """How rough one screw history is."""

    peaks: int
    """Cycles whose screw jump exceeds the threshold (translation or rotation)."""
    total_variation_v: float
    """Sum of |v_{k+1} - v_k| [m/s]."""
    total_variation_w: float
    """Sum of |w_{k+1} - w_k| [rad/s]."""
    max_jump_v: float
    """Largest |v_{k+1} - v_k| [m/s]."""
    max_jump_w: float
    """Largest |w_{k+1} - w_k| [rad/s]."""


def screw_measures(screw: FloatArray, jump_fraction: float) -> ScrewMeasures:
    """Peaks and total variation of a (n, 6) screw history.

    A peak is a cycle whose translational (rotational) jump exceeds ``jump_fraction``
    of the initial translational (rotational) speed of the same run.
    """
    d = np.diff(screw, axis=0)
    dv = np.linalg.norm(d[:, :3], axis=1)
    dw = np.linalg.norm(d[:, 3:], axis=1)
    v0 = max(float(np.linalg.norm(screw[0, :3])), 1e-12)
    w0 = max(float(np.linalg.norm(screw[0, 3:])), 1e-12)
    peaks = int(np.count_nonzero((dv > jump_fraction * v0) | (dw > jump_fraction * w0)))
    return ScrewMeasures(
        peaks,
        float(dv.sum()),
        float(dw.sum()),
        float(dv.max(initial=0.0)),
        float(dw.max(initial=0.0)),
    )


class LocalPeaks(NamedTuple):
    """Peaks of a screw history against its local noise scale (:func:`local_peaks`)."""

    n: int
    """Peaks: maximal runs of consecutive flagged cycles."""
    cycles: NDArray[np.intp]
    """Cycle of each peak (its largest excursion relative to the local scale)."""
    flagged: NDArray[np.bool_]
    """(n,) cycles where some component is above the threshold."""


def local_peaks(
    screw: FloatArray,
    k: float = PEAK_K,
    floor_fraction: float = PEAK_FLOOR,
    window: int = SCALE_WINDOW,
) -> LocalPeaks:
    """Peaks of a (n, 6) screw history [m/s, rad/s], detected against the local noise scale.

    Per component x: the high-pass residual r_i = x_i - (x_{i-1} + x_{i+1}) / 2 (an isolated
    excursion of height h gives r = h; a smooth trend almost nothing), its local scale
    sigma_i = 1.4826 median(|r|) over ``window`` cycles around i (robust: a few excursions do
    not raise it). A cycle is flagged when |r_i| > ``k`` sigma_i and |r_i| is above
    ``floor_fraction`` of the run's initial translational (for v) or rotational (for w)
    speed; consecutive flagged cycles are one peak. The first and last cycles have no
    residual and are never flagged. So Gaussian jitter at any level is not counted, an
    isolated jump well above it is.
    """
    x = np.asarray(screw, dtype=float)
    n = len(x)
    flagged = np.zeros(n, dtype=bool)
    score = np.zeros(n)
    if n >= 3:
        v0 = float(np.linalg.norm(x[0, :3]))
        w0 = float(np.linalg.norm(x[0, 3:]))
        r = x[1:-1] - 0.5 * (x[:-2] + x[2:])
        a = np.abs(r)
        scale = MAD_TO_SD * median_filter(a, size=(min(window, len(a)), 1), mode="reflect")
        floor = floor_fraction * np.array([v0] * 3 + [w0] * 3)
        hit = (a > k * scale) & (a > floor)
        flagged[1:-1] = np.any(hit, axis=1)
        score[1:-1] = np.max(np.where(hit, a / np.maximum(scale, 1e-300), 0.0), axis=1)
    starts = np.flatnonzero(flagged & ~np.r_[False, flagged[:-1]])
    ends = np.flatnonzero(flagged & ~np.r_[flagged[1:], False])
    at = np.array(
        [s + int(np.argmax(score[s : e + 1])) for s, e in zip(starts, ends)], dtype=np.intp
    )
    return LocalPeaks(len(starts), at, flagged)


def second_ippe_pose(camera: Any, uv: FloatArray, points_tool: FloatArray) -> pin.SE3 | None:
    """world_T_tool of IPPE's second (worse-reprojecting) planar solution, or None when it
    has none or puts a point behind the camera."""
    import cv2

    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(
            points_tool, uv, camera.K, None, flags=cv2.SOLVEPNP_IPPE
        )
    except cv2.error:
        return None
    if n < 2:
        return None
    c_T_t = pin.SE3(cv2.Rodrigues(rvecs[1])[0], np.asarray(tvecs[1], float).reshape(3))
    depth = points_tool @ c_T_t.rotation[2] + c_T_t.translation[2]
    if not np.all(depth > MIN_DEPTH):
        return None
    return pin.SE3(camera.world_T_camera) * c_T_t


class FlippingPoseJacobian(ImageJacobian):
    """The 'estimated' Jacobian whose monocular pose flips as a paper-era estimator's did:
    each frame, with ``probability``, IPPE's second solution instead of its first (stereo
    laws: unchanged). ``flip_cycles`` lists the frames that flipped (counted from the
    episode's first)."""

    def __init__(self, config: LawConfig, probability: float, seed: int) -> None:
        super().__init__(config)
        self.probability = float(probability)
        self._seed = int(seed)
        self._rng = np.random.default_rng(seed)
        self.flip_cycles: list[int] = []
        self._frame = 0

    def reset(self) -> None:
        """A new episode: the same flip draws again."""
        super().reset()
        self._rng = np.random.default_rng(self._seed)
        self.flip_cycles, self._frame = [], 0

    def _estimate_pose(self, s: FloatArray, visible: NDArray[np.bool_] | None) -> pin.SE3:
        pose = super()._estimate_pose(s, visible)
        frame = self._frame
        self._frame += 1
        if self._camera is None or visible is not None or self._rng.random() >= self.probability:
            return pose
        pts = self.config.points_tool
        uv = s[camera_rows(self._camera, len(pts))].reshape(-1, 2)
        second = second_ippe_pose(self.config.rig.camera(self._camera), uv, pts)
        if second is None:
            return pose
        self.flip_cycles.append(frame)
        return second


class PoseErrors(NamedTuple):
    """Errors of the per-cycle pose estimate behind the Jacobian."""

    rotation_deg: FloatArray
    """(n,) rotation error of each cycle's estimate [deg]."""
    flips: int
    """Cycles with a rotation error above :data:`FLIP_DEG`."""
    flip_cycles: NDArray[np.intp]
    """Indices of those cycles."""


def pose_errors(trace: Trace, law: str, task: TrialTask) -> PoseErrors:
    """Re-run the estimator of ``law`` on the recorded measurements; compare with the truth."""
    setup = robot(task.robot)
    kin = KinematicState(setup.model, setup.tool_frame)
    m = len(setup.points_tool)
    errs = []
    for q, s in zip(trace.q, trace.extra["measured"]):
        kin.update(q)
        camera = camera_of(law)  # a monocular law's estimator: PnP in its camera
        if camera is not None:
            uv = s[camera_rows(camera, m)].reshape(-1, 2)
            est = estimate_tool_pose_monocular(task.rig.camera(camera), uv, setup.points_tool)
        else:
            est = estimate_tool_pose(task.rig, s, setup.points_tool)
        R = est.rotation.T @ kin.tool_rotation
        errs.append(np.degrees(Rotation.from_matrix(R).magnitude()))
    e = np.array(errs)
    return PoseErrors(e, int(np.count_nonzero(e > FLIP_DEG)), np.flatnonzero(e > FLIP_DEG))


class SmoothnessOutcome(NamedTuple):
    """One rig position at one noise level."""

    position: int
    measures: dict[str, ScrewMeasures]
    pose_rotation_p95_deg: dict[str, float]
    flips: dict[str, int]
    flip_jumps: dict[str, list[float]]
    """Per law: translational screw jump into each flip cycle over the initial speed [-]."""
    error_3d_m: dict[str, float]
    image_straightness: dict[str, FloatArray]
    failures: dict[str, str]
    traces: dict[str, Trace] | None
    image_deviation: dict[str, FloatArray]
    """Per law: (m, 2) largest distance of each point's image path from its chord [px]."""
    noise_px: float = 0.0
    """The measurement noise of this trial [px]."""
    peaks: dict[str, int] | None = None
    """Per law: peaks against the local noise scale (:func:`local_peaks`)."""
    injected: dict[str, tuple[int, int]] | None = None
    """Per flipping run: (flips injected, of them followed by a detected peak within one
    cycle)."""


@dataclasses.dataclass(frozen=True)
class SmoothnessTask:
    """A trial plus the peak rules; ``figure4``: the plain trial of the Figure 4 runs."""

    trial: TrialTask
    jump_fraction: float
    figure4: bool = False
    flip_probability: float = FLIP_PROBABILITY
    peak_k: float = PEAK_K
    peak_floor: float = PEAK_FLOOR
    keep_example: bool = True
    """Position 0 returns its traces (for the figures)."""


def _run_laws(task: SmoothnessTask) -> tuple[dict[str, Trace], dict[str, str], dict[str, Any]]:
    """Every run of the trial (a run named ``... (flips)`` with the flipping estimator):
    traces, failures and, per flipping run, its flip cycles."""
    trial = task.trial
    setup = robot(trial.robot)
    traces: dict[str, Trace] = {}
    failures: dict[str, str] = {}
    flipped: dict[str, Any] = {}
    for run in trial.runs:
        try:
            ctrl = build_controller(trial, run)
            flipping = None
            if run.name.endswith(FLIPS):
                step: Any = ctrl.law_step
                flipping = FlippingPoseJacobian(
                    step.jacobian.config, task.flip_probability, trial.seed + 7
                )
                step.jacobian = flipping
            tr = servo(
                setup,
                ctrl,
                trial.steps,
                true_rig=trial.rig,
                goal_noise_px=trial.goal_noise_px,
                noise_px=trial.noise_px,
                seed=trial.seed,
                record_measured=True,
                stop_joint_step=None,
            )
        except ConstrainedServoError as e:
            failures[run.name] = f"{type(e).__name__}: {e}"
            continue
        traces[run.name] = tr
        if flipping is not None:
            flipped[run.name] = list(flipping.flip_cycles)
    return traces, failures, flipped


def run_smoothness_trial(task: SmoothnessTask) -> SmoothnessOutcome | TrialOutcome:
    """Run the laws of one position and measure their screws (or the Figure 4 trial)."""
    if task.figure4:
        return run_trial(task.trial)
    traces, failures, flipped = _run_laws(task)
    meas, p95, flips, err, straight, jumps, dev = {}, {}, {}, {}, {}, {}, {}
    peaks, injected = {}, {}
    for law, tr in traces.items():
        meas[law] = screw_measures(tr.screw, task.jump_fraction)
        lp = local_peaks(tr.screw, task.peak_k, task.peak_floor)
        peaks[law] = lp.n
        if law in flipped:
            # flip at frame f changes the screw of cycle f: detected if a flagged cycle is near
            hit = sum(bool(lp.flagged[max(f - 1, 0) : f + 2].any()) for f in flipped[law])
            injected[law] = (len(flipped[law]), int(hit))
        if not task.keep_example:  # a sweep level: the peaks only (the pose checks cost)
            p95[law], flips[law] = float("nan"), len(flipped.get(law, []))
        else:
            try:
                pe = pose_errors(tr, tr.law, task.trial)
                p95[law], flips[law] = float(np.percentile(pe.rotation_deg, 95)), pe.flips
                if law in flipped:
                    flips[law] = len(flipped[law]) + pe.flips
                dv = np.linalg.norm(np.diff(tr.screw[:, :3], axis=0), axis=1)
                v0 = max(float(np.linalg.norm(tr.screw[0, :3])), 1e-12)
                cyc = flipped.get(law, pe.flip_cycles)
                jumps[law] = [float(dv[k - 1] / v0) for k in cyc if 0 < k <= len(dv)]
            except ConstrainedServoError as e:
                failures[f"{law} pose"] = str(e)
        err[law] = tr.final_error_3d_m
        straight[law] = image_straightness(tr.features)
        dev[law] = image_deviation(tr.features)
    keep = traces if task.trial.position == 0 and task.keep_example else None
    return SmoothnessOutcome(
        task.trial.position,
        meas,
        p95,
        flips,
        jumps,
        err,
        straight,
        failures,
        keep,
        dev,
        task.trial.noise_px,
        peaks,
        injected,
    )


def noise_levels(ctx: Context) -> list[float]:
    """The sweep's levels with the claims' level ``--noise`` among them, sorted; a level
    outside (0, :data:`MAX_NOISE_PX`] is a one-line :class:`InvalidInputError`."""
    levels = [float(v) for v in ctx.noise_levels] + [float(ctx.noise)]
    for v in levels:
        if not (np.isfinite(v) and 0.0 < v <= MAX_NOISE_PX):
            raise InvalidInputError(
                f"smoothness: noise level {v!r} px is out of range; expected (0, "
                f"{MAX_NOISE_PX:g}] px (--noise and --noise-levels)"
            )
    return sorted(set(levels))


def _runs(ctx: Context) -> tuple[LawRun, ...]:
    gain = AdaptiveGain(*ctx.gain)
    runs = tuple(LawRun(law, law, jacobian="estimated", gain=gain) for law in LAWS)
    runs += tuple(
        LawRun(f"{law}{FLIPS}", law, jacobian="estimated", gain=gain) for law in ("left", "right")
    )
    if not ctx.no_control:
        runs += tuple(LawRun(f"{law}{CONTROL}", law, jacobian="current", gain=gain) for law in LAWS)
    return runs


def tasks(ctx: Context) -> list[SmoothnessTask]:
    """Every position at the claims' noise level (``--noise``) and the first
    ``--sweep-positions`` at the sweep's other levels, each with the re-estimated Jacobian
    (IPPE, and the flipping estimator for the monocular laws) and, unless ``--no-control``,
    the exact one; then the Figure 4 runs at position 0."""
    levels = noise_levels(ctx)
    if not (0.0 <= ctx.flip_probability <= 1.0):
        raise InvalidInputError(
            f"smoothness: --flip-probability {ctx.flip_probability!r}; expected [0, 1]"
        )
    for name, v in (("--peak-k", ctx.peak_k), ("--peak-floor", ctx.peak_floor)):
        if not (np.isfinite(v) and v > 0):
            raise InvalidInputError(f"smoothness: {name} {v!r}; expected a positive number")
    rigs = generate_rigs(robot(ctx.robot), ctx.positions, ctx.seed, DEFAULT_GEOMETRY)
    runs = _runs(ctx)
    out = []
    for level in levels:
        count = ctx.positions if level == ctx.noise else min(ctx.sweep_positions, ctx.positions)
        out += [
            SmoothnessTask(
                TrialTask(
                    i,
                    ctx.robot,
                    r.rig,
                    ctx.seed_of(i),
                    runs,
                    goal_noise_px=ctx.goal_noise,
                    noise_px=level,
                    steps=ctx.steps,
                    stop_early=False,
                ),
                ctx.jump_fraction,
                flip_probability=ctx.flip_probability,
                peak_k=ctx.peak_k,
                peak_floor=ctx.peak_floor,
                keep_example=level == ctx.noise,
            )
            for i, r in enumerate(rigs[:count])
        ]
    # Figure 4: the same laws at position 0 with the Jacobian at the goal (the paper's
    # classical setting), where a monocular law's image paths curve; noiseless measurements
    # so that the straightness measures the shape, not the jitter.
    desired_runs = tuple(LawRun(f"{law}{DESIRED}", law, jacobian="desired") for law in LAWS)
    first = next(x for x in out if x.trial.noise_px == ctx.noise)
    fig4 = dataclasses.replace(
        first.trial, runs=desired_runs, keep_traces=True, noise_px=0.0, record_measured=False
    )
    return out + [SmoothnessTask(fig4, ctx.jump_fraction, figure4=True)]


def law_measures(outcomes: Sequence[SmoothnessOutcome], law: str, seed: int) -> dict[str, Any]:
    """One law's peaks, variations, flips and errors over positions, means with intervals."""
    ms = [r.measures[law] for r in outcomes]
    peaks = [(r.peaks or {})[law] for r in outcomes]
    d: dict[str, Any] = {"peaks": peaks, "jump_peaks": [m.peaks for m in ms]}
    stats.put_means(
        d,
        seed,
        mean_peaks=peaks,
        mean_jump_peaks=[m.peaks for m in ms],
        mean_total_variation_v_m_s=[m.total_variation_v for m in ms],
        mean_total_variation_w_deg_s=[np.degrees(m.total_variation_w) for m in ms],
        mean_max_jump_v_m_s=[m.max_jump_v for m in ms],
        mean_max_jump_w_deg_s=[np.degrees(m.max_jump_w) for m in ms],
        mean_flips=[r.flips[law] for r in outcomes],
        mean_pose_rotation_p95_deg=[r.pose_rotation_p95_deg[law] for r in outcomes],
        mean_3d_error_m=[r.error_3d_m[law] for r in outcomes],
        image_straightness_left=[r.image_straightness[law][:, 0].mean() for r in outcomes],
        image_straightness_right=[r.image_straightness[law][:, 1].mean() for r in outcomes],
        image_deviation_left_px=[r.image_deviation[law][:, 0].mean() for r in outcomes],
        image_deviation_right_px=[r.image_deviation[law][:, 1].mean() for r in outcomes],
    )
    d["image_deviation_px"] = [float(r.image_deviation[law].mean()) for r in outcomes]
    d["positions_with_flips"] = int(sum(r.flips[law] > 0 for r in outcomes))
    d["flip_jumps_over_v0"] = [j for r in outcomes for j in r.flip_jumps.get(law, [])]
    inj = [(r.injected or {}).get(law) for r in outcomes]
    if any(x is not None for x in inj):
        n_inj = sum(x[0] for x in inj if x is not None)
        n_hit = sum(x[1] for x in inj if x is not None)
        d["flips_injected"], d["flips_detected"] = int(n_inj), int(n_hit)
        stats.with_ci(d, "flips_detected_fraction", stats.Interval(*wilson(n_hit, n_inj)))
    return d


def _split(results: Sequence[Any]) -> tuple[list[SmoothnessOutcome], TrialOutcome | None]:
    runs = [r for r in results if isinstance(r, SmoothnessOutcome)]
    fig4 = next((r for r in results if isinstance(r, TrialOutcome)), None)
    return runs, fig4


def _names(ctx: Context) -> list[str]:
    return [r.name for r in _runs(ctx)]


def _complete(runs: Sequence[SmoothnessOutcome], names: list[str]) -> list[SmoothnessOutcome]:
    return [
        r
        for r in runs
        if all(n in r.measures and n in r.flips and n in (r.peaks or {}) for n in names)
    ]


def _mono(laws: dict[str, Any], key: str, suffix: str = "") -> NDArray[np.float64]:
    """Per position, the mean of the left and right law's ``key``."""
    return (
        np.asarray(laws[f"left{suffix}"][key], float)
        + np.asarray(laws[f"right{suffix}"][key], float)
    ) / 2


def summarize(ctx: Context, results: list[Any]) -> dict[str, Any]:
    """Per law at the claims' noise level: peaks, variations, flips with intervals; the
    mono-vs-stereo comparisons; the noise sweep."""
    runs, _ = _split(results)
    names = _names(ctx)
    levels = noise_levels(ctx)
    ok = _complete([r for r in runs if r.noise_px == ctx.noise], names)
    laws = {law: law_measures(ok, law, ctx.seed + 20 * k) for k, law in enumerate(names)}
    more_peaks = all(
        laws[m]["mean_peaks"] > laws["stereo"]["mean_peaks"] for m in ("left", "right")
    )
    s: dict[str, Any] = {
        "noise_px": ctx.noise,
        "noise_levels_px": levels,
        "goal_noise_px": ctx.goal_noise,
        "steps": ctx.steps,
        "adaptive_gain": list(ctx.gain),
        "jump_fraction": ctx.jump_fraction,
        "flip_threshold_deg": FLIP_DEG,
        "flip_probability": ctx.flip_probability,
        "peak_k": ctx.peak_k,
        "peak_floor": ctx.peak_floor,
        "scale_window": SCALE_WINDOW,
        "peaks_margin": PEAKS_MARGIN,
        "dt": STUDY_DT,
        "laws": {k: v for k, v in laws.items() if CONTROL not in k},
        "controls_exact_jacobian": {
            k.replace(CONTROL, ""): v for k, v in laws.items() if CONTROL in k
        },
        "mono_more_peaks_than_stereo": bool(more_peaks),
        "positions_mono_more_peaks": int(
            sum(
                min((r.peaks or {})["left"], (r.peaks or {})["right"]) > (r.peaks or {})["stereo"]
                for r in ok
            )
        ),
        "rig_geometry": dataclasses.asdict(DEFAULT_GEOMETRY),
        "failures": {f"{r.position} @ {r.noise_px:g} px": r.failures for r in runs if r.failures},
    }
    s.update(claim_statistics(laws, ctx.seed + 900))
    s["sweep"] = sweep_statistics(ctx, runs, names, levels)
    s["sentences"] = peak_sentences(s["laws"], ctx.seed)
    s["sentences"]["why"] = _why(s)
    s["sentences"]["sweep"] = sweep_sentence(s)
    return s


#: The sweep's conditions: name -> (runs averaged, suffix).
SWEEP_CONDITIONS = {
    "mono, flipping estimator": (("left", "right"), FLIPS),
    "mono, IPPE": (("left", "right"), ""),
    "mono, exact J": (("left", "right"), CONTROL),
    "stereo": (("stereo",), ""),
    "stereo, exact J": (("stereo",), CONTROL),
}


def sweep_statistics(
    ctx: Context, runs: Sequence[SmoothnessOutcome], names: list[str], levels: list[float]
) -> list[dict[str, Any]]:
    """Per noise level: mean local peaks per run of each condition (bootstrap intervals),
    the paired differences flipping mono - stereo and flipping mono - exact mono, the old
    jump count (which counts jitter), and how many injected flips a peak followed."""
    out = []
    for li, level in enumerate(levels):
        ok = _complete([r for r in runs if r.noise_px == level], names)
        row: dict[str, Any] = {"noise_px": level, "positions": len(ok)}
        if not ok:
            out.append(row)
            continue

        def per(
            laws: tuple[str, ...],
            suffix: str,
            key: str = "peaks",
            ok: list[SmoothnessOutcome] = ok,
        ) -> NDArray[np.float64]:
            if key == "peaks":
                vals = [[(r.peaks or {})[f"{x}{suffix}"] for x in laws] for r in ok]
            else:
                vals = [[r.measures[f"{x}{suffix}"].peaks for x in laws] for r in ok]
            return np.mean(np.asarray(vals, float), axis=1)

        seed = ctx.seed + 1000 + 10 * li
        conds = {
            k: v
            for k, v in SWEEP_CONDITIONS.items()
            if ctx.no_control is False or CONTROL not in v[1]
        }
        for j, (name, (laws, suffix)) in enumerate(conds.items()):
            stats.with_ci(row, f"peaks {name}", stats.mean_ci(per(laws, suffix), seed + j))
            row[f"jump_peaks {name}"] = float(per(laws, suffix, "jumps").mean())
        flips = per(("left", "right"), FLIPS)
        stats.with_ci(
            row,
            "flips_minus_stereo",
            stats.difference_ci(flips, per(("stereo",), ""), seed + 8),
        )
        if not ctx.no_control:
            stats.with_ci(
                row,
                "flips_minus_exact",
                stats.difference_ci(flips, per(("left", "right"), CONTROL), seed + 9),
            )
        inj = [(r.injected or {}).get(f"{x}{FLIPS}", (0, 0)) for r in ok for x in ("left", "right")]
        n_inj, n_hit = sum(a for a, _ in inj), sum(b for _, b in inj)
        row["flips_injected_per_run"] = n_inj / (2 * len(ok))
        stats.with_ci(row, "flips_detected_fraction", stats.Interval(*wilson(n_hit, n_inj)))
        out.append(row)
    return out


def sweep_sentence(s: dict[str, Any]) -> str:
    """Where the flips' peaks stand out, from the sweep's intervals."""
    rows = [r for r in s["sweep"] if r.get("positions")]
    if not rows:
        return "No sweep level ran."
    m = s["peaks_margin"]
    shown = [r["noise_px"] for r in rows if r["flips_minus_stereo_ci95"][0] > m]
    parts = [
        f"{r['noise_px']:g} px: flipping mono {stats.cell(r, 'peaks mono, flipping estimator', 2)}"
        f", stereo {stats.cell(r, 'peaks stereo', 2)} peaks per run, "
        f"{100 * r['flips_detected_fraction']:.0f} % of the flips followed by a peak "
        f"(old jump count: mono {r['jump_peaks mono, IPPE']:.1f}, stereo "
        f"{r['jump_peaks stereo']:.1f})"
        for r in rows
    ]
    return (
        "Noise sweep (" + "; ".join(parts) + "). The flips' peaks stand out of the noise "
        "(flipping mono - stereo above the margin of "
        f"{m:g} peaks per run) at "
        + (", ".join(f"{v:g}" for v in shown) + " px" if shown else "no level")
        + "; above that the jitter hides them (the local scale grows with the noise, a "
        "flip's jump does not)."
    )


def claim_statistics(laws: dict[str, Any], seed: int) -> dict[str, Any]:
    """Paired intervals behind the claims: peaks mono (flipping estimator, the paper's) -
    stereo, the same with OpenCV's IPPE, image deviation mono / stereo (Figure 4), and peaks
    flipping mono - exact-Jacobian mono (the peaks' cause)."""
    d: dict[str, Any] = {"claim_positions": len(laws["stereo"]["peaks"])}
    stereo = laws["stereo"]["peaks"]
    stats.with_ci(
        d, "peaks_mono_minus_stereo", stats.difference_ci(_mono(laws, "peaks", FLIPS), stereo, seed)
    )
    stats.with_ci(
        d,
        "peaks_mono_ippe_minus_stereo",
        stats.difference_ci(_mono(laws, "peaks"), stereo, seed + 6),
    )
    stats.with_ci(
        d,
        "deviation_mono_over_stereo",
        stats.ratio_of_means_ci(
            _mono(laws, "image_deviation_px"),
            laws["stereo"]["image_deviation_px"],
            seed + 1,
            paired=True,
        ),
    )
    stats.with_ci(
        d, "deviation_mono_px", stats.mean_ci(_mono(laws, "image_deviation_px"), seed + 2)
    )
    if f"left{CONTROL}" in laws:
        stats.with_ci(
            d,
            "peaks_mono_flips_minus_exact",
            stats.difference_ci(
                _mono(laws, "peaks", FLIPS), _mono(laws, "peaks", CONTROL), seed + 3
            ),
        )
        stats.with_ci(
            d,
            "peaks_mono_estimated_minus_exact",
            stats.difference_ci(_mono(laws, "peaks"), _mono(laws, "peaks", CONTROL), seed + 5),
        )
        stats.with_ci(
            d,
            "peaks_mono_exact_minus_stereo_exact",
            stats.difference_ci(
                _mono(laws, "peaks", CONTROL), laws[f"stereo{CONTROL}"]["peaks"], seed + 4
            ),
        )
    return d


def peak_sentences(laws: dict[str, Any], seed: int) -> dict[str, str]:
    """Each monocular law's peaks against stereo's (paired by position), computed."""
    out = {}
    for k, mono in enumerate(("left", "right")):
        if mono in laws and "stereo" in laws:
            iv = stats.difference_ci(laws[mono]["peaks"], laws["stereo"]["peaks"], seed + 700 + k)
            out[mono] = stats.compare_sentence(
                f"the {mono} law", "stereo", iv, "peaks per run", digits=2
            ).sentence
    return out


def sweep_panels(
    s: dict[str, Any],
) -> dict[str, dict[str, list[tuple[float, float, float, float]]]]:
    """Figure panels: conditions with the re-estimated and with the exact Jacobian ->
    condition -> [(noise [px], peaks, low, high)]."""
    panels: dict[str, dict[str, list[tuple[float, float, float, float]]]] = {}
    for row in s.get("sweep", []):
        for name in SWEEP_CONDITIONS:
            key = f"peaks {name}"
            if key not in row:
                continue
            panel = "exact Jacobian" if "exact" in name else "re-estimated Jacobian"
            lo, hi = row[f"{key}_ci95"]
            panels.setdefault(panel, {}).setdefault(name, []).append(
                (float(row["noise_px"]), float(row[key]), float(lo), float(hi))
            )
    return panels


def report(ctx: Context, summary: dict[str, Any], results: list[Any], rep: Report) -> None:
    """Tables, figures and sentences."""
    runs, fig4 = _split(results)
    all_tasks = tasks(ctx)
    laws = dict(summary["laws"])
    laws.update({k + CONTROL: v for k, v in summary["controls_exact_jacobian"].items()})
    g0, ginf, slope = summary["adaptive_gain"]
    rep.text(
        f"{summary['positions']} rig positions (seed {summary['seed']}, same geometry as "
        f"mono-vs-stereo). Each cycle the Jacobian is re-estimated from the measured images "
        f"alone: monocular laws by OpenCV IPPE planar PnP on the law's camera, stereo by "
        f"triangulation and a rigid fit; each monocular law also with the *flipping "
        f"estimator*, IPPE's second solution in a frame with probability "
        f"{summary['flip_probability']:g} (declared: the paper gives no rate). Measurement "
        f"noise {summary['noise_px']:g} px here (the sweep below: "
        + ", ".join(f"{v:g}" for v in summary["noise_levels_px"])
        + f" px), goal noise {summary['goal_noise_px']:g} px, adaptive gain g(0) = {g0:g}, "
        f"g(inf) = {ginf:g} 1/s, slope {slope:g}, dt = {summary['dt']:g} s, "
        f"{summary['steps']} cycles, no filtering. A *peak* is an excursion of a screw "
        f"component (residual against the mean of its two neighbours) above "
        f"{summary['peak_k']:g} times its local noise scale (1.4826 x the median absolute "
        f"residual over {summary['scale_window']} cycles) and above "
        f"{summary['peak_floor']:g} of the run's initial speed; consecutive cycles are one "
        f"peak. The *jump count* is the old measure (screw jump above "
        f"{summary['jump_fraction']:g} of the initial speed), which counts noise jitter. A "
        f"*flip* is a cycle whose pose estimate is more than {FLIP_DEG:g} deg off in rotation "
        "(or an injected one). Means over positions with 95 % bootstrap intervals."
    )
    rep.table(
        [
            "law",
            "mean peaks / run",
            "jump count / run",
            "mean TV v [m/s]",
            "mean TV w [deg/s]",
            "mean max jump v [m/s]",
            "mean max jump w [deg/s]",
            "pose rot. err p95 [deg]",
            "flips / run",
            "runs with flips",
            "mean 3-D error [m]",
        ],
        [
            [law]
            + [
                stats.cell(p, k)
                for k in (
                    "mean_peaks",
                    "mean_jump_peaks",
                    "mean_total_variation_v_m_s",
                    "mean_total_variation_w_deg_s",
                    "mean_max_jump_v_m_s",
                    "mean_max_jump_w_deg_s",
                    "mean_pose_rotation_p95_deg",
                    "mean_flips",
                )
            ]
            + [p["positions_with_flips"], stats.cell(p, "mean_3d_error_m")]
            for law, p in laws.items()
        ],
        3,
    )
    verdict = "more" if summary["mono_more_peaks_than_stereo"] else "NOT more"
    rep.text(
        f"With OpenCV's IPPE (no injected flips), monocular re-estimated screws show "
        f"{verdict} peaks than stereo ones on average; at "
        f"{summary['positions_mono_more_peaks']} of {summary['positions']} positions both "
        f"monocular laws have more peaks than stereo. "
        + " ".join(summary["sentences"][k] for k in ("left", "right") if k in summary["sentences"])
    )
    rep.text(summary["sentences"]["why"])
    panels = sweep_panels(summary)
    if panels:
        rep.figure(
            ci_figures.curves_with_ci(
                panels,
                {k: "measurement noise [px]" for k in panels},
                "peaks per run",
                "Peaks against the local noise scale, over the measurement noise",
                ncols=2,
            ),
            "peaks_noise_sweep.png",
            "Peaks per run against the measurement noise: the flipping monocular estimator, "
            "OpenCV's IPPE, the exact Jacobian and stereo (95 % bootstrap intervals). Look at "
            "where the flipping estimator's curve separates from the others and where the "
            "jitter closes the gap",
        )
    rep.text(summary["sentences"]["sweep"])
    example = next((r for r in runs if r.traces), None)
    if example is not None and example.traces:
        rep.figure(
            figures.screws(
                {k: v.screw for k, v in example.traces.items()},
                summary["dt"],
                f"screws at rig position {example.position} (Figure 8): left, right, stereo",
            ),
            "fig8_screws.png",
            "Figure 8: kinematic screws with the re-estimated Jacobian, one row per law. Look "
            "for sharp isolated spikes in the monocular rows that the stereo row lacks",
        )
        rig = all_tasks[example.position].trial.rig
        estimated = {law: t for law, t in example.traces.items() if law in LAWS}
        flipping = {k: v.screw for k, v in example.traces.items() if k.endswith(FLIPS)}
        if flipping and "stereo" in example.traces:
            flipping["stereo"] = example.traces["stereo"].screw
            rep.figure(
                figures.screws(
                    flipping,
                    summary["dt"],
                    f"screws at rig position {example.position}, flipping monocular estimator",
                ),
                "fig8_screws_flips.png",
                "Figure 8 with the flipping estimator: the monocular rows should show isolated "
                "spikes at the flips, the stereo row none",
            )
        rep.figure(
            figures.image_paths_per_law(
                estimated,
                rig,
                f"image paths at rig position {example.position}, Jacobian "
                "re-estimated from the images",
            ),
            "fig4_image_trajectories_estimated.png",
            "Image paths with the re-estimated Jacobian (S = mean straightness in that image)",
        )
    if fig4 is not None and fig4.traces:
        rig = all_tasks[fig4.position].trial.rig
        desired = {k.replace(DESIRED, ""): t for k, t in fig4.traces.items()}
        rep.figure(
            figures.image_paths_per_law(
                desired,
                rig,
                f"image paths at rig position {fig4.position}, Jacobian at the goal, "
                "noiseless measurements (Figure 4)",
            ),
            "fig4_image_trajectories_desired.png",
            "Figure 4: image paths with the Jacobian at the goal (desired J), one column per "
            "law; compare a monocular law in the other camera's image with stereo (S = mean "
            "straightness in that image, 1 = straight)",
        )
    rep.table(
        [
            "law",
            "image straightness left",
            "image straightness right",
            "deviation from straight, left image [px]",
            "right image [px]",
        ],
        [
            [
                law,
                stats.cell(p, "image_straightness_left", 5),
                stats.cell(p, "image_straightness_right", 5),
                stats.cell(p, "image_deviation_left_px"),
                stats.cell(p, "image_deviation_right_px"),
            ]
            for law, p in laws.items()
        ],
    )
    rep.text(_figure4_text(summary))
    if summary["failures"]:
        rep.heading("Failures")
        rep.text("\n".join(f"- position {k}: {v}" for k, v in summary["failures"].items()))


def _figure4_text(s: dict[str, Any]) -> str:
    """Figure 4's deviations, from the numbers."""
    laws = s["laws"]
    iv = stats.Interval(s["deviation_mono_over_stereo"], *s["deviation_mono_over_stereo_ci95"])
    worse = {
        law: (
            "left"
            if laws[law]["image_deviation_left_px"] > laws[law]["image_deviation_right_px"]
            else "right"
        )
        for law in LAWS
    }
    return (
        "Deviation = largest distance of a point's image path from the straight segment joining "
        "its ends [px], averaged over the points, per image and per position (means over "
        "positions with 95 % intervals). The paper's Figure 4 (same experiment as its Figure 8, "
        "Jacobian re-estimated from the images) shows straight stereo paths and monocular ones "
        "with severe deviations, principally in the left image. Here: monocular deviation "
        f"{stats.cell(s, 'deviation_mono_px')} px, stereo "
        f"{laws['stereo']['image_deviation_left_px']:.3g} / "
        f"{laws['stereo']['image_deviation_right_px']:.3g} px (left / right image); mono / "
        f"stereo = {iv.text(3)}, paired by position: "
        + (
            "monocular paths deviate more"
            if iv.low > 1
            else "stereo paths deviate more"
            if iv.high < 1
            else "no difference is shown"
        )
        + f". The larger deviation is in the {worse['left']} image for the left law and in the "
        f"{worse['right']} image for the right law."
    )


def _why(summary: dict[str, Any]) -> str:
    """The explanation, with this run's numbers (and the exact-Jacobian controls if run)."""
    laws, ctl = summary["laws"], summary.get("controls_exact_jacobian", {})
    fl = {x: laws[f"{x}{FLIPS}"] for x in ("left", "right") if f"{x}{FLIPS}" in laws}
    text = (
        "Why. Two mechanisms. (1) Noise propagation: one camera observes the depth of an 8 cm "
        "plate poorly, so the monocular interaction matrix is ill-conditioned and J+ maps "
        "pixel noise into large screw jitter along the line of sight; jitter is noise, not "
        "peaks, and the local-scale detector does not count it. (2) Re-estimation: the planar "
        "PnP pose can flip about a plane parallel to the image (IPPE's two solutions); OpenCV's "
        f"IPPE was off by more than {FLIP_DEG:g} deg in {laws['left']['mean_flips']:.2f} (left) "
        f"and {laws['right']['mean_flips']:.2f} (right) cycles per run at "
        f"{summary['noise_px']:g} px (stereo: {laws['stereo']['mean_flips']:.2f}). "
    )
    if fl:
        text += (
            "The flipping estimator flipped "
            + ", ".join(f"{x} {v['mean_flips']:.2f}" for x, v in fl.items())
            + " times per run; "
            + ", ".join(
                f"{x}: {v['flips_detected']} of {v['flips_injected']} flips followed by a peak"
                for x, v in fl.items()
                if "flips_injected" in v
            )
            + ". "
        )
    if ctl:
        text += (
            "Peaks per run with the exact Jacobian (same noise draws): "
            + ", ".join(f"{x} {ctl[x]['mean_peaks']:.2f}" for x in LAWS if x in ctl)
            + "; re-estimated (IPPE): "
            + ", ".join(f"{x} {laws[x]['mean_peaks']:.2f}" for x in LAWS)
            + "; flipping: "
            + ", ".join(f"{x} {v['mean_peaks']:.2f}" for x, v in fl.items())
            + ". "
        )
    fj = [j for v in fl.values() for j in v["flip_jumps_over_v0"]]
    if fj:
        text += (
            f"The translational screw jump into a flip cycle was {np.median(fj):.2f} of the "
            f"initial speed (median over {len(fj)} flips, max {max(fj):.2f}). "
        )
    text += "The paper attributes its sharp peaks to (2)."
    return text


def _iv(d: dict[str, Any], key: str) -> stats.Interval:
    lo, hi = d.get(key + "_ci95") or (float("nan"), float("nan"))
    return stats.Interval(float(d.get(key, float("nan"))), float(lo), float(hi))


def claims(s: dict[str, Any]) -> list[Claim]:
    """The section 5.2.1 and 5.2.4 claims, each from a paired interval with its n, at the
    claims' noise level, with the flipping estimator (the paper's) for the peaks."""
    n = int(s.get("claim_positions", s["positions"]))
    laws = s["laws"]
    m = float(s.get("peaks_margin", PEAKS_MARGIN))
    at = f"at {s['noise_px']:g} px"
    peaks = ", ".join(
        f"{law} {stats.cell(laws[law], 'mean_peaks', 2)}" for law in laws if law in laws
    )
    out = [
        Claim.ruled(
            "With the Jacobian re-estimated from the images, monocular screws show sharp peaks, "
            "stereo ones do not (section 5.2.4)",
            direction_verdict(
                _iv(s, "peaks_mono_minus_stereo"),
                0.0,
                +1,
                f"peaks per run {at}, flipping mono (mean of left and right) - stereo",
                margin=m,
                n=n,
                digits=2,
            ),
            f"peaks per run: {peaks}; with OpenCV's IPPE (no injected flips) mono - stereo "
            f"{stats.cell(s, 'peaks_mono_ippe_minus_stereo', 2)}; flips injected with "
            f"probability {s.get('flip_probability', FLIP_PROBABILITY):g} per frame (declared)",
            section="5.2.4",
            paper="peaks (no number)",
            figure="fig8_screws_flips.png",
        )
    ]
    out.append(
        Claim.ruled(
            "Stereo image trajectories are straight, monocular ones deviate (Figure 4, section "
            "5.2.1)",
            direction_verdict(
                _iv(s, "deviation_mono_over_stereo"),
                1.0,
                +1,
                "image-path deviation from straight, mono / stereo",
                margin=RATIO_MARGIN,
                n=n,
            ),
            f"mono {stats.cell(s, 'deviation_mono_px')} px, stereo "
            f"{laws['stereo']['image_deviation_left_px']:.3g} (left image) / "
            f"{laws['stereo']['image_deviation_right_px']:.3g} (right) px; re-estimated Jacobian",
            section="5.2.1, Fig. 4",
            paper="straight (no number)",
            figure="fig4_image_trajectories_estimated.png",
        )
    )
    if "peaks_mono_flips_minus_exact" in s:
        ctl = s["controls_exact_jacobian"]
        out.append(
            Claim.ruled(
                "The monocular peaks come from re-estimating the Jacobian (pose flips), section "
                "5.2.4: the same runs with the exact Jacobian lack them",
                direction_verdict(
                    _iv(s, "peaks_mono_flips_minus_exact"),
                    0.0,
                    +1,
                    f"monocular peaks per run {at}, flipping re-estimated - exact Jacobian "
                    "(same noise)",
                    margin=m,
                    n=n,
                    digits=2,
                ),
                "IPPE re-estimated - exact "
                f"{stats.cell(s, 'peaks_mono_estimated_minus_exact', 2)} peaks; with the exact "
                "Jacobian mono - stereo "
                f"{stats.cell(s, 'peaks_mono_exact_minus_stereo_exact', 2)} peaks; exact-J peaks "
                + ", ".join(f"{law} {ctl[law]['mean_peaks']:.2g}" for law in LAWS),
                section="5.2.4",
                paper="pose flips (no number)",
                figure="peaks_noise_sweep.png",
            )
        )
    return out


def headline(s: dict[str, Any]) -> str:
    """Printed at the end."""
    names = [*LAWS, *(f"{x}{FLIPS}" for x in ("left", "right"))]
    return (
        f"at {s['noise_px']:g} px: "
        + ", ".join(
            f"{law} {stats.cell(s['laws'][law], 'mean_peaks', 2)}"
            for law in names
            if law in s["laws"]
        )
        + " peaks"
    )


STUDY = declare(
    __name__,
    name=NAME,
    positions=30,
    quick_positions=3,
    trial=run_smoothness_trial,
    title="Movement smoothness with a re-estimated Jacobian (paper, section 5.2.4)",
    options=(
        Option(
            "--noise",
            float,
            0.05,
            "measurement noise on s at which the claims are judged [px] (the paper's precise "
            "detection; added to the sweep)",
            low=0.0,
            high=MAX_NOISE_PX,
        ),
        Option(
            "--noise-levels",
            float,
            list(NOISE_LEVELS),
            "measurement noise levels of the sweep [px], each in (0, 5]",
            low=0.0,
            high=MAX_NOISE_PX,
            nargs="+",
            quick=[0.05, 1.0],
        ),
        Option(
            "--sweep-positions",
            int,
            10,
            "rig positions at the sweep's other levels (the first of --positions)",
            low=1,
            high=100000,
            quick=3,
        ),
        Option(
            "--flip-probability",
            float,
            FLIP_PROBABILITY,
            "per-frame probability of the flipping estimator's second IPPE solution",
            low=0.0,
            high=1.0,
        ),
        Option(
            "--peak-k",
            float,
            PEAK_K,
            "a peak is a residual above this many local noise scales",
            low=0.0,
            high=1e3,
        ),
        Option(
            "--peak-floor",
            float,
            PEAK_FLOOR,
            "... and above this fraction of the run's initial speed",
            low=0.0,
            high=100.0,
        ),
        goal_noise_option(DEFAULT_GOAL_NOISE),
        steps_option(100, 60),
        Option(
            "--gain",
            float,
            (8.0, 2.0, 4.0),
            "adaptive gain: g(0) [1/s], g(inf) [1/s], slope at 0 [1/(s px)]",
            low=0.0,
            high=1e3,
            nargs=3,
        ),
        Option(
            "--jump-fraction",
            float,
            0.25,
            "the old jump count (reported beside the peaks): a screw jump above this fraction "
            "of the run's initial speed",
            low=0.0,
            high=100.0,
        ),
        Option(
            "--no-control",
            bool,
            False,
            "skip the control runs with the exact Jacobian (same noise)",
        ),
    ),
)
main, build_parser = STUDY.main, STUDY.parser


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
