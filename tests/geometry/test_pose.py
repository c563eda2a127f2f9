"""Pose from images: the checks name the true cause of a failure."""

import numpy as np
import pytest

from constrained_servo import Camera, KinematicState, PoseEstimationError, StereoRig, load_robot
from constrained_servo.geometry.pose import estimate_tool_pose


def _tiny_baseline_rig(setup, baseline):
    left = setup.rig.left
    T = left.world_T_camera.copy()
    T[:3, 3] += T[:3, 0] * baseline
    return StereoRig(left, Camera(left.K, T, left.width, left.height))


def test_tiny_baseline_names_the_baseline_not_the_depth():
    setup = load_robot("panda")
    rig = _tiny_baseline_rig(setup, 1e-6)
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_start)
    s = rig.features(kin.points_world(setup.points_tool))
    rng = np.random.default_rng(0)
    with pytest.raises(PoseEstimationError, match="baseline of 1e-06 m") as err:
        estimate_tool_pose(rig, s + rng.normal(0.0, 0.1, s.size), setup.points_tool)
    assert "behind" not in str(err.value)


def test_swapped_pair_meets_behind_the_cameras():
    setup = load_robot("panda")
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_start)
    s = setup.rig.features(kin.points_world(setup.points_tool)).reshape(-1, 4)
    pts = setup.rig.triangulate(s.reshape(-1))
    from constrained_servo.geometry.pose import check_triangulation

    check_triangulation(setup.rig, pts)  # the true pair is fine
    mirrored = setup.rig.left.center + (setup.rig.left.center - pts)  # behind the left camera
    with pytest.raises(PoseEstimationError, match="behind a camera"):
        check_triangulation(setup.rig, np.vstack([pts, mirrored[:1]]))
