"""The goal update as generated C (compiled/target_goal.py) against the numpy reference:
exp3/log3 against Pinocchio's, s*, its rate and the prediction over seeded random poses,
motions and lost frames in both modes, the rate as the derivative of the predicted goal, the
snapshot, and the goal source with and without C."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from constrained_servo import load_robot
from constrained_servo.compiled.build import find_compiler
from constrained_servo.exceptions import InvalidInputError
from constrained_servo.geometry.target_goal import TargetGoal
from constrained_servo.robot.target import parse_motion
from constrained_servo.servo.target import TargetGoalSource
from constrained_servo.world.kinematic import KinematicWorld

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="no C compiler")
DT = 0.02
TOL_PX = 1e-9


@pytest.fixture(scope="module")
def panda():  # type: ignore[no-untyped-def]
    return load_robot("panda")


def _rotations(rng: np.random.Generator) -> list[np.ndarray]:
    """Rotation vectors of every regime: generic, tiny, zero, within the near-pi margin."""
    out = [rng.normal(size=3) for _ in range(30)]
    for angle in (0.0, 1e-9, 1e-6, 1e-4, 0.3, math.pi - 0.05, math.pi - 1e-3, math.pi - 1e-6):
        axis = rng.normal(size=3)
        out.append(angle * axis / np.linalg.norm(axis))
    return out


def test_exp3_and_log3_are_pinocchios() -> None:
    from constrained_servo.compiled.target_goal import exp3, log3

    w = ca.SX.sym("w", 3)
    R = ca.SX.sym("R", 3, 3)
    f_exp = ca.Function("e", [w], [exp3(w)])
    f_log = ca.Function("l", [R], [log3(R)])
    rng = np.random.default_rng(3)
    for v in _rotations(rng):
        Rv = pin.exp3(v)
        np.testing.assert_allclose(np.array(f_exp(v)), Rv, atol=1e-14)
        ref = pin.log3(Rv)
        # near pi the logarithm is ill-conditioned: both recover the rotation itself
        np.testing.assert_allclose(np.array(f_log(Rv)).ravel(), ref, atol=1e-7)
        np.testing.assert_allclose(pin.exp3(np.array(f_log(Rv)).ravel()), Rv, atol=1e-7)
        if np.linalg.norm(v) < 3.0:
            np.testing.assert_allclose(np.array(f_log(Rv)).ravel(), ref, atol=1e-13)


def _pair(panda, mode, filtered=True):  # type: ignore[no-untyped-def]
    from constrained_servo.compiled.target_goal import CompiledTargetGoal

    args = (panda.rig, panda.points_tool, panda.target.tool_in_target, mode)
    fast = CompiledTargetGoal(*args, filtered=filtered)
    slow = TargetGoal(*args, filtered=filtered)
    assert fast.implementation == "compiled" and slow.implementation == "numpy"
    return fast, slow


def _same(a, b) -> None:  # type: ignore[no-untyped-def]
    np.testing.assert_allclose(a.s_goal, b.s_goal, atol=TOL_PX, rtol=0)
    np.testing.assert_allclose(a.s_goal_rate, b.s_goal_rate, atol=TOL_PX, rtol=0)
    assert a.seen == b.seen
    assert a.age_s == b.age_s


def _measurements(W0: np.ndarray, seed: int, frames: int = 80):  # type: ignore[no-untyped-def]
    """A target moving with a random twist, noisy poses, lost frames (None, NaN, a pin.SE3)."""
    rng = np.random.default_rng(seed)
    v, w = rng.normal(0, 0.05, 3), rng.normal(0, 0.4, 3)
    t = 0.0
    for k in range(frames):
        t += DT * (1 + rng.integers(0, 3))  # irregular frame times
        T = W0.copy()
        T[:3, :3] = pin.exp3(w * t + rng.normal(0, 0.002, 3)) @ W0[:3, :3]
        T[:3, 3] = W0[:3, 3] + v * t + rng.normal(0, 2e-4, 3)
        r = rng.random()
        if k > 0 and r < 0.15:
            yield None, t
        elif k > 0 and r < 0.2:
            yield np.full((4, 4), np.nan), t
        elif r < 0.25:
            yield pin.SE3(T), t
        else:
            yield T, t


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("mode", ["live", "once"])
def test_compiled_goal_is_the_numpy_goal(panda, seed, mode) -> None:  # type: ignore[no-untyped-def]
    fast, slow = _pair(panda, mode)
    rng = np.random.default_rng(100 + seed)
    for rep in range(2):  # a second run after reset
        W0 = panda.target.world_T_target.copy()
        W0[:3, :3] = pin.exp3(rng.normal(0, 0.3, 3)) @ W0[:3, :3]
        W0[:3, 3] += rng.normal(0, 0.03, 3)
        fast.reset()
        slow.reset()
        _same(fast.goal_at(0.0), slow.goal_at(0.0))  # nothing seen yet: NaN alike
        for meas, t in _measurements(W0, seed + 10 * rep):
            _same(fast.update(meas, t), slow.update(meas, t))
            assert fast.filter.count == slow.filter.count
            assert fast.filter.time_s == slow.filter.time_s
            later = t + rng.uniform(0.0, 0.05)
            _same(fast.goal_at(later), slow.goal_at(later))
        if mode == "live":
            a, b = fast.snapshot(), slow.snapshot()
            assert a is not None and b is not None
            _same(a.goal_at(t + 0.01), b.goal_at(t + 0.01))
            pa, pb = fast.filter.predict(t + 0.01), slow.filter.predict(t + 0.01)
            np.testing.assert_allclose(pa.world_T_target, pb.world_T_target, atol=1e-12)
            np.testing.assert_allclose(pa.twist, pb.twist, atol=1e-12)


def test_compiled_goal_unfiltered_and_the_filter_alone(panda) -> None:  # type: ignore[no-untyped-def]
    fast, slow = _pair(panda, "live", filtered=False)
    for meas, t in _measurements(panda.target.world_T_target, 7, 40):
        _same(fast.update(meas, t), slow.update(meas, t))
    with pytest.raises(InvalidInputError, match="increase"):
        fast.update(panda.target.world_T_target, t)
    with pytest.raises(InvalidInputError, match="increase"):
        slow.update(panda.target.world_T_target, t)
    # the filter's own update (without the goal's projection) is PoseFilter's
    fast.filter.reset()
    slow.filter.reset()
    with pytest.raises(InvalidInputError, match="no measurement"):
        fast.filter.predict(0.0)
    for meas, t in _measurements(panda.target.world_T_target, 8, 30):
        if meas is None or isinstance(meas, pin.SE3) or not np.isfinite(meas).all():
            continue
        a, b = fast.filter.update(meas, t), slow.filter.update(meas, t)
        np.testing.assert_allclose(a.world_T_target, b.world_T_target, atol=1e-12)
        np.testing.assert_allclose(a.twist, b.twist, atol=1e-9)


def test_the_snapshot_keeps_its_frame(panda) -> None:  # type: ignore[no-untyped-def]
    fast, slow = _pair(panda, "live")
    assert fast.snapshot() is None and slow.snapshot() is None
    frames = list(_measurements(panda.target.world_T_target, 4, 30))
    for meas, t in frames[:10]:
        fast.update(meas, t)
        slow.update(meas, t)
    a, b = fast.snapshot(), slow.snapshot()
    assert a is not None and b is not None
    t10 = frames[9][1]
    before = a.goal_at(t10 + 0.03)
    for meas, t in frames[10:]:  # later frames move the live filter, not the snapshots
        fast.update(meas, t)
        slow.update(meas, t)
    after = a.goal_at(t10 + 0.03)
    _same(before, after)
    _same(after, b.goal_at(t10 + 0.03))
    assert after.age_s == pytest.approx(0.03)


def test_the_rate_is_the_derivative_of_the_predicted_goal(panda) -> None:  # type: ignore[no-untyped-def]
    """The generated rate (the rig's image Jacobian times the points' velocity) against a
    central difference of the generated prediction along the filter's constant twist."""
    fast, _ = _pair(panda, "live")
    for meas, t in _measurements(panda.target.world_T_target, 5, 20):
        fast.update(meas, t)
    snap = fast.snapshot()
    assert snap is not None
    h = 1e-5
    for dt in (0.0, 0.02, 0.1):
        g = snap.goal_at(t + dt)
        fd = (snap.goal_at(t + dt + h).s_goal - snap.goal_at(t + dt - h).s_goal) / (2 * h)
        assert np.abs(g.s_goal_rate).max() > 1.0  # a real motion [px/s]
        np.testing.assert_allclose(g.s_goal_rate, fd, atol=1e-5 * np.abs(fd).max())


