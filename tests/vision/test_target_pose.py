"""The target's pose from stereo tag corners: epipolar correction, accuracy under noise, "not
seen", input forms, lens, and the time per frame."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pinocchio as pin
import pytest

from constrained_servo import Camera, StereoRig, load_robot
from constrained_servo.compiled.codegen import find_compiler
from constrained_servo.exceptions import UnknownNameError
from constrained_servo.geometry.epipolar import epipolar_residual
from constrained_servo.geometry.pose import fit_rigid_transform
from constrained_servo.robot.target import load_target
from constrained_servo.vision import TagDetection
from constrained_servo.vision.target import (
    TargetEstimator,
    correct_matches_fast,
    estimate_target_pose,
    kabsch,
)

ROBOTS_DIR = Path(__file__).resolve().parents[2] / "robots"
NOISE_PX = 0.2


def _setup(robot: str):
    setup = load_robot(robot)
    return setup, load_target(ROBOTS_DIR / f"{robot}.toml", setup.tags.ids)


def _corners(rig: StereoRig, spec, W=None):
    """(n_tags, 4, 2, 2) exact corner pixels (tag, corner, camera, uv) at the pose W."""
    W = spec.world_T_target if W is None else W
    P = spec.corner_points() @ W[:3, :3].T + W[:3, 3]
    return rig.features(P).reshape(-1, 4, 2, 2)


def _tags(uv, ids):
    left = {i: uv[k, :, 0] for k, i in enumerate(ids)}
    right = {i: uv[k, :, 1] for k, i in enumerate(ids)}
    return left, right


def _errors(T, W):
    """Position [mm] and rotation [deg] error of T against W."""
    dp = 1e3 * np.linalg.norm(T[:3, 3] - W[:3, 3])
    dr = np.degrees(np.linalg.norm(pin.log3(T[:3, :3] @ W[:3, :3].T)))
    return dp, dr


def test_fast_correction_is_opencvs_optimal_correction(panda):
    rig = panda.rig
    rng = np.random.default_rng(3)
    P = rng.uniform([0.3, -0.3, 0.1], [0.7, 0.3, 0.5], (50, 3))
    s = rig.features(P).reshape(-1, 2, 2) + rng.normal(0, 1.0, (50, 2, 2))
    left, right = s[:, 0], s[:, 1]
    fl, fr = correct_matches_fast(rig.F, left, right)
    # OpenCV's F is the transpose of the project's (x_r^T F_cv x_l = 0).
    ol, or_ = cv2.correctMatches(rig.F.T, left[None], right[None])
    np.testing.assert_allclose(fl, ol[0], atol=1e-6)
    np.testing.assert_allclose(fr, or_[0], atol=1e-6)
    h = epipolar_residual(rig.F, np.hstack([fl, fr]).reshape(-1))
    assert np.abs(h).max() < 1e-10 < np.abs(epipolar_residual(rig.F, s.reshape(-1))).max()


@pytest.mark.parametrize("robot", ["panda", "ur5"])
def test_noiseless_corners_give_the_exact_pose(robot):
    setup, spec = _setup(robot)
    W = spec.world_T_target
    out = TargetEstimator(spec, setup.rig)(*_tags(_corners(setup.rig, spec), spec.ids))
    assert out.seen and out.tags_used == len(spec.ids) and out.rms_m < 1e-9
    np.testing.assert_allclose(out.world_T_target, W, atol=1e-9)


@pytest.mark.parametrize("robot", ["panda", "ur5"])
def test_accuracy_under_noise_with_and_without_the_correction(robot, capsys):
    """0.2 px noise on every corner, 300 frames: RMS position < 1 mm and rotation < 0.2 deg."""
    setup, spec = _setup(robot)
    W = spec.world_T_target
    uv = _corners(setup.rig, spec)
    ests = {c: TargetEstimator(spec, setup.rig, c) for c in ("fast", "opencv", "none")}
    rng = np.random.default_rng(11)
    errs: dict[str, list[tuple[float, float]]] = {c: [] for c in ests}
    for _ in range(300):
        tags = _tags(uv + rng.normal(0.0, NOISE_PX, uv.shape), spec.ids)
        for c, est in ests.items():
            out = est(*tags)
            assert out.seen
            errs[c].append(_errors(out.world_T_target, W))
    rms = {c: np.sqrt(np.mean(np.square(e), axis=0)) for c, e in errs.items()}
    with capsys.disabled():
        for c, (p, r) in rms.items():
            print(f"\n{robot} correction={c}: RMS position {p:.4f} mm, rotation {r:.4f} deg")
    for p, r in rms.values():
        assert p < 1.0 and r < 0.2
    # OpenCV's correction and the fast one are the same estimate.
    np.testing.assert_allclose(errs["fast"], errs["opencv"], atol=1e-6)
    # The optimal correction is at least as good as none (to within 2 %).
    assert rms["fast"][0] <= 1.02 * rms["none"][0] and rms["fast"][1] <= 1.02 * rms["none"][1]


def test_kabsch_matches_the_geometry_rigid_fit(rng):
    a = rng.normal(size=(12, 3))
    T = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3))
    b = a @ T.rotation.T + T.translation + rng.normal(0, 1e-3, (12, 3))
    K, rms = kabsch(b, a)
    ref = fit_rigid_transform(b, a)
    np.testing.assert_allclose(K, ref.homogeneous, atol=1e-9)
    r = a @ K[:3, :3].T + K[:3, 3] - b
    assert rms == pytest.approx(np.sqrt((r**2).sum(axis=1).mean()))


def test_not_seen_below_three_tags_in_both_images(panda):
    _, spec = _setup("panda")
    uv = _corners(panda.rig, spec)
    left, right = _tags(uv, spec.ids)
    est = TargetEstimator(spec, panda.rig)
    ids = spec.ids
    two_left = {i: left[i] for i in ids[:2]}
    out = est(two_left, right)
    assert not out.seen and out.tags_used == 2
    assert np.isnan(out.world_T_target).all() and np.isnan(out.rms_m)
    # Three in each image but only two in both.
    out = est({i: left[i] for i in ids[:3]}, {i: right[i] for i in ids[1:4] if i != ids[2]})
    assert not out.seen
    assert est({}, {}).tags_used == 0
    # Three of six are enough.
    out = est({i: left[i] for i in ids[:3]}, right)
    assert out.seen and out.tags_used == 3
    np.testing.assert_allclose(out.world_T_target, spec.world_T_target, atol=1e-9)
    # Left and right swapped: corners that do not have the target's shape, not a pose.
    swapped = est(right, left)
    assert not swapped.seen and swapped.rms_m > est.max_rms_m
    # Non-finite corners are a failed detection, not an error.
    bad = dict(left)
    bad[ids[0]] = np.full((4, 2), np.nan)
    assert est(bad, right).tags_used == len(ids)
    assert not est(bad, right).seen
    with pytest.raises(UnknownNameError, match="fast, opencv, none"):
        TargetEstimator(spec, panda.rig, "sampson")  # type: ignore[arg-type]


def test_detection_lists_and_other_tags_in_the_same_frame(panda):
    """The detector's list (tool and target tags together): target ids are picked out, an id
    seen twice is left out."""
    _, spec = _setup("panda")
    uv = _corners(panda.rig, spec)
    left, right = _tags(uv, spec.ids)

    def dets(tags):
        out = [TagDetection(i, c, c.mean(axis=0), 50.0, 0) for i, c in tags.items()]
        tool = np.array([[10.0, 10], [30, 10], [30, 30], [10, 30]])
        return [*out, TagDetection(0, tool, tool.mean(axis=0), 50.0, 0)]

    dl = dets(left)
    out = estimate_target_pose(spec, panda.rig, dl, dets(right))
    assert out.seen and out.tags_used == len(spec.ids)
    np.testing.assert_allclose(out.world_T_target, spec.world_T_target, atol=1e-9)
    first = spec.ids[0]
    twice = [*dl, TagDetection(first, left[first] + 50, left[first].mean(0), 50.0, 0)]
    assert estimate_target_pose(spec, panda.rig, twice, dets(right)).tags_used == len(spec.ids) - 1


def test_lens_distortion_is_undone_before_the_correction(panda):
    _, spec = _setup("panda")
    d = np.array([-0.15, 0.05, 0.001, -0.001, 0.0])
    cams = [
        Camera(c.K, c.world_T_camera, c.width, c.height, d)
        for c in (panda.rig.left, panda.rig.right)
    ]
    rig = StereoRig(*cams)
    W = spec.world_T_target
    P = spec.corner_points() @ W[:3, :3].T + W[:3, 3]
    # Detected corners are distorted pixels (Camera.project goes through the lens).
    pl = rig.left.project(P).pixels.reshape(-1, 4, 2)
    pr = rig.right.project(P).pixels.reshape(-1, 4, 2)
    left = {i: pl[k] for k, i in enumerate(spec.ids)}
    right = {i: pr[k] for k, i in enumerate(spec.ids)}
    out = TargetEstimator(spec, rig)(left, right)
    p, r = _errors(out.world_T_target, W)
    assert out.seen and p < 0.01 and r < 0.01
    # Without undoing the lens the same corners give a visibly wrong pose.
    flat = TargetEstimator(spec, StereoRig(rig.left.pinhole(), rig.right.pinhole()))(left, right)
    assert _errors(flat.world_T_target, W)[0] > 10 * p


def test_time_per_frame(panda, capsys):
    """The pose update's CPU time per frame (reported; the issue's budget for pose +
    projection + filter is 50 us). Asserted only loosely: the machine is shared."""
    _, spec = _setup("panda")
    uv = _corners(panda.rig, spec) + np.random.default_rng(0).normal(0, NOISE_PX, (6, 4, 2, 2))
    tags = _tags(uv, spec.ids)
    out = {}
    for c in ("fast", "opencv", "none"):
        est = TargetEstimator(spec, panda.rig, c)
        best = np.inf
        for _ in range(5):
            t0 = time.thread_time()
            for _ in range(200):
                est(*tags)
            best = min(best, (time.thread_time() - t0) / 200)
        out[c] = best
    with capsys.disabled():
        print("\ntarget pose per frame [us CPU]:", {c: round(1e6 * t, 1) for c, t in out.items()})
    assert out["fast"] < 2e-3
    assert out["fast"] < out["opencv"]


@pytest.mark.parametrize("robot", ["panda", "ur5"])
def test_the_fused_pose_is_the_step_by_step_one(robot):
    """The estimator's fused hot path (correction and rays on [x_l, y_l, x_r, y_r] rows, the
    model centred beforehand) against the public steps: correct_matches_fast, triangulate,
    kabsch; all tags and a subset."""
    setup, spec = _setup(robot)
    est = TargetEstimator(spec, setup.rig)
    rng = np.random.default_rng(5)
    corners = spec.tag_corners()
    for ids in (spec.ids, spec.ids[1:4]):
        uv = _corners(setup.rig, spec) + rng.normal(0, 1.0, (len(spec.ids), 4, 2, 2))
        left, right = _tags(uv, spec.ids)
        left = {i: left[i] for i in ids}
        out = est(left, right)
        ql = np.concatenate([left[i] for i in ids])
        qr = np.concatenate([right[i] for i in ids])
        cl, cr = correct_matches_fast(setup.rig.F, ql, qr)
        pts, ok = est.triangulate(cl, cr)
        T, rms = kabsch(pts, np.concatenate([corners[i] for i in ids]))
        assert ok and out.seen and out.tags_used == len(ids)
        np.testing.assert_allclose(out.world_T_target, T, atol=1e-12)
        assert out.rms_m == pytest.approx(rms, rel=1e-9, abs=1e-15)


@pytest.mark.skipif(find_compiler() is None, reason="no C compiler")
def test_the_compiled_pose_is_the_numpy_one(panda):
    """The generated C path (a flat target seen whole) against the numpy path, noisy frames;
    a target not in one plane and another correction stay in numpy or are refused."""
    import dataclasses

    from constrained_servo.exceptions import InvalidInputError

    _, spec = _setup("panda")
    fast = TargetEstimator(spec, panda.rig, compiled=True)
    slow = TargetEstimator(spec, panda.rig, compiled=False)
    assert fast.implementation == "compiled" and slow.implementation == "numpy"
    rng = np.random.default_rng(11)
    for _ in range(20):
        W = spec.world_T_target.copy()
        W[:3, :3] = pin.exp3(rng.normal(0, 0.1, 3)) @ W[:3, :3]
        W[:3, 3] += rng.normal(0, 0.02, 3)
        uv = _corners(panda.rig, spec, W) + rng.normal(0, NOISE_PX, (6, 4, 2, 2))
        a, b = fast(*_tags(uv, spec.ids)), slow(*_tags(uv, spec.ids))
        assert a.seen and b.seen
        np.testing.assert_allclose(a.world_T_target, b.world_T_target, atol=1e-12)
        assert a.rms_m == pytest.approx(b.rms_m, rel=1e-9)
    # a shape that is not the target's: refused alike
    uv = _corners(panda.rig, spec) + rng.normal(0, 20.0, (6, 4, 2, 2))
    assert not fast(*_tags(uv, spec.ids)).seen and not slow(*_tags(uv, spec.ids)).seen
    # one tag tilted out of the part's plane: numpy (or refused when required)
    poses = spec.tag_poses.copy()
    poses[0, :3, :3] = pin.exp3(np.array([0.3, 0.0, 0.0])) @ poses[0, :3, :3]
    bent = dataclasses.replace(spec, tag_poses=poses)
    assert TargetEstimator(bent, panda.rig).implementation == "numpy"
    with pytest.raises(InvalidInputError, match="plane"):
        TargetEstimator(bent, panda.rig, compiled=True)
    with pytest.raises(InvalidInputError, match="fast"):
        TargetEstimator(spec, panda.rig, "opencv", compiled=True)
