"""Scene building without a browser: geometry, node paths, frusta, animation, HTML."""

from __future__ import annotations

import re

import numpy as np
import pytest
import umsgpack

from constrained_servo.exceptions import InvalidInputError
from constrained_servo.geometry.camera import Camera, look_at
from constrained_servo.loops.simulation import Scenario, make_controller, simulate
from constrained_servo.robot.setup import load_robot
from constrained_servo.viz import geometry as geo
from constrained_servo.viz._meshcat import scene_html
from constrained_servo.viz.replay import build_replay, frame_indices, primary_law
from constrained_servo.viz.scene import (
    ROBOT,
    ROOT,
    VIEW_FOV_DEG,
    camera_path,
    image_law_path,
    law_colors,
    law_path,
)

LAWS = ("left", "constrained")


@pytest.fixture(scope="module")
def setup():
    return load_robot("panda")


@pytest.fixture(scope="module")
def traces(setup):
    sc = Scenario.from_setup(setup, goal_noise_px=0.5, seed=3)
    return {law: simulate(sc, make_controller(setup, law), 60) for law in LAWS}


@pytest.fixture(scope="module")
def replay(setup, traces):
    return build_replay(setup, traces, image_depth=0.3)


def _camera() -> Camera:
    K = np.array([[520.0, 0.0, 300.0], [0.0, 540.0, 250.0], [0.0, 0.0, 1.0]])
    return Camera(K, look_at([1.0, 0.2, 1.0], [0.3, 0.0, 0.3]), 640, 480)


def _decode(packed: bytes) -> dict:
    return umsgpack.unpackb(packed)


def _array(ext) -> np.ndarray:
    """A meshcat-packed numpy array (msgpack ext type 0x17 float32 / 0x16 uint32)."""
    dtype = {0x17: np.float32, 0x16: np.uint32}[ext.type]
    return np.frombuffer(ext.data, dtype=dtype)


def _positions(window, path: str) -> np.ndarray:
    obj = _decode(window.node(path).object)["object"]
    pos = obj["geometries"][0]["data"]["attributes"]["position"]
    return _array(pos["array"]).reshape(-1, 3).astype(np.float64)


def _transform(window, path: str) -> np.ndarray:
    return np.array(_decode(window.node(path).transform)["matrix"]).reshape(4, 4).T


# -- pure geometry ----------------------------------------------------------------------
def test_back_project_lands_on_the_pixel_at_the_depth():
    cam = _camera()
    uv = np.array([[0.0, 0.0], [640.0, 480.0], [123.4, 321.0]])
    pc = geo.back_project(cam, uv, 0.37)
    np.testing.assert_allclose(pc[:, 2], 0.37)
    proj = cam.project(geo.to_world(cam, pc))
    np.testing.assert_allclose(proj.pixels, uv, atol=1e-9)
    np.testing.assert_allclose(proj.depths, 0.37, atol=1e-12)


def test_frustum_matches_intrinsics():
    cam = _camera()
    d = 0.5
    segs = geo.frustum_segments(cam, d)
    assert segs.shape == (16, 3)
    np.testing.assert_allclose(segs[0:8:2], 0.0)  # edges start at the optical centre
    corners = segs[1:8:2]
    np.testing.assert_allclose(corners[:, 2], d)
    # Width and height of the cut follow the focal lengths and the principal point.
    assert corners[1, 0] - corners[0, 0] == pytest.approx(d * 640 / 520.0)
    assert corners[2, 1] - corners[1, 1] == pytest.approx(d * 480 / 540.0)
    assert corners[0, 0] == pytest.approx(-d * 300.0 / 520.0)
    px = cam.project(geo.to_world(cam, corners)).pixels
    np.testing.assert_allclose(px, geo.image_corners(cam), atol=1e-9)


def test_bad_depth_is_rejected():
    with pytest.raises(InvalidInputError):
        geo.back_project(_camera(), [[1.0, 2.0]], -0.1)


