"""Loops: whatever drives a controller over time, and what it records.

* :mod:`.simulation`: the kinematic closed loop, :class:`Trace`, :class:`Scenario`.
* :mod:`.image_loop`: the camera-rate loop on any world (latency, hold, prediction).
* :mod:`.world_run`: a whole image-in-the-loop run in the MuJoCo world.
* :mod:`.metrics`: straightness, settling, pixel errors.

A loop talks to a world through its methods (:mod:`constrained_servo.world`) and to the
controller through ``compute``; a new loop goes here. The setup tools (a new robot file, the
setup check, calibration) are in :mod:`constrained_servo.setup`.
"""
