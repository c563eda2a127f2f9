"""The gate's vectorised pass and GateFilter (controller/gating.py): the fast pass is exact
(the same flags, reasons and state as the full tests), and the filter's hold."""

import numpy as np
import pytest
from conftest import random_rig

from constrained_servo import ControlStatus, NonFiniteError, ShapeError
from constrained_servo.controller.gating import GateFilter, MeasurementGate
from constrained_servo.laws.output import ControlOutput, CycleInfo

OPTIONS = [
    {},
    {"image_margin": None},
    {"epipolar_threshold": None, "jump_floor": 0.5},
    {"jump_slack": None},
    {"reacquire_after": 3, "jump_floor": 1.0},
]


def _sequence(rng, rig, pts, n=300, hold=3):
    """Features of points moving slowly, with held frames, noise, and every kind of fault."""
    out, s = [], rig.features(pts)
    for k in range(n):
        if k % hold:
            feats = s.copy()  # a held frame (most cycles)
        else:
            pts = pts + rng.normal(0.0, 2e-4, pts.shape)
            s = rig.features(pts) + rng.normal(0.0, 0.2, 4 * len(pts))
            feats = s.copy()
        fault = rng.integers(0, 12)
        i = int(rng.integers(0, len(pts)))
        if fault == 0:
            feats[4 * i] += rng.choice([-1, 1]) * rng.uniform(3.0, 80.0)  # jump, epipolar
        elif fault == 1:
            feats[4 * i + 3] = -rng.uniform(0.0, 60.0)  # outside the right image
        elif fault == 2:
            feats[4 * i : 4 * i + 4] = np.nan  # lost
        elif fault == 3:
            feats[4 * i + 1] = 1e13  # absurd
        out.append(feats)
    return out


@pytest.mark.parametrize("hold", [3, 13])  # 13: longer than the allowance may wait
@pytest.mark.parametrize("options", OPTIONS)
def test_the_fast_pass_is_exact(rng, options, hold):
    rig = random_rig(rng)
    pts = rng.uniform(-0.08, 0.08, size=(5, 3))
    fast, full = MeasurementGate(rig, **options), MeasurementGate(rig, **options)
    full._fast_filter = lambda *a, **k: None  # the full tests every cycle
    served = 0
    real = fast._fast_filter

    def counting(*a, **k):
        nonlocal served
        res = real(*a, **k)
        served += res is not None
        return res

    fast._fast_filter = counting
    Jq = rng.normal(0.0, 300.0, (20, 6))
    for k, s in enumerate(_sequence(rng, rig, pts, hold=hold)):
        qdot = None if k % 50 == 0 else rng.normal(0.0, 0.05, 6)
        jac = (lambda: Jq) if k % 2 else Jq  # as an array or computed when needed
        a = fast.filter(s, qdot, jac, 0.01)
        b = full.filter(s, qdot, Jq, 0.01)
        np.testing.assert_array_equal(a.valid, b.valid)
        assert a.reasons == b.reasons, k
        if k % 7 == 0:  # the allowance of held frames may wait: the same once added
            fast._settle()
            for name in ("_ref", "_allowed", "_rejected", "_ref_ok"):
                np.testing.assert_array_equal(
                    getattr(fast, name), getattr(full, name), err_msg=name
                )
        else:
            for name in ("_ref", "_rejected", "_ref_ok"):
                np.testing.assert_array_equal(
                    getattr(fast, name), getattr(full, name), err_msg=name
                )
    assert served > 150  # the fast pass served most cycles


def test_the_jacobian_is_formed_only_when_needed(rng):
    rig = random_rig(rng)
    s = rig.features(rng.uniform(-0.08, 0.08, size=(4, 3)))
    gate = MeasurementGate(rig)
    calls = []

    def jac():
        calls.append(1)
        return np.ones((16, 3))

    qdot = np.full(3, 0.1)
    gate.filter(s, qdot, jac, 0.01)  # the first cycle: the full tests
    calls.clear()
    for k in range(5):  # a new frame each cycle, within the noise floor: no bound needed
        gate.filter(s + 0.1 * (k + 1), qdot, jac, 0.01)
    assert not calls
    for _ in range(3):  # a held frame: its allowance waits until a test needs it
        gate.filter(s + 0.5, qdot, jac, 0.01)
    assert not calls
    gate.filter(s + 0.6, qdot, jac, 0.01)  # a new frame within the floor: none needed
    assert not calls and not gate._pending
    for _ in range(3):
        gate.filter(s + 0.6, qdot, jac, 0.01)
    gate.filter(s + 9.0, qdot, jac, 0.01)  # beyond the floor: the held cycles' bounds added
    assert len(calls) == 4


def _filter(rng, m=4):
    rig = random_rig(rng)
    s = rig.features(rng.uniform(-0.08, 0.08, size=(m, 3)))
    gate = MeasurementGate(rig, velocity_limit=np.ones(3))
    return GateFilter(gate, m, 0.01), s


def test_gate_filter_masks_flagged_points_and_not_lost_ones(rng):
    f, s = _filter(rng)
    jac = np.ones((16, 3))
    assert f(s, None, None, jac) == (s, None, {})
    bad = s.copy()
    bad[8] += 200.0  # point 2 jumps (and leaves the epipolar manifold)
    bad[4:8] = np.nan  # point 1 lost: the law drops it, the gate does not report it
    out = f(bad, None, np.zeros(3), jac)
    assert set(out.reasons) == {2} and out.visible.tolist() == [True, False, False, True]
    vis = np.array([True, True, True, False])
    out = f(s, vis, np.zeros(3), jac)  # point 3 not visible; the others are as before
    assert out.reasons == {} and out.visible is vis
    with pytest.raises(ShapeError, match="length 16"):
        f(s[:-1], None, None, jac)
    with pytest.raises(NonFiniteError, match="infinite"):
        f(np.where(np.arange(16) == 3, np.inf, s), None, None, jac)


def _output(qdot, status=ControlStatus.REDUCED):
    qdot = np.asarray(qdot, float)
    return ControlOutput(
        qdot=qdot,
        screw=np.concatenate([qdot, qdot])[:6],
        error=np.zeros(16),
        at_limit=np.zeros(0, dtype=np.intp),
        info=CycleInfo(dropped=[2]),
        status=status,
    )


def test_the_hold_never_speeds_the_arm_up_on_a_gated_cycle(rng):
    f, _ = _filter(rng)
    out = _output([3.0, 4.0, 0.0])
    assert f.hold(out, np.array([1.0, 0.0, 0.0]), {}) is out  # nothing gated: untouched
    held = f.hold(out, np.array([1.0, 0.0, 0.0]), {2: "jump"})
    assert np.isclose(np.linalg.norm(held.qdot), 1.0) and held.info["gate_hold"] == 0.2
    np.testing.assert_allclose(held.qdot, [0.6, 0.8, 0.0])
    np.testing.assert_allclose(held.screw, 0.2 * out.screw)
    assert held.info["gate"] == {2: "jump"} and held.info["dropped"] == [2]
    slow = f.hold(out, np.array([10.0, 0.0, 0.0]), {2: "jump"})
    np.testing.assert_array_equal(slow.qdot, out.qdot)  # already slower: kept
    stop = f.hold(_output([0.0] * 3, ControlStatus.STOPPED_NO_POINTS), None, {0: "x"})
    assert stop.info["stop_reason"] == "the gate dropped every measured point"
