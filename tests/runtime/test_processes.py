"""The runtime's two processes together: the simulator's and the detection worker's children
end with their parent, however it ends.
"""

from __future__ import annotations

import time

import pytest
from runtime_helpers import open_sim, segment_exists

_ORPHAN = """
import functools, os, signal, sys, time
from constrained_servo import load_robot
from constrained_servo.loops.image_loop import Measurement
from constrained_servo.runtime import MujocoRealtime
from constrained_servo.runtime.detection_process import ProcessMeasure

if __name__ == "__main__":
    setup = load_robot("panda")
    sim = MujocoRealtime(setup)
    worker = ProcessMeasure(functools.partial(Measurement, setup), ((640, 480), (640, 480)))
    sim.camera.start()
    print(sim._proc.pid, worker._proc.pid, sim._shm.name, worker._shm.name, flush=True)
    if sys.argv[1] == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    # else: the interpreter exits with both still open
"""


@pytest.mark.parametrize("how", ["exit", "kill"])
def test_the_children_end_with_their_parent(tmp_path, how, panda):
    import os
    import subprocess
    import sys

    open_sim(panda).close()  # skips without OpenGL
    script = tmp_path / "orphan.py"
    script.write_text(_ORPHAN)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run(
        [sys.executable, str(script), how], capture_output=True, text=True, env=env, timeout=300
    ).stdout.split()
    assert len(out) == 4, out
    pids, names = [int(p) for p in out[:2]], out[2:]

    def gone() -> bool:
        alive = []
        for pid in pids:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                continue
            alive.append(pid)
        return not alive and not any(segment_exists(n) for n in names)

    t0 = time.monotonic()
    while not gone() and time.monotonic() - t0 < 30.0:  # the resource tracker cleans up too
        time.sleep(0.1)
    assert gone()
