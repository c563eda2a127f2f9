import numpy as np
import pinocchio as pin
import pytest
from conftest import random_points, random_rig
from jacobian_check import assert_jacobian

from constrained_servo import VisibilityError, camera_rows


def test_feature_layout(rng):
    rig = random_rig(rng)
    pts = random_points(rng, 3)
    s = rig.features(pts).reshape(3, 4)
    np.testing.assert_allclose(s[:, :2], rig.left.project(pts).pixels)
    np.testing.assert_allclose(s[:, 2:], rig.right.project(pts).pixels)
    np.testing.assert_array_equal(camera_rows("left", 2), [0, 1, 4, 5])
    np.testing.assert_array_equal(camera_rows("right", 2), [2, 3, 6, 7])


@pytest.mark.parametrize("m", [1, 4, 16])
def test_image_jacobian_finite_differences(rng, m):
    rig = random_rig(rng)
    pts = random_points(rng, m)
    o = pts.mean(axis=0) + rng.normal(scale=0.05, size=3)

    def features_after(screw):
        # world-aligned screw at o: p -> o + exp(w) (p - o) + v
        return rig.features(o + (pts - o) @ pin.exp3(screw[3:]).T + screw[:3])

    assert_jacobian(features_after, np.zeros(6), rig.image_jacobian(pts, o))


def test_joint_space_jacobian_finite_differences(setup, rng):
    """J (image) @ J_tool (Pinocchio, LOCAL_WORLD_ALIGNED) against differences through the
    joints."""
    from constrained_servo import KinematicState

    kin = KinematicState(setup.model, setup.tool_frame)
    for q0 in (setup.q_start, setup.q_goal):
        kin.update(q0)
        J = setup.rig.image_jacobian(kin.points_world(setup.points_tool), kin.tool_position)
        Jq = J @ kin.tool_jacobian

        def features_at(q):
            kin.update(q)
            return setup.rig.features(kin.points_world(setup.points_tool))

        assert_jacobian(features_at, q0.copy(), Jq, rtol=1e-6)


def test_triangulation_inverts_projection(rng):
    rig = random_rig(rng)
    pts = random_points(rng, 6)
    np.testing.assert_allclose(rig.triangulate(rig.features(pts)), pts, atol=1e-9)


def test_point_behind_a_camera_raises(rng):
    rig = random_rig(rng)
    behind = rig.left.center - 0.5 * rig.left.rotation[:, 2]
    with pytest.raises(VisibilityError, match="behind"):
        rig.features([behind])


def test_unknown_camera_name(rng):
    rig = random_rig(rng)
    with pytest.raises(KeyError, match="valid choices: left, right"):
        rig.camera("middle")


def test_with_fundamental_overrides_F_only(rng):
    rig = random_rig(rng)
    F = rig.F + 1e-3 * rng.normal(size=(3, 3))
    other = rig.with_fundamental(3.0 * F)
    np.testing.assert_allclose(other.F, F / np.linalg.norm(F), rtol=1e-12)
    np.testing.assert_allclose(rig.F, rig.with_fundamental(rig.F).F, rtol=1e-12)
    assert other.left is rig.left and other.right is rig.right
    with pytest.raises(ValueError, match="zero"):
        rig.with_fundamental(np.zeros((3, 3)))
