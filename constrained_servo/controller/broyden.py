r"""Online image-Jacobian estimation: recursive least squares with a forgetting factor.

Hosoda and Asada's estimator (Hosoda K., Asada M., "Versatile visual servoing without
knowledge of true Jacobian", IROS 1994): the Jacobian that best explains every feature
change so far, older ones discounted by a forgetting factor :math:`\lambda \in (0, 1]`,

.. math::

    \hat J_k = \arg\min_J \sum_i \lambda^{k-i} \lVert \Delta s_i - J \Delta x_i \rVert^2
               + \lambda^k \operatorname{tr}\big((J - J_0) P_0^{-1} (J - J_0)^\top\big),

computed recursively (no matrix inverse but a scalar):

.. math::

    g = \frac{P \Delta x}{\lambda + \Delta x^\top P \Delta x}, \qquad
    \hat J \leftarrow \hat J + (\Delta s - \hat J \Delta x)\, g^\top, \qquad
    P \leftarrow \frac{P - g\, \Delta x^\top P}{\lambda}.

Units. :math:`\Delta x = (\Delta t, \Delta\theta)` mixes [m] and [rad]; nothing in the
recursion mixes them as long as :math:`P` (units [1/m^2] in its translation block,
[1/rad^2] in its rotation block, [1/(m rad)] across) is started with consistent units:
:math:`P_0 = \operatorname{diag}(1/d_0^2\,I_3,\; L^2/d_0^2\,I_3)`, the prior worth as much
as one motion of :math:`d_0` [m] in every translation and :math:`d_0 / L` [rad] in every
rotation, :math:`L` [m] the length that turns a rotation into the motion it gives the
points (their RMS distance from the tool origin). The no-update threshold is on the same
metric, :math:`\lVert \Delta t \rVert^2 + L^2 \lVert \Delta\theta \rVert^2` [m^2].

With :math:`\lambda < 1` the gain stays open (the estimate can follow a Jacobian that
changes as the arm moves), but in directions the motion does not excite :math:`P` grows
as :math:`\lambda^{-k}` (wind-up); it is therefore bounded: the eigenvalues of the scaled
:math:`P` (translation units) are clipped to at most those of :math:`P_0`, so the
estimator is never less certain than it started.
"""

from __future__ import annotations

import math

import numpy as np

from .._types import FloatArray
from ..exceptions import InvalidInputError, ShapeError

#: Default forgetting factor [-]: an update's weight halves after about 14 updates.
FORGETTING = 0.95
#: Default prior motion [m]: the starting model is worth one 5 mm motion in every direction.
PRIOR_STEP_M = 5e-3
#: Default no-update threshold on the scaled step [m]: a period whose commanded motion is
#: smaller changes the features by less than their noise.
MIN_STEP_M = 1e-4


class RLSBroyden:
    """Recursive-least-squares Broyden estimate of a (n, 6) Jacobian from (Δx, Δs) pairs.

    Args:
        J0: (n, 6) starting model [px/m | px/rad].
        length_m: L [m], the length turning a rotation [rad] into a motion [m] (> 0).
        forgetting: λ [-] in (0, 1]; 1 is ordinary recursive least squares.
        prior_step_m: d0 [m] (> 0), the motion the starting model is worth in every
            direction (smaller: the first updates move the estimate more).
        min_step_m: no update when the scaled step is below this [m] (>= 0).

    Raises:
        ShapeError: ``J0`` is not (n, 6) and finite.
        InvalidInputError: a parameter outside its range.
    """

    def __init__(
        self,
        J0: FloatArray,
        length_m: float,
        forgetting: float = FORGETTING,
        prior_step_m: float = PRIOR_STEP_M,
        min_step_m: float = MIN_STEP_M,
    ) -> None:
        J0 = np.asarray(J0, dtype=float)
        if J0.ndim != 2 or J0.shape[1] != 6 or not np.all(np.isfinite(J0)):
            raise ShapeError(
                f"RLSBroyden: J0 has shape {J0.shape} (or non-finite entries); expected a "
                "finite (n, 6) Jacobian"
            )
        for name, value, ok, want in (
            ("length_m", length_m, length_m > 0, "> 0 [m]"),
            ("forgetting", forgetting, 0 < forgetting <= 1, "in (0, 1]"),
            ("prior_step_m", prior_step_m, prior_step_m > 0, "> 0 [m]"),
            ("min_step_m", min_step_m, min_step_m >= 0, ">= 0 [m]"),
        ):
            if not (math.isfinite(value) and ok):
                raise InvalidInputError(f"RLSBroyden: {name} = {value!r}; expected {want}")
        self.length_m = float(length_m)
        self.forgetting = float(forgetting)
        self.prior_step_m = float(prior_step_m)
        self.min_step_m = float(min_step_m)
        # scale: x_scaled = D x, D = diag(1, 1, 1, L, L, L) [m]
        self._d = np.array([1.0, 1.0, 1.0, length_m, length_m, length_m])
        self._p_max = 1.0 / prior_step_m**2  # [1/m^2], the scaled P's largest eigenvalue
        self.J0 = J0.copy()
        """The starting model."""
        self.J = J0.copy()
        """The current estimate."""
        self.P = np.diag(self._p_max * self._d**2)  # [1/m^2 | 1/(m rad) | 1/rad^2]
        self.updates = 0
        """Updates applied so far."""

    def scaled_step(self, dx: FloatArray) -> float:
        """sqrt(|Δt|^2 + L^2 |Δθ|^2) [m] of a (6,) motion [m, rad]."""
        return float(np.linalg.norm(self._d * dx))

    def update(self, dx: FloatArray, ds: FloatArray) -> bool:
        """One step: motion ``dx`` (6,) [m, rad] and the feature change ``ds`` (n,) [px] it
        caused. Returns whether it updated (False below the threshold, or non-finite)."""
        dx = np.asarray(dx, dtype=float)
        ds = np.asarray(ds, dtype=float)
        if dx.shape != (6,) or ds.shape != (self.J.shape[0],):
            raise ShapeError(
                f"RLSBroyden.update: dx {dx.shape}, ds {ds.shape}; expected (6,) and "
                f"({self.J.shape[0]},)"
            )
        if not (np.all(np.isfinite(dx)) and np.all(np.isfinite(ds))):
            return False
        if self.scaled_step(dx) <= self.min_step_m:
            return False
        lam, P = self.forgetting, self.P
        Pdx = P @ dx
        g = Pdx / (lam + float(dx @ Pdx))
        self.J = self.J + np.outer(ds - self.J @ dx, g)
        P = (P - np.outer(g, Pdx)) / lam
        P = 0.5 * (P + P.T)
        if lam < 1.0:  # bound the wind-up: scaled P no larger than the prior's
            inv = 1.0 / self._d
            w, V = np.linalg.eigh(inv[:, None] * P * inv[None, :])
            if w[-1] > self._p_max:
                w = np.clip(w, 0.0, self._p_max)
                P = self._d[:, None] * ((V * w) @ V.T) * self._d[None, :]
        self.P = P
        self.updates += 1
        return True
