"""The QP law under failure: data guard, time budget, pinned second stage, fallback chain."""

import dataclasses
import warnings

import numpy as np
import pytest
from qp_helpers import BACKENDS, features, goal_features

from constrained_servo import SolverError, load_robot, make_controller
from constrained_servo.exceptions import UnsafeQPDataError
from constrained_servo.qp import QPOptions, QPProblem, make_backend
from constrained_servo.qp.backends import SolveBudget
from constrained_servo.qp.law import STATUSES, unsafe_data
from constrained_servo.qp.priority import stage_is_pinned


def _cycle(setup, opts, big=None, q=None):
    ctrl = make_controller(setup, "qp", qp=opts, posture_gain=0.5)
    q = setup.q_start if q is None else q
    s, s_goal = features(setup, q), goal_features(setup)
    if big is not None:
        s[0] = big
    ctrl.kin.update(q)
    return ctrl, ctrl.law_step.qp.build(ctrl.kin, ctrl.image_jacobian(s, s_goal), s - s_goal, s)


@pytest.mark.parametrize("bad", [np.inf, np.nan, 1e11])
def test_guard_names_the_bad_array(bad):
    p = QPProblem(np.eye(2), np.array([0.0, bad]), lb=-np.ones(2), ub=np.ones(2))
    assert unsafe_data(p).startswith("q ")
    assert unsafe_data(QPProblem(np.eye(2), np.zeros(2), lb=-np.ones(2), ub=np.ones(2))) is None


@pytest.mark.parametrize("big", [1e50, 1e300])
def test_absurd_data_never_reaches_a_solver(panda, big):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numpy overflow notes while building
        ctrl, cyc = _cycle(panda, QPOptions(backend="proxsuite"), big)
    assert unsafe_data(cyc.problem) is not None
    with pytest.raises(UnsafeQPDataError):
        ctrl.law_step.qp.solve(cyc)

    def must_not_be_called(*args, **kwargs):
        raise AssertionError("the solver was called with absurd data")

    ctrl.law_step.qp.backend.solve = must_not_be_called
    called = []
    with pytest.warns(RuntimeWarning, match="zero joint velocity"):
        step = ctrl.law_step.qp.solve_cycle(cyc, fallback=lambda: called.append(1) or np.ones(7))
    assert step.info["status"] == "zero-fallback" and step.info["qp_fallback"]
    assert "rejected before the solver" in step.info["fallback_cause"]
    assert not called  # garbage in: the closed form would obey it too
    assert np.all(step.qdot == 0.0)


def test_normal_data_passes_the_guard(panda):
    _, cyc = _cycle(panda, QPOptions(backend="daqp"))
    assert unsafe_data(cyc.problem) is None


@pytest.mark.parametrize(
    "spec", [b for b in BACKENDS if b.split(":")[-1] in ("osqp", "proxqp", "proxsuite")]
)
def test_budget_caps_a_hard_solve(panda, spec):
    """Absurd data given to a backend directly (the guard bypassed) stops at the iteration cap."""
    _, cyc = _cycle(panda, QPOptions(backend="daqp"), 1e50)
    backend = make_backend(spec, budget=SolveBudget(0.01, 20))
    with pytest.raises(SolverError):
        backend.solve(cyc.problem.copy())


def test_budget_reaches_every_backend_setting():
    for spec in BACKENDS:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            b = make_backend(spec, budget=SolveBudget(0.004, 77))
        text = repr(b.settings)
        assert "77" in text, (spec, b.settings)  # the iteration cap in the solver's own name
        assert b.max_iter == 77
    assert make_backend("daqp").settings["iter_limit"] == make_backend("daqp").default_max_iter


def _stage(A, h):
    A = np.asarray(A, float)
    k = A.shape[1]
    return QPProblem(np.eye(k), np.zeros(k), np.asarray(A, float), np.asarray(h, float))


