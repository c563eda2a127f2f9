"""The compiled control step (constrained_servo.compiled.closed_form) against the numpy
reference."""

import dataclasses
import warnings

import numpy as np
import pytest
from conftest import goal_features

from constrained_servo import (
    AdaptiveGain,
    DegenerateRigError,
    KinematicState,
    NonFiniteError,
    SingularTaskError,
    VisibilityError,
    make_controller,
)
from constrained_servo.compiled.codegen import find_compiler

pytestmark = pytest.mark.skipif(
    find_compiler() is None, reason="needs a C compiler (apt-get install gcc)"
)


@pytest.mark.parametrize("law", ["left", "right", "stereo", "constrained"])
def test_compiled_step_equals_numpy_step(setup, law):
    a, b = _pair(setup, law, {}, gain=1.5, posture_gain=0.7)  # the default is compiled
    kin = KinematicState(setup.model, setup.tool_frame)
    sg = goal_features(setup)
    rng = np.random.default_rng(5)
    q = setup.q_start.copy()
    for _ in range(40):
        kin.update(q)
        s = setup.rig.features(kin.points_world(setup.points_tool)) + rng.normal(0, 0.5, sg.size)
        x, y = a.compute(q, s, sg), b.compute(q, s, sg)
        np.testing.assert_allclose(y.qdot, x.qdot, rtol=1e-8, atol=1e-10 * np.abs(x.qdot).max())
        np.testing.assert_allclose(y.screw, x.screw, rtol=1e-8, atol=1e-10 * np.abs(x.screw).max())
        np.testing.assert_array_equal(y.at_limit, x.at_limit)
        q = q + x.qdot * a.dt


def test_compiled_step_clips_at_limits_like_numpy(panda):
    import pinocchio as pin

    model = pin.Model(panda.model)
    upper = model.upperPositionLimit.copy()
    upper[0] = panda.q_start[0] + 1e-3
    model.upperPositionLimit = upper
    tight = dataclasses.replace(panda, model=model)
    a = make_controller(tight, "constrained", gain=3.0)
    b = make_controller(tight, "constrained", gain=3.0, accelerate="compiled")
    kin = KinematicState(model, tight.tool_frame)
    kin.update(panda.q_start)
    s = panda.rig.features(kin.points_world(panda.points_tool))
    x, y = (
        a.compute(panda.q_start, s, goal_features(panda)),
        b.compute(panda.q_start, s, goal_features(panda)),
    )
    assert 0 in x.at_limit.tolist()
    np.testing.assert_array_equal(y.at_limit, x.at_limit)
    np.testing.assert_allclose(y.qdot, x.qdot, rtol=1e-8)


def test_compiled_errors(panda):
    one = dataclasses.replace(panda, points_tool=panda.points_tool[:1])
    c = make_controller(one, "constrained", accelerate="compiled")
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_start)
    s = one.rig.features(kin.points_world(one.points_tool))
    with pytest.raises(SingularTaskError, match="fewer than 6"):
        c.compute(panda.q_start, s, s + 1.0)
    with pytest.raises(ValueError, match="accelerate='compiled' supports.*got jacobian='desired'"):
        make_controller(panda, "stereo", jacobian="desired", accelerate="compiled")
    with pytest.raises(ValueError, match="valid choices: numpy, compiled, auto"):
        make_controller(panda, "stereo", accelerate="fortran")


def test_compiled_degenerate_rig_raises():
    from degenerate_rigs import degenerate_features, degenerate_rig

    rig = degenerate_rig()
    from constrained_servo import load_robot

    panda = load_robot("panda")
    setup = dataclasses.replace(panda, rig=rig, points_tool=panda.points_tool[:2])
    c = make_controller(setup, "constrained", accelerate="compiled")
    good = rig.features(np.array([[0.1, 0.05, 1.0]]))
    s = np.concatenate([good, degenerate_features(rig.F)])
    with pytest.raises(DegenerateRigError, match=r"points \[1\]"):
        c.compute(panda.q_start, s, s)


