"""Study ``under-constrained`` (paper, section 4): one and two points, fewer than six DOF.

With m = 1 point the stereo features fix 3 DOF of the tool (its position), with m = 2 five
(all but the rotation about the line through them); one camera fixes 2m. Per rig position
and m in (1, 2, and 4 as the control): the rank of the task (the stacked normal matrix
J^T J, the constrained one J^T P J, one camera's) and what each law does: the closed-form
laws (eq. 2, 4, 9) need a full-rank normal matrix; the QP law with either objective
(stacked, constrained) solves the image task in its DOF and leaves the rest to a strictly
lower priority: nothing (the free DOF drift), or an orientation task toward the tool's goal
orientation plus a posture task. Per run: the final image and 3-D errors, the tool's
position and rotation errors, and the final pose error split into the task's row space
(controlled DOF) and its null space (free DOF).

"QP stacked + orientation + posture" is the control of the constrained objective with the
same secondary tasks: the stacked normal matrix J^T J has the same rank as J^T P J (the
task's dimension is the points', not the constrained form's), so whatever the secondary
tasks achieve is credited to the constrained form only where it beats this control.
Verdicts: the ranks are a check (3 DOF per point, 5 for two); "the free DOF take
secondary tasks" and "that needs the constrained form" are effects on the tool rotation
error beyond :data:`ROTATION_TOL` (paired over positions).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin

from ..controller.controller import StereoServoController
from ..exceptions import ConstrainedServoError
from ..geometry.epipolar import epipolar_gradient, epipolar_projector
from ..geometry.stereo import StereoRig, camera_rows
from ..qp.tasks import OrientationTask
from ..robot.kinematics import KinematicState
from . import stats as st
from . import verdicts as vd
from .common import STUDY_DT, STUDY_GAIN, robot
from .framework import CHECK_KIND, Claim, Context, Option, declare, steps_option
from .loop import servo
from .mono_vs_stereo import DEFAULT_GEOMETRY
from .report import Report
from .rigs import generate_rigs

POINTS = (1, 2, 4)
#: name -> (law, QP objective or None, secondary tasks)
LAWS: dict[str, tuple[str, str | None, bool]] = {
    "left (eq. 2)": ("left", None, False),
    "stacked (eq. 4)": ("stereo", None, False),
    "constrained (eq. 9)": ("constrained", None, False),
    "QP stacked": ("qp", "stacked", False),
    "QP constrained": ("qp", "constrained", False),
    "QP constrained + orientation + posture": ("qp", "constrained", True),
    "QP stacked + orientation + posture": ("qp", "stacked", True),
}
#: The QP laws with secondary tasks, constrained objective and its stacked control.
QP_TASKS = "QP constrained + orientation + posture"
QP_STACKED_TASKS = "QP stacked + orientation + posture"
#: Rank of the task with m points: 3 DOF for one point, 5 for two (rotation about the line
#: through them free), 6 from three non-collinear points.
EXPECTED_RANK = {1: 3, 2: 5, 4: 6}
#: Converged: points within this of their goal [m] ...
POINT_TOL = 1e-4
#: ... and the tool within this of its goal orientation [rad].
ROTATION_TOL = 1e-3


@dataclass(frozen=True)
class UnderTask:
    """One rig position, one number of points, every law."""

    position: int
    robot: str
    rig: StereoRig
    points: int
    steps: int
    orientation_gain: float


class LawResult(NamedTuple):
    """What one law reached (NaNs and ``failure`` if it refused)."""

    failure: str
    error_px: float
    error_3d_m: float
    tool_position_m: float
    rotation_rad: float
    controlled: float
    """|pose error| in the task's row space [m, rad mixed]."""
    free: float
    """|pose error| in the task's null space."""


class UnderOutcome(NamedTuple):
    """Ranks at the start and each law's result."""

    position: int
    points: int
    rank_stacked: int
    rank_constrained: int
    rank_mono: int
    laws: dict[str, LawResult]


def _rank(A: np.ndarray) -> int:
    s = np.linalg.svd(A, compute_uv=False)
    return int(np.sum(s > 1e-9 * max(s[0], 1e-300)))


def ranks(setup: Any, rig: StereoRig, q: np.ndarray) -> tuple[int, int, int, np.ndarray]:
    """Ranks of J^T J, J^T P J and one camera's J_c^T J_c at ``q``, and J (4m x 6)."""
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q)
    fj = kin.image_jacobian(rig, setup.points_tool, check=True)
    J = fj.jacobian
    P = epipolar_projector(epipolar_gradient(rig.F, fj.features))
    m = len(setup.points_tool)
    Jl = J[camera_rows("left", m)]
    return _rank(J.T @ J), _rank(J.T @ P @ J), _rank(Jl.T @ Jl), J


