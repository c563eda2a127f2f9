"""The measurement gate on its own: image margin, epipolar (Sampson) test, jump test, filter."""

import numpy as np
import pytest
from conftest import random_rig

from constrained_servo import InvalidInputError, KinematicState, load_robot
from constrained_servo.controller.gating import MeasurementGate


def _scene(rng):
    rig = random_rig(rng)
    pts = rng.uniform(-0.1, 0.1, size=(6, 3))
    return rig, pts, rig.features(pts)


def test_clean_features_pass(rng):
    rig, _, s = _scene(rng)
    res = MeasurementGate(rig).check(s)
    assert res.valid.all() and res.reasons == {}


def test_feature_outside_the_image_is_flagged(rng):
    rig, _, s = _scene(rng)
    gate = MeasurementGate(rig, image_margin=20.0, epipolar_threshold=None)
    s[4 * 2 + 2] = rig.right.width + 25.0  # point 2, right u: 25 px beyond the border
    s[4 * 3 + 1] = -15.0  # point 3, left v: 15 px outside, within the margin
    res = gate.check(s)
    assert res.dropped == [2]
    assert "right image by 25 px" in res.reasons[2]


def test_nan_is_reported_as_lost(rng):
    rig, _, s = _scene(rng)
    s[4:8] = np.nan
    res = MeasurementGate(rig).check(s)
    assert res.dropped == [1] and res.reasons[1].startswith("lost")


def test_epipolar_gate_matches_opencv_sampson(rng):
    """Sampson distance against OpenCV's (squared) Sampson distance, with its F convention."""
    import cv2

    rig, pts, s = _scene(rng)
    noisy = s.copy()
    noisy[2::4] += rng.normal(0.0, 4.0, len(pts))  # right u shifted: off the epipolar lines
    gate = MeasurementGate(rig, epipolar_threshold=3.0, image_margin=None)
    res = gate.check(noisy)
    uv = noisy.reshape(-1, 4)
    for i in range(len(pts)):
        left = np.array([uv[i, 0], uv[i, 1], 1.0])
        right = np.array([uv[i, 2], uv[i, 3], 1.0])
        # OpenCV: sampsonDistance(pt1, pt2, F) for pt2^T F pt1 = 0, with F_cv = F_paper^T
        d2 = cv2.sampsonDistance(left.reshape(3, 1), right.reshape(3, 1), rig.F.T.copy())
        assert (not res.valid[i]) == (np.sqrt(d2) > 3.0), (i, np.sqrt(d2), res.reasons)
    assert res.reasons, "the noise should produce at least one outlier"
    assert all("Sampson distance" in r for r in res.reasons.values())
    assert gate.check(s).valid.all()  # exact features: on the manifold


def test_jump_bound_from_the_command(rng):
    panda = load_robot("panda")
    kin = KinematicState(panda.model, panda.tool_frame)
    rig = panda.rig
    q = panda.q_start
    kin.update(q)
    fj = rig.features_and_jacobian(kin.points_world(panda.points_tool), kin.tool_position)
    Jq = fj.jacobian @ kin.tool_jacobian
    qdot = rng.normal(0.0, 0.2, 7)
    dt = 0.02
    q1 = q + qdot * dt
    kin.update(q1)
    s1 = rig.features(kin.points_world(panda.points_tool))
    gate = MeasurementGate(rig, jump_slack=2.0, jump_floor=1.0, image_margin=None)
    assert gate.check(s1, fj.features, qdot, Jq, dt).valid.all()  # the motion it explains
    s_bad = s1.copy()
    s_bad[4] += 500.0
    res = gate.check(s_bad, fj.features, qdot, Jq, dt)
    assert res.dropped == [1] and "jump: moved" in res.reasons[1]
    # the bound itself: slack * |Jq| |qdot| dt + floor, an over-estimate of the true motion
    bound = gate.jump_bound(s1.size, qdot, Jq, dt)
    assert np.all(np.abs(s1 - fj.features) <= bound)
    np.testing.assert_allclose(bound, 2.0 * np.abs(Jq) @ np.abs(qdot) * dt + 1.0)


def test_filter_compares_with_the_last_good_value(rng):
    rig, pts, s = _scene(rng)
    Jq = np.ones((s.size, 3))
    qdot, dt = np.full(3, 0.1), 0.01  # bound 2 * 0.3 * 0.01 + 1 = 1.006 px per row
    gate = MeasurementGate(
        rig, jump_slack=2.0, jump_floor=1.0, epipolar_threshold=None, image_margin=None
    )
    assert gate.filter(s).valid.all()
    glitch = s.copy()
    glitch[0] += 300.0
    assert gate.filter(glitch, qdot, Jq, dt).dropped == [0]
    # back to normal: compared with the last accepted value, not the glitch
    assert gate.filter(s, qdot, Jq, dt).valid.all()
    gate.reset()
    assert gate.filter(glitch).valid.all()  # nothing to compare with after a reset


def test_filter_reacquires_a_real_fast_motion(rng):
    rig, _, s = _scene(rng)
    gate = MeasurementGate(
        rig, jump_floor=0.0, epipolar_threshold=None, image_margin=None, reacquire_after=3
    )
    Jq, qdot = np.zeros((s.size, 2)), np.zeros(2)  # the command explains no motion at all
    gate.filter(s)
    moved = s + 40.0
    assert not gate.filter(moved, qdot, Jq, 0.01).valid.any()
    assert not gate.filter(moved, qdot, Jq, 0.01).valid.any()
    assert gate.filter(moved, qdot, Jq, 0.01).valid.all()


def test_gate_checks_its_arguments(rng):
    rig, _, _ = _scene(rng)
    with pytest.raises(InvalidInputError, match="epipolar_threshold"):
        MeasurementGate(rig, epipolar_threshold=0.0)
    with pytest.raises(InvalidInputError, match="jump_slack"):
        MeasurementGate(rig, jump_slack=0.5)


def test_filter_allows_the_motion_of_a_whole_frame_interval(rng):
    """Features held between camera frames: the next frame may move by what the commands of
    every held cycle explain, not one cycle's worth; the noise floor is counted once."""
    rig, _, s = _scene(rng)
    Jq = np.full((s.size, 3), 100.0)
    qdot, dt = np.full(3, 1.0), 0.01  # 2 * 300 * 0.01 = 6 px per cycle, + 1 px floor
    gate = MeasurementGate(
        rig, jump_slack=2.0, jump_floor=1.0, epipolar_threshold=None, image_margin=None
    )
    gate.filter(s)
    for _ in range(9):  # nine cycles on the same (held) frame
        assert gate.filter(s, qdot, Jq, dt).valid.all()
    assert gate.filter(s + 50.0, qdot, Jq, dt).valid.all()  # 10 cycles explain 60 px + 1
    one = MeasurementGate(
        rig, jump_slack=2.0, jump_floor=1.0, epipolar_threshold=None, image_margin=None
    )
    one.filter(s)
    assert one.filter(s + 50.0, qdot, Jq, dt).dropped == [0, 1, 2, 3, 4, 5]  # one cycle: 7 px
    still = MeasurementGate(
        rig, jump_slack=2.0, jump_floor=1.0, epipolar_threshold=None, image_margin=None
    )
    still.filter(s)
    for _ in range(9):
        still.filter(s, np.zeros(3), Jq, dt)
    assert not still.filter(s + 3.0, np.zeros(3), Jq, dt).valid.any()  # no command: 1 px
