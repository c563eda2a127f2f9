"""Lens distortion end to end in the MuJoCo world: render, calibrate, servo."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import no_gl

from constrained_servo import StereoRig, load_robot, make_controller
from constrained_servo.exceptions import RenderError

pytest.importorskip("constrained_servo.world")

LEFT = (-0.25, 0.08, 1e-3, -1e-3, 0.0)
RIGHT = (0.15, -0.05, -5e-4, 5e-4, 0.0)


@pytest.fixture(scope="module")
def panda():
    return load_robot("panda")


@pytest.fixture(scope="module")
def lens_setup(panda):
    rig = StereoRig(panda.rig.left.with_distortion(LEFT), panda.rig.right.with_distortion(RIGHT))
    return dataclasses.replace(panda, rig=rig)


def _world(setup):
    from constrained_servo.world import MujocoWorld

    try:
        return MujocoWorld(setup)
    except RenderError as e:
        no_gl(e)


def test_lens_remap_maps_rays_where_project_puts_them(lens_setup):
    from constrained_servo.world.lens import lens_remap

    cam = lens_setup.rig.left
    lens = lens_remap(cam)
    assert lens_remap(cam.pinhole()) is None
    r = lens.render_camera
    assert not r.has_distortion and r.width > cam.width and r.height > cam.height
    # A ray: its distorted pixel (project) maps to its pinhole pixel in the padded render.
    rng = np.random.default_rng(0)
    pts = cam.center + (rng.uniform(-0.3, 0.3, (40, 3)) * [1, 0.75, 0] + [0, 0, 1]) @ cam.rotation.T
    uv = cam.project(pts).pixels
    inside = cam.in_image(uv, 1.0)
    uv, pts = uv[inside], pts[inside]
    iu, iv = np.floor(uv).astype(int), np.floor(uv).astype(int)
    fu, fv = uv[:, 0] - iu[:, 0], uv[:, 1] - iv[:, 1]

    def interp(m):
        a, b = m[iv[:, 1], iu[:, 0]], m[iv[:, 1], iu[:, 0] + 1]
        c, d = m[iv[:, 1] + 1, iu[:, 0]], m[iv[:, 1] + 1, iu[:, 0] + 1]
        return (1 - fv) * ((1 - fu) * a + fu * b) + fv * ((1 - fu) * c + fu * d)

    src = np.column_stack([interp(lens.map_x), interp(lens.map_y)])
    np.testing.assert_allclose(src, r.project(pts).pixels, atol=0.02)


def test_rendered_through_the_lens_and_undistorted(lens_setup):
    """Detected tag centres: distorted where project() says; undistorted, the pinhole ones."""
    from constrained_servo.loops.image_loop import Measurement

    world = _world(lens_setup)
    try:
        world.reset(lens_setup.q_goal)  # the plate off the image centre
        frame = world.render()
        pts = world.points_world()
    finally:
        world.close()
    rig = lens_setup.rig
    s, valid = Measurement(lens_setup)(frame)
    raw, _ = Measurement(lens_setup, undistort=False)(frame)
    assert valid.all()
    pinhole = rig.features(pts)
    distorted = np.concatenate(
        [rig.left.project(pts).pixels, rig.right.project(pts).pixels], axis=1
    ).reshape(-1)
    assert np.abs(pinhole - distorted).max() > 2.0  # the lens matters here
    assert np.abs(s - pinhole).max() < 0.4  # detector accuracy (~0.2 px on pinhole renders)
    assert np.abs(raw - distorted).max() < 0.4


def test_calibration_recovers_the_lens(lens_setup):
    from constrained_servo.setup.calibration import run_calibration

    try:
        report = run_calibration(lens_setup, views=10, seed=3)
    except RenderError as e:
        no_gl(e)
    cal = report.calibration
    for est, true in ((cal.left, lens_setup.rig.left), (cal.right, lens_setup.rig.right)):
        assert abs(est.distortion[0] - true.distortion[0]) < 0.03  # k1
    for name in ("left", "right"):
        e = report.errors[name]
        assert e.focal_pct < 0.5 and e.position_mm < 3.0 and e.rotation_deg < 0.3
    assert report.epipolar_rms_true_px < 0.2  # the rendering's lens is the model's
    fixed = run_calibration(lens_setup, views=10, seed=3, fix_distortion=True)
    assert max(fixed.errors[n].position_mm for n in ("left", "right")) > 3 * max(
        report.errors[n].position_mm for n in ("left", "right")
    )


class _ModelGoal:
    """The goal features from the model (pinhole projection of the goal points)."""

    def __init__(self, inner, world):
        self.inner, self.world, self.first = inner, world, True

    def reset(self):
        self.inner.reset()

    def __call__(self, frame):
        s, valid = self.inner(frame)
        if self.first:
            self.first = False
            return self.world.rig.features(self.world.points_world()), np.ones(len(valid), bool)
        return s, valid


def test_image_loop_through_the_lens(lens_setup):
    """A model goal: undistorted features converge as on a pinhole; raw ones stop mm away."""
    from constrained_servo.loops.image_loop import Measurement, simulate_images

    errors = {}
    for undistort in (True, False):
        world = _world(lens_setup)
        try:
            c = make_controller(lens_setup, "constrained", gain=3.0, dt=0.004)
            measure = _ModelGoal(Measurement(lens_setup, undistort=undistort), world)
            tr = simulate_images(lens_setup, c, world, 500, measure=measure)
        finally:
            world.close()
        errors[undistort] = tr.final_error_3d_m
    assert errors[True] < 1e-3  # as the pinhole world (test_image_loop: < 1 mm)
    assert errors[False] > 2e-3 and errors[False] > 5 * errors[True]