def run_under(task: UnderTask) -> UnderOutcome:
    """Every law with the first ``task.points`` control points."""
    base = robot(task.robot)
    setup = dataclasses.replace(base, points_tool=base.points_tool[: task.points])
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    R_goal, p_goal = kin.tool_rotation.copy(), kin.tool_position.copy()
    r_s, r_c, r_m, _ = ranks(setup, task.rig, setup.q_start)
    _, _, _, J_goal = ranks(setup, task.rig, setup.q_goal)
    _, sv, Vt = np.linalg.svd(J_goal)
    row = Vt[: int(np.sum(sv > 1e-9 * sv[0]))]
    out: dict[str, LawResult] = {}
    for name, (law, objective, secondary) in LAWS.items():
        qp: dict[str, Any] | None = None
        if law == "qp":
            qp = {"objective": objective}
            if secondary:
                qp["secondary"] = (OrientationTask(R_goal, gain=task.orientation_gain), "posture")
                qp["weights"] = {"orientation": 1.0, "posture": 1e-4}
        try:
            ctrl = StereoServoController(
                setup.model,
                setup.tool_frame,
                task.rig,
                setup.points_tool,
                law=law,
                gain=STUDY_GAIN,
                dt=STUDY_DT,
                damping=setup.damping,
                q_rest=setup.q_rest,
                qp=qp,
            )
            tr = servo(setup, ctrl, task.steps, true_rig=task.rig)
        except ConstrainedServoError as e:
            nan = float("nan")
            out[name] = LawResult(type(e).__name__, nan, nan, nan, nan, nan, nan)
            continue
        kin.update(tr.q[-1])
        dp = kin.tool_position - p_goal
        dr = pin.log3(kin.tool_rotation @ R_goal.T)
        delta = np.concatenate([dp, dr])
        ctl = row.T @ (row @ delta)
        out[name] = LawResult(
            "",
            tr.final_error_px,
            tr.final_error_3d_m,
            float(np.linalg.norm(dp)),
            float(np.linalg.norm(dr)),
            float(np.linalg.norm(ctl)),
            float(np.linalg.norm(delta - ctl)),
        )
    return UnderOutcome(task.position, task.points, r_s, r_c, r_m, out)


def tasks(ctx: Context) -> list[UnderTask]:
    """One task per rig position and number of points."""
    rigs = generate_rigs(robot(ctx.robot), ctx.positions, ctx.seed, DEFAULT_GEOMETRY)
    return [
        UnderTask(i, ctx.robot, r.rig, m, ctx.steps, ctx.orientation_gain)
        for i, r in enumerate(rigs)
        for m in POINTS
    ]


def _converged(r: LawResult) -> bool:
    return bool(not r.failure and r.error_3d_m < POINT_TOL and r.rotation_rad < ROTATION_TOL)


def _image_converged(r: LawResult) -> bool:
    return bool(not r.failure and r.error_3d_m < POINT_TOL)


def summarize(ctx: Context, results: list[UnderOutcome]) -> dict[str, Any]:
    """Per m: the ranks seen; per m and law: refusals, convergence, errors with intervals."""
    per: dict[str, Any] = {}
    for m in POINTS:
        g = [r for r in results if r.points == m]
        d: dict[str, Any] = {
            "rank_stacked": sorted({r.rank_stacked for r in g}),
            "rank_constrained": sorted({r.rank_constrained for r in g}),
            "rank_mono": sorted({r.rank_mono for r in g}),
            "laws": {},
        }
        for j, name in enumerate(LAWS):
            rs = [r.laws[name] for r in g]
            seed = ctx.seed + 37 * m + j
            L: dict[str, Any] = {
                "refused_fraction": float(np.mean([bool(x.failure) for x in rs])),
                "refusals": sorted({x.failure for x in rs if x.failure}),
                "image_converged_fraction": float(np.mean([_image_converged(x) for x in rs])),
                "pose_converged_fraction": float(np.mean([_converged(x) for x in rs])),
            }
            for k, field in (
                ("error_3d_m", "error_3d_m"),
                ("rotation_error_rad", "rotation_rad"),
                ("tool_position_error_m", "tool_position_m"),
                ("controlled_error", "controlled"),
                ("free_error", "free"),
            ):
                st.with_ci(L, k, st.mean_ci([getattr(x, field) for x in rs], seed + 101 * len(k)))
            L["rotation_errors_rad"] = [x.rotation_rad for x in rs]
            L["position_ids"] = [r.position for r in g]
            d["laws"][name] = L
        d["n"] = len(g)
        per[str(m)] = d
    return {
        "steps_max": ctx.steps,
        "orientation_gain": ctx.orientation_gain,
        "point_tol_m": POINT_TOL,
        "rotation_tol_rad": ROTATION_TOL,
        "points": per,
        "sentences": _sentences(per),
    }


