r"""Fused closed-form laws for the control loop (kept for imports: each law's normal
equations now live in its own module).

Every closed-form law solves the normal equations
:math:`(J^\top W J) T = -g J^\top W e` from one matrix :math:`[J \mid e]^\top W [J \mid e]`
(7 x 7): its top-left block is the normal matrix and its last column the right-hand side.
The stacked form is in :mod:`.base` (:func:`stacked_normal_matrix`), the constrained one
(W = P, never formed) in :mod:`.constrained`; each law object gives its own through
:meth:`~.base.ClosedFormLaw.normal_matrix`.
"""

from __future__ import annotations

from .base import screw_from_normal_matrix, stacked_normal_matrix
from .constrained import constrained_normal_matrix

__all__ = ["constrained_normal_matrix", "screw_from_normal_matrix", "stacked_normal_matrix"]
