import numpy as np

from constrained_servo import limit_joint_velocity, screw_to_joint_velocity


def test_mapping_realises_screw_and_null_space(rng):
    J = rng.normal(size=(6, 7))
    T = rng.normal(size=6)
    qd = screw_to_joint_velocity(J, T, damping=0.0)
    np.testing.assert_allclose(J @ qd, T, atol=1e-10)
    np.testing.assert_allclose(qd, np.linalg.pinv(J) @ T, atol=1e-10)
    z = rng.normal(size=7)
    qz = screw_to_joint_velocity(J, T, 0.0, z)
    np.testing.assert_allclose(J @ qz, T, atol=1e-10)
    N = np.eye(7) - np.linalg.pinv(J) @ J
    np.testing.assert_allclose(qz, qd + N @ z, atol=1e-10)


def test_limits_respected(rng):
    lower, upper = -np.ones(4), np.ones(4)
    vmax = np.full(4, 2.0)
    q = np.array([0.0, 0.99, -0.99, 1.05])  # the last joint starts outside its bound
    qdot = np.array([10.0, 3.0, -3.0, 1.0])
    out = limit_joint_velocity(q, qdot, 0.1, lower, upper, vmax)
    assert np.all(np.abs(out.qdot) <= vmax + 1e-12)
    q_next = q + out.qdot * 0.1
    assert np.all(q_next[:3] <= upper[:3] + 1e-12) and np.all(q_next[:3] >= lower[:3] - 1e-12)
    assert out.qdot[3] <= 0.0  # may only move back toward the feasible set
    assert set(out.at_limit.tolist()) == {1, 2, 3}
    assert out.velocity_scale == 0.2
