"""Continuous joints (nq != nv): example-robot-data's Kinova (joints 1, 4 and 6) and xArm7.

The laws, the limits, the compiled step, the worlds and the robot files take a continuous
joint as Pinocchio does: configuration (cos, sin), one velocity, no position limits.
"""

from __future__ import annotations

from importlib import metadata
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from constrained_servo import KinematicState, load_robot, make_controller
from constrained_servo.cli.main import main
from constrained_servo.loops.simulation import Scenario, simulate
from constrained_servo.robot.joints import (
    angles_of,
    configuration_of,
    continuous_joints,
    velocity_position_limits,
)

pytest.importorskip("casadi")

ERD = "example-robot-data"
KINOVA_TOOL = "j2s6s200_end_effector"


def _erd_file(tail: str) -> Path:
    try:
        files = metadata.files(ERD) or []
    except metadata.PackageNotFoundError:
        pytest.skip(f"{ERD} is not installed")
    for f in files:
        if str(f).replace("\\", "/").endswith(tail):
            return Path(str(f.locate())).resolve()
    pytest.skip(f"{tail} is not in {ERD}")


@pytest.fixture(scope="module")
def kinova_model() -> pin.Model:
    return pin.buildModelFromUrdf(str(_erd_file("/kinova_description/robots/kinova.urdf")))


@pytest.fixture(scope="module")
def kinova_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from constrained_servo.setup.new_robot import new_robot

    out = tmp_path_factory.mktemp("kinova") / "kinova.toml"
    new_robot(out, KINOVA_TOOL, erd="kinova")
    return out


@pytest.fixture(scope="module")
def xarm_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from constrained_servo.setup.new_robot import new_robot

    out = tmp_path_factory.mktemp("xarm7") / "xarm7.toml"
    new_robot(out, "link_eef", erd="xarm7")
    return out


def test_panda_coordinates_are_q_itself() -> None:
    setup = load_robot("panda")
    kin = KinematicState(setup.model, setup.tool_frame)
    q = setup.q_start
    assert not kin.continuous
    assert kin.coordinates(q) is q
    assert angles_of(setup.model, q) is q
    np.testing.assert_array_equal(kin.lower, setup.model.lowerPositionLimit)
    np.testing.assert_array_equal(kin.upper, setup.model.upperPositionLimit)
    np.testing.assert_array_equal(kin.difference(q, setup.q_goal), setup.q_goal - q)


def test_kinova_limits_per_velocity_index(kinova_model: pin.Model) -> None:
    m = kinova_model
    assert (m.nq, m.nv) == (9, 6)
    assert continuous_joints(m) == [f"j2s6s200_joint_{i}" for i in (1, 4, 6)]
    lo, hi = velocity_position_limits(m)
    assert lo.shape == hi.shape == (6,)
    for k in (0, 3, 5):
        assert lo[k] == -np.inf and hi[k] == np.inf
    for k, iq in ((1, 2), (2, 3), (4, 6)):  # one-dof joints keep the URDF's limits
        assert lo[k] == m.lowerPositionLimit[iq] and hi[k] == m.upperPositionLimit[iq]


def test_angles_and_configurations_round_trip(kinova_model: pin.Model) -> None:
    m = kinova_model
    rng = np.random.default_rng(3)
    a = rng.uniform(-3.0, 3.0, m.nv)
    q = configuration_of(m, a)
    assert q.shape == (9,)
    np.testing.assert_allclose(q[0:2], [np.cos(a[0]), np.sin(a[0])], atol=1e-15)
    np.testing.assert_allclose(angles_of(m, q), a, atol=1e-12)
    # a whole turn more is the same configuration: a goal, not a number to unwind to
    turned = a.copy()
    turned[0] += 2 * np.pi
    np.testing.assert_allclose(configuration_of(m, turned), q, atol=1e-14)


