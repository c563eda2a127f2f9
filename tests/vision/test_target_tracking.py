"""The target's tags tracked by an edge fit (vision.tags.refine_quads and
vision.target.TargetTagTracker): as accurate as a detection on rendered frames, lost when the
tags are gone, found again."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from constrained_servo import load_robot
from constrained_servo.compiled.codegen import find_compiler
from constrained_servo.exceptions import InvalidInputError, ShapeError
from constrained_servo.robot.target import parse_motion
from constrained_servo.servo.measurement import Measurement
from constrained_servo.vision import detect_tags
from constrained_servo.vision.tags import prepare_refine, refine_quads, refine_quads_in
from constrained_servo.vision.target import TargetEstimator, TargetTagTracker


@pytest.fixture(scope="module")
def panda() -> Any:
    return load_robot("panda")


@pytest.fixture(scope="module")
def views(panda: Any) -> list[Any]:
    """Rendered pairs along the Panda's path, the default target in view."""
    from constrained_servo.world import MujocoWorld

    world = MujocoWorld(panda, target=panda.target)
    out = []
    for a in np.linspace(0.0, 1.0, 4):
        world.reset((1 - a) * panda.q_start + a * panda.q_goal)
        out.append(world.render())
    world.close()
    return out


def _true_corners(setup: Any, camera: Any, T: np.ndarray) -> np.ndarray:
    corners = setup.target.tag_corners()
    return np.stack(
        [camera.project(corners[i] @ T[:3, :3].T + T[:3, 3]).pixels for i in setup.target.ids]
    )


#: Both implementations of the edge fit: numpy, and generated C where a compiler is.
PATHS = [
    False,
    pytest.param(True, marks=pytest.mark.skipif(find_compiler() is None, reason="no C compiler")),
]


@pytest.mark.parametrize("compiled", PATHS)
def test_the_edge_fit_finds_the_true_corners_from_predictions_a_pixel_off(panda, views, compiled):
    rng = np.random.default_rng(3)
    T = panda.target.world_T_target
    edge, lib = [], []
    for frame in views:
        for cam, img in ((panda.rig.left, frame.left), (panda.rig.right, frame.right)):
            truth = _true_corners(panda, cam, T)
            # a tag moved by up to 1 px since its last corners, its shape barely changed
            pred = truth + rng.uniform(-1.0, 1.0, (len(truth), 1, 2))
            pred += rng.normal(0.0, 0.1, truth.shape)
            r = refine_quads(img, pred, compiled=compiled)
            assert r.ok.all()
            edge.append(np.linalg.norm(r.corners - truth, axis=2).ravel())
            found = detect_tags(img)
            lib.append(
                np.linalg.norm(
                    np.stack([found[i] for i in panda.target.ids]) - truth, axis=2
                ).ravel()
            )
    edge_px, lib_px = np.concatenate(edge), np.concatenate(lib)
    # measured (distance per corner): edge fit median 0.041 px, max 0.136 px (numpy and C
    # alike); the AprilTag library 0.061 / 0.256 px
    assert np.median(edge_px) < 0.05 and edge_px.max() < 0.3
    assert np.median(edge_px) <= np.median(lib_px)