@pytest.mark.parametrize("objective", ["constrained", "stacked"])
def test_compiled_qp_cost_equals_numpy_qp(setup, objective):
    from constrained_servo.qp.backends import available_backends

    backend = "daqp" if "daqp" in available_backends() else "osqp"
    opts = {"backend": backend, "objective": objective}
    a = make_controller(setup, "qp", gain=1.5, qp=opts, accelerate="numpy")
    b = make_controller(setup, "qp", gain=1.5, qp=opts, accelerate="compiled")
    kin = KinematicState(setup.model, setup.tool_frame)
    sg = goal_features(setup)
    rng = np.random.default_rng(9)
    q = setup.q_start.copy()
    for _ in range(30):
        kin.update(q)
        s = setup.rig.features(kin.points_world(setup.points_tool)) + rng.normal(0, 0.5, sg.size)
        x, y = a.compute(q, s, sg), b.compute(q, s, sg)
        np.testing.assert_allclose(y.qdot, x.qdot, rtol=1e-7, atol=1e-9 * np.abs(x.qdot).max())
        assert y.info["active_limits"] == x.info["active_limits"]
        q = q + x.qdot * a.dt


def test_compiled_qp_needs_built_in_tasks(panda):
    from constrained_servo.qp.tasks import PostureTask

    class MyPosture(PostureTask):
        name = "my-posture"

    task = MyPosture(panda.q_rest)
    with pytest.raises(ValueError, match="secondary task of a class with no compiled form"):
        make_controller(panda, "qp", qp={"secondary": [task]}, accelerate="compiled")
    auto = make_controller(panda, "qp", qp={"secondary": [task]}, accelerate="auto")
    assert auto.implementation == "numpy"  # falls back to numpy
    built_in = make_controller(panda, "qp", qp={"secondary": ["posture"]}, accelerate="auto")
    assert built_in.implementation == "compiled"


def test_log3_matches_pinocchio():
    import casadi as ca
    import pinocchio as pin

    from constrained_servo.compiled.tasks import NEAR_PI, log3

    R = ca.SX.sym("R", 3, 3)
    f = ca.Function("log3", [R], [log3(R)])
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(60, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate(
        [
            rng.uniform(0, np.pi, 20),
            np.pi - rng.uniform(0, 2 * NEAR_PI, 20),
            rng.uniform(0, 1e-5, 10),
            [0.0] * 5,
            [np.pi] * 5,
        ]
    )
    for a, theta in zip(axes, angles):
        Rm = pin.exp3(a * theta)
        np.testing.assert_allclose(np.array(f(Rm)).ravel(), pin.log3(Rm), atol=1e-12)


QP_TASK_CASES = [
    ("weighted", ("posture",), None),
    ("weighted", ("joint-limits",), None),
    ("weighted", ("image-centre",), None),
    ("weighted", ("orientation",), None),
    ("weighted", ("posture", "image-centre", "orientation", "joint-limits"), 30.0),
    ("strict", ("posture",), None),
    ("strict", ("orientation", "posture"), None),
    ("strict", ("posture", "image-centre", "joint-limits"), 30.0),
    ("strict", (), 30.0),
]


@pytest.mark.parametrize(("priority", "secondary", "margin"), QP_TASK_CASES)
def test_compiled_qp_with_tasks_and_visibility_equals_numpy(setup, priority, secondary, margin):
    qp = {"secondary": list(secondary), "priority": priority, "visibility_margin": margin}
    a, b = _pair(setup, "qp", qp, gain=AdaptiveGain(4.0, 1.0, 2.0))
    m = len(setup.points_tool)

    def damage(k, s):
        if k % 4 == 3:
            s[4 * (k % m) + 1] = np.nan  # one point lost
        return None

    assert len(list(_run_both(setup, a, b, 25, 11, damage))) == 25


@pytest.mark.parametrize("priority", ["weighted", "strict"])
def test_compiled_visibility_rows_bind_like_numpy(panda, priority):
    """A margin that the free motion would cross: the rows change the command, alike."""
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_start)
    s = panda.rig.features(kin.points_world(panda.points_tool))
    sizes = np.tile(
        [
            panda.rig.left.width,
            panda.rig.left.height,
            panda.rig.right.width,
            panda.rig.right.height,
        ],
        len(panda.points_tool),
    )
    room = np.minimum(s, sizes - s).min()  # the closest feature's distance to its border [px]
    sg = goal_features(panda)
    free = make_controller(
        panda,
        "qp",
        gain=20.0,
        accelerate="numpy",
        qp={"secondary": ["posture"], "priority": priority},
    )
    opts = {"secondary": ["posture"], "priority": priority, "visibility_margin": room - 0.05}
    a, b = _pair(panda, "qp", opts, gain=20.0)
    x, y = a.compute(panda.q_start, s, sg), b.compute(panda.q_start, s, sg)
    _assert_same(x, y)
    assert np.abs(free.compute(panda.q_start, s, sg).qdot - x.qdot).max() > 1e-3