def test_pinned_stage_detection_against_sampling(rng):
    # k = 1: +z and -z both blocked at zero slack
    assert stage_is_pinned(_stage([[1.0], [-2.0]], [0.0, 0.0]))
    assert not stage_is_pinned(_stage([[1.0], [2.0]], [0.0, 0.0]))
    assert not stage_is_pinned(_stage([[1.0], [-2.0]], [0.0, 1e-3]))  # slack: z < 0 is feasible
    for _ in range(60):
        k = int(rng.integers(2, 4))
        A = rng.normal(size=(int(rng.integers(k, k + 4)), k))
        pinned = stage_is_pinned(_stage(A, np.zeros(A.shape[0])))
        # independent evidence: some direction z with A z <= 0 exists iff not pinned
        dirs = rng.normal(size=(20000, k))
        free = np.any(np.all(dirs @ A.T <= 0.0, axis=1))
        if free:
            assert not pinned
        elif not pinned:  # sampling may miss a thin cone: check with a tiny LP of our own
            from scipy.optimize import linprog

            best = max(
                -linprog(-d, A_ub=A, b_ub=np.zeros(len(A)), bounds=[(-1, 1)] * k).fun
                for d in np.vstack([np.eye(k), -np.eye(k)])
            )
            assert best > 1e-9


def _pinned_case(setup):
    """Panda start with joint 0..5 driven to their bounds: no self-motion is left."""
    q = setup.q_start.copy()
    lo, hi = setup.model.lowerPositionLimit, setup.model.upperPositionLimit
    return q, lo, hi


def test_stage2_failure_commands_stage1_not_zero(panda, monkeypatch):
    opts = QPOptions(backend="daqp", secondary=("posture",))
    ctrl, cyc = _cycle(panda, opts)
    x1 = ctrl.law_step.qp._stage1(cyc)

    def fail(*args):
        raise SolverError("stage 2 broke")

    ctrl.law_step.qp._stage2.solve = fail
    monkeypatch.setattr("constrained_servo.qp.law.line_stage", fail)  # the Panda's one direction
    with pytest.warns(RuntimeWarning, match="stage-1 solution"):
        step = ctrl.law_step.qp.solve_cycle(cyc)
    assert step.info["status"] == "stage1-only" and step.info["qp_fallback"]
    np.testing.assert_allclose(step.qdot, x1, atol=1e-12)
    assert np.abs(step.qdot).max() > 1e-3  # not locked at zero


def test_stage1_failure_uses_the_closed_form_clipped(panda):
    opts = QPOptions(backend="osqp", settings={"max_iter": 1})
    ctrl, cyc = _cycle(panda, opts)
    lb, ub = cyc.problem.lb.copy(), cyc.problem.ub.copy()
    wild = np.linspace(-50.0, 50.0, 7)
    with pytest.warns(RuntimeWarning, match="closed-form law"):
        step = ctrl.law_step.qp.solve_cycle(cyc, fallback=lambda: wild)
    assert step.info["status"] == "closed-form-fallback"
    assert np.all(step.qdot >= lb) and np.all(step.qdot <= ub)
    np.testing.assert_array_equal(step.qdot, np.clip(wild, lb, ub))


def test_failing_fallback_ends_at_zero_and_warns_once(panda):
    from constrained_servo import SingularTaskError

    opts = QPOptions(backend="osqp", settings={"max_iter": 1})
    ctrl = make_controller(panda, "qp", qp=opts)
    s, s_goal = features(panda, panda.q_start), goal_features(panda)

    def broken():
        raise SingularTaskError("closed form singular")

    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        for _ in range(5):
            ctrl.kin.update(panda.q_start)
            J = ctrl.image_jacobian(s, s_goal)
            step = ctrl.law_step.qp.compute(ctrl.kin, J, s - s_goal, s, fallback=broken)
            assert step.info["status"] == "zero-fallback"
    assert sum("zero joint velocity" in str(w.message) for w in rec) == 1
    ctrl.law_step.qp.reset()  # a new episode warns again
    with pytest.warns(RuntimeWarning, match="zero joint velocity"):
        ctrl.law_step.qp.compute(ctrl.kin, J, s - s_goal, s, fallback=broken)


def test_failed_persistent_solver_is_reset(panda):
    opts = QPOptions(backend="daqp")
    ctrl, cyc = _cycle(panda, opts)
    law = ctrl.law_step.qp
    law.solve_cycle(cyc)
    resets = []
    real_reset = law.backend.reset
    law.backend.reset = lambda: (resets.append(1), real_reset())
    law.backend.solve = lambda p: (_ for _ in ()).throw(RuntimeError("solver crashed"))
    with pytest.warns(RuntimeWarning):
        step = law.solve_cycle(cyc)
    assert resets and step.info["status"] == "zero-fallback"
    assert "solver crashed" in step.info["fallback_cause"]