def test_epipolar_lines_pass_through_the_matches(setup):
    rig = setup.rig
    p = np.array([[0.5, 0.05, 0.3]])
    s = rig.features(p).reshape(2, 2)
    line_l, line_r = geo.epipolar_lines(rig.F, s[0], s[1])
    assert np.dot(line_l, [*s[0], 1.0]) / np.linalg.norm(line_l[:2]) == pytest.approx(0.0, abs=1e-6)
    assert np.dot(line_r, [*s[1], 1.0]) / np.linalg.norm(line_r[:2]) == pytest.approx(0.0, abs=1e-6)
    ends = geo.clip_line_to_image(line_r, 640, 480)
    assert ends is not None
    assert np.all((ends >= -1e-9) & (ends <= [640 + 1e-9, 480 + 1e-9]))
    np.testing.assert_allclose(np.column_stack([ends, np.ones(2)]) @ line_r, 0.0, atol=1e-6)


def test_line_outside_the_image_is_clipped_away():
    assert geo.clip_line_to_image([0.0, 1.0, 10.0], 640, 480) is None  # v = -10


def test_view_pixels_centre_and_orientation():
    eye, target = np.array([2.0, 0.0, 0.0]), np.zeros(3)
    px = geo.view_pixels(eye, target, [[0, 0, 0], [0, 0, 0.5], [0, 0.5, 0]], 800, 600, 60.0)
    np.testing.assert_allclose(px[0], [400, 300])
    assert px[1, 1] < 300  # up is up in the image
    assert px[2, 0] > 400  # +y is to the right when looking along -x with z up


def test_law_colors_are_distinct():
    c = law_colors(["left", "right", "stereo", "constrained", "qp", "a", "b"])
    assert len(set(c.values())) == 7


def test_frame_indices_keep_the_last_sample():
    idx = frame_indices(401, 0.02, 25.0)
    assert idx[0] == 0 and idx[-1] == 400 and np.all(np.diff(idx) == 2)
    assert list(frame_indices(6, 0.02, 25.0)) == [0, 2, 4, 5]


@pytest.mark.parametrize("steps", [5, 20])
def test_replay_keys_each_frame_at_its_sample_time(steps):
    """A run of 5 steps at 25 fps shows samples 0, 2, 4, 5: the last one is 0.02 s after the
    one before, so its keyframe must sit at 0.10 s, not at a uniform 3 frames / 25 fps."""
    setup = load_robot("panda")
    tr = simulate(Scenario.from_setup(setup), make_controller(setup, "constrained"), steps)
    replay = build_replay(setup, {"constrained": tr}, meshes=None)
    clips = _decode(replay.window.animation)["animations"]
    assert clips
    for clip in clips:
        c = clip["clip"]
        times = [key["time"] / c["fps"] for key in c["tracks"][0]["keys"]]
        assert times[-1] == pytest.approx(replay.duration)
        assert times[-2] == pytest.approx(replay.duration - 0.02 * (1 + (steps % 2 == 0)))


def test_primary_law():
    assert primary_law({"left": 1, "constrained": 2, "right": 3}) == "constrained"
    assert primary_law({"left": 1, "right": 3}) == "right"
    with pytest.raises(InvalidInputError):
        primary_law({})


# -- the recorded scene -----------------------------------------------------------------
def test_expected_nodes_exist(setup, replay):
    paths = set(replay.window.paths())
    m = len(setup.points_tool)
    visual = setup.load_visual_model()
    expected = {f"/meshcat/{ROBOT}/visuals/{g.name}" for g in visual.geometryObjects}
    for cam in ("left", "right"):
        expected |= {
            f"/meshcat/{camera_path(cam)}/{n}"
            for n in ("frustum", "image_plane", "goal", "epipolar")
        }
        for law in LAWS:
            expected.add(f"/meshcat/{image_law_path(cam, law)}/trajectory")
            expected |= {f"/meshcat/{image_law_path(cam, law)}/points/{i}" for i in range(m)}
    for law in LAWS:
        expected |= {f"/meshcat/{law_path(law)}/{n}" for n in ("tool_path", "point_paths")}
        expected |= {f"/meshcat/{law_path(law)}/points/{i}" for i in range(m)}
    expected |= {f"/meshcat/{ROOT}/goal/points/{i}" for i in range(m)}
    missing = expected - paths
    assert not missing, sorted(missing)


