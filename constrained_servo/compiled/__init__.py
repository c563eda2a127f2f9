"""The compiled step: the whole cycle from q to q̇ generated as C by CasADi, cached, one call.

* :mod:`.codegen`: C compiler discovery, shared-library build, the cache and its key.
* :mod:`.symbolic_kinematics`: the tool kinematics of a ``pin.Model`` as CasADi graphs.
* :mod:`.closed_form`: the closed-form laws' step (:class:`CompiledClosedFormStep`).
* :mod:`.qp`, :mod:`.tasks`: the QP law's cycle around daqp's workspace, the tasks' graphs.

Sits above :mod:`constrained_servo.qp` (it builds the same problems) and below the
controller. A compiled form of a new law or QP task goes here.
"""
