"""One way into the controller: the compiled step falls back to its numpy twin inside the
step (controller/fallback.py), and the compiled step stays on with the gate."""

import inspect

import numpy as np
import pytest
from conftest import goal_features

import constrained_servo.controller.controller as controller_module
from constrained_servo import ControlStatus, KinematicState, NonFiniteError, make_controller
from constrained_servo.compiled.codegen import find_compiler
from constrained_servo.controller.config import LawConfig
from constrained_servo.controller.fallback import RawInputs, WithFallback
from constrained_servo.controller.law_steps import make_law_step
from constrained_servo.exceptions import CompiledSolveFailed

needs_cc = pytest.mark.skipif(find_compiler() is None, reason="needs a C compiler")


def _features(setup, q):
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q)
    return setup.rig.features(kin.points_world(setup.points_tool))


def test_the_controller_holds_no_retry():
    source = inspect.getsource(controller_module)
    assert "CompiledSolveFailed" not in source and "compute_with" not in source
    cls = controller_module.StereoServoController
    body = inspect.getsource(cls.compute)
    code = body[body.index('"""', body.index('"""') + 3) + 3 :]  # after the docstring
    inner = inspect.getsource(cls._compute)  # compute's one path (after the feed-forward)
    assert "self._compute(" in code and "self._step.step(" not in code
    assert inner.count("self._step.step(") == 1
    assert len(code.strip().splitlines()) <= 20 and len(inner.strip().splitlines()) <= 30


class _FailingCompiled:
    """A stand-in compiled step whose every cycle fails as a C check does."""

    implementation = "compiled"
    checks_inputs = True

    def __init__(self) -> None:
        self.calls = 0
        self.resets = 0
        self.last_q = np.zeros(7)

    def step(self, q, s, s_goal, visible, previous_qdot, s_goal_rate=None):
        self.calls += 1
        self.rate = s_goal_rate
        raise CompiledSolveFailed("injected")

    def needs_strict_pass(self) -> bool:
        return False

    def reset(self) -> None:
        self.resets += 1


def _numpy_step(panda, law="constrained"):
    config = LawConfig(
        law=__import__("constrained_servo").Law.parse(law),
        rig=panda.rig,
        points_tool=panda.points_tool,
        gain=1.0,
        gain_schedule=None,
        dt=panda.dt,
        damping=panda.damping,
        q_rest=None,
        posture_gain=0.0,
    )
    kin = KinematicState(panda.model, panda.tool_frame)
    return make_law_step(config, kin, "numpy", None).numpy


def test_with_fallback_runs_the_numpy_twin_on_the_raw_inputs(panda):
    compiled, numpy_step = _FailingCompiled(), _numpy_step(panda)
    step = WithFallback(compiled, numpy_step)
    raw = RawInputs(_numpy_step(panda))
    sg = goal_features(panda)
    s = _features(panda, panda.q_start)
    s[4:8] = np.nan  # a lost point: the raw inputs as a tracker gives them
    out = step.step(panda.q_start, s, sg, None, None)
    ref = raw.step(panda.q_start, s, sg, None, None)
    assert compiled.calls == 1 and step.fallbacks == 1 and step.needs_strict_pass()
    np.testing.assert_array_equal(out.qdot, ref.qdot)
    assert out.status == ControlStatus.REDUCED and out.info["dropped"] == [1]
    assert not hasattr(step, "fn")  # looked up on the compiled step, which has none
    s[0] = np.inf  # the numpy twin raises the detailed error
    with pytest.raises(NonFiniteError, match="infinite"):
        step.step(panda.q_start, s, sg, None, None)
    step.reset()
    assert compiled.resets == 1 and not step._fell_back