def test_status_is_ok_on_a_normal_cycle(panda):
    _, cyc = _cycle(panda, QPOptions(backend="daqp", secondary=("posture",)))
    law = make_controller(
        panda, "qp", qp=QPOptions(backend="daqp", secondary=("posture",))
    ).law_step.qp
    step = law.solve_cycle(cyc)
    assert step.info["status"] == "ok" and not step.info["qp_fallback"]
    assert set(STATUSES) >= {step.info["status"]}
    assert not step.info["over_budget"]


def test_ur5_elbow_singularity_is_not_a_failure():
    """Stage 2 at a stretched elbow: proxsuite used to report it infeasible (zero lock-up)."""
    ur5 = load_robot("ur5")
    q = ur5.q_start.copy()
    q[2] = 0.0
    for spec in [b for b in ("proxsuite", "qpsolvers:proxqp", "daqp") if b in BACKENDS]:
        ctrl = make_controller(
            ur5, "qp", qp=QPOptions(backend=spec, secondary=("posture",)), posture_gain=0.5
        )
        s = features(ur5, q)
        out = ctrl.compute(q, s, goal_features(ur5))
        assert out.info["status"] == "ok", (spec, out.info)
        assert np.abs(out.qdot).max() > 1e-4


def test_acceleration_limit_as_qp_bounds(panda):
    a = 2.0
    ctrl = make_controller(panda, "qp", qp=QPOptions(backend="daqp", acceleration_limit=a))
    s_goal = goal_features(panda)
    s_goal = s_goal + 40.0  # a large error asks for a large step
    prev = np.zeros(7)
    q = panda.q_start.copy()
    for _ in range(5):
        out = ctrl.compute(q, features(panda, q), s_goal)
        assert np.all(np.abs(out.qdot - prev) <= a * ctrl.dt + 1e-9)
        prev = out.qdot
        q = q + out.qdot * ctrl.dt
    assert np.abs(prev).max() > 3 * a * ctrl.dt  # it did accelerate, step by step


def test_options_check_the_new_fields():
    from constrained_servo import InvalidInputError

    with pytest.raises(InvalidInputError, match="time_budget"):
        QPOptions(time_budget=0.0)
    with pytest.raises(InvalidInputError, match="max_iter"):
        QPOptions(max_iter=0)
    with pytest.raises(InvalidInputError, match="acceleration_limit"):
        QPOptions(acceleration_limit=-1.0)
    assert QPOptions(acceleration_limit=[1, 2]).acceleration_limit == (1.0, 2.0)


def test_line_stage_is_the_solved_second_stage(panda):
    """The closed form of a one-direction second stage against daqp on the same QP."""
    from constrained_servo.qp.backends import make_backend
    from constrained_servo.qp.priority import line_stage, null_space_basis, secondary_stage

    rng = np.random.default_rng(4)
    backend = make_backend("daqp")
    clipped = 0
    cycles = [
        _cycle(
            panda,
            QPOptions(
                backend="daqp", secondary=("posture", "joint-limits"), visibility_margin=margin
            ),
        )
        for margin in (None, 20.0)
    ]
    for trial in range(40):
        ctrl, cyc = cycles[trial % 2]
        x1 = ctrl.law_step.qp._stage1(cyc)
        Z = null_space_basis(cyc.primary_hessian)
        assert Z.shape[1] == 1
        prob = cyc.problem
        # random task data, and bounds narrowed around x1 so that some trials clip
        A = rng.normal(size=(3, 7))
        rows = ((1.0, type(cyc.task_rows[0][1])(A, rng.normal(size=3))),)
        width = 10.0 ** rng.uniform(-4, 0)
        lb, ub = np.maximum(prob.lb, x1 - width), np.minimum(prob.ub, x1 + width)
        narrowed = dataclasses.replace(prob, lb=lb, ub=ub)
        z = line_stage(Z[:, 0], x1, rows, narrowed, 1e-10)
        st = secondary_stage(Z, x1, rows, narrowed, 1e-10)
        z_qp = backend.solve(st.problem).x[0]
        assert z == pytest.approx(z_qp, rel=1e-7, abs=1e-12)
        free = -st.problem.q[0] / st.problem.P[0, 0]
        clipped += not np.isclose(z, free)
    assert 5 < clipped < 35  # both the interior and the clipped cases are exercised
