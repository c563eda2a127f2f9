"""Perception: tag detection on synthetic warped tags, stereo features, fundamental matrix."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from conftest import no_gl, random_rig

from constrained_servo import (
    Camera,
    DegenerateRigError,
    InvalidInputError,
    NonFiniteError,
    ShapeError,
    UnknownNameError,
    fundamental_matrix,
    look_at,
)
from constrained_servo.vision import (
    FAMILIES,
    detect_tags,
    estimate_fundamental,
    estimate_fundamental_with_inliers,
    quad_centre,
    sampson_distances,
    stereo_features,
)
from constrained_servo.vision.synthetic import (
    homography,
    match_detections,
    render_textures,
    tag_texture,
)

CAMERA = Camera.from_fov(45.0, 640, 480, np.eye(4))


def tag_view(rng, camera=CAMERA, size=0.06, distance=(0.5, 0.9)):
    """Image corners (4, 2) [px] of a square tag of side ``size`` [m] in a random pose
    facing ``camera`` (tilted up to ~50 deg, any roll), via ``Camera.project``."""
    h = 0.5 * size
    square = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    while True:
        tilt = rng.normal(0.0, 0.45, 2)
        R = pin.exp3(np.array([tilt[0], tilt[1], 0.0])) @ pin.exp3(
            np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
        )
        z = rng.uniform(*distance)
        c = np.array([rng.uniform(-0.3, 0.3) * z, rng.uniform(-0.22, 0.22) * z, z])
        uv = camera.project(square @ R.T + c).pixels
        if camera.in_image(uv, 15.0).all():
            return uv


def render_tag(rng, tag_id=7, family="tag36h11", blur=0.7, noise=2.0, **kw):
    tex = tag_texture(family, tag_id)
    uv = tag_view(rng, **kw)
    img = render_textures(
        [(tex.image, homography(tex.corners, uv))],
        (640, 480),
        blur_sigma=blur,
        noise_sigma=noise,
        rng=rng,
    )
    return img, uv


# --- detect_tags ---------------------------------------------------------------------------


@pytest.mark.parametrize("blur,noise", [(0.0, 0.0), (0.7, 2.0), (1.2, 4.0)])
def test_detect_tags_corner_accuracy(blur, noise):
    rng = np.random.default_rng(3)
    errors, missed = [], 0
    for _ in range(25):
        img, uv = render_tag(rng, blur=blur, noise=noise)
        tags = detect_tags(img)
        if 7 not in tags:
            missed += 1
            continue
        assert set(tags) == {7}
        assert tags[7].shape == (4, 2) and tags[7].dtype == np.float64
        errors.append(np.linalg.norm(tags[7] - uv, axis=1))
    e = np.concatenate(errors)
    assert missed <= 2
    assert np.median(e) <= 0.3
    assert np.percentile(e, 95) <= 0.6


def test_detect_tags_no_bias_and_order():
    # Mean signed corner error is well below a pixel: a half-pixel convention slip
    # (AprilTag's quad fit uses half-integer pixel centres) would show as +-0.5.
    rng = np.random.default_rng(11)
    signed = []
    for _ in range(20):
        img, uv = render_tag(rng)
        tags = detect_tags(img)
        if 7 in tags:
            # OpenCV order: the corner matched to the texture's top-left comes first, and the
            # error per corner is small, so a rotated order would fail here.
            assert np.all(np.linalg.norm(tags[7] - uv, axis=1) < 1.0)
            signed.append(tags[7] - uv)
    mean = np.concatenate(signed).mean(axis=0)
    assert np.all(np.abs(mean) < 0.15), mean


def test_detect_tags_rgb_equals_grey_and_several_tags():
    rng = np.random.default_rng(5)
    textures, truth = [], {}
    for tag_id, centre in zip((0, 3, 12), ((150, 150), (450, 170), (300, 360))):
        tex = tag_texture("tag36h11", tag_id)
        a = rng.uniform(0, 2 * np.pi)
        r = 55.0
        uv = np.array(
            [
                [
                    centre[0] + r * np.cos(a + k * np.pi / 2),
                    centre[1] + r * np.sin(a + k * np.pi / 2),
                ]
                for k in range(4)
            ]
        )
        textures.append((tex.image, homography(tex.corners, uv)))
        truth[tag_id] = uv
    grey = render_textures(textures, (640, 480), blur_sigma=0.5, noise_sigma=1.0, rng=rng)
    rgb = np.repeat(grey[:, :, None], 3, axis=2)
    tags_g, tags_rgb = detect_tags(grey), detect_tags(rgb)
    assert set(tags_g) == set(truth) == set(tags_rgb)
    for i in truth:
        np.testing.assert_allclose(tags_rgb[i], tags_g[i])
        assert np.median(np.linalg.norm(tags_g[i] - truth[i], axis=1)) < 0.3


@pytest.mark.parametrize("family", ["tag25h9", "tag16h5", "tag36h10", "4x4_50", "6x6_250"])
def test_detect_tags_other_families(family):
    rng = np.random.default_rng(1)
    found = 0
    for _ in range(3):
        img, uv = render_tag(rng, tag_id=2, family=family, size=0.08)
        tags = detect_tags(img, family=family)
        if 2 in tags:
            found += 1
            assert np.median(np.linalg.norm(tags[2] - uv, axis=1)) < 0.5
    assert found >= 2


def test_detect_tags_empty_image_and_wrong_family():
    assert detect_tags(np.full((480, 640), 128, np.uint8)) == {}
    # A tag36h11 tag is not decoded as an ArUco 4x4 tag.
    img, _ = render_tag(np.random.default_rng(0))
    assert 7 not in detect_tags(img, family="4x4_50")


def test_detect_tags_bad_input():
    with pytest.raises(UnknownNameError, match="tag36h11"):
        detect_tags(np.zeros((48, 64), np.uint8), family="tag99h1")
    with pytest.raises(UnknownNameError, match="apriltag"):
        detect_tags(np.zeros((48, 64), np.uint8), refinement="magic")
    with pytest.raises(InvalidInputError, match="uint8"):
        detect_tags(np.zeros((48, 64), np.float32))
    with pytest.raises(ShapeError, match=r"\(H, W\)"):
        detect_tags(np.zeros((48, 64, 4), np.uint8))
    with pytest.raises(ShapeError):
        detect_tags(np.zeros((48,), np.uint8))
    with pytest.raises(InvalidInputError):
        detect_tags([[0, 1], [2, 3]])
    assert "tag36h11" in FAMILIES and "4x4_50" in FAMILIES


# --- stereo features -----------------------------------------------------------------------


def test_quad_centre_is_projected_centre():
    h = 0.05
    square = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    R = pin.exp3(np.array([0.7, -0.4, 0.3]))
    c = np.array([0.05, -0.02, 0.4])
    uv = CAMERA.project(square @ R.T + c).pixels
    centre = CAMERA.project(c).pixels[0]
    np.testing.assert_allclose(quad_centre(uv), centre, atol=1e-9)
    # The corner mean is biased under this strong perspective, so the test discriminates.
    assert np.linalg.norm(uv.mean(axis=0) - centre) > 0.5
    with pytest.raises(InvalidInputError, match="degenerate"):
        quad_centre([[0, 0], [1, 0], [2, 0], [3, 0]])


def test_stereo_features_layout_and_mask():
    quads = {i: np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float) + 20 * i for i in range(4)}
    left = {0: quads[0], 1: quads[1], 3: quads[3]}
    right = {0: quads[0] + [100, 1], 2: quads[2] + 100, 3: quads[3] + [100, 2]}
    f = stereo_features(left, right, [3, 0, 1, 2])
    assert f.s.shape == (16,) and f.valid.tolist() == [True, True, False, False]
    np.testing.assert_allclose(f.s[0:4], [65, 65, 165, 67])  # tag 3: (u_l, v_l, u_r, v_r)
    np.testing.assert_allclose(f.s[4:8], [5, 5, 105, 6])
    assert np.isnan(f.s[8:]).all()
    fc = stereo_features(left, right, [0, 1], point="corners")
    assert fc.s.shape == (32,) and fc.valid.tolist() == [True] * 4 + [False] * 4
    np.testing.assert_allclose(fc.s[:16].reshape(4, 4)[:, :2], quads[0])
    np.testing.assert_allclose(fc.s[:16].reshape(4, 4)[:, 2:], quads[0] + [100, 1])


def test_stereo_features_bad_input():
    q = {0: np.zeros((4, 2)) + [[0, 0], [1, 0], [1, 1], [0, 1]]}
    with pytest.raises(UnknownNameError, match="centre"):
        stereo_features(q, q, [0], point="middle")
    with pytest.raises(ShapeError):
        stereo_features(q, q, [])
    with pytest.raises(InvalidInputError, match="distinct"):
        stereo_features(q, q, [0, 0])
    with pytest.raises(ShapeError):
        stereo_features({0: np.zeros((3, 2))}, q, [0])
    # A degenerate quadrilateral is a failed detection: invalid, not an exception.
    flat = {0: np.array([[0, 0], [1, 0], [2, 0], [3, 0]], float)}
    assert stereo_features(flat, q, [0]).valid.tolist() == [False]


def test_stereo_features_from_rendered_stereo_pair():
    # Two synthetic cameras see a plate with three tags; features match Camera.project.
    rng = np.random.default_rng(8)
    target = np.array([0.0, 0.0, 0.8])
    left = Camera.from_fov(50.0, 640, 480, look_at([-0.1, -0.05, 0.0], target, [0, -1, 0]))
    right = Camera.from_fov(50.0, 640, 480, look_at([0.12, -0.03, 0.0], target, [0, -1, 0]))
    h = 0.03
    centres = {1: [-0.08, 0.0], 4: [0.08, 0.0], 9: [0.0, 0.07]}
    images, truth = [], {}
    for cam in (left, right):
        textures = []
        for tid, (x, y) in centres.items():
            tex = tag_texture("tag36h11", tid)
            corners = np.array(
                [[x - h, y - h, 0.8], [x + h, y - h, 0.8], [x + h, y + h, 0.8], [x - h, y + h, 0.8]]
            )
            uv = cam.project(corners).pixels
            textures.append((tex.image, homography(tex.corners, uv)))
            truth.setdefault(tid, []).append(cam.project([x, y, 0.8]).pixels[0])
        images.append(
            render_textures(textures, (640, 480), blur_sigma=0.6, noise_sigma=1.5, rng=rng)
        )
    f = stereo_features(detect_tags(images[0]), detect_tags(images[1]), [9, 1, 4, 42])
    assert f.valid.tolist() == [True, True, True, False]
    want = np.concatenate([np.concatenate(truth[t]) for t in (9, 1, 4)])
    err = np.abs(f.s[:12] - want)
    assert np.median(err) < 0.2 and np.max(err) < 0.6
    assert np.isnan(f.s[12:]).all()


# --- fundamental matrix --------------------------------------------------------------------


def correspondences(rng, n=50, outliers=10, noise=0.5):
    rig = random_rig(rng)
    P = rng.uniform(-0.25, 0.25, (n, 3))
    l0, r0 = rig.left.project(P).pixels, rig.right.project(P).pixels
    ul = l0 + rng.normal(0.0, noise, l0.shape)
    ur = r0 + rng.normal(0.0, noise, r0.shape)
    bad = rng.choice(n, outliers, replace=False)
    ur[bad] = rng.uniform([0, 0], [640, 480], (outliers, 2))
    is_out = np.zeros(n, bool)
    is_out[bad] = True
    return rig, ul, ur, l0, r0, is_out


@pytest.mark.parametrize("method", ["ransac", "lmeds", "magsac"])
@pytest.mark.parametrize("seed", range(4))
def test_estimate_fundamental_with_outliers(method, seed):
    rng = np.random.default_rng(100 + seed)
    rig, ul, ur, l0, r0, is_out = correspondences(rng)
    F_true = fundamental_matrix(rig.left, rig.right)
    est = estimate_fundamental_with_inliers(ul, ur, method=method)
    F = est.F
    assert F.shape == (3, 3)
    assert np.linalg.norm(F) == pytest.approx(1.0)
    assert np.linalg.matrix_rank(F, tol=1e-9) == 2
    assert F.flat[np.argmax(np.abs(F))] > 0
    assert min(np.linalg.norm(F - F_true), np.linalg.norm(F + F_true)) < 0.02
    # The noise-free correspondences lie within a fraction of the noise of F's epipolar
    # geometry (the noisy ones at about the 0.5 px noise).
    clean = np.sqrt(np.mean(sampson_distances(F, l0[~is_out], r0[~is_out]) ** 2))
    assert clean < 0.5
    assert est.sampson_rms_px < 0.8
    # Every gross outlier that is far from its true epipolar line is rejected.
    far = is_out & (np.abs(sampson_distances(F_true, ul, ur)) > 3.0)
    assert not np.any(est.inliers & far)
    assert est.inliers[~is_out].mean() > 0.8
    if method == "lmeds":  # deterministic, so the array-only entry point returns the same F
        np.testing.assert_array_equal(estimate_fundamental(ul, ur, method=method), F)


def test_estimate_fundamental_matches_opencv_transpose_noise_free():
    import cv2

    rng = np.random.default_rng(7)
    rig, _, _, l0, r0, _ = correspondences(rng, n=30, outliers=0)
    F = estimate_fundamental(l0, r0, method="8point")
    F_true = fundamental_matrix(rig.left, rig.right)
    assert min(np.linalg.norm(F - F_true), np.linalg.norm(F + F_true)) < 1e-6
    Fcv, _ = cv2.findFundamentalMat(l0, r0, cv2.FM_8POINT)
    Fcv = Fcv.T / np.linalg.norm(Fcv)
    assert min(np.linalg.norm(F - Fcv), np.linalg.norm(F + Fcv)) < 1e-6
    # Paper convention: x_l^T F x_r = 0.
    hl, hr = np.column_stack([l0, np.ones(30)]), np.column_stack([r0, np.ones(30)])
    assert np.max(np.abs(np.einsum("ni,ij,nj->n", hl, F, hr))) < 1e-6


@pytest.mark.parametrize("method", ["8point", "lmeds"])
def test_estimate_fundamental_from_exactly_eight_points(method):
    """Eight generic correspondences determine F: the minimum the issue names."""
    rng = np.random.default_rng(11)
    rig, _, _, l0, r0, _ = correspondences(rng, n=8, outliers=0)
    F = estimate_fundamental(l0, r0, method=method)
    F_true = fundamental_matrix(rig.left, rig.right)
    assert min(np.linalg.norm(F - F_true), np.linalg.norm(F + F_true)) < 1e-6
    noisy = estimate_fundamental(l0 + rng.normal(0, 0.3, l0.shape), r0, method=method)
    assert 1e-6 < min(np.linalg.norm(noisy - F_true), np.linalg.norm(noisy + F_true)) < 0.5


def test_sampson_refinement_reduces_error():
    from constrained_servo.vision import refine_fundamental

    rng = np.random.default_rng(9)
    rig, ul, ur, _, _, _ = correspondences(rng, n=40, outliers=0, noise=1.0)
    F0 = estimate_fundamental_with_inliers(ul, ur, method="8point", refine=False).F
    F1 = refine_fundamental(F0, ul, ur)
    rms = lambda F: np.sqrt(np.mean(sampson_distances(F, ul, ur) ** 2))  # noqa: E731
    assert rms(F1) < rms(F0)
    assert np.linalg.matrix_rank(F1, tol=1e-9) == 2


def test_estimate_fundamental_bad_input():
    rng = np.random.default_rng(0)
    _, ul, ur, _, _, _ = correspondences(rng, n=12, outliers=0)
    with pytest.raises(InvalidInputError, match="at least 8"):
        estimate_fundamental(ul[:7], ur[:7])
    with pytest.raises(ShapeError, match="same shape"):
        estimate_fundamental(ul, ur[:10])
    with pytest.raises(ShapeError):
        estimate_fundamental(ul[:, :1], ur[:, :1])
    bad = ul.copy()
    bad[3, 1] = np.nan
    with pytest.raises(NonFiniteError):
        estimate_fundamental(bad, ur)
    with pytest.raises(UnknownNameError, match="ransac"):
        estimate_fundamental(ul, ur, method="sgd")
    with pytest.raises(InvalidInputError):
        estimate_fundamental(ul, ur, threshold_px=0.0)
    # Degenerate: every correspondence the same pair of pixels.
    with pytest.raises(DegenerateRigError):
        estimate_fundamental(np.full((10, 2), 100.0), np.full((10, 2), 200.0))
    # Degenerate: noise-free coplanar points (a homography does not fix F).
    rig = random_rig(rng)
    P = np.column_stack([rng.uniform(-0.2, 0.2, (20, 2)), np.zeros(20)])
    with pytest.raises(DegenerateRigError):
        estimate_fundamental(rig.left.project(P).pixels, rig.right.project(P).pixels)


def test_detect_tags_on_rendered_world_frames():
    """Tag centres detected in MuJoCo frames land on Camera.project of the control points."""
    world_mod = pytest.importorskip("constrained_servo.world")
    from constrained_servo import load_robot
    from constrained_servo.exceptions import RenderError

    setup = load_robot("panda")
    try:
        world = world_mod.MujocoWorld(setup, options=world_mod.WorldOptions(noise_std=2.0))
    except RenderError as e:  # only when no offscreen GL at all
        no_gl(e)
    errors = []
    for q in (setup.q_start, setup.q_goal):
        world.reset(q)
        frame = world.render()
        f = stereo_features(detect_tags(frame.left), detect_tags(frame.right), list(setup.tags.ids))
        assert f.valid.all()
        errors.append(np.abs(f.s - setup.rig.features(world.points_world())))
    e = np.concatenate(errors)
    assert np.median(e) <= 0.3 and e.max() < 0.6


# --- the AprilTag library backend -----------------------------------------------------------


@pytest.mark.parametrize("blur,noise", [(0.0, 0.0), (0.7, 2.0)])
def test_apriltag_library_backend_matches_opencv_order_and_accuracy(blur, noise):
    """Same corners, order and pixel convention as the OpenCV backend, at least as accurate."""
    pytest.importorskip("pupil_apriltags")
    rng = np.random.default_rng(8)
    errors, signed = [], []
    for _ in range(25):
        img, uv = render_tag(rng, blur=blur, noise=noise)
        lib = detect_tags(img, backend="apriltag")
        if 7 not in lib:
            continue
        assert set(lib) == {7} and lib[7].shape == (4, 2)
        d = lib[7] - uv
        # The order is OpenCV's: every other cyclic or mirrored order is much further off.
        orders = [np.roll(uv, k, axis=0) for k in range(1, 4)] + [
            np.roll(uv[::-1], k, axis=0) for k in range(4)
        ]
        assert all(np.abs(lib[7] - o).max() > 5 * np.abs(d).max() for o in orders)
        # Below 20 px across (here a tag seen almost edge-on, 16 px across, that quad
        # decimation 1 finds and 2 missed) the corners are not held to a pixel.
        diag1, diag2 = uv[2] - uv[0], uv[3] - uv[1]
        area = 0.5 * abs(diag1[0] * diag2[1] - diag1[1] * diag2[0])
        if area / np.linalg.norm(uv - np.roll(uv, 1, axis=0), axis=1).max() >= 20.0:
            assert np.all(np.linalg.norm(d, axis=1) < 1.0)
        errors.append(np.linalg.norm(d, axis=1))
        signed.append(d)
    assert len(errors) >= 22
    assert np.median(np.concatenate(errors)) <= 0.3
    assert np.all(np.abs(np.concatenate(signed).mean(axis=0)) < 0.15)  # no half-pixel slip


def test_apriltag_library_backend_bad_input():
    pytest.importorskip("pupil_apriltags")
    img = np.zeros((64, 64), np.uint8)
    with pytest.raises(ValueError, match="valid choices: tag36h11"):
        detect_tags(img, family="4x4_50", backend="apriltag")
    with pytest.raises(ValueError, match="valid choices: opencv, apriltag"):
        detect_tags(img, backend="zbar")
    assert detect_tags(img, backend="apriltag") == {}


def test_apriltag_library_backend_on_rendered_world_frames():
    pytest.importorskip("pupil_apriltags")
    world_mod = pytest.importorskip("constrained_servo.world")
    from constrained_servo import load_robot
    from constrained_servo.exceptions import RenderError

    setup = load_robot("panda")
    try:
        world = world_mod.MujocoWorld(setup, options=world_mod.WorldOptions(noise_std=2.0))
    except RenderError as e:
        no_gl(e)
    errors = []
    for q in (setup.q_start, setup.q_goal):
        world.reset(q)
        frame = world.render()
        tl = detect_tags(frame.left, backend="apriltag")
        tr = detect_tags(frame.right, backend="apriltag")
        f = stereo_features(tl, tr, list(setup.tags.ids))
        assert f.valid.all()
        errors.append(np.abs(f.s - setup.rig.features(world.points_world())))
    world.close()
    e = np.concatenate(errors)
    assert np.median(e) <= 0.2 and e.max() < 0.5


# --- detect_all: every detection, duplicates included ------------------------------------

#: Ids of the photograph-like scenes: 0 three times, 7 twice, the rest once.
SCENE_IDS = [0, 0, 0, 5, 7, 7, 11, 12, 13, 14]


def _match(detections, truth, tol_px=3.0):
    """Detections matched to true tags (same id, centres within tol_px): (pairs, unmatched)."""
    res = match_detections(detections, truth, tol_px)
    return res.pairs, res.false


@pytest.mark.parametrize("seed", range(6))
def test_detect_all_finds_every_tag_of_a_photograph_like_scene(seed):
    """Projective tags of 24-70 px, defocus, noise, uneven light, JPEG: every tag is found,
    duplicates included, nothing else, corners within 0.5 px (median within 0.15 px)."""
    from constrained_servo.vision import TagDetection, detect_all
    from constrained_servo.vision.synthetic import photo_scene

    scene = photo_scene(np.random.default_rng(seed), SCENE_IDS)
    found = detect_all(scene.image)
    assert all(isinstance(d, TagDetection) for d in found)
    pairs, false = _match(found, scene.tags)
    assert false == [] and len(pairs) == len(SCENE_IDS)
    err = np.concatenate([np.linalg.norm(d.corners - uv, axis=1) for d, uv in pairs])
    assert np.median(err) <= 0.15 and err.max() <= 0.5
    for d, _uv in pairs:
        assert d.corners.shape == (4, 2) and d.center.shape == (2,)
        np.testing.assert_allclose(d.center, quad_centre(d.corners), atol=0.05)
        assert d.decision_margin >= 20.0 and d.hamming in (0, 1, 2)  # bits corrected


@pytest.mark.parametrize("seed", range(3))
def test_refinement_after_the_search_equals_the_librarys_refinement_in_it(seed):
    """The default search (refine_after_search) finds the quads unrefined and refines each in a
    crop: the same tags, corners within 0.05 px of the library's refinement on the whole image
    (measured: 0.006 px at most on these scenes), moved from the unrefined fit."""
    from constrained_servo.vision import FULL_SEARCH, detect_all
    from constrained_servo.vision.synthetic import photo_scene

    assert FULL_SEARCH.refine_edges and FULL_SEARCH.refine_after_search
    scene = photo_scene(np.random.default_rng(seed), SCENE_IDS)
    after = detect_all(scene.image)
    inside = detect_all(scene.image, settings=FULL_SEARCH._replace(refine_after_search=False))
    plain = detect_all(scene.image, settings=FULL_SEARCH._replace(refine_edges=False))
    assert len(after) == len(inside) == len(plain) == len(SCENE_IDS)
    moved = []
    for d in inside:
        twin = min(after, key=lambda a: float(np.linalg.norm(a.center - d.center)))
        assert twin.id == d.id
        np.testing.assert_allclose(twin.corners, d.corners, atol=0.05)
        fit = min(plain, key=lambda a: float(np.linalg.norm(a.center - d.center)))
        moved.append(np.linalg.norm(twin.corners - fit.corners, axis=1).max())
    assert 0.01 < max(moved) <= 0.82  # refined, by a sub-pixel move


def test_refine_found_keeps_what_it_cannot_refine():
    """A detection whose refined crop moves a corner by more than REFINE_MAX_MOVE_PX, or holds
    no tag of its id, is returned as given; the others are refined, in the given order."""
    from constrained_servo.vision import FULL_SEARCH, TagDetection, detect_all
    from constrained_servo.vision.synthetic import photo_scene
    from constrained_servo.vision.tags import REFINE_MAX_MOVE_PX, as_grey_image, refine_found

    scene = photo_scene(np.random.default_rng(1), SCENE_IDS)
    grey = as_grey_image(scene.image)
    plain = detect_all(grey, settings=FULL_SEARCH._replace(refine_edges=False))
    off = plain[0]._replace(corners=plain[0].corners + [2.0, 1.0])  # 2.2 px from its tag
    alien = plain[1]._replace(id=99)  # no tag 99 in the crop
    given = [off, alien, *plain[2:]]
    out = refine_found(grey, given)
    assert [d.id for d in out] == [d.id for d in given]
    assert out[0] is off and out[1] is alien
    assert REFINE_MAX_MOVE_PX < 2.2
    for d, g in zip(out[2:], given[2:]):
        assert isinstance(d, TagDetection) and d is not g
        assert 0.0 < np.linalg.norm(d.corners - g.corners, axis=1).max() <= REFINE_MAX_MOVE_PX
    assert refine_found(grey, []) == []


def test_detect_tags_leaves_out_ids_seen_twice_and_warns_once():
    from constrained_servo.exceptions import TagDetectionWarning
    from constrained_servo.vision import DetectionLog, detect_all
    from constrained_servo.vision.synthetic import photo_scene

    scene = photo_scene(np.random.default_rng(0), SCENE_IDS)
    assert sorted(d.id for d in detect_all(scene.image)) == sorted(SCENE_IDS)
    log = DetectionLog()
    with pytest.warns(TagDetectionWarning) as rec:
        tags = detect_tags(scene.image, log=log)
    assert set(tags) == {5, 11, 12, 13, 14}
    assert log.ambiguous == {0, 7} and log.weak == frozenset()
    assert sorted(str(w.message).split()[2] for w in rec) == ["0", "7"]
    assert all("more than once" in str(w.message) for w in rec)
    for i, uv in scene.tags:
        if i in tags:
            assert np.linalg.norm(tags[i] - uv, axis=1).max() < 0.5
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the same run (log): no second warning
        assert set(detect_tags(scene.image, log=log)) == set(tags)
    log.reset()
    with pytest.warns(TagDetectionWarning):
        detect_tags(scene.image, log=log)


def test_detect_all_opencv_backend_reports_duplicates_without_quality():
    from constrained_servo.vision import detect_all
    from constrained_servo.vision.synthetic import photo_scene

    rng = np.random.default_rng(2)  # a seed where OpenCV finds every tag
    scene = photo_scene(rng, SCENE_IDS)
    found = detect_all(scene.image, backend="opencv")
    pairs, false = _match(found, scene.tags)
    assert false == [] and len(pairs) == len(SCENE_IDS)
    assert all(d.decision_margin is None and d.hamming is None for d in found)
    assert set(detect_tags(scene.image, backend="opencv")) == {5, 11, 12, 13, 14}


def test_weak_detections_are_left_out_and_do_not_make_an_id_ambiguous():
    from constrained_servo.vision import TagDetection
    from constrained_servo.vision.tags import min_margin, select_unique

    sq = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    t = min_margin("tag36h11")
    dets = [
        TagDetection(1, sq, sq.mean(0), t + 30.0, 0),
        TagDetection(1, sq + 50, sq.mean(0) + 50, t - 5.0, 2),  # a weak second copy
        TagDetection(2, sq + 90, sq.mean(0) + 90, t - 0.1, 1),  # weak, alone
        TagDetection(3, sq + 130, sq.mean(0) + 130, None, None),
    ]  # OpenCV: no margin
    sel = select_unique(dets, t)
    assert set(sel.tags) == {1, 3} and sel.ambiguous == frozenset() and sel.weak == {2}
    np.testing.assert_array_equal(sel.tags[1], sq)
    assert min_margin("tag16h5") > min_margin("tag36h11")


def test_default_backend_by_family():
    from constrained_servo.vision import default_backend, detect_all

    assert default_backend("tag36h11") == "apriltag" and default_backend("tag16h5") == "apriltag"
    assert default_backend("4x4_50") == "opencv" and default_backend("tag36h10") == "opencv"
    with pytest.raises(UnknownNameError, match="valid choices: opencv, apriltag"):
        detect_all(np.zeros((64, 64), np.uint8), backend="zbar")
    assert detect_all(np.full((64, 64), 128, np.uint8)) == []
