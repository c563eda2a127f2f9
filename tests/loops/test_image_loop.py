"""Image-in-the-loop runs: camera timing, latency and prediction, lost tags, convergence."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import panda_world

from constrained_servo import ControlStatus, load_robot, make_controller
from constrained_servo.loops.image_loop import CameraTiming, simulate_images
from constrained_servo.qp import QPOptions
from constrained_servo.world.kinematic import KinematicWorld


@pytest.fixture(scope="module")
def panda():
    return load_robot("panda")


def _overshoot(trace) -> float:
    """How far the points' centroid went past the goal, as a fraction of the start distance."""
    c = trace.points_world.mean(axis=1)
    cg = trace.goal_points_world.mean(axis=0)
    u = c[0] - cg
    dist = np.linalg.norm(u)
    return float(-min(0.0, ((c - cg) @ (u / dist)).min()) / dist)


def test_camera_timing_and_trace_keys(panda):
    c = make_controller(panda, "constrained", gain=2.0, dt=0.002)
    tr = simulate_images(panda, c, KinematicWorld(panda), 500, timing=CameraTiming(25.0, 0.06))
    assert len(tr.extra["frame_time_s"]) == 26  # t = 0, 0.04, ..., 1.0
    np.testing.assert_allclose(np.diff(tr.extra["frame_time_s"]), 0.04, atol=0.002)
    # nothing is measured before the first frame arrives, 60 ms after capture
    waiting = tr.extra["status"][:30]
    assert waiting == [ControlStatus.STOPPED_NO_POINTS.value] * 30
    assert tr.extra["status"][30] == ControlStatus.OK.value
    np.testing.assert_array_equal(tr.qdot[:30], 0.0)
    assert tr.extra["world"] == "kinematic" and tr.extra["latency_s"] == 0.06
    assert tr.extra["camera_rate_hz"] == 25.0 and tr.extra["detected_fraction"] == 1.0
    assert len(tr.q) == 501 and len(tr.extra["detected"]) == 26
    assert CameraTiming(30.0).latency == pytest.approx(1 / 30)  # default: one camera period


def test_prediction_removes_the_overshoot_of_a_late_camera(panda):
    """g = 8/s with 100 ms latency and a 30 Hz hold overshoots; predicting the features does not."""
    runs = {}
    for predict in (False, True):
        c = make_controller(panda, "stereo", gain=8.0, dt=0.002)
        runs[predict] = simulate_images(
            panda, c, KinematicWorld(panda), 1500, timing=CameraTiming(30.0, 0.1, predict)
        )
    assert _overshoot(runs[False]) > 0.1
    assert _overshoot(runs[True]) < 0.01
    assert runs[True].final_error_3d_m < 1e-6


def test_hidden_point_is_dropped_then_recovered(panda):
    world = KinematicWorld(panda)
    c = make_controller(panda, "constrained", gain=3.0, dt=0.002)

    def on_step(k, q, out):
        world.hidden[2] = 100 <= k < 600  # one second without point 2

    tr = simulate_images(panda, c, world, 2000, on_step=on_step)
    statuses = tr.extra["status"]
    assert ControlStatus.REDUCED.value in statuses[150:600]
    assert all(d == [2] for d, st in zip(tr.extra["dropped"], statuses) if st == "reduced")
    assert statuses[-1] == ControlStatus.OK.value
    assert tr.final_error_3d_m < 1e-5
    assert tr.extra["detected_fraction"] < 1.0


def test_invalid_timing():
    with pytest.raises(ValueError, match="camera rate"):
        CameraTiming(0.0)
    with pytest.raises(ValueError, match="latency"):
        CameraTiming(30.0, -0.01)


# -- the MuJoCo world: rendered images, the tag tracker --------------------------------
@pytest.fixture(scope="module")
def world(panda):
    yield from panda_world(panda)


class _Occluded:
    """The world with a white card over one tag of the left image during [t0, t1)."""

    def __init__(self, world, point: int, t0: float, t1: float) -> None:
        self.world, self.point, self.t0, self.t1 = world, point, t0, t1

    def __getattr__(self, name):
        return getattr(self.world, name)

    def render(self):
        frame = self.world.render()
        if self.t0 - 1e-9 <= self.world.time < self.t1 - 1e-9:  # time accumulates round-off
            u, v = self.world.rig.left.project(self.world.points_world()[self.point]).pixels[0]
            left = frame.left.copy()
            left[max(0, int(v) - 40) : int(v) + 40, max(0, int(u) - 40) : int(u) + 40] = 255
            frame = frame._replace(left=left)
        return frame


@pytest.mark.parametrize("law", ["left", "right", "stereo", "constrained", "qp"])
def test_converges_from_rendered_images(panda, world, law):
    qp = QPOptions(backend="daqp") if law == "qp" else None
    c = make_controller(panda, law, gain=3.0, dt=0.004, qp=qp)
    tr = simulate_images(panda, c, world, 500)  # 2 s simulated, 30 Hz camera
    start = np.linalg.norm(tr.points_world[0] - tr.goal_points_world, axis=1).mean()
    assert tr.extra["detected_fraction"] == 1.0
    assert tr.final_error_3d_m < 0.01 * start  # the noiseless detector: ~0.1 px, sub-mm
    assert tr.final_error_3d_m < 3e-3 if law in ("left", "right") else tr.final_error_3d_m < 1e-3
    assert tr.extra["world"] == "mujoco"


def test_a_tag_hidden_for_one_second(panda, world):
    c = make_controller(panda, "constrained", gain=3.0, dt=0.004)
    tr = simulate_images(panda, c, _Occluded(world, 1, 0.3, 1.3), 750)
    det = np.array(tr.extra["detected"])
    times = np.array(tr.extra["frame_time_s"])
    hidden = (times >= 0.3 - 1e-9) & (times < 1.3 - 1e-9)
    assert not det[hidden, 1].any() and det[~hidden].all()
    assert "reduced" in tr.extra["status"]
    assert tr.final_error_3d_m < 1e-3
