"""The gate's pre-test in the compiled step (compiled/gate.py, the controller's one-call
cycle): the controller with it flags, drops, holds and commands exactly as with the gate in
Python, on random and adversarial inputs (outside an image, epipolar-violating, jumping,
held frames, NaN, absurd and infinite pixels, masks, a long loss), and serves the fault-free
cycles in its one C call."""

import numpy as np
import pytest

from constrained_servo import KinematicState, StereoServoController
from constrained_servo.controller.gating import MeasurementGate

pytest.importorskip("casadi")
from constrained_servo.compiled.codegen import find_compiler  # noqa: E402

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="needs a C compiler")

POINTS = np.array(
    [[-0.04, -0.04, 0.02], [0.04, -0.04, 0.02], [0.04, 0.04, 0.02], [-0.04, 0.04, 0.02]]
)
OPTIONS = [
    {},
    {"image_margin": None, "jump_floor": 0.5},
    {"epipolar_threshold": None, "jump_slack": 1.0, "jump_floor": 1.0},
    {"jump_slack": None},
    {"reacquire_after": 3, "jump_floor": 1.0, "epipolar_threshold": 1.0},
]


class PythonGate(MeasurementGate):
    """The same gate, which a controller runs in Python (only the class itself runs in C)."""


def _script(panda, rng, n=240):
    """(q, s, visible) per cycle: a servo run's joint readings (a reference controller's
    commands), features of a camera at a third of the loop rate (held two cycles) with noise,
    and every kind of fault on random cycles."""
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_goal)
    goal = panda.rig.features(kin.points_world(POINTS))
    ref = StereoServoController(
        panda.model, panda.tool_frame, panda.rig, POINTS, dt=panda.dt, accelerate="numpy"
    )
    q, s, out = panda.q_start.copy(), None, []
    for k in range(n):
        kin.update(q)
        if k % 3 == 0 or s is None:
            s = panda.rig.features(kin.points_world(POINTS)) + rng.normal(0.0, 0.05, 16)
        feats, vis = s.copy(), None
        i = int(rng.integers(0, 4))
        fault = int(rng.integers(0, 16))
        if fault == 0:
            feats[4 * i : 4 * i + 4] += rng.uniform(8.0, 60.0)  # a jump
        elif fault == 1:
            feats[4 * i + 1] += rng.choice([-1, 1]) * rng.uniform(4.0, 40.0)  # epipolar
        elif fault == 2:
            feats[4 * i + 2] = panda.rig.right.width + rng.uniform(25.0, 200.0)  # outside
        elif fault == 3:
            feats[4 * i : 4 * i + 4] = np.nan  # lost
        elif fault == 4:
            feats[4 * i] = 1e7  # absurd: lost
        elif fault == 5:
            vis = np.ones(4, dtype=bool)
            vis[i] = False
        elif fault == 6 and 100 <= k < 130:
            feats[:4] += 25.0 + (k - 100)  # a point away for a while (reacquired)
        elif fault in (8, 9):  # a jump of the point itself: epipolar-consistent
            moved = kin.points_world(POINTS)
            moved[i] += rng.normal(0.0, 0.01, 3)
            feats[4 * i : 4 * i + 4] = panda.rig.features(moved)[4 * i : 4 * i + 4]
        if k == 200:
            feats[3] = np.inf  # an error, the same in all
        out.append((np.full_like(q, np.nan) if k == 150 else q.copy(), feats, vis))  # (an error)
        q = kin.integrate(q, ref.compute(q, s, goal, now=k * panda.dt).qdot, panda.dt)
    return goal, out


def _run(c, goal, script, dt):
    rows = []
    for k, (q, s, vis) in enumerate(script):
        try:
            out = c.compute(q, s, goal, vis, now=k * dt)
        except Exception as e:  # noqa: BLE001 - the same exception for both is the check
            rows.append((type(e).__name__, str(e)))
            continue
        info = out.info
        rows.append(
            (
                out.status,
                None if info is None else info.dropped,
                None if info is None else info.gate,
                None if info is None else info.gate_hold,
                out.qdot,
            )
        )
    return rows