@pytest.mark.parametrize("compiled", PATHS)
def test_the_edge_fit_refuses_where_there_is_no_tag(panda, views, compiled):
    frame = views[0]
    truth = _true_corners(panda, panda.rig.left, panda.target.world_T_target)
    # 8 px off (beyond the 2 px search), a quad in an empty part of the image, one at the border
    far = truth[:2] + [8.0, 0.0]
    empty = np.array([[[5.0, 5.0], [40.0, 5.0], [40.0, 40.0], [5.0, 40.0]]]) + [300.0, 0.0]
    edge = np.array([[[-10.0, 100.0], [20.0, 100.0], [20.0, 130.0], [-10.0, 130.0]]])
    r = refine_quads(frame.left, np.concatenate([far, empty, edge]), compiled=compiled)
    assert not r.ok.any()
    np.testing.assert_array_equal(r.corners[:2], far)  # not refined: the prediction back
    # degenerate quads (a point, two equal corners, far outside, self-intersecting): refused
    odd = np.array(
        [
            [[100.0, 100.0]] * 4,
            [[100.0, 100.0], [130.0, 100.0], [130.0, 100.0], [100.0, 100.0]],
            [[1e12, 1e12], [1e12 + 30, 1e12], [1e12 + 30, 1e12 + 30], [1e12, 1e12 + 30]],
            [[100.0, 100.0], [130.0, 100.0], [100.0, 130.0], [130.0, 130.0]],
        ]
    )
    r = refine_quads(frame.left, odd, compiled=compiled)
    assert not r.ok.any()
    np.testing.assert_array_equal(r.corners, odd)
    # a side covered (half the tag painted white): refused, the others kept
    covered = frame.left.copy()
    c = truth[0]
    x0, y0 = np.floor(c.min(axis=0)).astype(int) - 3
    x1 = int(np.ceil(c[:, 0].max())) + 3
    ym = int(round(c[:, 1].mean()))
    covered[y0:ym, x0:x1] = 255
    r = refine_quads(covered, truth, compiled=compiled)
    assert not r.ok[0] and r.ok[1:].all()
    # both images in one pass: the same result as one by one
    pair = refine_quads_in([frame.left, frame.right], [truth, truth[:3]], compiled=compiled)
    one = refine_quads(frame.left, truth, compiled=compiled)
    np.testing.assert_allclose(pair[0].corners, one.corners, atol=1e-9)
    assert pair[1].corners.shape == (3, 4, 2)
    with pytest.raises(InvalidInputError, match="finite"):
        refine_quads(frame.left, np.full((1, 4, 2), np.nan), compiled=compiled)
    with pytest.raises(InvalidInputError, match="uint8"):
        refine_quads(frame.left.astype(np.float32), truth, compiled=compiled)
    with pytest.raises(ShapeError, match=r"\(H, W\)"):
        refine_quads(frame.left[..., :2], truth, compiled=compiled)
    with pytest.raises(InvalidInputError, match="search_px"):
        refine_quads(frame.left, truth, 0.0, compiled=compiled)
    with pytest.raises(InvalidInputError, match="search_px"):
        TargetTagTracker([10, 11, 12], search_px=0.0)


@pytest.mark.skipif(find_compiler() is None, reason="no C compiler")
def test_the_compiled_edge_fit_matches_the_numpy_one(panda, views):
    """The C path (two generated calls, its own sampler) against numpy's on the same quads:
    the same checks, corners within 0.01 px (they sample the image differently: grey levels of
    the pixels against colour channels rounded by cv2.remap); grey images, views of an image
    and more quads than one call holds too."""
    from constrained_servo.vision.tags_compiled import CAPACITY

    assert prepare_refine()
    rng = np.random.default_rng(11)
    T = panda.target.world_T_target
    worst = 0.0
    for frame in views:
        truths = [_true_corners(panda, cam, T) for cam in (panda.rig.left, panda.rig.right)]
        # predictions off by up to 1.5 px, some 4 px off (refused), one quad in the wrong winding
        preds = [t + rng.uniform(-1.5, 1.5, (len(t), 1, 2)) for t in truths]
        preds[0][0] += 4.0
        preds[1][1] = preds[1][1][::-1]
        images = [frame.left, frame.right]
        grey = [np.ascontiguousarray(im.mean(axis=2).round().astype(np.uint8)) for im in images]
        view = [np.pad(im, ((0, 0), (5, 0), (0, 0)))[:, 5:] for im in images]  # strided
        for imgs in (images, grey, view):
            c = refine_quads_in(imgs, preds, compiled=True)
            n = refine_quads_in(imgs, preds, compiled=False)
            for a, b in zip(c, n):
                np.testing.assert_array_equal(a.ok, b.ok)
                worst = max(worst, float(np.abs(a.corners - b.corners).max()))
        assert not refine_quads_in(images, preds, compiled=True)[0].ok[0]
        assert refine_quads_in(images, preds, compiled=True)[1].ok[1]  # any consistent winding
    # measured: at most 0.0033 px apart
    assert worst < 0.01
    # more quads than one call holds: in several calls, the same as numpy
    frame = views[1]
    many = np.concatenate([_true_corners(panda, panda.rig.left, T)] * 3)  # 18 quads
    many = many + rng.uniform(-1.0, 1.0, (len(many), 1, 2))
    right = _true_corners(panda, panda.rig.right, T) + rng.uniform(-1.0, 1.0, (6, 1, 2))
    assert len(many) + len(right) > CAPACITY
    c = refine_quads_in([frame.left, frame.right], [many, right], compiled=True)
    n = refine_quads_in([frame.left, frame.right], [many, right], compiled=False)
    for a, b in zip(c, n):
        assert a.ok.all() and b.ok.all()
        np.testing.assert_allclose(a.corners, b.corners, atol=0.01)
    # threads at once (a C call lets go of the interpreter lock): each its own buffer
    from concurrent.futures import ThreadPoolExecutor

    jobs = [([f.left, f.right], [many[: 2 + k % 5], right]) for k, f in enumerate(views * 6)]
    alone = [refine_quads_in(im, q, compiled=True) for im, q in jobs]
    with ThreadPoolExecutor(4) as pool:
        together = list(pool.map(lambda job: refine_quads_in(*job, compiled=True), jobs))
    for a, b in zip(alone, together):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x.corners, y.corners)


