"""The compiled steps' shared plumbing: one buffer, shape checks, the error mapping.

A compiled step (:class:`CompiledStep`) loads its library through
:func:`constrained_servo.compiled.build.load_library`, keyed by its kind, law, sizes and
model and by the sources of its graph module and its law (:attr:`CompiledStep.graph_module`,
:func:`~constrained_servo.compiled.build.module_source`), and keeps views of the buffer's
inputs, parameters and outputs. Values (finite, depth, rank) are checked in C; a failure
comes back as a status code (:data:`STATUS`).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from .._types import FloatArray
from ..constants import ABSURD_PX
from ..exceptions import SolverError
from ..laws.base import ClosedFormLaw
from ..laws.output import ControlOutput, ControlStatus, CycleInfo
from .build import Built, load_library, module_source
from .symbolic_kinematics import model_digest

#: Status codes of the generated steps, in the order the numpy path checks.
STATUS = {
    0: "ok",
    1: "s_goal is not finite",
    2: "s has infinite entries",
    3: "q is not finite",
    4: "a point is behind a camera",
    5: "the epipolar gradient vanishes",
    6: "the normal matrix is singular",
    7: "the step is not finite",
}


def _error_class(status: int) -> type[Exception]:
    from ..exceptions import DegenerateRigError, NonFiniteError, SingularTaskError, VisibilityError

    return {
        1: NonFiniteError,
        2: NonFiniteError,
        3: NonFiniteError,
        4: VisibilityError,
        5: DegenerateRigError,
        6: SingularTaskError,
    }.get(status, SolverError)


Reference = Callable[[object, object, object, object], object]


def c_name(law: ClosedFormLaw) -> str:
    """The law's name as a C identifier part (a registered name may hold '-' or '.')."""
    return re.sub(r"\W", "_", law.name)


