"""The exact-limit pass (robot/joint_mapping.strictly_limited): never an ulp past a limit."""

import numpy as np
import pinocchio as pin

from constrained_servo import load_robot
from constrained_servo.robot.joint_mapping import (
    exactly_within,
    strict_velocity_box,
    strictly_limited,
)


def _nudged_over(q, bound, dt, up):
    """A velocity whose step q + v dt lands just past ``bound`` in floating point."""
    v = (bound - q) / dt
    step = (1.0 if up else -1.0) * np.spacing(abs(bound)) / dt / 4.0  # a quarter ulp of q
    for _ in range(64):
        over = q + v * dt > bound if up else q + v * dt < bound
        if over:
            return v
        v = v + step if v + step != v else np.nextafter(v, np.sign(step) * np.inf)
    raise AssertionError("no velocity lands past the bound")


def test_never_an_ulp_past_a_limit():
    panda = load_robot("panda")
    model = panda.model
    lower, upper = model.lowerPositionLimit, model.upperPositionLimit
    vlim = model.velocityLimit
    rng = np.random.default_rng(2024)
    n, fixed = model.nv, 0
    for trial in range(400):
        dt = float(rng.choice([1e-3, 0.01, 1 / 30, 0.1]))
        q = rng.uniform(lower, upper)
        at = rng.random(n) < 0.4  # joints exactly on (or an ulp inside) a bound
        on_upper = rng.random(n) < 0.5
        q[at & on_upper] = upper[at & on_upper]
        q[at & ~on_upper] = lower[at & ~on_upper]
        inside = rng.random(n) < 0.2
        q[inside & on_upper] = np.nextafter(upper[inside & on_upper], -np.inf)
        qdot = rng.normal(0.0, 1.0, n) * vlim * rng.choice([0.1, 1.0, 10.0])
        for j in range(n):  # a command as a compiled step rounds it: just past the bound
            if rng.random() < 0.5:
                up = bool(on_upper[j])
                qdot[j] = _nudged_over(q[j], upper[j] if up else lower[j], dt, up)
        prev, accel = None, None
        if trial % 3 == 0:
            prev = rng.uniform(-vlim, vlim)
            accel = rng.uniform(1.0, 50.0, n)
        out = strictly_limited(q, qdot, dt, lower, upper, vlim, prev, accel)
        nxt = q + out * dt  # the sum pin.integrate forms for revolute joints
        integrated = pin.integrate(model, q, out * dt)
        assert np.all(nxt <= upper) and np.all(nxt >= lower), trial
        assert np.all(integrated <= upper) and np.all(integrated >= lower), trial
        assert np.all(np.abs(out) <= vlim), trial
        if prev is not None:  # where the position and velocity box allows it (they win)
            box = strict_velocity_box(q, dt, lower, upper, vlim)
            p = np.clip(prev, -vlim, vlim)
            reachable = (p - accel * dt <= box.upper) & (p + accel * dt >= box.lower)
            assert np.all((np.abs(out - prev) <= accel * dt)[reachable & (np.abs(prev) <= vlim)])
        else:
            assert exactly_within(q, out, dt, lower, upper, vlim)
        fixed += out is not qdot
    assert fixed > 300  # most commands needed the pass (the test is not vacuous)


def test_a_command_within_the_limits_is_returned_as_is():
    lower, upper, vlim = -np.ones(3), np.ones(3), np.full(3, 2.0)
    q, qdot = np.zeros(3), np.array([0.5, -1.0, 2.0])
    assert strictly_limited(q, qdot, 0.01, lower, upper, vlim) is qdot
    prev = np.array([0.5, -1.0, 1.0])  # joint 2 would change by 1 rad/s in 10 ms
    out = strictly_limited(q, qdot, 0.01, lower, upper, vlim, prev, 10.0)
    assert out is not qdot and np.all(np.abs(out - prev) <= 10.0 * 0.01)
    assert not exactly_within(q, qdot, 0.01, lower, upper, vlim, prev, 10.0)
    assert exactly_within(q, qdot, 0.01, lower, upper, vlim)