def test_the_tracked_pose_of_a_moving_target_matches_the_full_frame_one(panda):
    """A target moving at 50 mm/s, 30 Hz frames: the pose from the edge-fit tracking (and the
    shared detector call) against the pose from a whole-image detection of every frame, for
    0.8 s (then the tool's plate starts to cover a tag: both paths are off there, by 1-5 px on
    that tag's corner)."""
    from constrained_servo.world import MujocoWorld

    target = panda.target
    motion = parse_motion("line:-0.04,0.03,0.0", target.world_T_target)
    world = MujocoWorld(panda, target=target, motion=motion)
    world.reset(panda.q_start)
    fast = Measurement(panda, target_ids=target.ids, full_budget_s=np.inf)
    estimate = TargetEstimator(target, panda.rig)
    d_pos, d_ang, e_fast, e_full = [], [], [], []
    for _ in range(24):
        frame = world.render()
        fast(frame)
        assert fast.last_tags is not None
        p_fast = estimate(*fast.last_tags)
        p_full = estimate(detect_tags(frame.left), detect_tags(frame.right))
        assert p_fast.seen and p_full.seen
        A, B = p_fast.world_T_target, p_full.world_T_target
        truth = world.target_pose()
        d_pos.append(np.linalg.norm(A[:3, 3] - B[:3, 3]))
        cos = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2
        d_ang.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
        e_fast.append(np.linalg.norm(A[:3, 3] - truth[:3, 3]))
        e_full.append(np.linalg.norm(B[:3, 3] - truth[:3, 3]))
        world.advance(1.0 / 30.0)
    world.close()
    tracker = fast.target_tracker
    assert tracker is not None
    # the edge fit carried the target between the tool tracker's whole-image searches
    assert tracker.refined > 18 * 2 * len(target.ids)
    assert tracker.detections == 0
    # measured: within 0.047 mm and 0.033 deg of the full-frame pose; mean distance to the truth
    # 0.014 mm (tracked) and 0.024 mm (full frame)
    assert max(d_pos) < 1e-4 and max(d_ang) < 0.05
    assert np.mean(e_fast) < 1.5 * np.mean(e_full) + 2e-5


def test_a_hidden_target_is_lost_then_found_again(panda):
    from constrained_servo.world import MujocoWorld

    target = panda.target
    with_target = MujocoWorld(panda, target=target)
    without = MujocoWorld(panda)
    for w in (with_target, without):
        w.reset(panda.q_start)
    shown, hidden = with_target.render(), without.render()
    with_target.close()
    without.close()
    tracker = TargetTagTracker(target.ids, target.family, detect_budget_s=np.inf)
    left, right = tracker(shown.left, shown.right)  # nothing known: a whole-image detection
    assert set(left) == set(right) == set(target.ids)
    assert tracker.detections == 2
    left, right = tracker(shown.left, shown.right)  # tracked: no detector call
    assert set(left) == set(target.ids) and tracker.detections == 2
    assert tracker.refined == 2 * len(target.ids)
    left, right = tracker(hidden.left, hidden.right)  # gone: the edge fit and the window fail
    assert left == {} and right == {}
    assert tracker.detections == 4
    left, right = tracker(shown.left, shown.right)  # back: detected in the window
    assert set(left) == set(right) == set(target.ids)
    reference = {i: c for i, c in detect_tags(shown.left).items() if i in target.ids}
    for i in target.ids:
        np.testing.assert_allclose(left[i], reference[i], atol=0.3)  # window vs whole image
    # a budget of zero never detects: the lost target stays lost
    frugal = TargetTagTracker(target.ids, target.family, detect_budget_s=0.0)
    assert frugal(shown.left, shown.right) == ({}, {}) and frugal.detections == 0


