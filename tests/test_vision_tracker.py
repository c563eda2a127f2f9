"""TagTracker: the detector's corners, found in a window around the last frame's tags."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import no_gl

from constrained_servo import load_robot
from constrained_servo.vision import TagTracker, detect_tags

BACKENDS = ["opencv"] + (["apriltag"] if __import__("importlib").util.find_spec("pupil_apriltags") else [])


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
        truth = {i: setup.rig.left.project(c @ T.rotation.T + T.translation).pixels
                 for i, c in tag_corners(setup).items()}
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