def test_compiled_strict_qp_falls_back_like_numpy(panda):
    """A stage-1 failure of the compiled strict QP: the numpy law redoes the cycle."""
    from constrained_servo.exceptions import SolverError

    opts = {"secondary": ["posture"], "priority": "strict"}
    a, b = _pair(panda, "qp", opts)
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_start)
    s = panda.rig.features(kin.points_world(panda.points_tool))
    sg = goal_features(panda)

    def broken(*args):
        raise SolverError("injected failure")

    for c in (a, b):
        c.law_step.qp.backend.solve = broken
    fn = b.law_step.fn

    def exhausted():  # the compiled stage 1 solves with its own workspace
        fn._flag = -4  # daqp's iteration limit
        return 10

    fn._solve = exhausted
    with pytest.warns(RuntimeWarning, match="injected failure"):
        x = a.compute(panda.q_start, s, sg)
    with pytest.warns(RuntimeWarning, match="injected failure"):
        y = b.compute(panda.q_start, s, sg)
    assert x.status == y.status == "closed-form-fallback"
    _assert_same(x, y)


# -- the numpy path against the compiled path, every law, robot and mode ---------------------
CASES = [
    ("left", {}),
    ("right", {}),
    ("stereo", {}),
    ("constrained", {}),
    ("qp", {"objective": "constrained"}),
    ("qp", {"objective": "stacked"}),
]


def _pair(setup, law, qp, **kw):
    if law == "qp":
        # numpy and compiled must agree on the maths, not on the wall clock: a loaded machine
        # can spend a control period's stage budget and turn one side's cycle stage1-only
        qp = {"time_budget": 10.0, **(qp or {})}
    a = make_controller(setup, law, qp=qp or None, accelerate="numpy", **kw)
    b = make_controller(setup, law, qp=qp or None, accelerate="compiled", **kw)
    assert (a.implementation, b.implementation) == ("numpy", "compiled")
    return a, b


def _assert_same(x, y):
    scale = max(np.abs(x.qdot).max(), 1e-12)
    np.testing.assert_allclose(y.qdot, x.qdot, rtol=1e-8, atol=1e-8 * scale)
    np.testing.assert_allclose(
        y.screw, x.screw, rtol=1e-8, atol=1e-8 * max(np.abs(x.screw).max(), 1e-12)
    )
    np.testing.assert_array_equal(y.error, x.error)
    np.testing.assert_array_equal(y.at_limit, x.at_limit)
    assert y.status == x.status
    if x.info is not None:
        assert set(y.info) == set(x.info)
        for key in ("dropped", "active_limits", "stop_reason", "qp_fallback"):
            assert y.info.get(key) == x.info.get(key)
    else:
        assert y.info is None


