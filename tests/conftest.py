"""Shared fixtures: robots, random generic rigs, seeded generators."""

from __future__ import annotations

import numpy as np
import pytest

from constrained_servo import Camera, KinematicState, StereoRig, load_robot, look_at

ROBOTS = ("panda", "ur5")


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
        K = np.array([[f, rng.uniform(-2, 2), rng.uniform(280, 360)],
                      [0.0, f * rng.uniform(0.95, 1.05), rng.uniform(200, 280)],
                      [0.0, 0.0, 1.0]])
        cams.append(Camera(K, look_at(eye, target, up), 640, 480))
    return StereoRig(*cams)


def random_points(rng: np.random.Generator, m: int, scale: float = 0.1) -> np.ndarray:
    return rng.normal(scale=scale, size=(m, 3))


def goal_features(setup) -> np.ndarray:
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    return setup.rig.features(kin.points_world(setup.points_tool))