def test_scene_frusta_match_the_rig(setup, replay):
    for name in ("left", "right"):
        cam = setup.rig.camera(name)
        T = _transform(replay.window, f"/meshcat/{camera_path(name)}")
        np.testing.assert_allclose(T, cam.world_T_camera, atol=1e-6)
        segs = _positions(replay.window, f"/meshcat/{camera_path(name)}/frustum")
        world = segs @ T[:3, :3].T + T[:3, 3]
        np.testing.assert_allclose(world[0], cam.center, atol=1e-6)
        proj = cam.project(world[1:8:2])
        np.testing.assert_allclose(proj.pixels, geo.image_corners(cam), atol=1e-2)
        np.testing.assert_allclose(proj.depths, 0.3, atol=1e-6)


def test_image_trajectories_reproject_to_the_features(setup, traces, replay):
    law = "left"
    cam = setup.rig.left
    segs = _positions(replay.window, f"/meshcat/{image_law_path('left', law)}/trajectory")
    px = cam.project(geo.to_world(cam, segs)).pixels
    m = len(setup.points_tool)
    s = traces[law].features.reshape(len(traces[law].features), m, 2, 2)[:, :, 0]  # left camera
    # Segments in time order (step, point, end): the starts of point 0 are every m-th.
    first_point = px.reshape(len(s) - 1, m, 2, 2)[:, 0, 0]
    np.testing.assert_allclose(first_point, s[:-1, 0], atol=1e-2)
    ends = px.reshape(len(s) - 1, m, 2, 2)[:, :, 1]
    np.testing.assert_allclose(ends, s[1:], atol=1e-2)


def test_goal_markers_at_goal_positions(traces, replay):
    goal = next(iter(traces.values())).goal_points_world
    for i, p in enumerate(goal):
        np.testing.assert_allclose(
            _transform(replay.window, f"/meshcat/{ROOT}/goal/points/{i}")[:3, 3], p, atol=1e-6
        )


def test_animation_ends_on_the_final_state(setup, traces, replay):
    anim = _decode(replay.window.animation)
    clips = {a["path"]: a["clip"] for a in anim["animations"]}
    for law, tr in traces.items():
        clip = clips[f"/meshcat/{law_path(law)}/points/0"]
        pos = next(t for t in clip["tracks"] if t["name"] == ".position")
        np.testing.assert_allclose(pos["keys"][-1]["value"], tr.points_world[-1, 0], atol=1e-6)
        np.testing.assert_allclose(pos["keys"][0]["value"], tr.points_world[0, 0], atol=1e-6)
    robot_clips = [p for p in clips if p.startswith(f"/meshcat/{ROBOT}/visuals/")]
    assert len(robot_clips) == len(setup.load_visual_model().geometryObjects)


def test_root_offset_puts_the_target_at_the_view_origin(replay):
    T = _transform(replay.window, f"/meshcat/{ROOT}")
    np.testing.assert_allclose(T[:3, 3], -replay.target, atol=1e-9)
    cam = _decode(replay.window.node("/Cameras/default/rotated/<object>").properties[-1])
    e = replay.eye - replay.target
    np.testing.assert_allclose(cam["value"], [e[0], e[2], -e[1]], atol=1e-9)
    # The default view sees the robot base and both camera centres.
    pts = geo.view_pixels(replay.eye, replay.target, [[0, 0, 0.3]], 1280, 800, VIEW_FOV_DEG)
    assert np.all((pts >= 0) & (pts <= [1280, 800]))


def test_html_is_self_contained_with_a_legend(setup, traces, replay):
    page = scene_html(replay.window, "t", replay.legend)
    assert not re.search(r"<(script|link|img)[^>]+(src|href)\s*=", page)
    assert "MeshCat.Viewer" in page and "handle_command_bytearray" in page
    for law, color in law_colors(list(traces)).items():
        assert f"#{color:06x}" in replay.legend and law in replay.legend
    assert "robot follows: constrained" in replay.legend


def test_dae_meshes_are_optional(setup, traces):
    with pytest.raises(InvalidInputError):
        build_replay(setup, traces, meshes="ply")