def _run_both(setup, a, b, steps, seed, damage):
    """A noisy run driven by ``a``: at each cycle ``damage(k, s)`` may lose points in s (and
    return a visibility mask); a and b must command the same. Yields (k, a's output)."""
    kin = KinematicState(setup.model, setup.tool_frame)
    sg = goal_features(setup)
    rng = np.random.default_rng(seed)
    q = setup.q_start.copy()
    for k in range(steps):
        kin.update(q)
        s = setup.rig.features(kin.points_world(setup.points_tool)) + rng.normal(0, 0.5, sg.size)
        visible = damage(k, s)
        x, y = a.compute(q, s, sg, visible), b.compute(q, s, sg, visible)
        _assert_same(x, y)
        yield k, x
        q = q + x.qdot * a.dt


@pytest.mark.parametrize(("law", "qp"), CASES)
def test_numpy_and_compiled_agree_along_a_run_with_lost_points(setup, law, qp):
    gain = AdaptiveGain(4.0, 1.0, 2.0) if law == "stereo" else 1.5
    a, b = _pair(setup, law, qp, gain=gain, posture_gain=0.0 if law == "qp" else 0.7)
    m = len(setup.points_tool)

    def damage(k, s):
        if k % 3 == 1:
            s[4 * (k % m) + 2] = np.nan  # one point lost in the right image
        if k % 3 == 2:
            visible = np.ones(m, bool)
            visible[(k + 1) % m] = False
            return visible
        return None

    for k, x in _run_both(setup, a, b, 30, 21, damage):
        assert (x.status == "reduced") == (k % 3 != 0)


@pytest.mark.parametrize(("law", "qp"), CASES)
def test_numpy_and_compiled_stop_alike(panda, law, qp):
    a, b = _pair(panda, law, qp)
    sg = goal_features(panda)
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_start)
    s = panda.rig.features(kin.points_world(panda.points_tool))
    two = s.copy()
    two[8:] = np.nan
    _assert_same(a.compute(panda.q_start, two, sg), b.compute(panda.q_start, two, sg))
    none = np.full_like(s, np.nan)
    x, y = a.compute(panda.q_start, none, sg), b.compute(panda.q_start, none, sg)
    _assert_same(x, y)
    assert y.status == "stopped-no-points"


def _messages(c, *args, **kw):
    try:
        c.compute(*args, **kw)
    except Exception as err:  # noqa: BLE001 -- comparing what each path raises
        return type(err), str(err)
    return None


@pytest.mark.parametrize(
    ("law", "qp"),
    [
        ("constrained", {}),
        ("qp", {}),
        ("qp", {"secondary": ["posture", "orientation"], "visibility_margin": 10.0}),
    ],
)
def test_bad_input_raises_the_numpy_exception_and_message(panda, law, qp):
    a, b = _pair(panda, law, qp)
    sg = goal_features(panda)
    q = panda.q_start
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(q)
    s = panda.rig.features(kin.points_world(panda.points_tool))
    bad_q, bad_goal, bad_s = q.copy(), sg.copy(), s.copy()
    bad_q[2] = np.nan
    bad_goal[3] = np.inf
    bad_s[5] = np.inf
    for args in [
        (bad_q, s, sg),
        (q, s, bad_goal),
        (q, bad_s, sg),
        (q[:3], s, sg),
        (q, s[:5], sg),
        (list(q), list(s), list(sg)),
    ]:
        x, y = _messages(a, *args), _messages(b, *args)
        assert x == y
    assert _messages(b, bad_q, s, sg)[0] is NonFiniteError
    assert _messages(b, q, s, sg, visible=[1, 0, 1, 1]) == _messages(
        a, q, s, sg, visible=[1, 0, 1, 1]
    )