@pytest.mark.parametrize("law", ["constrained", "qp"])
@pytest.mark.parametrize("options", OPTIONS)
def test_the_compiled_gate_decides_as_the_python_gate(panda, law, options):
    rng = np.random.default_rng(7)
    goal, script = _script(panda, rng)
    qp = {"backend": "daqp"} if law == "qp" else None

    def controller(gate_class, accelerate):
        gate = gate_class(panda.rig, velocity_limit=panda.model.velocityLimit, **options)
        return StereoServoController(
            panda.model,
            panda.tool_frame,
            panda.rig,
            POINTS,
            law=law,
            dt=panda.dt,
            qp=qp,
            gate=gate,
            accelerate=accelerate,
        )

    in_c = controller(MeasurementGate, "compiled")
    in_python = controller(PythonGate, "compiled")
    in_numpy = controller(MeasurementGate, "numpy")
    assert in_c._gated_step is not None and in_python._gated_step is None
    passes = 0
    real = in_c._gated_step

    def counting(*args):
        nonlocal passes
        out = real(*args)
        passes += out is not None
        return out

    in_c._gated_step = counting
    a = _run(in_c, goal, script, panda.dt)
    b = _run(in_python, goal, script, panda.dt)
    c = _run(in_numpy, goal, script, panda.dt)
    flagged = 0
    for k, (x, y, z) in enumerate(zip(a, b, c)):
        assert x[:3] == y[:3] == z[:3], k  # statuses, dropped, the reasons' text
        if len(x) == 5:
            assert x[3] == y[3] and (x[3] is None) == (z[3] is None), k  # hold factors
            assert x[3] is None or x[3] == pytest.approx(z[3], rel=1e-9), k
            np.testing.assert_array_equal(x[4], y[4], err_msg=str(k))  # the same C law
            np.testing.assert_allclose(x[4], z[4], rtol=1e-7, atol=1e-9, err_msg=str(k))
            flagged += bool(x[2])
    assert a[150][0] == "NonFiniteError" and a[200][0] == "NonFiniteError"  # q, then s
    assert flagged >= 20  # the faults were seen, and dropped alike
    assert passes >= 75  # a third of the cycles at least (a fault every fourth): one C call


def test_a_clean_run_commands_as_without_the_gate(panda):
    """No fault: every cycle after the first is one C call, the commands those without a gate."""
    rng = np.random.default_rng(3)
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_goal)
    goal = panda.rig.features(kin.points_world(POINTS))

    def controller(gate):
        return StereoServoController(
            panda.model,
            panda.tool_frame,
            panda.rig,
            POINTS,
            dt=panda.dt,
            gate=gate,
            accelerate="compiled",
        )

    gated, plain = controller(True), controller(None)
    q, s = panda.q_start.copy(), None
    for k in range(90):
        kin.update(q)
        if k % 3 == 0 or s is None:
            s = panda.rig.features(kin.points_world(POINTS)) + rng.normal(0.0, 0.05, 16)
        a = gated.compute(q, s, goal, now=k * panda.dt)
        b = plain.compute(q, s, goal, now=k * panda.dt)
        np.testing.assert_array_equal(a.qdot, b.qdot)
        assert a.status == b.status and (a.info is None or not a.info.gate)
        assert gated._gate.in_c  # the next cycle may be one C call
        q = kin.integrate(q, a.qdot, panda.dt)
    gated.reset()
    assert not gated._gate.in_c and gated._gate.gate._ref is None


def test_the_gate_runs_in_c_up_to_its_point_count(panda):
    from constrained_servo.controller.gating import GATE_IN_C_MAX_POINTS

    for m, in_c in ((GATE_IN_C_MAX_POINTS, True), (GATE_IN_C_MAX_POINTS + 1, False)):
        grid = np.linspace(-0.04, 0.04, m)
        points = np.column_stack([grid, np.zeros(m), np.full(m, 0.02)])
        c = StereoServoController(
            panda.model, panda.tool_frame, panda.rig, points, gate=True, accelerate="compiled"
        )
        assert (c._gated_step is not None) is in_c
        assert (c._gate_io is not None) is in_c


def _run_with_rate(c, goal, script, rates, dt, fed=True, tick=None):
    """``_run`` with a goal rate per cycle: fed forward (``fed``), or the law handed the
    shifted goal s* + rate / g itself (the reference); rows add the error reported;
    ``tick()`` after each cycle."""
    rows = []
    g = c.gain
    for k, ((q, s, vis), rate) in enumerate(zip(script, rates)):
        try:
            if fed:
                out = c.compute(q, s, goal, vis, now=k * dt, s_goal_rate=rate)
            else:
                out = c.compute(q, s, goal + rate / g, vis, now=k * dt)
        except Exception as e:  # noqa: BLE001 - the same exception for all is the check
            rows.append((type(e).__name__, str(e)))
        else:
            info = out.info
            rows.append(
                (
                    out.status,
                    None if info is None else info.dropped,
                    None if info is None else info.gate,
                    None if info is None else info.gate_hold,
                    out.qdot,
                    out.error,
                )
            )
        if tick is not None:
            tick()
    return rows


