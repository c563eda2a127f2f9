"""Tag detection on real photographs: the AprilTag library's regression photographs.

Three 799x533 JPEGs of tag36h11 cubes (47 tags, all of id 0; NASA Kennedy via Flickr, CC BY-SA
2.0) with the library's reference corners beside them (``NAME.txt``: its own output at
quad_decimate 1 without edge refinement). They are not part of the repository: the tests read
them from ``../shared/data/apriltag-photos/`` beside the clone (where CI has them) or from the
folder named by ``CONSTRAINED_SERVO_APRILTAG_PHOTOS``, and skip, saying why, when neither exists
(they fail instead when ``CONSTRAINED_SERVO_REQUIRE_PHOTOS`` is set).
"""

from __future__ import annotations

import itertools
import os
import re
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from constrained_servo.exceptions import TagDetectionWarning
from constrained_servo.vision import DetectionLog, TagTracker, detect_all, detect_tags

#: Folder of the photographs, when not beside the clone.
PHOTOS_ENV = "CONSTRAINED_SERVO_APRILTAG_PHOTOS"
#: Set (to anything) to fail rather than skip when the photographs are missing.
REQUIRE_ENV = "CONSTRAINED_SERVO_REQUIRE_PHOTOS"
#: Tags in the three photographs' reference files.
TAGS = 47
#: Every assignment of a detection's four corners to a reference tag's.
_PERMUTATIONS = np.array(list(itertools.permutations(range(4))))


def photos_folder() -> Path:
    """The photographs' folder: ``$CONSTRAINED_SERVO_APRILTAG_PHOTOS``, else
    ``shared/data/apriltag-photos`` beside the repository's root."""
    named = os.environ.get(PHOTOS_ENV)
    if named:
        return Path(named)
    return Path(__file__).resolve().parents[2].parent / "shared" / "data" / "apriltag-photos"


def read_reference(path: Path) -> list[tuple[int, np.ndarray]]:
    """(id, (4, 2) corners [px]) per line ``id, (x0 y0), ..., (x3 y3)``, moved to pixel centres
    at integers (the library's are at half-integers); the corners keep the library's order."""
    out = []
    for line in path.read_text().splitlines():
        nums = re.findall(r"-?\d+(?:\.\d+)?", line)
        if len(nums) == 9:
            out.append((int(nums[0]), np.array(nums[1:], float).reshape(4, 2) - 0.5))
    return out


def corner_distances(corners: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(4,) distances [px] between two quads compared as sets of points: under the assignment of
    corners to reference corners whose largest distance is smallest."""
    d = np.linalg.norm(corners[:, None, :] - reference[None, :, :], axis=2)
    costs = d[np.arange(4), _PERMUTATIONS]
    return costs[costs.max(axis=1).argmin()]


@pytest.fixture(scope="module")
def photos() -> list[tuple[str, np.ndarray, list[tuple[int, np.ndarray]]]]:
    """(name, grey image, reference tags) of each photograph."""
    folder = photos_folder()
    if not folder.is_dir():
        msg = (
            f"the AprilTag library's regression photographs are not at {folder} (set {PHOTOS_ENV}"
            " to their folder: JPEGs with the library's reference files NAME.txt beside them)"
        )
        if os.environ.get(REQUIRE_ENV):
            pytest.fail(msg + f" (required: {REQUIRE_ENV} is set)")
        pytest.skip(msg)
    out = []
    for jpg in sorted(folder.glob("*.jpg")):
        ref = jpg.with_suffix(".txt")
        if ref.exists():
            image = cv2.imread(str(jpg), cv2.IMREAD_GRAYSCALE)
            assert image is not None, f"{jpg} does not read as an image"
            out.append((jpg.name, image, read_reference(ref)))
    count = sum(len(r) for _, _, r in out)
    assert count == TAGS, f"{folder}: {len(out)} photographs with {count} reference tags, not 47"
    return out


def test_detect_all_finds_the_photographs_tags_and_nothing_else(photos):
    """Default settings: at least 46 of the 47 tags, every detection within 2 px of a reference
    tag of its id (each reference tag matched once), median corner distance within 0.5 px."""
    found, far, distances = 0, [], []
    for name, image, reference in photos:
        used: set[int] = set()
        for det in detect_all(image):
            near = [
                (float(corner_distances(det.corners, uv).max()), k)
                for k, (i, uv) in enumerate(reference)
                if i == det.id and k not in used
            ]
            worst, k = min(near, default=(np.inf, -1))
            if worst > 2.0:
                far.append((name, det.id, det.center.round(1).tolist(), round(worst, 2)))
                continue
            used.add(k)
            distances.append(corner_distances(det.corners, reference[k][1]))
        found += len(used)
    assert far == [], f"detections farther than 2 px from every reference tag: {far}"
    assert found >= 46, f"{found} of {TAGS} tags found"
    median = float(np.median(np.concatenate(distances)))
    assert median <= 0.5, f"median corner distance {median:.3f} px"


def test_detect_tags_returns_no_id_seen_47_times(photos):
    """Every tag carries id 0: the per-id view cannot say which one is the control point, so
    it returns none of them, says so once per run, and keeps the id as ambiguous."""
    log = DetectionLog()
    for k, (name, image, _) in enumerate(photos):
        assert sum(d.id == 0 for d in detect_all(image)) >= 2, name
        with warnings.catch_warnings(record=True) as rec:
            warnings.simplefilter("always")
            tags = detect_tags(image, log=log)
        assert 0 not in tags, f"{name}: detect_tags returned one of the id-0 tags"
        assert log.ambiguous == {0}, name
        said = [w for w in rec if issubclass(w.category, TagDetectionWarning)]
        assert len(said) == (1 if k == 0 else 0), name  # once per id and run
        if said:
            assert "tag id 0" in str(said[0].message) and "more than once" in str(said[0].message)


def test_tracker_returns_no_id_seen_47_times(photos):
    """The tracker on a photograph, whole image then window: id 0 never comes out."""
    _, image, _ = max(photos, key=lambda p: len(p[2]))
    tracker = TagTracker()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TagDetectionWarning)
        for _ in range(3):
            assert 0 not in tracker(image)
            assert tracker.ambiguous_ids == {0}
