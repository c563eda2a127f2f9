"""constrained_servo.interop.pink: the stereo task and the visibility barrier inside pink."""

from __future__ import annotations

import importlib
import sys

import numpy as np
import pinocchio as pin
import pytest
from jacobian_check import assert_jacobian

pink = pytest.importorskip("pink", reason="pin-pink is in the test extra")

from constrained_servo import (  # noqa: E402
    BackendNotInstalledError,
    KinematicState,
    RobotConfigError,
    Scenario,
    ShapeError,
    UnknownNameError,
    camera_rows,
    epipolar_gradient,
    epipolar_projector,
    make_controller,
    simulate,
)
from constrained_servo.exceptions import InvalidInputError, TargetNotSetError  # noqa: E402
from constrained_servo.interop.pink import (  # noqa: E402
    PinkServoController,
    StereoServoTask,
    ToolPointsModel,
    VisibilityBarrier,
)
from constrained_servo.qp import QPOptions  # noqa: E402


def _configuration(setup, q):
    return pink.Configuration(setup.model, setup.model.createData(), q)


def _truth(setup, q):
    """Features, image Jacobian and tool Jacobian from the project's own functions."""
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q)
    fj = setup.rig.features_and_jacobian(kin.points_world(setup.points_tool), kin.tool_position)
    return fj, kin.tool_jacobian


def _goal(setup):
    return _truth(setup, setup.q_goal)[0].features


def _retract(model):
    def move(q, dx):
        return pin.integrate(model, q, dx)

    move.dim = model.nv
    return move


def _q_near_start(setup, rng):
    return setup.q_start + rng.uniform(-0.05, 0.05, setup.model.nq)


