"""Array type aliases shared by every module (layer 0: imports nothing of the package)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: A float64 array of any shape.
FloatArray = NDArray[np.float64]
#: A boolean array of any shape.
BoolArray = NDArray[np.bool_]