class CompiledStep:
    """Shared input handling of the compiled steps: buffers, shape checks, error mapping.

    Values (finite, depth, rank) are checked in C; when C reports a failure, ``reference``
    (the numpy path) runs on the same inputs to raise its exception with its message.
    """

    kind: str
    graph_module: str
    """The package module whose graph the step compiles (its cache key hashes its sources)."""
    implementation = "compiled"

    def _setup(
        self,
        law: ClosedFormLaw,
        model: pin.Model,
        frame: str,
        m: int,
        layout: Any,
        build: Callable[[], Built],
        entries: tuple[str, ...],
        reference: Reference | None,
        variant: str = "",
    ) -> None:
        """Load (or build and cache) the library; ``variant`` names a compile-time option set."""
        self.law, self.m, self.layout, self.reference = law, m, layout, reference
        kind = f"{self.kind}{variant}"
        self.library = load_library(
            f"cs_{kind}_{c_name(law)}_{m}",
            build,
            f"{kind} {law!r} {m} {model_digest(model, frame)}",
            (self.graph_module, module_source(law)),
            entries,
        )
        mem = self.library.mem
        nq = layout.nq
        x = mem[: layout.n_x]
        self._q, self._s = x[:nq], x[nq : nq + 4 * m]
        self._sg, self._vis = x[nq + 4 * m : nq + 8 * m], x[nq + 8 * m : nq + 9 * m]
        self._rate = x[nq + 9 * m : nq + 13 * m]
        self._vis[:] = 1.0
        self._all_visible = True
        self._rate[:] = 0.0
        self._no_rate = True
        self.last_q = self._q
        """The q of the last cycle (a view of the buffer)."""
        self._p = mem[layout.n_x : layout.n_x + layout.n_p]
        self._out = mem[layout.n_x + layout.n_p : layout.n_x + layout.n_p + layout.n_out]
        self._ptr = self.library.pointer
        self._n_nan = np.zeros(1)

    def _load(
        self,
        q: ArrayLike,
        s: ArrayLike,
        s_goal: ArrayLike,
        visible: object,
        s_goal_rate: ArrayLike | None = None,
    ) -> None:
        """Copy one cycle's inputs into the buffer (shapes checked here, values in C); no
        ``s_goal_rate``: a zero rate."""
        for value, buf, name in (
            (s_goal, self._sg, "s_goal"),
            (s, self._s, "s"),
            (q, self._q, "q"),
        ):
            try:  # the size test and the copy's own checks: the cheapest that suffice
                if type(value) is not np.ndarray or value.size != buf.size:
                    raise TypeError
                _copyto(buf, value)  # (same-kind casting; a (1, k) row is the vector)
            except (TypeError, ValueError):
                _copyto(buf, _vector(value, buf.size, name))
        if s_goal_rate is None:
            if not self._no_rate:
                self._rate[:] = 0.0
                self._no_rate = True
        else:
            rate, buf = s_goal_rate, self._rate
            try:
                if type(rate) is not np.ndarray or rate.size != buf.size:
                    raise TypeError
                _copyto(buf, rate)
            except (TypeError, ValueError):
                _copyto(buf, _vector(rate, buf.size, "s_goal_rate [px/s]"))
            self._no_rate = False
        if visible is None:
            if not self._all_visible:
                self._vis[:] = 1.0
                self._all_visible = True
        elif (
            type(visible) is np.ndarray and visible.dtype == np.bool_ and visible.shape == (self.m,)
        ):
            _copyto(self._vis, visible, casting="unsafe")
            self._all_visible = False
        else:
            from ..exceptions import ShapeError

            vis = np.asarray(visible)
            raise ShapeError(
                f"visible must be a boolean vector of length {self.m}, "
                f"got {vis.dtype} of shape {vis.shape}"
            )

    def _raise(
        self, status: int, q: ArrayLike, s: ArrayLike, s_goal: ArrayLike, visible: object
    ) -> None:
        """Raise what the numpy path raises for this failure (its message), else the mapped
        class (a goal finite but its rate not: :class:`NonFiniteError` naming the rate)."""
        if self.reference is not None:
            self.reference(q, s, s_goal, visible)  # raises with the numpy path's details
        if status == 1 and np.isfinite(self._sg).all() and not np.isfinite(self._rate).all():
            from .._checks import fast_vector

            fast_vector(self._rate, self._rate.size, "s_goal_rate [px/s]")  # raises, named
        raise _error_class(status)(
            f"law {self.law.name!r}: compiled step failed: {STATUS.get(status, status)}"
        )

    def _dropped(self) -> list[int]:
        vis = self._vis.copy()
        with np.errstate(invalid="ignore"):
            bad = np.isnan(self._s) | (np.abs(self._s) >= ABSURD_PX)
        vis[bad.reshape(-1, 4).any(axis=1)] = 0.0
        return np.flatnonzero(vis == 0.0).tolist()

    def _stopped(self, e: FloatArray, why: str | None) -> ControlOutput:
        """Zero velocity when the measured points constrain fewer than 6 DOF, or none is left."""
        dropped = self._dropped()
        n = self.layout.n
        if len(dropped) == self.m:
            return ControlOutput(
                qdot=np.zeros(n),
                screw=np.zeros(6),
                error=np.zeros(4 * self.m),
                at_limit=NO_INDICES,
                info=CycleInfo(dropped=dropped, stop_reason="no point measured"),
                status=ControlStatus.STOPPED_NO_POINTS,
            )
        return ControlOutput(
            qdot=np.zeros(n),
            screw=np.zeros(6),
            error=e,
            at_limit=NO_INDICES,
            info=CycleInfo(stop_reason=why, dropped=dropped),
            status=ControlStatus.STOPPED_UNDERCONSTRAINED,
        )


def _vector(value: ArrayLike, n: int, name: str) -> FloatArray:
    from .._checks import as_array
    from ..exceptions import ShapeError

    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = as_array(value, name)  # raises the numpy path's message
    if arr.shape != (n,):
        raise ShapeError(f"{name} must be a vector of length {n}, got shape {arr.shape}")
    return arr


_copyto = np.copyto
NO_INDICES = np.zeros(0, dtype=np.intp)