@pytest.mark.parametrize("mode", ["live", "once"])
def test_the_goal_source_is_the_same_with_and_without_c(panda, mode) -> None:  # type: ignore[no-untyped-def]
    """TargetGoalSource compiled (pose and goal) and numpy on a moving target's noisy
    corners, with frames that miss the target, miss a tag, or repeat a capture time."""
    target = panda.target
    motion = parse_motion("circle:0.03,2", target.world_T_target)
    world = KinematicWorld(panda, noise_px=0.2, seed=3, target=target, motion=motion)
    fast = TargetGoalSource(target, panda.rig, panda.points_tool, mode=mode, compiled=True)
    slow = TargetGoalSource(target, panda.rig, panda.points_tool, mode=mode, compiled=False)
    assert fast.estimator.implementation == "compiled"
    assert slow.estimator.implementation == "numpy"
    assert fast.goal.implementation == ("compiled" if mode == "live" else "numpy")
    assert slow.goal.implementation == "numpy"
    rng = np.random.default_rng(9)
    stamp = 0.0
    for k in range(60):
        frame = world.render()
        tags = (frame.target_tags[0], frame.target_tags[1])
        r = rng.random()
        if r < 0.1:
            tags = None  # not detected
        elif r < 0.2:  # one tag missing in the left image: the numpy pose path
            left = dict(tags[0])
            left.pop(next(iter(left)))
            tags = (left, tags[1])
        elif r < 0.25:  # fewer than three tags: not seen
            tags = ({i: c for i, c in list(tags[0].items())[:2]}, tags[1])
        if r > 0.95 and k > 0:
            pass  # a capture time that does not advance: not a new measurement
        else:
            stamp = frame.time_s
        a, b = fast.observe(tags, stamp), slow.observe(tags, stamp)
        assert (a.seen, a.stamp, a.last_seen, a.feedforward) == (
            b.seen,
            b.stamp,
            b.last_seen,
            b.feedforward,
        )
        np.testing.assert_allclose(a.s_goal, b.s_goal, atol=TOL_PX, rtol=0)
        np.testing.assert_allclose(a.s_goal_rate, b.s_goal_rate, atol=TOL_PX, rtol=0)
        assert (a.predictor is None) == (b.predictor is None)
        assert (a.pose is None) == (b.pose is None)
        if a.pose is not None and b.pose is not None:
            assert a.pose.seen == b.pose.seen and a.pose.tags_used == b.pose.tags_used
            if a.pose.seen:
                np.testing.assert_allclose(a.pose.world_T_target, b.pose.world_T_target, atol=1e-12)
        for later in (stamp, stamp + 0.007, stamp + 0.05):
            sa, ra = a.at(later)
            sb, rb = b.at(later)
            np.testing.assert_allclose(sa, sb, atol=TOL_PX, rtol=0)
            np.testing.assert_allclose(ra, rb, atol=TOL_PX, rtol=0)
        world.advance(DT)
    assert fast.last is not None and fast.last.valid