def test_tool_points_match_the_rig_and_the_world_aligned_jacobian(setup, rng):
    q = _q_near_start(setup, rng)
    img = ToolPointsModel(setup.rig, setup.tool_frame, setup.points_tool).evaluate(
        _configuration(setup, q)
    )
    fj, J_tool = _truth(setup, q)
    m = len(setup.points_tool)
    J = np.matmul(img.pixel_rate, img.point_jacobian).reshape(4 * m, -1)
    np.testing.assert_allclose(img.features, fj.features, rtol=0, atol=1e-9)
    np.testing.assert_allclose(img.depths, fj.depths.T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(J, fj.jacobian @ J_tool, rtol=0, atol=1e-9 * np.abs(J).max())


@pytest.mark.parametrize("law", ["stereo", "left", "right"])
def test_task_jacobian_is_the_derivative_of_its_error(setup, law, rng):
    task = StereoServoTask(setup.rig, setup.tool_frame, setup.points_tool, law=law)
    task.set_target(_goal(setup))
    q0 = _q_near_start(setup, rng)

    def error(q):
        return task.compute_error(_configuration(setup, q)).copy()

    J = task.compute_jacobian(_configuration(setup, q0))
    assert J.shape == (task.dim, setup.model.nv)
    assert_jacobian(error, q0, J, rtol=1e-6, retract=_retract(setup.model))
    e = error(q0)
    fj, _ = _truth(setup, q0)
    rows = camera_rows(law, len(setup.points_tool)) if law != "stereo" else slice(None)
    np.testing.assert_allclose(e, (fj.features - _goal(setup))[rows], atol=1e-9)


def test_constrained_task_is_eq9_weighting_at_the_measurement(setup, rng):
    """Error P (s - s*) and Jacobian P ds/dq, with P (a full 4m x 4m projector from the
    epipolar module) at the noisy measurement, P frozen: the finite difference is of
    q -> P (s(q) - s*)."""
    task = StereoServoTask(setup.rig, setup.tool_frame, setup.points_tool, law="constrained")
    s_goal = _goal(setup)
    task.set_target(s_goal)
    q0 = _q_near_start(setup, rng)
    s_meas = _truth(setup, q0)[0].features + rng.normal(0.0, 2.0, s_goal.size)
    task.set_measurement(s_meas)
    P = epipolar_projector(epipolar_gradient(setup.rig.F, s_meas))
    conf = _configuration(setup, q0)
    J = task.compute_jacobian(conf)
    np.testing.assert_allclose(task.compute_error(conf), P @ (s_meas - s_goal), atol=1e-9)

    def weighted_features(q):
        return P @ _truth(setup, q)[0].features

    assert_jacobian(weighted_features, q0, J, rtol=1e-6, retract=_retract(setup.model))
    # Noise leaves the measured features off the epipolar manifold: P changes J, by far
    # more than the check's tolerance, so the unweighted Jacobian fails the same check.
    stereo = StereoServoTask(setup.rig, setup.tool_frame, setup.points_tool, law="stereo")
    stereo.set_target(s_goal)
    with pytest.raises(AssertionError, match="Jacobian mismatch"):
        assert_jacobian(
            weighted_features,
            q0,
            stereo.compute_jacobian(conf),
            rtol=1e-6,
            retract=_retract(setup.model),
        )


def test_predicted_features_satisfy_eq12(panda, rng):
    """Without a measurement s is s(q), on the epipolar manifold: G J = 0 so P J = J."""
    q = _q_near_start(panda, rng)
    conf = _configuration(panda, q)
    tasks = {}
    for law in ("constrained", "stereo"):
        tasks[law] = StereoServoTask(panda.rig, panda.tool_frame, panda.points_tool, law=law)
        tasks[law].set_target(_goal(panda))
    Jc, Js = (tasks[k].compute_jacobian(conf) for k in ("constrained", "stereo"))
    np.testing.assert_allclose(Jc, Js, atol=1e-9 * np.abs(Js).max())


def test_cache_follows_the_configuration_and_the_measurement(panda, rng):
    task = StereoServoTask(panda.rig, panda.tool_frame, panda.points_tool, law="stereo")
    task.set_target(_goal(panda))
    conf = _configuration(panda, panda.q_start)
    e0 = task.compute_error(conf).copy()
    conf.update(panda.q_goal)
    np.testing.assert_allclose(task.compute_error(conf), 0.0, atol=1e-9)
    s = rng.normal(300.0, 50.0, e0.size)
    task.set_measurement(s)
    np.testing.assert_allclose(task.compute_error(conf), s - _goal(panda))
    task.set_measurement(None)
    conf.update(panda.q_start)
    np.testing.assert_allclose(task.compute_error(conf), e0)


def test_barrier_values_and_jacobian(setup, rng):
    margin, z_min = 12.0, 0.2
    barrier = VisibilityBarrier(
        setup.rig, setup.tool_frame, setup.points_tool, margin, min_depth=z_min
    )
    q0 = _q_near_start(setup, rng)
    m = len(setup.points_tool)
    assert barrier.dim == 10 * m

    def h(q):
        return barrier.compute_barrier(_configuration(setup, q)).copy()

    J = barrier.compute_jacobian(_configuration(setup, q0))
    assert J.shape == (10 * m, setup.model.nv)
    assert_jacobian(h, q0, J, rtol=1e-6, retract=_retract(setup.model))
    # Independent values: each camera's own projection.
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q0)
    hv = h(q0).reshape(m, 2, 5)
    for c, cam in enumerate((setup.rig.left, setup.rig.right)):
        proj = cam.project(kin.points_world(setup.points_tool))
        u, v = proj.pixels.T
        ref = np.column_stack(
            [
                u - margin,
                cam.width - margin - u,
                v - margin,
                cam.height - margin - v,
                proj.depths - z_min,
            ]
        )
        np.testing.assert_allclose(hv[:, c], ref, atol=1e-9)


def _border_distance(setup, q):
    s = _truth(setup, q)[0].features.reshape(-1, 2, 2)
    size = np.array(
        [
            [setup.rig.left.width, setup.rig.left.height],
            [setup.rig.right.width, setup.rig.right.height],
        ]
    )
    return float(np.minimum(s, size - s).min())


def test_barrier_keeps_the_points_inside_the_margin(panda):
    """A margin the goal violates: without the barrier the points cross it, with it they
    stop at it (pink's discrete barrier condition is exact only to first order: 0.5 px)."""
    d_start, d_goal = _border_distance(panda, panda.q_start), _border_distance(panda, panda.q_goal)
    assert d_goal < d_start - 10.0
    margin = 0.5 * (d_start + d_goal)
    sc = Scenario.from_setup(panda)
    args = (panda.model, panda.tool_frame, panda.rig, panda.points_tool, 2.0, panda.dt)
    free = simulate(sc, PinkServoController(*args), 150)
    barrier = VisibilityBarrier(panda.rig, panda.tool_frame, panda.points_tool, margin, gain=5.0)
    held = simulate(sc, PinkServoController(*args, barriers=[barrier]), 150)

    def closest(tr):
        s = tr.features.reshape(len(tr.features), -1, 2, 2)
        size = np.array([[640.0, 480.0]])
        return np.minimum(s, size - s).min(axis=(1, 2, 3))

    assert closest(free).min() < margin - 5.0
    assert closest(held).min() >= margin - 0.5
    assert held.final_error_px > 1.0  # the goal lies beyond the margin


