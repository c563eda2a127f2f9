"""Interoperability with other stacks: :mod:`.pink` (a pink ``Task`` and ``Barrier``).

Public path: :mod:`constrained_servo.pink`.
"""
