"""TagTracker: the detector's corners, found in a window around the last frame's tags."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import no_gl

from constrained_servo import load_robot
from constrained_servo.vision import TagTracker, detect_tags

BACKENDS = ["opencv"] + (
    ["apriltag"] if __import__("importlib").util.find_spec("pupil_apriltags") else []
)


@pytest.fixture(scope="module")
def views():
    """Left images of the Panda moving from its start toward its goal (20 frames), with the
    true tag corners (``Camera.project`` of the plate's corners)."""
    from constrained_servo.exceptions import RenderError
    from constrained_servo.world import MujocoWorld
    from constrained_servo.world.plate import tag_corners

    setup = load_robot("panda")
    try:
        world = MujocoWorld(setup)
    except RenderError as e:
        no_gl(e)
    out = []
    for a in np.linspace(0.0, 0.3, 20):
        world.reset((1 - a) * setup.q_start + a * setup.q_goal)
        T = world.tool_pose()
        truth = {
            i: setup.rig.left.project(c @ T.rotation.T + T.translation).pixels
            for i, c in tag_corners(setup).items()
        }
        out.append((world.render().left, truth))
    world.close()
    return out


@pytest.fixture(scope="module")
def frames(views):
    return [img for img, _ in views]


@pytest.mark.parametrize("backend", BACKENDS)
def test_tracked_corners_are_as_accurate_as_a_full_search(views, backend):
    tracker = TagTracker(backend=backend, full_every=0)
    err_tracked, err_full = [], []
    for img, truth in views:
        tracked, full = tracker(img), detect_tags(img, backend=backend)
        assert set(tracked) == set(full) == {0, 1, 2, 3}
        for i in full:
            if backend == "opencv":  # the coarse pass finds the same quads: the same corners
                np.testing.assert_allclose(tracked[i], full[i], atol=1e-9)
            err_tracked.append(np.linalg.norm(tracked[i] - truth[i], axis=1))
            err_full.append(np.linalg.norm(full[i] - truth[i], axis=1))
    med_t, med_f = np.median(err_tracked), np.median(err_full)
    assert med_t < 0.2 and abs(med_t - med_f) < 0.01  # tracking changes the time, not the error
    assert tracker.full_searches == 1  # only the first frame was searched whole


def test_lost_tag_and_jump_fall_back_to_a_full_search(frames):
    tracker = TagTracker(full_every=0)
    tracker(frames[0])
    covered = frames[1].copy()
    c = detect_tags(frames[1])[2]
    x0, y0 = np.floor(c.min(axis=0)).astype(int) - 5
    x1, y1 = np.ceil(c.max(axis=0)).astype(int) + 5
    covered[y0:y1, x0:x1] = 255
    assert set(tracker(covered)) == {0, 1, 3} and tracker.full_searches == 2
    # the whole scene shifted by 200 px: out of the window, found again by a full search
    shifted = np.full_like(frames[2], 128)
    shifted[:, 200:] = frames[2][:, :-200]
    got = tracker(shifted)
    ref = detect_tags(shifted)
    assert set(got) == set(ref) and tracker.full_searches == 3
    periodic = TagTracker(full_every=5)
    for img in frames[:10]:
        periodic(img)
    assert periodic.full_searches == 3  # frames 1, 5 and 10


def test_bad_options():
    with pytest.raises(ValueError, match="margin_px"):
        TagTracker(margin_px=-1.0)


def _cover(img, corners, value=255, pad=5):
    """``img`` with the bounding boxes of ``corners`` (a list of (4, 2)) painted over."""
    out = img.copy()
    for c in corners:
        x0, y0 = np.floor(c.min(axis=0)).astype(int) - pad
        x1, y1 = np.ceil(c.max(axis=0)).astype(int) + pad
        out[y0:y1, x0:x1] = value
    return out


@pytest.mark.parametrize("budget", [0.0, 0.01])
def test_tags_found_again_on_the_frame_an_occlusion_ends(views, budget):
    """Two of four tags hidden for five frames come back on the first frame they show, with
    their true corners, whatever the budget of full searches (the window keeps their place)."""
    tracker = TagTracker(ids=[0, 1, 2, 3], full_every=0, full_budget_s=budget)
    assert set(tracker(views[0][0])) == {0, 1, 2, 3}
    for img, truth in views[1:6]:
        assert set(tracker(_cover(img, [truth[1], truth[2]]))) == {0, 3}
    img, truth = views[6]
    back = tracker(img)
    assert set(back) == {0, 1, 2, 3}
    for i in (1, 2):
        assert np.linalg.norm(back[i] - truth[i], axis=1).max() < 0.5
    if budget == 0.0:
        assert tracker.full_searches == 1  # found in the window, not by a full search


def _moved(img, corners, shift):
    """``img`` with the tag of ``corners`` cut out and pasted ``shift`` (dx, dy) [px] away."""
    x0, y0 = np.floor(corners.min(axis=0)).astype(int) - 6
    x1, y1 = np.ceil(corners.max(axis=0)).astype(int) + 6
    out = img.copy()
    patch = img[y0:y1, x0:x1].copy()
    out[y0:y1, x0:x1] = 128
    dx, dy = shift
    out[y0 + dy : y1 + dy, x0 + dx : x1 + dx] = patch
    return out


def test_an_expected_id_absent_from_the_window_is_searched_for_everywhere(views):
    img0, _ = views[0]
    img1, truth1 = views[1]
    moved = _moved(img1, truth1[2], (-200, 120))  # out of the window of the last frame
    want = truth1[2] + [-200, 120]
    eager = TagTracker(ids=[0, 1, 2, 3], full_every=0, full_budget_s=np.inf)
    eager(img0)
    got = eager(moved)
    assert set(got) == {0, 1, 2, 3} and eager.full_searches == 2
    assert np.linalg.norm(got[2] - want, axis=1).max() < 0.5
    # Without budget the window's three tags are all there is; the next frame's window then
    # still holds tag 2's last place only, and the periodic search finds it.
    frugal = TagTracker(ids=[0, 1, 2, 3], full_every=3, full_budget_s=0.0)
    frugal(img0)
    assert set(frugal(moved)) == {0, 1, 3} and frugal.full_searches == 1
    assert set(frugal(moved)) == {0, 1, 2, 3} and frugal.full_searches == 2  # frame 3


def test_a_tag_shown_twice_is_left_out_with_one_warning_per_run(views):
    import warnings

    from constrained_servo.exceptions import TagDetectionWarning

    img0, truth0 = views[0]
    # a copy of tag 1 far from the plate: the window of later frames does not see it
    x0, y0 = np.floor(truth0[1].min(axis=0)).astype(int) - 6
    x1, y1 = np.ceil(truth0[1].max(axis=0)).astype(int) + 6
    twice = img0.copy()
    twice[20 : 20 + y1 - y0, 20 : 20 + x1 - x0] = img0[y0:y1, x0:x1]
    tracker = TagTracker(ids=[0, 1, 2, 3], full_every=0, full_budget_s=0.0)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        results = [(set(tracker(twice)), tracker.ambiguous_ids) for _ in range(4)]
    assert results == [({0, 2, 3}, {1})] * 4
    ours = [w for w in rec if issubclass(w.category, TagDetectionWarning)]
    assert len(ours) == 1 and "tag id 1 is seen more than once" in str(ours[0].message)
    assert tracker.full_searches == 1  # frames 2-4 were windowed, and still left tag 1 out
    tracker.reset()
    with pytest.warns(TagDetectionWarning, match="tag id 1"):
        tracker(twice)  # a new run warns again
    assert set(tracker(img0)) == {0, 2, 3}  # the copy is out of view, but the window cannot know


def test_tracked_settings_coarse_for_large_tags_then_finer():
    from constrained_servo.vision import FULL_SEARCH
    from constrained_servo.vision.tags import tracked_settings

    assert [s.quad_decimate for s in tracked_settings(60.0)] == [3.0, 2.0, 1.0]
    assert [s.quad_decimate for s in tracked_settings(31.0)] == [2.0, 1.0]
    assert tracked_settings(12.0) == (FULL_SEARCH,)
    assert all(s.refine_edges for s in tracked_settings(60.0))
