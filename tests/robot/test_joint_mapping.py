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


# -- strict limits ---------------------------------------------------------------------------
import pinocchio as pin  # noqa: E402

from constrained_servo import load_robot  # noqa: E402
from constrained_servo.robot.joint_mapping import (  # noqa: E402
    limit_with_secondary,
    screw_to_joint_velocity_parts,
    strict_velocity_box,
)


def _adversarial_states(rng, lower, upper, count):
    """Configurations on, one ulp inside, and a hair inside the bounds; huge commands."""
    n = lower.size
    for _ in range(count):
        q = rng.uniform(lower, upper)
        pick = rng.integers(0, 6, n)
        q = np.where(pick == 0, upper, q)
        q = np.where(pick == 1, lower, q)
        q = np.where(pick == 2, np.nextafter(upper, -np.inf), q)
        q = np.where(pick == 3, np.nextafter(lower, np.inf), q)
        q = np.where(pick == 4, upper - rng.uniform(0, 1e-9, n), q)
        scale = 10.0 ** rng.uniform(-3, 3, n)
        yield q, rng.choice([-1.0, 1.0], n) * scale


def test_limits_strict_to_the_ulp_after_pin_integrate(rng):
    setup = load_robot("panda")
    model = setup.model
    lower, upper = model.lowerPositionLimit, model.upperPositionLimit
    vmax = model.velocityLimit
    for dt in (0.02, 0.001, 1.0 / 3.0):
        for q, qdot in _adversarial_states(rng, lower, upper, 300):
            out = limit_joint_velocity(q, qdot, dt, lower, upper, vmax)
            assert np.all(np.abs(out.qdot) <= vmax)
            q_next = pin.integrate(model, q, out.qdot * dt)
            assert np.all(q_next <= upper) and np.all(q_next >= lower)
            qn = q + out.qdot * dt
            assert np.all(qn <= upper) and np.all(qn >= lower)


def test_the_naive_clip_crosses_by_an_ulp():
    """Independent evidence that the repair is needed: (upper - q) / dt * dt + q can exceed
    upper."""
    rng = np.random.default_rng(3)
    crossed = 0
    for _ in range(2000):
        upper, q, dt = rng.uniform(0.5, 3.0), rng.uniform(-3.0, 0.5), rng.uniform(1e-3, 0.05)
        crossed += q + ((upper - q) / dt) * dt > upper
        box = strict_velocity_box(
            np.array([q]), dt, np.array([-5.0]), np.array([upper]), np.array([1e9])
        )
        assert q + box.upper[0] * dt <= upper
    assert crossed > 0


def test_velocity_scaling_strict_at_the_limit(rng):
    vmax = np.array([2.175, 2.175, 2.61, 0.3])
    big = np.full(4, 10.0)
    for _ in range(500):
        qdot = rng.normal(size=4) * 10.0 ** rng.uniform(-1, 3)
        out = limit_joint_velocity(np.zeros(4), qdot, 0.01, -big, big, vmax)
        assert np.all(np.abs(out.qdot) <= vmax)
        assert out.at_limit.size == 0  # velocity scaling is not a position stop


def test_acceleration_limit_bounds_the_step(rng):
    n = 5
    lower, upper, vmax = -np.full(n, 3.0), np.full(n, 3.0), np.full(n, 2.0)
    amax = np.array([1.0, 5.0, 10.0, 0.5, 2.0])
    dt = 0.01
    for _ in range(300):
        q = rng.uniform(-2.0, 2.0, n)  # far enough from the bounds: no conflict with them
        prev = rng.uniform(-1.0, 1.0, n)
        qdot = rng.normal(size=n) * 5.0
        out = limit_joint_velocity(q, qdot, dt, lower, upper, vmax, prev, amax)
        assert np.all(np.abs(out.qdot - prev) <= amax * dt)
        assert np.all(np.abs(out.qdot) <= vmax)
        # the change keeps its direction (uniform scaling of the step after the velocity scaling)
        v = qdot * min(1.0, 1.0 / np.max(np.abs(qdot) / vmax))
        d, d0 = out.qdot - prev, v - prev
        np.testing.assert_allclose(d / np.linalg.norm(d), d0 / np.linalg.norm(d0), atol=1e-9)


def test_acceleration_limit_yields_to_a_position_bound():
    q, prev = np.array([0.999]), np.array([1.0])
    out = limit_joint_velocity(
        q, np.array([1.0]), 0.01, np.array([-1.0]), np.array([1.0]), np.array([2.0]), prev, 1.0
    )
    assert q[0] + out.qdot[0] * 0.01 <= 1.0  # stops at the bound, harder than a_max allows
    assert out.at_limit.tolist() == [0]


def test_secondary_part_never_leaks_into_the_task(rng):
    J = rng.normal(size=(6, 7))
    T = rng.normal(size=6) * 0.05
    z = rng.normal(size=7) * 3.0  # a strong posture pull
    task, null = screw_to_joint_velocity_parts(J, T, 0.0, z)
    np.testing.assert_allclose(task + null, screw_to_joint_velocity(J, T, 0.0, z), atol=1e-12)
    np.testing.assert_allclose(J @ null, 0.0, atol=1e-10)
    lower, upper, vmax = -np.ones(7), np.ones(7), np.full(7, 2.0)
    q = np.zeros(7)
    i = np.argmax(np.abs(null))
    q[i] = 0.999 * np.sign(null[i])  # the pull hits a bound
    dt = 0.01
    out = limit_with_secondary(q, task, null, dt, lower, upper, vmax)
    assert np.all(np.abs(out.qdot) <= vmax)
    assert np.all(q + out.qdot * dt <= upper) and np.all(q + out.qdot * dt >= lower)
    np.testing.assert_allclose(J @ out.qdot, T, atol=1e-9)  # the screw is untouched
    naive = limit_joint_velocity(q, task + null, dt, lower, upper, vmax)
    assert np.linalg.norm(J @ naive.qdot - T) > 1e-3  # the old way leaks