def test_without_a_compiler_the_source_falls_back(panda, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from constrained_servo.compiled import build
    from constrained_servo.exceptions import BackendNotInstalledError

    monkeypatch.setenv("CONSTRAINED_SERVO_CACHE", str(tmp_path))  # nothing built before
    monkeypatch.setattr(build, "find_compiler", lambda: None)
    source = TargetGoalSource(panda.target, panda.rig, panda.points_tool)
    assert source.goal.implementation == "numpy"
    assert source.estimator.implementation == "numpy"
    with pytest.raises(BackendNotInstalledError, match="C compiler"):
        TargetGoalSource(panda.target, panda.rig, panda.points_tool, compiled=True)


def test_the_pose_fast_path_refuses_bad_corners_like_numpy(panda) -> None:  # type: ignore[no-untyped-def]
    """Every tag seen, the corners written straight into the C buffer: a corner that is NaN
    or infinite, or a tag of the wrong shape, gives "not seen" as the numpy path does."""
    from constrained_servo.vision.target import TargetEstimator

    target = panda.target
    world = KinematicWorld(panda, noise_px=0.2, seed=1, target=target, motion=None)
    left, right = world.render().target_tags
    fast = TargetEstimator(target, panda.rig, compiled=True)
    slow = TargetEstimator(target, panda.rig, compiled=False)
    a, b = fast(left, right), slow(left, right)
    assert a.seen and b.seen
    np.testing.assert_allclose(a.world_T_target, b.world_T_target, atol=1e-12)
    first = next(iter(left))
    for bad in (np.nan, np.inf, -np.inf):
        broken = {i: np.array(c, float) for i, c in left.items()}
        broken[first][2, 1] = bad
        for est in (fast, slow):
            out = est(broken, right)
            assert not out.seen and out.tags_used == len(left)
            assert np.isnan(out.world_T_target).all() and math.isnan(out.rms_m)
    for shape in ((3, 2), (4, 3), (1, 2)):
        odd = dict(left)
        odd[first] = np.zeros(shape)
        assert not fast(odd, right).seen and not slow(odd, right).seen


def test_snapshots_predict_right_while_another_thread_updates(panda) -> None:  # type: ignore[no-untyped-def]
    """A runtime's logger extrapolates frames' goals in its own thread while the intake takes
    new frames: the shared buffer is used under the library's lock."""
    import threading

    fast, slow = _pair(panda, "live")
    frames = list(_measurements(panda.target.world_T_target, 6, 200))
    snaps = []
    for meas, t in frames[:40]:
        fast.update(meas, t)
        slow.update(meas, t)
        snaps.append((fast.snapshot(), slow.snapshot(), t))
    errors: list[float] = []

    def predict() -> None:
        for _ in range(20):
            for a, b, t in snaps:
                if a is None or b is None:
                    continue
                x, y = a.goal_at(t + 0.01), b.goal_at(t + 0.01)
                errors.append(float(np.abs(x.s_goal - y.s_goal).max()))
                errors.append(float(np.abs(x.s_goal_rate - y.s_goal_rate).max()))

    worker = threading.Thread(target=predict)
    worker.start()
    for rep in range(5):
        for meas, t in frames[40:]:
            fast.update(meas, t + rep * 10.0)
        fast.reset()
    worker.join()
    assert len(errors) > 1000 and max(errors) <= TOL_PX