def test_solve_ik_converges_at_pink_rate(panda):
    """With J dq = -alpha e solved exactly (7 DOF, 6-D task), the error shrinks by about
    (1 - alpha) per step; alpha = 0.5 reaches 1e-6 of the start error in 40 steps."""
    task = StereoServoTask(panda.rig, panda.tool_frame, panda.points_tool, gain=0.5)
    task.set_target(_goal(panda))
    conf = _configuration(panda, panda.q_start)
    e0 = np.linalg.norm(task.compute_error(conf))
    norms = []
    for _ in range(40):
        v = pink.solve_ik(conf, [task], 0.02, solver="daqp", limits=[])
        conf.integrate_inplace(v, 0.02)
        norms.append(np.linalg.norm(task.compute_error(conf)))
    assert norms[-1] < 1e-6 * e0
    assert 0.3 < norms[1] / norms[0] < 0.7


def test_first_step_agrees_with_our_qp_law(setup):
    """Pink's first step with the task alone (no limit, alpha = g dt) against our QP law
    (daqp, no bound active). Both minimise 1/2 |P (J qdot + g e)|^2: pink with damping
    1e-12 [cost^2] against a Hessian of order 1e5 px^2/rad^2, ours with relative damping
    1e-10 and a self-motion damping that, like pink's tiny damping, selects the least-norm
    joint velocity. The screw then differs by about damping x condition number of the
    normalised task Hessian (~1e3 here): we allow 1e-6 relative, for the screw and qdot."""
    s_goal = _goal(setup)
    ctrl = make_controller(setup, "qp", qp=QPOptions(backend="daqp"))
    fj, J_tool = _truth(setup, setup.q_start)
    ours = ctrl.compute(setup.q_start, fj.features, s_goal)
    assert ours.info["active_limits"] == [] and not ours.info["qp_fallback"]
    task = StereoServoTask(setup.rig, setup.tool_frame, setup.points_tool, gain=ctrl.gain * ctrl.dt)
    task.set_target(s_goal)
    task.set_measurement(fj.features)
    v = pink.solve_ik(
        _configuration(setup, setup.q_start), [task], ctrl.dt, solver="daqp", limits=[]
    )
    screw = J_tool @ v
    assert np.linalg.norm(screw - ours.screw) <= 1e-6 * np.linalg.norm(ours.screw)
    assert np.linalg.norm(v - ours.qdot) <= 1e-6 * np.linalg.norm(ours.qdot)


def test_pink_controller_reaches_the_goal_like_the_closed_form(panda):
    sc = Scenario.from_setup(panda)
    tr = simulate(
        sc,
        PinkServoController(
            panda.model, panda.tool_frame, panda.rig, panda.points_tool, panda.gain, panda.dt
        ),
        400,
    )
    ref = simulate(sc, make_controller(panda, "constrained"), 400)
    assert tr.law == "pink" and tr.converged
    # Same first-order decay exp(-g t) as the closed form: e^-8 of the start after 8 s.
    assert tr.final_error_3d_m == pytest.approx(ref.final_error_3d_m, rel=1e-2)
    assert (
        tr.final_error_3d_m
        < 1e-3 * np.linalg.norm(tr.points_world[0] - tr.goal_points_world, axis=1).mean()
    )
    assert abs(tr.iterations_to_converge - ref.iterations_to_converge) <= 2
    np.testing.assert_allclose(tr.features[-1], ref.features[-1], atol=1e-3)


# -- bad input ------------------------------------------------------------------------


