"""A short smoke test of an installed constrained_servo (any supported Python).

Imports the package, loads the shipped Panda, servos it 200 cycles with the numpy law and
checks that the image error fell by two orders of magnitude. Exit status 0 on success.
"""

from __future__ import annotations

import sys

import numpy as np
import pinocchio as pin

import constrained_servo as cs


def main() -> int:
    setup = cs.load_robot("panda")
    controller = cs.StereoServoController(
        setup.model, setup.tool_frame, setup.rig, setup.points_tool,
        law="constrained", gain=2.0, dt=0.02, accelerate="numpy",
    )
    kin = cs.KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    s_goal = setup.rig.features(kin.points_world(setup.points_tool))
    q = setup.q_start.copy()
    errors = []
    for _ in range(200):
        kin.update(q)
        s = setup.rig.features(kin.points_world(setup.points_tool))
        errors.append(float(np.abs(s - s_goal).max()))
        out = controller.compute(q, s, s_goal, now=0.0)
        q = pin.integrate(setup.model, q, out.qdot * controller.dt)
    print(f"python {sys.version.split()[0]}: constrained_servo {cs.__version__}, "
          f"image error {errors[0]:.1f} -> {errors[-1]:.2e} px")
    return 0 if errors[-1] < 1e-2 * errors[0] else 1


if __name__ == "__main__":
    raise SystemExit(main())
