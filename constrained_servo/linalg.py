"""Small linear-algebra pieces shared by the robot and law layers (LAPACK through scipy)."""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

from ._types import FloatArray
from .constants import SINGULAR_RATIO
from .exceptions import SingularTaskError

_dposv = lapack.dposv
_prod = np.multiply.reduce


def solve_spd(A: FloatArray, b: FloatArray, what: str, check_rank: bool = False) -> FloatArray:
    """Solve A x = b for a symmetric positive definite A through LAPACK's dposv.

    With ``check_rank``, also reject a numerically singular A (see :data:`SINGULAR_RATIO`),
    which round-off can leave barely positive definite.
    """
    c, x, info = _dposv(A, b)
    if info == 0 and check_rank:
        d = c.diagonal()
        if not _prod(d * d / A.diagonal()) > SINGULAR_RATIO:
            info = -1
    if info != 0:
        raise SingularTaskError(
            f"{what}: the normal matrix is singular; "
            "the features constrain fewer than 6 DOF of the tool (too few points?)"
        )
    return x