def test_point_behind_a_camera_raises_like_numpy(panda):
    from constrained_servo import Camera, StereoRig, look_at

    # The right camera looks away from the tool: every point is behind it.
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_start)
    tool = kin.tool_position
    K = panda.rig.left.K
    rig = StereoRig(
        Camera(K, look_at(tool + [0.0, 0.0, 0.5], tool, (1.0, 0.0, 0.0)), 640, 480),
        Camera(K, look_at(tool + [0.3, 0.0, 0.0], tool + [1.0, 0.0, 0.0]), 640, 480),
    )
    setup = dataclasses.replace(panda, rig=rig)
    a, b = _pair(setup, "stereo", {})
    s = np.full(16, 100.0)
    x, y = _messages(a, panda.q_start, s, s + 1.0), _messages(b, panda.q_start, s, s + 1.0)
    assert x == y and x[0] is VisibilityError


def test_artefacts_are_reused_by_a_process_without_a_compiler(panda, tmp_path):
    import os
    import subprocess
    import sys

    env = {**os.environ, "CONSTRAINED_SERVO_CACHE": str(tmp_path)}
    script = (
        "import warnings; warnings.simplefilter('error');"
        "from constrained_servo import load_robot, make_controller;"
        "from constrained_servo.compiled.codegen import find_compiler;"
        "s = load_robot('panda');"
        "c = make_controller(s, 'constrained', accelerate='{acc}');"
        "print(find_compiler(), c.implementation)"
    )
    first = subprocess.run(
        [sys.executable, "-c", script.format(acc="compiled")],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    assert first.stdout.split()[-1] == "compiled"
    assert list(tmp_path.glob("cs_step_constrained_4_*.so"))
    no_cc = {**env, "PATH": str(tmp_path / "empty"), "CC": ""}
    second = subprocess.run(
        [sys.executable, "-c", script.format(acc="compiled")],
        env=no_cc,
        capture_output=True,
        text=True,
        check=True,
    )
    assert second.stdout.split() == ["None", "compiled"]


def test_missing_compiler_falls_back_to_numpy_with_one_warning(panda, monkeypatch, tmp_path):
    monkeypatch.setenv("CONSTRAINED_SERVO_CACHE", str(tmp_path))
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    monkeypatch.delenv("CC", raising=False)
    with pytest.warns(RuntimeWarning, match="no C compiler found") as record:
        c = make_controller(panda, "constrained")
    assert len(record) == 1 and c.implementation == "numpy"
    with pytest.raises(ImportError, match="needs a C compiler"):
        make_controller(panda, "constrained", accelerate="compiled")


def test_generated_code_does_not_grow_with_m(tmp_path, monkeypatch):
    from constrained_servo import load_robot
    from constrained_servo.compiled.closed_form import build_step
    from constrained_servo.laws.reference import Law

    panda = load_robot("panda")
    for gated in (False, True):  # the gate's block is in the same per-point loop
        sizes = []
        for m in (4, 200):
            f = build_step(Law.CONSTRAINED, panda.model, panda.tool_frame, m, gated)
            monkeypatch.chdir(tmp_path)
            f.generate(f"f{m}.c")
            sizes.append((tmp_path / f"f{m}.c").stat().st_size)
        assert sizes[1] < 1.05 * sizes[0]


def test_generated_qp_code_does_not_grow_with_m(tmp_path, monkeypatch):
    """Visibility rows and image-centre sums included: the per-point work is a C loop."""
    from constrained_servo import load_robot
    from constrained_servo.compiled.qp import QPConfig, build_qp_cost, build_qp_post
    from constrained_servo.laws.reference import Law

    panda = load_robot("panda")
    config = QPConfig(("posture", "image-centre", "orientation"), False, True)
    monkeypatch.chdir(tmp_path)
    for gated in (False, True):  # the gate's block is in the same per-point loop
        sizes = []
        for m in (4, 200):
            cost = build_qp_cost(Law.CONSTRAINED, panda.model, panda.tool_frame, m, config, gated)
            cost.generate(f"c{m}.c")
            build_qp_post(7, 1e-5, 1e-6, 8 * m).generate(f"p{m}.c")
            sizes.append(sum((tmp_path / f"{k}{m}.c").stat().st_size for k in "cp"))
        assert sizes[1] < 1.05 * sizes[0]


def test_null_direction_certifies_the_numpy_null_space():
    """cert = 1 only where null_space_basis finds exactly span{z} (Panda) or nothing (UR5)."""
    import casadi as ca

    from constrained_servo import load_robot
    from constrained_servo.compiled.qp import _null_direction
    from constrained_servo.qp.priority import null_space_basis

    rng = np.random.default_rng(8)
    for name in ("panda", "ur5"):
        robot = load_robot(name)
        n = robot.model.nv
        H1, Jt = ca.SX.sym("H1", n, n), ca.SX.sym("Jt", 6, n)
        f = ca.Function("nd", [H1, Jt], list(_null_direction(H1, Jt, Jt @ Jt.T)))
        kin = KinematicState(robot.model, robot.tool_frame)
        lo, hi = kin.lower, kin.upper
        configs = [rng.uniform(lo, hi) for _ in range(30)] + [np.zeros(n)]
        certified = 0
        for q in configs:
            kin.update(q)
            J = kin.tool_jacobian
            B = rng.normal(size=(6, 6))
            H = J.T @ (B @ B.T + 0.1 * np.eye(6)) @ J
            z, cert = (np.array(v).ravel() for v in f(H, J))
            Z = null_space_basis(H)
            if cert[0]:
                certified += 1
                assert Z.shape[1] == n - 6
                if n == 7:
                    assert abs(abs(z @ Z[:, 0]) - 1.0) < 1e-9
            if n == 7 and not np.any(q):  # the stretched-out Panda: its Jacobian loses rank
                assert Z.shape[1] == 2 and not cert[0]
        assert certified >= 25  # generic configurations are certified


# 10 s: no budget pressure on any machine (the default, 0.8 dt, can run out on a loaded one)
@pytest.mark.parametrize("budget", [10.0, 1e-9])
def test_compiled_strict_qp_at_a_singularity_and_over_budget_equals_numpy(panda, budget):
    """Where the null direction is not certain, numpy's stages run on the compiled data; a
    stage 1 over its budget skips stage 2 on both paths."""
    import dataclasses as dc

    opts = {"secondary": ["posture"], "priority": "strict", "time_budget": budget}
    singular = np.zeros(7)  # stretched out (the elbow 0.07 rad past its limit): rank 5
    for q0 in (panda.q_start, singular):
        setup = dc.replace(panda, q_start=q0)
        a, b = _pair(setup, "qp", opts)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # relaxed bounds, stage1-only
            for k, x in _run_both(setup, a, b, 5, 3, lambda k, s: None):
                assert x.status == ("stage1-only" if budget < 1.0 else "ok")
                if k == 0:  # the null direction is certain except at the singularity
                    assert b.law_step.fn._cert[0] == (q0 is not singular)


@pytest.mark.parametrize("route", ["compiled stage 2", "numpy stage 2"])
def test_relaxed_visibility_notice_comes_once_like_numpy(panda, route):
    """A point inside the margin (rows relaxed), both routes of the compiled strict QP."""
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_start)
    s = panda.rig.features(kin.points_world(panda.points_tool))
    size = np.tile([640.0, 480.0, 640.0, 480.0], len(panda.points_tool))
    margin = float(np.minimum(s, size - s).min()) + 5.0  # the nearest border is 5 px too close
    opts = {
        "secondary": ["posture"],
        "priority": "strict",
        "visibility_margin": margin,
        "time_budget": 10.0,
    }  # the notice, not the wall clock, is under test
    counts = []
    for acc in ("numpy", "compiled"):
        c = make_controller(panda, "qp", qp=opts, accelerate=acc)
        if acc == "compiled" and route == "numpy stage 2":
            c.law_step.fn._cert = np.zeros(1)  # as where the null direction is not certain
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            outs = [c.compute(panda.q_start, s, goal_features(panda)) for _ in range(4)]
        assert all(o.status == "ok" for o in outs)
        counts.append(sum("visibility margin" in str(w.message) for w in caught))
    assert counts == [1, 1]
