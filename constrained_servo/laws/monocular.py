r"""The monocular laws (eq. 2): :math:`T = -g J_c^+ e_c` on one camera's 2m features.

``left`` and ``right`` are one class, :class:`MonocularLaw`, parametrised by the camera:
they share every line but the rows they read.
"""

from __future__ import annotations

from numpy.typing import ArrayLike

from ..exceptions import UnknownNameError
from .base import ClosedFormLaw, FloatArray
from .registry import register
from .stereo import stacked_screw

__all__ = ["LEFT", "RIGHT", "MonocularLaw", "monocular_screw"]

_CAMERA_ROWS = {"left": (0, 1), "right": (2, 3)}


def monocular_screw(J_c: ArrayLike, error_c: ArrayLike, gain: float) -> FloatArray:
    """Monocular law (eq. 2): the stacked law on one camera's 2m rows."""
    return stacked_screw(J_c, error_c, gain)


class MonocularLaw(ClosedFormLaw):
    """Eq. 2 in one camera: the unweighted law on that camera's (u, v) of every point.

    Args:
        camera: 'left' or 'right' (the law's name too).
    """

    def __init__(self, camera: str) -> None:
        if camera not in _CAMERA_ROWS:
            raise UnknownNameError(
                f"unknown camera {camera!r}; valid choices: {', '.join(_CAMERA_ROWS)}"
            )
        self.name = self.camera = camera
        self.point_rows = _CAMERA_ROWS[camera]

    def __repr__(self) -> str:
        return f"MonocularLaw({self.camera!r})"


LEFT = register(MonocularLaw("left"))
RIGHT = register(MonocularLaw("right"))
