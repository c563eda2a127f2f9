"""Symbolic (CasADi) tool kinematics against Pinocchio's."""

import numpy as np
import pinocchio as pin
import pytest

from constrained_servo.compiled.symbolic_kinematics import (
    SUPPORTED_JOINTS,
    kinematics_function,
    model_digest,
)
from constrained_servo.exceptions import UnknownNameError


def _check_against_pinocchio(model, frame, rng, trials=20):
    fk = kinematics_function(model, frame)
    data = model.createData()
    fid = model.getFrameId(frame) if isinstance(frame, str) else frame
    for _ in range(trials):
        q = pin.integrate(model, pin.neutral(model), rng.uniform(-3.0, 3.0, model.nv))
        J_ref = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
        M = data.oMf[fid]
        R, p, J = (np.asarray(x) for x in fk(q))
        np.testing.assert_allclose(R, M.rotation, rtol=0, atol=1e-12)
        np.testing.assert_allclose(p.ravel(), M.translation, rtol=0, atol=1e-12)
        np.testing.assert_allclose(J, J_ref, rtol=0, atol=1e-12)


def test_shipped_robots_match_pinocchio(setup, rng):
    _check_against_pinocchio(setup.model, setup.tool_frame, rng)


def _every_joint_model(rng):
    model = pin.Model()
    parent = 0
    for kind in SUPPORTED_JOINTS:
        if kind.endswith("Unaligned"):
            axis = rng.normal(size=3)
            joint = getattr(pin, kind)(axis / np.linalg.norm(axis))
        else:
            joint = getattr(pin, kind)()
        place = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(scale=0.3, size=3))
        parent = model.addJoint(parent, joint, place, f"j_{kind}")
    tool = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(scale=0.2, size=3))
    model.addFrame(pin.Frame("tool", parent, tool, pin.FrameType.OP_FRAME))
    return model


def test_every_supported_joint_type_matches_pinocchio(rng):
    model = _every_joint_model(rng)
    assert model.nq > model.nv  # the unbounded joints take (cos, sin)
    _check_against_pinocchio(model, "tool", rng)


def test_jacobian_matches_finite_differences_of_the_pose(panda):
    fk = kinematics_function(panda.model, panda.tool_frame)
    q = panda.q_start + 0.1
    R, p, J = (np.asarray(x) for x in fk(q))
    h = 1e-6
    for k in range(panda.model.nv):
        dq = np.zeros(panda.model.nv)
        dq[k] = h
        Rp, pp, _ = (np.asarray(x) for x in fk(q + dq))
        Rm, pm, _ = (np.asarray(x) for x in fk(q - dq))
        np.testing.assert_allclose((pp - pm).ravel() / (2 * h), J[:3, k], atol=1e-7)
        W = (Rp - Rm) / (2 * h) @ R.T  # [omega]x
        np.testing.assert_allclose([W[2, 1], W[0, 2], W[1, 0]], J[3:, k], atol=1e-7)


def test_unsupported_joint_type_lists_the_supported_ones():
    model = pin.Model()
    j = model.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "ball")
    model.addFrame(pin.Frame("tool", j, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    with pytest.raises(UnknownNameError, match="JointModelSpherical.*valid choices: JointModelRX"):
        kinematics_function(model, "tool")


def test_model_digest_changes_with_the_chain(panda):
    a = model_digest(panda.model, panda.tool_frame)
    assert a == model_digest(pin.Model(panda.model), panda.tool_frame)
    other = pin.Model(panda.model)
    X = other.jointPlacements[3]
    other.jointPlacements[3] = pin.SE3(X.rotation, X.translation + 1e-9)
    assert model_digest(other, panda.tool_frame) != a