def test_tracks_segments_are_in_time_order():
    t = np.arange(4 * 2 * 3, dtype=float).reshape(4, 2, 3)  # 4 steps, 2 points
    segs = geo.tracks_segments(t)
    assert segs.shape == (2 * 2 * 3, 3)
    np.testing.assert_array_equal(segs[0], t[0, 0])
    np.testing.assert_array_equal(segs[1], t[1, 0])
    np.testing.assert_array_equal(segs[2], t[0, 1])
    np.testing.assert_array_equal(segs[4], t[1, 0])  # step 1 starts after 2 m rows
    with pytest.raises(InvalidInputError):
        geo.tracks_segments(np.zeros((3, 3)))


def test_floor_grid_and_world_axes(replay):
    grid = _positions(replay.window, f"/meshcat/{ROOT}/world/floor")
    np.testing.assert_allclose(grid[:, 2], 0.0)
    xs = np.unique(np.round(grid[:, 0], 9))
    assert np.allclose(np.diff(xs), 0.1) and xs.min() < 0.0 < xs.max()
    for k, axis in enumerate("xyz"):
        seg = _positions(replay.window, f"/meshcat/{ROOT}/world/axes/{axis}")
        np.testing.assert_allclose(seg[0], 0.0)
        assert seg[1][k] > 0 and np.count_nonzero(seg[1]) == 1


def test_frusta_at_one_scale(setup, traces):
    """Cameras with different focal lengths get image planes of the same width."""
    import dataclasses

    from constrained_servo import Camera, StereoRig

    left = setup.rig.left
    K = left.K.copy()
    K[0, 0] *= 2.0
    K[1, 1] *= 2.0
    rig = StereoRig(left, Camera(K, setup.rig.right.world_T_camera, left.width, left.height))
    other = dataclasses.replace(setup, rig=rig)
    rp = build_replay(other, traces, image_depth=0.3, meshes=None)
    widths = []
    for name in ("left", "right"):
        segs = _positions(rp.window, f"/meshcat/{camera_path(name)}/frustum")
        corners = segs[1:8:2]
        widths.append(np.linalg.norm(corners[1] - corners[0]))
    assert widths[0] == pytest.approx(widths[1], rel=1e-6)


def test_progressive_paths_cover_every_path(setup, traces, replay):
    m = len(setup.points_tool)
    spec = {p.path: p for p in replay.progressive}
    for law, tr in traces.items():
        n = len(tr.points_world)
        tool = spec[f"/meshcat/{law_path(law)}/tool_path"]
        assert (tool.base, tool.per_step, tool.total) == (1, 1, n)
        assert _positions(replay.window, tool.path).shape[0] == tool.total
        for path in (
            f"/meshcat/{law_path(law)}/point_paths",
            f"/meshcat/{image_law_path('left', law)}/trajectory",
        ):
            p = spec[path]
            assert p.dt == tr.dt and p.per_step == 2 * m and p.base == 0
            assert _positions(replay.window, path).shape[0] == p.total
    assert replay.duration == pytest.approx((len(traces["constrained"].q) - 1) * 0.02)
    page = scene_html(
        replay.window,
        "t",
        replay.legend,
        progressive=[p._asdict() for p in replay.progressive],
        duration=replay.duration,
    )
    assert 'id="cs-time"' in page and "setDrawRange" in page


def test_default_view_frames_the_tool_workspace(setup, traces, replay):
    """The view target is the centre of the tool's workspace, and the control points'
    spread covers a good part of the view (not a few pixels)."""
    pts = np.vstack([tr.points_world.reshape(-1, 3) for tr in traces.values()])
    goal = next(iter(traces.values())).goal_points_world
    centre = 0.5 * (
        np.minimum(pts.min(axis=0), goal.min(axis=0))
        + np.maximum(pts.max(axis=0), goal.max(axis=0))
    )
    np.testing.assert_allclose(replay.target, centre, atol=1e-9)
    px = geo.view_pixels(replay.eye, replay.target, pts, 1280, 800, VIEW_FOV_DEG)
    assert np.all(np.isfinite(px))
    extent = px.max(axis=0) - px.min(axis=0)
    assert extent.max() > 80, extent
