"""Shared fixtures: robots, random generic rigs, seeded generators."""

from __future__ import annotations

import os

import numpy as np
import pytest

from constrained_servo import Camera, KinematicState, StereoRig, load_robot, look_at

ROBOTS = ("panda", "ur5")

# MuJoCo picks its OpenGL backend when first imported: headless EGL unless told otherwise,
# whichever test module imports it first.
os.environ.setdefault("MUJOCO_GL", "egl")


def no_gl(error: Exception) -> None:
    """Skip a test that needs offscreen rendering, or fail it when CI requires rendering
    (CONSTRAINED_SERVO_REQUIRE_GL set), so that a missing EGL never passes silently."""
    msg = f"no offscreen OpenGL: {error}"
    if os.environ.get("CONSTRAINED_SERVO_REQUIRE_GL"):
        pytest.fail(msg + " (required: CONSTRAINED_SERVO_REQUIRE_GL is set)")
    pytest.skip(msg)


def panda_world(panda):
    """The Panda's MuJoCo world for a module-scoped fixture (``yield from``): skipped, or
    failed under CI, without offscreen rendering; closed after the module."""
    from constrained_servo.exceptions import RenderError

    try:
        from constrained_servo.world import MujocoWorld

        w = MujocoWorld(panda)
    except RenderError as e:
        no_gl(e)
    yield w
    w.close()


@pytest.fixture(scope="session", params=ROBOTS)
def setup(request):
    """Each shipped robot setup."""
    return load_robot(request.param)


@pytest.fixture(scope="session")
def panda():
    return load_robot("panda")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def random_rig(rng: np.random.Generator, target=(0.0, 0.0, 0.0)) -> StereoRig:
    """A generic rig: two cameras 0.8-1.5 m from ``target``, random baseline and roll."""
    cams = []
    for _ in range(2):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        eye = np.asarray(target) + rng.uniform(0.8, 1.5) * direction
        up = rng.normal(size=3)
        f = rng.uniform(400, 900)
        K = np.array(
            [
                [f, rng.uniform(-2, 2), rng.uniform(280, 360)],
                [0.0, f * rng.uniform(0.95, 1.05), rng.uniform(200, 280)],
                [0.0, 0.0, 1.0],
            ]
        )
        cams.append(Camera(K, look_at(eye, target, up), 640, 480))
    return StereoRig(*cams)


def random_points(rng: np.random.Generator, m: int, scale: float = 0.1) -> np.ndarray:
    return rng.normal(scale=scale, size=(m, 3))


def goal_features(setup) -> np.ndarray:
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    return setup.rig.features(kin.points_world(setup.points_tool))