def test_the_numpy_twin_redoes_a_cycle_with_its_goal_rate(panda):
    """A failed compiled cycle with a goal rate is redone in numpy with the rate: the law on
    the shifted goal s* + rate / g, the error s - s* (zero for the lost point)."""
    compiled, numpy_step = _FailingCompiled(), _numpy_step(panda)
    step = WithFallback(compiled, numpy_step)
    raw = RawInputs(_numpy_step(panda))
    sg = goal_features(panda)
    s = _features(panda, panda.q_start)
    s[4:8] = np.nan
    rate = np.random.default_rng(5).normal(0.0, 20.0, sg.size)
    out = step.step(panda.q_start, s, sg, None, None, rate)
    assert compiled.rate is rate and step.fallbacks == 1
    ref = raw.step(panda.q_start, s, sg + rate / numpy_step.config.gain, None, None)
    np.testing.assert_allclose(out.qdot, ref.qdot, rtol=0, atol=1e-12)
    expected = s - sg
    expected[4:8] = 0.0
    np.testing.assert_allclose(out.error, expected, rtol=0, atol=1e-9)
    assert out.status == ControlStatus.REDUCED and out.info["dropped"] == [1]
    rate[2] = np.nan
    with pytest.raises(NonFiniteError, match="s_goal_rate"):
        step.step(panda.q_start, s, sg, None, None, rate)


@needs_cc
def test_a_failed_compiled_cycle_is_redone_inside_the_step(panda):
    c = make_controller(panda, "constrained", accelerate="compiled")
    ref = make_controller(panda, "constrained", accelerate="numpy")
    assert isinstance(c.law_step, WithFallback) and c.implementation == "compiled"
    sg = goal_features(panda)
    s = _features(panda, panda.q_start) + np.random.default_rng(3).normal(0, 0.3, sg.size)
    real = c.law_step._run

    def fail_once(*args):
        c.law_step._run = real
        raise CompiledSolveFailed("injected")

    c.law_step._run = fail_once
    out = c.compute(panda.q_start, s, sg, now=0.0)
    np.testing.assert_allclose(out.qdot, ref.compute(panda.q_start, s, sg, now=0.0).qdot)
    assert c.law_step.fallbacks == 1
    again = c.compute(panda.q_start, s, sg, now=0.01)  # the compiled step again
    assert c.law_step.fallbacks == 1
    np.testing.assert_allclose(again.qdot, out.qdot, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(c.kin.q, panda.q_start)  # the lazy kinematics follow


def _glitch_sequence(panda, n=40):
    """(q, s) per cycle of a servo run with held frames and a glitch of point 2."""
    rng = np.random.default_rng(7)
    c = make_controller(panda, "constrained", accelerate="numpy", gate=True, gain=2.0)
    sg = goal_features(panda)
    q, seq, s = panda.q_start.copy(), [], None
    for k in range(n):
        if k % 3 == 0 or s is None:  # a camera at a third of the loop rate: frames held
            s = _features(panda, q) + rng.normal(0.0, 0.1, sg.size)
        feats = s.copy()
        if 12 <= k <= 14:
            feats[8:10] += (60.0, -45.0)  # point 2, left image: a false detection
        seq.append((q.copy(), feats))
        out = c.compute(q, feats, sg, now=k * panda.dt)
        q = KinematicState(panda.model, panda.tool_frame).integrate(q, out.qdot, panda.dt)
    return seq, sg


@needs_cc
@pytest.mark.parametrize("law", ["constrained", "stereo", "qp"])
def test_compiled_with_the_gate_equals_numpy_with_the_gate(panda, law):
    qp = {"backend": "daqp"} if law == "qp" else None
    seq, sg = _glitch_sequence(panda)
    comp = make_controller(panda, law, accelerate="compiled", gate=True, gain=2.0, qp=qp)
    ref = make_controller(panda, law, accelerate="numpy", gate=True, gain=2.0, qp=qp)
    assert comp.implementation == "compiled" and ref.implementation == "numpy"
    flagged = 0
    for k, (q, s) in enumerate(seq):
        a = comp.compute(q, s, sg, now=k * panda.dt)
        b = ref.compute(q, s, sg, now=k * panda.dt)
        np.testing.assert_allclose(a.qdot, b.qdot, rtol=0, atol=1e-8)
        np.testing.assert_allclose(a.screw, b.screw, rtol=0, atol=1e-8)
        assert a.status == b.status
        ga, gb = a.info and a.info.get("gate"), b.info and b.info.get("gate")
        assert ga == gb
        if ga:
            flagged += 1
            assert set(ga) == {2} and a.status == ControlStatus.REDUCED
    assert flagged >= 3  # the glitch was seen and dropped on every glitched cycle
    assert comp.law_step.fallbacks == 0  # the compiled step ran every cycle, gate on
