"""A law in one file: the registry, and the worked example of docs/laws.md (a weighted stereo
law) registered and run through the numpy step, pink's task and the compiled step."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from conftest import goal_features

from constrained_servo import Law, make_controller, simulate
from constrained_servo.compiled.codegen import find_compiler
from constrained_servo.controller.law_steps import NumpyClosedForm
from constrained_servo.exceptions import InvalidInputError, UnknownNameError
from constrained_servo.geometry.epipolar import gradient_operator
from constrained_servo.laws import CLOSED_FORM_LAWS, LAWS, get_law, register
from constrained_servo.laws.base import ClosedFormLaw, screw_from_normal_matrix
from constrained_servo.laws.registry import camera_of, rows_of, unregister
from constrained_servo.loops.simulation import Scenario

DOC = Path(__file__).resolve().parents[2] / "docs" / "laws.md"
NAME = "weighted-stereo"


def _example() -> dict:
    """Run the page's example (it registers the law) and return its namespace."""
    code = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)[0]
    ns: dict = {}
    exec(compile(code, str(DOC), "exec"), ns)
    return ns


@pytest.fixture(scope="module")
def weighted():
    """The example's class (its law registered as 'weighted-stereo' for the module)."""
    unregister(NAME)
    ns = _example()
    assert isinstance(LAWS[NAME], ns["WeightedStereoLaw"])
    assert ns["trace"].final_error_3d_m < 1e-3  # the page's own run reached its goal
    yield ns["WeightedStereoLaw"]
    unregister(NAME)


def _with(law: ClosedFormLaw):
    register(law, replace=True)
    return law


def test_built_in_laws_are_registered_one_module_each():
    assert [get_law(x).name for x in CLOSED_FORM_LAWS] == ["left", "right", "stereo", "constrained"]
    assert type(get_law("left")) is type(get_law("right"))  # one class, the camera its parameter
    modules = {type(get_law(x)).__module__ for x in CLOSED_FORM_LAWS}
    assert modules == {
        "constrained_servo.laws.monocular",
        "constrained_servo.laws.stereo",
        "constrained_servo.laws.constrained",
    }
    assert camera_of("left") == "left" and camera_of(Law.RIGHT) == "right"
    assert camera_of("stereo") is None and camera_of("qp") is None
    np.testing.assert_array_equal(rows_of("right", 2), [2, 3, 6, 7])
    assert rows_of("constrained", 2) is None and rows_of(Law.QP, 2) is None


def test_registry_rejects_bad_laws():
    with pytest.raises(InvalidInputError, match="already registered"):
        register(type(get_law("stereo"))())
    with pytest.raises(InvalidInputError, match="reserved"):
        register(type("Q", (ClosedFormLaw,), {"name": "qp"})())
    with pytest.raises(InvalidInputError, match="non-empty string"):
        register(ClosedFormLaw())
    with pytest.raises(InvalidInputError, match="ClosedFormLaw"):
        register("stereo")  # type: ignore[type-var]
    with pytest.raises(UnknownNameError, match="no closed-form law named 'qp'"):
        get_law(Law.QP)
    assert get_law(Law.QP, default="stereo") is get_law("stereo")
    with pytest.raises(UnknownNameError, match="valid choices: left, right, stereo"):
        Law.parse("no-such-law")


def test_a_registered_name_is_a_law(weighted):
    law = Law.parse(NAME)
    assert isinstance(law, Law) and law.value == NAME and law == NAME
    assert Law(NAME) is law and get_law(law) is LAWS[NAME]
    assert list(Law) == [Law.LEFT, Law.RIGHT, Law.STEREO, Law.CONSTRAINED, Law.QP]
    with pytest.raises(UnknownNameError, match=NAME):
        Law.parse("weighted")  # the error lists the registered names too


def test_bad_weights_are_rejected(weighted):
    for left, right in ((-1.0, 1.0), (0.0, 0.0), (np.nan, 1.0)):
        with pytest.raises(InvalidInputError, match="camera weights"):
            weighted(left, right)


