"""The detection worker (ProcessMeasure): the in-process features, and its failures."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from runtime_helpers import frame_sizes, segment_exists

from constrained_servo.exceptions import DeviceError, ShapeError
from constrained_servo.loops.image_loop import Measurement
from constrained_servo.runtime.detection_process import ProcessMeasure


def test_the_detection_process_gives_the_in_process_features(panda, frames):
    pairs, _ = frames
    local = Measurement(panda)
    with ProcessMeasure(functools.partial(Measurement, panda), frame_sizes(panda)) as worker:
        name, proc = worker._shm.name, worker._proc
        for f in pairs:  # the same trackers' states, the same order: identical results
            s_local, v_local = local(f)
            s, v = worker(f)
            np.testing.assert_array_equal(s, s_local)
            np.testing.assert_array_equal(v, v_local)
        grey = type(pairs[0])(pairs[0].left[..., 1].copy(), pairs[0].right[..., 1].copy(), 0.0)
        local.reset()
        worker.reset()
        np.testing.assert_array_equal(worker(grey)[0], local(grey)[0])
        with pytest.raises(ShapeError):
            worker(type(grey)(np.zeros((2000, 2000, 3), np.uint8), grey.right, 0.0))
        proc.kill()
        proc.join()
        with pytest.raises(DeviceError, match="detection process ended"):
            worker(pairs[0])
        with pytest.raises(DeviceError):  # and every later pair, without waiting
            worker(pairs[0])
    assert not proc.is_alive() and not segment_exists(name)


def test_a_worker_whose_factory_fails_raises_the_projects_error(panda):
    from constrained_servo.exceptions import InvalidInputError

    with pytest.raises(InvalidInputError, match="unknown detector"):
        ProcessMeasure(functools.partial(Measurement, panda, "nonsense"), frame_sizes(panda))
