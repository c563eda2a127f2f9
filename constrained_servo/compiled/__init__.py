"""The compiled step: the whole cycle from q to q̇ generated as C by CasADi, cached, one call.

The builder, apart from the graphs:

* :mod:`.build`: C generation, the compiler, the cache and its key (the graph's and the
  law's sources, CasADi's version, the compiler's identity), loading with ctypes.
* :mod:`.step`: the compiled steps' shared buffer handling and error mapping.

The graphs, all built through :mod:`.build`:

* :mod:`.closed_form`: a closed-form law's step (:class:`CompiledClosedFormStep`), its
  per-point share taken from the law's module (:mod:`constrained_servo.laws`).
* :mod:`.qp`, :mod:`.tasks`: the QP law's cycle around daqp's workspace, the tasks' graphs.
* :mod:`.pink_task`: pink's :class:`~constrained_servo.interop.pink.StereoServoTask`.
* :mod:`.gate`: the measurement gate's per-point pre-test and state, in the per-point loop
  of a closed-form or QP step built ``gated`` (one C call for a fault-free gated cycle).
* :mod:`.target_goal`: a target's goal update (the pose filter, s* and its rate) in one call
  (:class:`~constrained_servo.compiled.target_goal.CompiledTargetGoal`, used by
  :class:`~constrained_servo.servo.TargetGoalSource`).
* :mod:`.symbolic_kinematics`, :mod:`.projection`, :mod:`.codegen`: the tool kinematics of a
  ``pin.Model``, the rig's projection and symbolic helpers shared by the graphs.

Sits above :mod:`constrained_servo.qp` (it builds the same problems) and below the
controller. A new closed-form law needs nothing here (its module gives its graph); a
compiled form of a new QP task goes in :mod:`.tasks`.
"""
