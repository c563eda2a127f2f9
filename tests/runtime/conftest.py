"""Fixtures of the runtime's test files: the fake runner's features, rendered pairs, videos."""

from __future__ import annotations

import pytest
from runtime_helpers import open_sim, videos  # noqa: F401  (videos: a fixture)

from constrained_servo import KinematicState
from constrained_servo.loops.image_loop import Measurement


def _features(setup, q):
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q)
    return setup.rig.features(kin.points_world(setup.points_tool))


@pytest.fixture(scope="module")
def start_features(panda):
    return _features(panda, panda.q_start)


@pytest.fixture(scope="module")
def frames(panda):
    """Rendered pairs along a short motion, and the goal features."""
    with open_sim(panda) as sim:
        goal = Measurement(panda)(sim.render_at(panda.q_goal))[0]
        out = [sim.render_at(panda.q_start + 0.02 * k) for k in range(4)]
    return out, goal