def _sentences(per: dict[str, Any]) -> dict[str, str]:
    out = {}
    for m, d in per.items():
        laws = d["laws"]
        refused = [n for n, L in laws.items() if L["refused_fraction"] == 1.0]
        img = [n for n, L in laws.items() if L["image_converged_fraction"] == 1.0]
        pose = [n for n, L in laws.items() if L["pose_converged_fraction"] == 1.0]
        drift = [n for n in img if n not in pose]
        parts = [
            f"With {m} point(s) the stacked normal matrix has rank "
            f"{'/'.join(map(str, d['rank_stacked']))}, the constrained one "
            f"{'/'.join(map(str, d['rank_constrained']))}, one camera's "
            f"{'/'.join(map(str, d['rank_mono']))} (of 6)."
        ]
        parts.append(
            ("Refused at every position (singular task): " + ", ".join(refused) + ".")
            if refused
            else "No law refused."
        )
        if img:
            parts.append("The points reach their goal under: " + ", ".join(img) + ".")
        if drift:
            parts.append(
                "Of these, the free DOF are left where they drift (tool rotation error "
                + ", ".join(f"{n}: {laws[n]['rotation_error_rad']:.3g} rad" for n in drift)
                + "; its pose error is all in the task's null space: "
                + ", ".join(
                    f"{laws[n]['controlled_error']:.2g} controlled vs "
                    f"{laws[n]['free_error']:.2g} free"
                    for n in drift
                )
                + ")."
            )
        if pose:
            parts.append("The full pose converges under: " + ", ".join(pose) + ".")
        out[m] = " ".join(parts)
    return out


def report(ctx: Context, s: dict[str, Any], results: list[UnderOutcome], rep: Report) -> None:
    """Rank table, per-m law tables, sentences."""
    rep.text(
        f"{s['positions']} rig positions, noiseless, {s['steps_max']} cycles of gain x dt = 0.3. "
        "The first m of the plate's 4 points are the control points. The orientation task's "
        "target is the tool's goal orientation (from a model of the goal, not from the images), "
        f"gain {s['orientation_gain']:g} /s; posture pulls to the rest posture with a small "
        "weight. "
        f"Converged: points within {s['point_tol_m']:g} m; full pose: and tool rotation within "
        f"{s['rotation_tol_rad']:g} rad. Means over positions with 95 % bootstrap intervals."
    )
    rep.table(
        [
            "points",
            "rank J^T J (stacked)",
            "rank J^T P J (constrained)",
            "rank J_l^T J_l (one camera)",
        ],
        [
            [
                m,
                "/".join(map(str, d["rank_stacked"])),
                "/".join(map(str, d["rank_constrained"])),
                "/".join(map(str, d["rank_mono"])),
            ]
            for m, d in s["points"].items()
        ],
    )
    for m, d in s["points"].items():
        rep.heading(f"{m} point(s)")
        rows = []
        for name, L in d["laws"].items():
            if L["refused_fraction"] == 1.0:
                rows.append([name, "refused: " + ", ".join(L["refusals"])] + ["-"] * 5)
                continue
            rows.append(
                [
                    name,
                    f"{L['refused_fraction']:.2g}",
                    f"{L['image_converged_fraction']:.2g} / {L['pose_converged_fraction']:.2g}",
                    f"{L['error_3d_m']:.2g} [{L['error_3d_m_ci95'][0]:.2g}, "
                    f"{L['error_3d_m_ci95'][1]:.2g}]",
                    f"{L['rotation_error_rad']:.2g} [{L['rotation_error_rad_ci95'][0]:.2g}, "
                    f"{L['rotation_error_rad_ci95'][1]:.2g}]",
                    f"{L['controlled_error']:.2g}",
                    f"{L['free_error']:.2g}",
                ]
            )
        rep.table(
            [
                "law",
                "refused",
                "points / full pose converged",
                "points 3-D error [m]",
                "tool rotation error [rad]",
                "controlled DOF error",
                "free DOF error",
            ],
            rows,
            3,
        )
        rep.text(s["sentences"][m])


