"""Every installed backend against a brute-force active-set reference."""

import itertools

import numpy as np
import pytest
from qp_helpers import BACKENDS

from constrained_servo import InfeasibleProblemError, SolverError
from constrained_servo.qp import QPProblem, make_backend


def _random_qp(rng, n=3, k=2):
    L = rng.normal(size=(n, n))
    P = L @ L.T + 0.1 * np.eye(n)
    q = rng.normal(scale=3.0, size=n)
    G = rng.normal(size=(k, n))
    h = rng.uniform(0.2, 1.0, size=k)
    lb, ub = -rng.uniform(0.2, 1.0, n), rng.uniform(0.2, 1.0, n)
    return QPProblem(P, q, G, h, lb=lb, ub=ub)


def _brute_force(p: QPProblem) -> np.ndarray:
    """Minimum over every active set (each bound lower/upper/free, each row active/not)."""
    n = p.n
    rows = [(-np.eye(n)[i], -p.lb[i], np.eye(n)[i], p.ub[i]) for i in range(n)]
    best, best_x = np.inf, None
    for box in itertools.product((0, 1, 2), repeat=n):
        for act in itertools.product((0, 1), repeat=p.G.shape[0]):
            C = [rows[i][0] if c == 1 else rows[i][2] for i, c in enumerate(box) if c]
            d = [rows[i][1] if c == 1 else rows[i][3] for i, c in enumerate(box) if c]
            C += [p.G[j] for j, a in enumerate(act) if a]
            d += [p.h[j] for j, a in enumerate(act) if a]
            r = len(C)
            K = np.zeros((n + r, n + r))
            K[:n, :n] = p.P
            if r:
                K[:n, n:] = np.array(C).T
                K[n:, :n] = np.array(C)
            rhs = np.concatenate([-p.q, np.array(d, float)])
            try:
                x = np.linalg.solve(K, rhs)[:n]
            except np.linalg.LinAlgError:
                continue
            if p.violation(x) <= 1e-9 and p.objective(x) < best:
                best, best_x = p.objective(x), x
    return best_x


@pytest.mark.parametrize("backend", BACKENDS)
def test_backend_matches_brute_force_and_reuses_its_solver(backend, rng):
    solver = make_backend(backend)
    for _ in range(6):  # same structure each time: persistent solvers take the update path
        p = _random_qp(rng)
        ref = _brute_force(p)
        x = solver.solve(p).x
        assert np.allclose(x, ref, atol=1e-6, rtol=0), (x, ref)
    p = _random_qp(rng, n=4, k=3)  # new structure: a new setup
    assert np.allclose(solver.solve(p).x, _brute_force(p), atol=1e-6)
    p = QPProblem(p.P, p.q, lb=p.lb, ub=p.ub)  # bounds only
    assert np.allclose(
        solver.solve(p).x,
        _brute_force(QPProblem(p.P, p.q, np.zeros((0, 4)), np.zeros(0), lb=p.lb, ub=p.ub)),
        atol=1e-6,
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_infeasible_problem_raises(backend):
    p = QPProblem(
        np.eye(2),
        np.zeros(2),
        G=np.array([[1.0, 0.0]]),
        h=np.array([-1.0]),
        lb=np.zeros(2),
        ub=np.ones(2),
    )
    with pytest.raises(SolverError):
        make_backend(backend).solve(p)


def test_direct_backends_name_infeasibility():
    p = QPProblem(
        np.eye(2),
        np.zeros(2),
        G=np.array([[1.0, 0.0]]),
        h=np.array([-1.0]),
        lb=np.zeros(2),
        ub=np.ones(2),
    )
    for backend in ("daqp", "osqp", "proxsuite"):
        if backend in BACKENDS:
            with pytest.raises(InfeasibleProblemError):
                make_backend(backend).solve(p)


def test_iteration_limit_is_a_solver_error(rng):
    solver = make_backend("osqp", {"max_iter": 1})
    with pytest.raises(SolverError, match="maximum iterations"):
        solver.solve(_random_qp(rng))