def test_normal_matrix_matches_its_reference(weighted, panda, rng):
    law = weighted(0.7, 2.0, name="w-check")
    m = 5
    J = rng.normal(size=(4 * m, 6))
    e = rng.normal(scale=4.0, size=4 * m)
    s = rng.uniform(100, 500, size=4 * m)
    B, b0 = gradient_operator(panda.rig.F)
    fused = screw_from_normal_matrix(law.normal_matrix(np.column_stack([J, e]), s, B, b0), 1.3, "w")
    np.testing.assert_allclose(fused, law.screw(J, e, s, panda.rig.F, 1.3), rtol=1e-9)
    # equal weights: eq. 4 itself; (1, 0): the left camera's law
    for weights, other in (((2.0, 2.0), "stereo"), ((1.0, 0.0), "left")):
        w = weighted(*weights, name="w-check")
        ref = get_law(other)
        Je = np.column_stack([J, e])
        rows = ref.rows(m)
        Mw = w.normal_matrix(Je, s, B, b0)
        Mr = ref.normal_matrix(Je if rows is None else Je[rows], s, B, b0)
        scale = weights[0]
        np.testing.assert_allclose(Mw, scale * Mr, rtol=1e-12, atol=1e-9)


def _run(panda, law, steps=150, accelerate="numpy"):
    sc = Scenario.from_setup(panda)
    return simulate(sc, make_controller(panda, law, accelerate=accelerate), steps)


def test_servoes_through_the_numpy_path(weighted, panda):
    c = make_controller(panda, NAME, accelerate="numpy")
    assert c.implementation == "numpy" and isinstance(c.law_step, NumpyClosedForm)
    assert c.law_step.screw.law is LAWS[NAME]
    tr = _run(panda, NAME, 400)
    assert tr.reached and tr.final_error_3d_m < 1e-3
    assert np.isfinite(tr.qdot).all()
    stereo = _run(panda, "stereo", 400)
    assert np.abs(tr.qdot[:50] - stereo.qdot[:50]).max() > 1e-4  # its own path, not eq. 4's


@pytest.mark.parametrize("weights, other", [((1.0, 1.0), "stereo"), ((1.0, 0.0), "left")])
def test_special_weights_are_the_built_in_laws(weighted, panda, weights, other):
    _with(weighted(*weights, name="w-special"))
    try:
        a, b = _run(panda, "w-special", 60), _run(panda, other, 60)
    finally:
        unregister("w-special")
    np.testing.assert_allclose(a.qdot, b.qdot, rtol=1e-8, atol=1e-10)


def test_pink_task_weighs_the_rows(weighted, panda):
    pytest.importorskip("pink")
    import pink

    from constrained_servo.interop.pink import StereoServoTask

    conf = pink.Configuration(panda.model, panda.model.createData(), panda.q_start.copy())
    tasks = {
        law: StereoServoTask(
            panda.rig, panda.tool_frame, panda.points_tool, law=law, accelerate="numpy"
        )
        for law in (NAME, "stereo")
    }
    for t in tasks.values():
        t.set_target(goal_features(panda))
    r = np.sqrt(np.tile(LAWS[NAME].weights, len(panda.points_tool)))
    np.testing.assert_allclose(
        tasks[NAME].compute_error(conf), r * tasks["stereo"].compute_error(conf), rtol=1e-12
    )
    np.testing.assert_allclose(
        tasks[NAME].compute_jacobian(conf),
        r[:, None] * tasks["stereo"].compute_jacobian(conf),
        rtol=1e-12,
    )


@pytest.mark.skipif(find_compiler() is None, reason="no C compiler")
def test_compiled_step_runs_the_registered_law(weighted, panda):
    """The compiled step generates its C from the law's point_share: same commands."""
    a = _run(panda, NAME, 40, accelerate="numpy")
    c = make_controller(panda, NAME, accelerate="compiled")
    assert c.implementation == "compiled"
    b = simulate(Scenario.from_setup(panda), c, 40)
    np.testing.assert_allclose(b.qdot, a.qdot, rtol=1e-7, atol=1e-9)