@pytest.mark.parametrize("law", ["constrained", "qp"])
@pytest.mark.parametrize("gate_on", [False, True])
def test_a_goal_rate_in_the_compiled_step_is_the_numpy_law_on_the_shifted_goal(panda, law, gate_on):
    """The script's faults (lost, absurd, masked, jumping and outside points, a NaN q, an
    infinite pixel) with a goal rate every cycle: the compiled step feeds it forward in its
    C call (gate in C when on) and commands, drops and gates as the numpy law handed the
    shifted goal s* + rate / g, and as the numpy step fed the rate; the error is s - s*
    (zero for a dropped point); a cycle with the rate is one C call, as one without."""
    rng = np.random.default_rng(11)
    goal, script = _script(panda, rng, n=210)
    rates = [rng.normal(0.0, 15.0, 16) for _ in script]  # [px/s]
    qp = {"backend": "daqp"} if law == "qp" else None

    def controller(accelerate):
        gate = MeasurementGate(panda.rig, velocity_limit=panda.model.velocityLimit)
        return StereoServoController(
            panda.model,
            panda.tool_frame,
            panda.rig,
            POINTS,
            law=law,
            gain=2.0,
            dt=panda.dt,
            qp=qp,
            gate=gate if gate_on else None,
            accelerate=accelerate,
        )

    fed = controller("compiled")
    assert fed.implementation == "compiled" and (fed._gated_step is not None) is gate_on
    fn = fed.law_step.compiled.fn
    entry = "_cost" if law == "qp" else "_run"  # the C call that takes the inputs
    real = getattr(fn, entry)
    calls, per_cycle = [0], []

    def counting(ptr):
        calls[0] += 1
        return real(ptr)

    def tick():
        per_cycle.append(calls[0])
        calls[0] = 0

    setattr(fn, entry, counting)
    a = _run_with_rate(fed, goal, script, rates, panda.dt, tick=tick)
    b = _run_with_rate(controller("numpy"), goal, script, rates, panda.dt)
    c = _run_with_rate(controller("numpy"), goal, script, rates, panda.dt, fed=False)
    without = controller("compiled")
    plain = _run(without, goal, script, panda.dt)  # no rate
    dropped_cycles, moved = 0, 0.0
    for k, (x, y, z) in enumerate(zip(a, b, c)):
        assert x[:3] == y[:3] == z[:3], k  # statuses (or the error), dropped, gate reasons
        if len(x) == 2:
            continue
        assert (x[3] is None) == (y[3] is None) == (z[3] is None), k  # hold factors
        assert x[3] is None or x[3] == pytest.approx(z[3], rel=1e-9), k
        np.testing.assert_allclose(x[4], z[4], rtol=1e-7, atol=1e-9, err_msg=str(k))
        np.testing.assert_allclose(x[4], y[4], rtol=1e-7, atol=1e-9, err_msg=str(k))
        moved += float(np.abs(x[4] - plain[k][4]).sum())
        true = script[k][1] - goal
        if x[1]:  # the dropped points (lost, absurd, masked or gated): zero
            true.reshape(4, 4)[x[1]] = 0.0
            dropped_cycles += 1
        np.testing.assert_allclose(x[5], true, rtol=0, atol=1e-9, err_msg=str(k))
        np.testing.assert_allclose(y[5], true, rtol=0, atol=1e-9, err_msg=str(k))
    assert a[150][0] == "NonFiniteError" and a[200][0] == "NonFiniteError"  # q, then s
    assert dropped_cycles >= 20
    assert moved > 1.0  # the rate acts on the commands
    # the C calls per cycle: one, or with the gate a second when its C pre-test flagged
    assert set(per_cycle) <= ({1, 2} if gate_on else {1})
    assert per_cycle.count(1) >= (75 if gate_on else len(script))
    # only error cycles were redone in numpy, as without the rate: it never needs numpy
    assert fed.law_step.fallbacks == without.law_step.fallbacks <= 2
