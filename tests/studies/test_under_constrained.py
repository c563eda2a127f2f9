"""The under-constrained study on tiny sizes."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from constrained_servo.studies import run_study
from constrained_servo.studies.common import robot
from constrained_servo.studies.mono_vs_stereo import DEFAULT_GEOMETRY
from constrained_servo.studies.rigs import generate_rigs
from constrained_servo.studies.under_constrained import ranks

QP = "QP constrained + orientation + posture"


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    out = tmp_path_factory.mktemp("uc")
    assert (
        run_study(
            "under-constrained", ["--quick", "--out", str(out), "--workers", "1", "--no-progress"]
        )
        == 0
    )
    return json.loads((out / "summary.json").read_text())


@pytest.mark.parametrize(("m", "stacked", "mono"), [(1, 3, 2), (2, 5, 4), (4, 6, 6)])
def test_task_ranks(m, stacked, mono):
    s = robot("panda")
    s = dataclasses.replace(s, points_tool=s.points_tool[:m])
    rig = generate_rigs(robot("panda"), 1, 3, DEFAULT_GEOMETRY)[0].rig
    r_s, r_c, r_m, J = ranks(s, rig, s.q_start)
    assert (r_s, r_c, r_m) == (stacked, stacked, mono)
    assert np.linalg.matrix_rank(J) == stacked  # independent of the SVD threshold used


def test_closed_form_laws_refuse_and_the_qp_with_tasks_converges(summary):
    for m in ("1", "2"):
        laws = summary["points"][m]["laws"]
        for name in ("stacked (eq. 4)", "constrained (eq. 9)", "left (eq. 2)"):
            assert laws[name]["refused_fraction"] == 1.0
        assert laws[QP]["pose_converged_fraction"] == 1.0
        free = laws["QP constrained"]
        assert free["image_converged_fraction"] == 1.0
        assert free["pose_converged_fraction"] == 0.0  # the free DOF drift
        assert free["free_error"] > 10 * free["controlled_error"]
    assert summary["points"]["2"]["rank_stacked"] == [5]
    assert summary["points"]["4"]["laws"]["stacked (eq. 4)"]["pose_converged_fraction"] == 1.0


def test_stacked_qp_with_tasks_is_the_control(summary):
    """The success with secondary tasks is the QP's, not the constrained form's: the stacked
    objective with the same tasks also reaches the full pose."""
    from constrained_servo.studies.under_constrained import QP_STACKED_TASKS, claims

    for m in ("1", "2"):
        assert summary["points"][m]["laws"][QP_STACKED_TASKS]["pose_converged_fraction"] == 1.0
    ranks_, filled, needs = claims(summary)
    assert ranks_.verdict == "check" and "rank J^T J (stacked) 3" in ranks_.evidence
    assert filled.verdict == "reproduced qualitatively" and filled.n == 2
    # the old verdict credited the constrained form with the QP's success ("reproduced")
    # ... and no advantage of the constrained form is the identity P J = J holding: a check
    assert needs.verdict == "check" and needs.kind == "check" and needs.n == 2


def _crafted(constrained_tasks, stacked_tasks, free, rank=(3, 5)):
    from constrained_servo.studies.under_constrained import QP_STACKED_TASKS, QP_TASKS

    pts = {}
    for m, r in zip(("1", "2"), rank):
        pts[m] = {
            "rank_constrained": [r],
            "rank_stacked": [r],
            "n": len(free),
            "laws": {
                QP_TASKS: {"rotation_errors_rad": list(constrained_tasks)},
                QP_STACKED_TASKS: {"rotation_errors_rad": list(stacked_tasks)},
                "QP constrained": {"rotation_errors_rad": list(free)},
            },
        }
    return {"points": pts, "seed": 0}


def test_an_advantage_of_the_constrained_form_needs_a_gap_beyond_the_tolerance():
    from constrained_servo.studies.under_constrained import claims

    rng = np.random.default_rng(0)
    free = rng.uniform(0.1, 0.3, 10)
    good = rng.uniform(0, 1e-5, 10)
    # P J = J: no advantage is the identity holding (a check); an advantage fails it
    assert claims(_crafted(good, good + 1e-7, free))[2].verdict == "check"
    assert (
        claims(_crafted(good, good + rng.uniform(0.05, 0.1, 10), free))[2].verdict == "check failed"
    )
    assert claims(_crafted(good, good, free, rank=(3, 4)))[0].verdict == "check failed"
