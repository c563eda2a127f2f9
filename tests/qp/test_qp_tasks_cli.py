"""Secondary-task rows, and the CLI's QP options and JSON trace."""

import json

import numpy as np
import pytest

from constrained_servo import KinematicState, make_controller
from constrained_servo.cli import main
from constrained_servo.qp import (
    ImageCentreTask,
    JointLimitTask,
    OrientationTask,
    PostureTask,
    TaskContext,
    make_task,
    task_names,
)


def _ctx(setup, q):
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q)
    s = setup.rig.features(kin.points_world(setup.points_tool))
    J = setup.rig.image_jacobian(kin.points_world(setup.points_tool), kin.tool_position)
    return TaskContext(kin, s, J @ kin.tool_jacobian, 1.0)


def test_tasks_drive_their_error_down(setup, rng):
    """Following each task's desired velocity for a short step reduces its error."""
    ctrl = make_controller(setup, "constrained")
    lo, hi = setup.model.lowerPositionLimit, setup.model.upperPositionLimit
    q = np.minimum(setup.q_start + rng.normal(scale=0.1, size=setup.model.nq), hi - 0.05)
    q_band = q.copy()
    q_band[1] = hi[1] - 0.02 * (hi[1] - lo[1])  # inside the joint-limit band
    tasks = [make_task(name, ctrl) for name in task_names()]
    assert {type(t) for t in tasks} == {
        PostureTask,
        JointLimitTask,
        ImageCentreTask,
        OrientationTask,
    }
    for task in tasks:
        q0 = q_band if isinstance(task, JointLimitTask) else q
        ctx = _ctx(setup, q0)
        A, b = task.rows(ctx)
        qd = np.linalg.lstsq(A, b, rcond=None)[0]
        before = task.error(ctx)
        assert before > 0
        after = task.error(_ctx(setup, q0 + 0.02 * qd))
        assert after < before, task


def test_joint_limit_task_is_silent_away_from_the_limits(panda):
    task = JointLimitTask(panda.model.lowerPositionLimit, panda.model.upperPositionLimit)
    mid = 0.5 * (panda.model.lowerPositionLimit + panda.model.upperPositionLimit)
    A, b = task.rows(_ctx(panda, mid))
    assert np.all(A == 0) and np.all(b == 0)


def test_cli_run_qp_writes_active_limits_and_solve_times(tmp_path, capsys):
    out = tmp_path / "trace.json"
    rc = main(
        [
            "run",
            "--robot",
            "panda",
            "--law",
            "qp",
            "--backend",
            "daqp",
            "--steps",
            "25",
            "--objective",
            "constrained",
            "--secondary",
            "posture,joint-limits",
            "--visibility-margin",
            "5",
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    d = json.loads(out.read_text())
    assert d["law"] == "qp"
    assert len(d["active_limits"]) == 25 and all(isinstance(a, list) for a in d["active_limits"])
    assert len(d["solve_time_s"]) == 25 and all(t > 0 for t in d["solve_time_s"])
    assert np.all(np.isfinite(d["qdot"]))


@pytest.mark.parametrize("backend", ["qpsolvers:daqp", "casadi", "osqp"])
def test_cli_backend_specs(tmp_path, backend):
    assert (
        main(["run", "--law", "qp", "--backend", backend, "--steps", "3", "--objective", "stacked"])
        == 0
    )


def test_cli_unknown_backend_is_an_error(capsys):
    assert main(["run", "--law", "qp", "--backend", "nope", "--steps", "2"]) == 2
    assert "valid choices" in capsys.readouterr().err