def test_bad_input_raises_project_errors(panda):
    task = StereoServoTask(panda.rig, panda.tool_frame, panda.points_tool)
    conf = _configuration(panda, panda.q_start)
    with pytest.raises(TargetNotSetError, match="set_target"):
        task.compute_error(conf)
    with pytest.raises(TargetNotSetError):
        task.compute_jacobian(conf)
    with pytest.raises(ShapeError, match="length 4m = 16"):
        task.set_measurement(np.zeros(15))
    with pytest.raises(ShapeError, match="length 4m = 16"):
        task.set_target(np.zeros(8))
    with pytest.raises(InvalidInputError, match="NaN"):
        task.set_measurement(np.full(16, np.nan))
    with pytest.raises(UnknownNameError, match="constrained, stereo, left, right"):
        StereoServoTask(panda.rig, panda.tool_frame, panda.points_tool, law="qp")
    with pytest.raises(InvalidInputError, match=r"\[0, 1\]"):
        StereoServoTask(panda.rig, panda.tool_frame, panda.points_tool, gain=2.0)
    with pytest.raises(ShapeError):
        StereoServoTask(
            panda.rig, panda.tool_frame, panda.points_tool, law="left", cost=np.ones(16)
        )
    other = StereoServoTask(panda.rig, "no_such_frame", panda.points_tool)
    other.set_target(_goal(panda))
    with pytest.raises(RobotConfigError, match="no_such_frame.*panda_hand_tcp"):
        other.compute_error(conf)
    barrier = VisibilityBarrier(panda.rig, "no_such_frame", panda.points_tool, 5.0)
    with pytest.raises(RobotConfigError):
        barrier.compute_barrier(conf)
    with pytest.raises(InvalidInputError):
        VisibilityBarrier(panda.rig, panda.tool_frame, panda.points_tool, -1.0)
    with pytest.raises(RobotConfigError):
        PinkServoController(panda.model, "no_such_frame", panda.rig, panda.points_tool, 1.0, 0.02)


def test_task_with_vector_cost_in_pinks_objective(panda):
    task = StereoServoTask(
        panda.rig,
        panda.tool_frame,
        panda.points_tool,
        law="left",
        cost=np.full(8, 2.0),
        lm_damping=1e-3,
    )
    task.set_target(_goal(panda))
    conf = _configuration(panda, panda.q_start)
    H, c = task.compute_qp_objective(conf)
    J, e = task.compute_jacobian(conf), task.compute_error(conf)
    mu = 1e-3 * np.sum((2.0 * task.gain * e) ** 2)
    np.testing.assert_allclose(H, 4.0 * J.T @ J + mu * np.eye(panda.model.nv), rtol=1e-12)
    np.testing.assert_allclose(c, 4.0 * task.gain * J.T @ e, rtol=1e-12)


def test_import_without_pink_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pink", None)
    monkeypatch.delitem(sys.modules, "constrained_servo.interop.pink")
    with pytest.raises(BackendNotInstalledError, match=r'pip install "constrained-servo\[pink\]"'):
        importlib.import_module("constrained_servo.interop.pink")
    assert isinstance(BackendNotInstalledError("x"), ImportError)


def test_module_imports_the_real_pink():
    import constrained_servo.interop.pink as ours

    assert ours.pink is pink and issubclass(StereoServoTask, pink.tasks.Task)
    assert issubclass(VisibilityBarrier, pink.barriers.Barrier)


def _script(name):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "studies" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"_study_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_pink_stack_script_runs_briefly(tmp_path, capsys):
    html = tmp_path / "pink.html"
    assert _script("pink_stack").main(["--steps", "5", "--html", str(html)]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| ")]
    assert [r.split(" | ")[0][2:] for r in rows[1:]] == [
        "closed-form constrained",
        "qp",
        "pink task",
        "pink stack",
    ]
    assert "iterations" in rows[0] and "median step [us]" in rows[0]
    assert html.stat().st_size > 100_000 and "pink stack" in html.read_text()


@pytest.mark.parametrize("law", ["constrained", "stereo", "left", "right"])
def test_compiled_task_matches_numpy(panda, law, rng):
    from constrained_servo.compiled.codegen import find_compiler

    if find_compiler() is None:
        pytest.skip("needs a C compiler (apt-get install gcc)")
    ref = StereoServoTask(panda.rig, panda.tool_frame, panda.points_tool, law=law)
    fast = StereoServoTask(
        panda.rig, panda.tool_frame, panda.points_tool, law=law, accelerate="compiled"
    )
    s_goal = _goal(panda)
    for task in (ref, fast):
        task.set_target(s_goal)
    noise = rng.normal(0.0, 2.0, s_goal.size)
    for k in range(3):
        conf = _configuration(panda, _q_near_start(panda, rng))
        if k == 2:  # then with a measurement: the compiled buffers follow set_measurement
            s = _truth(panda, conf.q)[0].features + noise
            ref.set_measurement(s)
            fast.set_measurement(s)
        J = ref.compute_jacobian(conf)
        np.testing.assert_allclose(fast.compute_jacobian(conf), J, atol=1e-9 * np.abs(J).max())
        np.testing.assert_allclose(fast.compute_error(conf), ref.compute_error(conf), atol=1e-9)
    assert fast._fast is not None  # the compiled path ran
    with pytest.raises(UnknownNameError, match="numpy, compiled, auto"):
        StereoServoTask(panda.rig, panda.tool_frame, panda.points_tool, accelerate="gpu")