def test_difference_takes_the_short_way_round(kinova_model: pin.Model) -> None:
    kin = KinematicState(kinova_model, KINOVA_TOOL)
    a = np.array([3.1, 1.6, 1.5, 0.0, 2.0, 0.0])
    b = a.copy()
    b[0] = -3.1  # 0.0832 rad further on, across +-pi
    d = kin.difference(configuration_of(kinova_model, a), configuration_of(kinova_model, b))
    assert d[0] == pytest.approx(2 * np.pi - 6.2, abs=1e-12)
    np.testing.assert_allclose(d[1:], 0.0, atol=1e-12)


def test_symbolic_kinematics_match_pinocchio_on_the_kinova(kinova_model: pin.Model) -> None:
    import casadi as ca

    from constrained_servo.compiled.symbolic_kinematics import (
        joint_coordinates,
        kinematics_function,
    )

    m = kinova_model
    fk = kinematics_function(m, KINOVA_TOOL)
    qs = ca.SX.sym("q", m.nq)
    coords = ca.Function("c", [qs], [joint_coordinates(m, qs)])
    data = m.createData()
    fid = m.getFrameId(KINOVA_TOOL)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = configuration_of(m, rng.uniform(-np.pi, np.pi, m.nv))
        R, p, J = (np.asarray(x) for x in fk(q))
        J_pin = pin.computeFrameJacobian(m, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
        M = data.oMf[fid]
        np.testing.assert_allclose(R, M.rotation, atol=1e-12)
        np.testing.assert_allclose(p.ravel(), M.translation, atol=1e-12)
        np.testing.assert_allclose(J, J_pin, atol=1e-12)
        np.testing.assert_allclose(np.asarray(coords(q)).ravel(), angles_of(m, q), atol=1e-12)


def test_robot_file_takes_angles(kinova_file: Path) -> None:
    setup = load_robot(kinova_file)
    text = kinova_file.read_text()
    assert 'distribution = "example-robot-data"' in text
    assert ".venv" not in text and "site-packages" not in text
    assert setup.q_start.shape == (9,) and setup.q_rest.shape == (9,)
    for q in (setup.q_start, setup.q_goal, setup.q_rest):  # (cos, sin) pairs of unit norm
        for i in (0, 4, 7):
            assert np.hypot(q[i], q[i + 1]) == pytest.approx(1.0, abs=1e-12)
    kin = KinematicState(setup.model, setup.tool_frame)
    assert np.all(kin.coordinates(setup.q_start) >= kin.lower)
    assert np.all(kin.coordinates(setup.q_start) <= kin.upper)


@pytest.mark.parametrize("law", ["constrained", "qp"])
def test_kinova_kinematic_run_reaches_its_goal(kinova_file: Path, law: str) -> None:
    setup = load_robot(kinova_file)
    scenario = Scenario.from_setup(setup)
    c = make_controller(setup, law, accelerate="numpy", posture_gain=0.2)
    trace = simulate(scenario, c, 400)
    assert trace.reached, trace.final_error_3d_m
    assert trace.final_error_3d_m < 5e-3
    kin = KinematicState(setup.model, setup.tool_frame)
    for q in trace.q:  # every configuration on the manifold and inside the limits
        for i in (0, 4, 7):
            assert np.hypot(q[i], q[i + 1]) == pytest.approx(1.0, abs=1e-9)
        a = kin.coordinates(q)
        assert np.all(a >= kin.lower) and np.all(a <= kin.upper)
    # the goal configuration is reached, not a whole turn away: pin.difference is small
    d = kin.difference(trace.q[-1], setup.q_goal)
    assert np.max(np.abs(d)) < 0.05


def test_goal_a_turn_away_is_the_same_goal(kinova_file: Path) -> None:
    setup = load_robot(kinova_file)
    goal = setup.angles(setup.q_goal)
    goal[0] += 2 * np.pi  # as --goal would give it
    scenario = Scenario.from_setup(setup, q_goal=setup.configuration(goal))
    trace = simulate(scenario, make_controller(setup, "constrained", accelerate="numpy"), 400)
    assert trace.reached
    turned = float(np.sum(np.abs(trace.qdot[:, 0])) * setup.dt)
    assert turned < 1.0  # joint 1 moves about |difference| (0.22 rad), never a turn


def test_compiled_closed_form_matches_numpy_on_the_kinova(kinova_file: Path) -> None:
    pytest.importorskip("constrained_servo.compiled.closed_form")
    from constrained_servo.compiled.codegen import find_compiler

    if find_compiler() is None:
        pytest.skip("no C compiler")
    setup = load_robot(kinova_file)
    numpy_c = make_controller(setup, "constrained", accelerate="numpy", posture_gain=0.3)
    fast = make_controller(setup, "constrained", accelerate="compiled", posture_gain=0.3)
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    s_goal = setup.rig.features(kin.points_world(setup.points_tool))
    rng = np.random.default_rng(1)
    for _ in range(10):
        a = setup.angles(setup.q_start) + rng.uniform(-0.1, 0.1, 6)
        a[0] += rng.choice([0.0, 2 * np.pi, -2 * np.pi])  # a turn more or less: the same q
        q = setup.configuration(a)
        kin.update(q)
        s = setup.rig.features(kin.points_world(setup.points_tool))
        ref = numpy_c.compute(q, s, s_goal)
        out = fast.compute(q, s, s_goal)
        np.testing.assert_allclose(out.qdot, ref.qdot, atol=1e-9)


def test_xarm7_kinematic_run_reaches_its_goal(xarm_file: Path) -> None:
    setup = load_robot(xarm_file)
    trace = simulate(
        Scenario.from_setup(setup), make_controller(setup, "constrained", accelerate="numpy"), 400
    )
    assert trace.reached and trace.final_error_3d_m < 5e-3


def test_cli_run_on_the_kinova(kinova_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    setup = load_robot(kinova_file)
    start = ",".join(f"{x:.6f}" for x in setup.angles(setup.q_start))  # nv angles
    assert main(["run", "--robot", str(kinova_file), "--start", start]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if "| constrained |" in line)
    assert "| True | True |" in row
    bad = ",".join(["0.1"] * 9)  # nq numbers are not angles
    assert main(["run", "--robot", str(kinova_file), "--start", bad]) == 2
    err = capsys.readouterr().err
    assert "expected 6 comma-separated joint angles" in err


def test_kinova_mujoco_run_reaches_its_goal(
    kinova_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["run", "--robot", str(kinova_file), "--world", "mujoco"]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if "| constrained |" in line)
    assert "| True | True |" in row


def test_frames_lists_links_joints_and_frames(capsys: pytest.CaptureFixture[str]) -> None:
    path = _erd_file("/kinova_description/robots/kinova.urdf")
    assert main(["frames", str(path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = {line.split()[0]: line for line in lines[1:]}
    assert "joint (continuous)" in rows["j2s6s200_joint_1"]
    assert "joint (revolute)" in rows["j2s6s200_joint_2"]
    assert rows[KINOVA_TOOL].split()[-1] != ""
    assert rows["j2s6s200_link_1"].split()[-1] == "j2s6s200_joint_1"  # a link's parent joint


def test_unknown_tool_lists_the_closest_frames(tmp_path: Path) -> None:
    from constrained_servo.exceptions import RobotConfigError
    from constrained_servo.setup.new_robot import new_robot

    with pytest.raises(RobotConfigError) as e:
        new_robot(tmp_path / "x.toml", "tool", erd="xarm7")
    msg = str(e.value)
    assert "link_eef" in msg and "frames URDF" in msg
    assert "\n" not in msg


def test_urdf_in_an_installed_package_is_written_by_distribution(tmp_path: Path) -> None:
    from constrained_servo.setup.new_robot import urdf_source

    path = _erd_file("/xarm_description/urdf/xarm7.urdf")
    src = urdf_source(path, None, tmp_path / "x.toml")
    assert src.distribution == ERD
    assert src.relative == "example-robot-data/robots/xarm_description/urdf/xarm7.urdf"
    assert src.path == path
    own = tmp_path / "own.urdf"
    own.write_text(path.read_text())
    assert urdf_source(own, None, tmp_path / "x.toml").distribution is None


def test_a_urdf_that_does_not_parse_is_one_line_rc_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'>")
    for argv in (
        ["frames", str(bad)],
        ["new-robot", "--urdf", str(bad), "--tool", "a", "--out", str(tmp_path / "r.toml")],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(bad) in err and "not a valid URDF" in err


def test_collada_meshes_become_stl() -> None:
    from constrained_servo.world.dae import dae_as_stl, read_dae_triangles

    dae = _erd_file("/kinova_description/meshes/base.dae")
    tris = read_dae_triangles(dae)
    assert tris.ndim == 3 and tris.shape[1:] == (3, 3) and len(tris) > 100
    assert 0.05 < np.ptp(tris.reshape(-1, 3), axis=0).max() < 0.5  # a base of a few cm [m]
    stl = dae_as_stl(dae)
    assert stl.stat().st_size == 84 + 50 * len(tris)


@pytest.mark.parametrize(
    "qp",
    [
        {"backend": "daqp"},
        {"backend": "daqp", "secondary": ["posture", "joint-limits"], "priority": "weighted"},
        {"backend": "daqp", "secondary": ["posture"], "priority": "strict"},
    ],
)
def test_compiled_qp_matches_numpy_on_the_kinova(kinova_file: Path, qp: dict) -> None:
    from constrained_servo.compiled.codegen import find_compiler

    if find_compiler() is None:
        pytest.skip("no C compiler")
    setup = load_robot(kinova_file)
    numpy_c = make_controller(setup, "qp", accelerate="numpy", qp=qp)
    fast = make_controller(setup, "qp", accelerate="compiled", qp=qp)
    assert "compiled" in fast.implementation
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    s_goal = setup.rig.features(kin.points_world(setup.points_tool))
    rng = np.random.default_rng(2)
    for _ in range(8):
        a = setup.angles(setup.q_start) + rng.uniform(-0.1, 0.1, 6)
        a[3] += rng.choice([0.0, 2 * np.pi])
        q = setup.configuration(a)
        kin.update(q)
        s = setup.rig.features(kin.points_world(setup.points_tool))
        ref = numpy_c.compute(q, s, s_goal)
        out = fast.compute(q, s, s_goal)
        np.testing.assert_allclose(out.qdot, ref.qdot, atol=1e-6)


def test_bag_joint_states_hold_one_angle_per_joint(kinova_file: Path, tmp_path: Path) -> None:
    import time

    from constrained_servo.runtime import CycleRecord
    from constrained_servo.runtime.log import BagRecorder, read_log

    setup = load_robot(kinova_file)
    m = len(setup.points_tool)
    rec = BagRecorder(tmp_path / "bag", setup.joint_names, np.zeros(4 * m), {}, setup=setup)
    a = setup.angles(setup.q_goal) + np.array([0.0, 0.0, 0.0, 2.9, 0.0, -2.9])
    q = setup.configuration(a)
    t = time.monotonic()
    s, valid = np.full(4 * m, np.nan), np.zeros(m, bool)
    rec.cycle(CycleRecord(t, q, t, np.zeros(6), s, valid, -1, np.nan, "ok"))
    rec.close()
    run = read_log(tmp_path / "bag")
    assert run.q.shape == (1, 6)  # ROS angles, one per joint name
    np.testing.assert_allclose(run.q[0], angles_of(setup.model, q), atol=1e-15)
    np.testing.assert_allclose(setup.configuration(run.q[0]), q, atol=1e-15)