def test_the_tools_tracker_windows_the_tools_tags_only(panda, views):
    """With ``window_ids`` the tool's tracker searches around the tool's tags alone, so the
    target's small tags elsewhere do not widen its window (they are the target tracker's)."""
    from constrained_servo.vision import TagTracker

    tool, frame = list(panda.tags.ids), views[0]
    narrow = TagTracker(ids=tool, window_ids=tool, full_every=0)
    wide = TagTracker(ids=tool, full_every=0)
    for tracker in (narrow, wide):
        first = tracker(frame.left)  # the whole image: every tag
        assert set(panda.target.ids) <= set(first) and set(tool) <= set(first)
    assert set(narrow(frame.left)) == set(tool)  # the window around the tool's tags
    assert set(panda.target.ids) <= set(wide(frame.left))  # a window spanning both
    assert narrow.full_searches == wide.full_searches == 1


def test_the_tools_whole_image_search_refines_a_targets_tags_by_the_edge_fit(panda, views):
    """With ``window_ids``, the tool tracker's whole-image search refines the tags outside
    them (a target's) by the edge fit at the found corners, not in a crop each: the tool's
    corners stay the library's, the target's come out closer to the truth."""
    from constrained_servo.vision import TagTracker
    from constrained_servo.vision.tags import detect_all

    tool, target = list(panda.tags.ids), panda.target
    split, library = [], []
    for frame in views:
        for cam, img in ((panda.rig.left, frame.left), (panda.rig.right, frame.right)):
            tracker = TagTracker(ids=tool, window_ids=tool, full_every=0)
            tags = tracker(img)  # the first frame: the whole image
            assert tracker.full_searches == 1
            reference = {d.id: d.corners for d in detect_all(img)}  # every tag in a crop
            for i in tool:
                np.testing.assert_allclose(tags[i], reference[i], atol=1e-9)
            truth = _true_corners(panda, cam, target.world_T_target)
            for j, i in enumerate(target.ids):
                split.append(np.linalg.norm(tags[i] - truth[j], axis=1))
                library.append(np.linalg.norm(reference[i] - truth[j], axis=1))
    # measured: median 0.038 px against the crops' 0.061 px (max 0.14 against 0.26 px)
    assert np.median(np.concatenate(split)) < 0.8 * np.median(np.concatenate(library))
    assert np.concatenate(split).max() < 0.3


def test_without_a_compiler_the_edge_fit_runs_in_numpy(panda, views, monkeypatch, tmp_path):
    """No C compiler and no library built before: the default path is numpy's (the same result
    as ``compiled=False``), ``compiled=True`` says what is missing. In a new thread: the
    compiled fits are kept per thread."""
    import threading

    from constrained_servo.exceptions import BackendNotInstalledError

    monkeypatch.setenv("CONSTRAINED_SERVO_CACHE", str(tmp_path))
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    frame = views[0]
    truth = _true_corners(panda, panda.rig.left, panda.target.world_T_target)
    pred = truth + 0.5
    out: dict[str, Any] = {}

    def run() -> None:
        out["prepared"] = prepare_refine()
        out["auto"] = refine_quads(frame.left, pred)
        out["numpy"] = refine_quads(frame.left, pred, compiled=False)
        with pytest.raises(BackendNotInstalledError, match="C compiler"):
            refine_quads(frame.left, pred, compiled=True)
        out["raised"] = True

    worker = threading.Thread(target=run)
    worker.start()
    worker.join()
    assert out["prepared"] is False and out["raised"]
    assert out["auto"].ok.all()
    np.testing.assert_array_equal(out["auto"].corners, out["numpy"].corners)