def _rotation_effect(d: dict[str, Any], a: str, b: str, what: str, seed: int) -> vd.Ruling:
    """Paired rotation error of law ``a`` minus law ``b`` (same positions), claimed below
    -:data:`ROTATION_TOL`."""
    xa = np.asarray(d["laws"][a]["rotation_errors_rad"], dtype=float)
    xb = np.asarray(d["laws"][b]["rotation_errors_rad"], dtype=float)
    iv = st.difference_ci(xa, xb, seed) if len(xa) > 1 else None
    keep = np.isfinite(xa) & np.isfinite(xb)
    return vd.effect_verdict(xa[keep] - xb[keep], ROTATION_TOL, -1, what, iv, digits=2, unit="rad")


def claims(s: dict[str, Any]) -> list[Claim]:
    """Section 4: the ranks (a check), the free DOF filled by secondary tasks, and whether
    that needs the constrained form (against the stacked QP control)."""
    pts = {int(m): d for m, d in s["points"].items() if int(m) < 3}
    if not pts:
        return []
    rank_checks = []
    for m, d in pts.items():
        rc, rs = d["rank_constrained"], d["rank_stacked"]
        iv = st.Interval(float(min(rc)), float(min(rc)), float(max(rc)), "range over positions")
        pred = float(EXPECTED_RANK[m])
        r = vd.check_verdict(
            iv,
            pred,
            vd.Band(pred, pred),
            f"{m} point(s): {EXPECTED_RANK[m]} DOF",
            n=d.get("n"),
            digits=2,
        )
        rank_checks.append(
            (
                f"{m} point(s), rank J^T P J",
                r._replace(
                    evidence=r.evidence + f"; rank J^T J (stacked) {'/'.join(map(str, rs))}"
                ),
            )
        )
    filled = vd.combine(
        [
            (
                f"{m} point(s)",
                _rotation_effect(
                    d,
                    QP_TASKS,
                    "QP constrained",
                    "rotation error with - without the tasks",
                    s["seed"] + m,
                ),
            )
            for m, d in pts.items()
        ]
    )
    control = vd.combine(
        [
            (
                f"{m} point(s)",
                _rotation_effect(
                    d,
                    QP_TASKS,
                    QP_STACKED_TASKS,
                    "rotation error, constrained - stacked objective",
                    s["seed"] + 10 + m,
                ),
            )
            for m, d in pts.items()
        ]
    )
    return [
        Claim.ruled(
            "With fewer than three points the task has its real dimension (3 DOF for "
            "one point, 5 for two; section 4; a check)",
            vd.combine(rank_checks),
            "the stacked J^T J has the same rank: both forms show the dimension, it is "
            "the points', not the constrained form's",
            kind=CHECK_KIND,
            section="4",
            paper="3 / 5 DOF",
            why="rank J^T P J = rank J^T J = the points' DOF (P J = J)",
        ),
        Claim.ruled(
            "The free DOF of an under-constrained task can take complementary tasks (section 4)",
            filled,
            "QP with strict priorities; the orientation target is the tool's goal "
            "orientation from a model of the goal, not from the images",
            section="4",
        ),
        Claim.ruled(
            "Filling the free DOF needs the constrained form (section 4, advantage 1 over eq. 4)",
            control,
            f"control: '{QP_STACKED_TASKS}', the same secondary tasks on the stacked "
            "objective; a difference below the rotation tolerance is no advantage",
            kind=CHECK_KIND,
            section="4 (advantage 1)",
            holds=(vd.CONTRADICTED,),
            why="P J = J gives J^T P J = J^T J: the constrained and stacked objectives "
            "leave the same free DOF, so no difference is the identity holding",
        ),
    ]


def headline(s: dict[str, Any]) -> str:
    """Printed at the end."""
    qp = QP_TASKS
    return "; ".join(
        f"{m} pt: rank {'/'.join(map(str, d['rank_stacked']))}, QP+tasks pose "
        f"{d['laws'][qp]['pose_converged_fraction']:.0%}"
        for m, d in s["points"].items()
    )


STUDY = declare(
    __name__,
    name="under-constrained",
    title="Under-constrained tasks: one and two points (paper, section 4)",
    positions=10,
    quick_positions=2,
    options=(
        steps_option(200, 120),
        Option(
            "--orientation-gain",
            float,
            3.0,
            "gain of the orientation task [1/s]",
            low=0.0,
            high=100.0,
        ),
    ),
    trial=run_under,
)
main, build_parser = STUDY.main, STUDY.parser


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
