r"""Pink's :class:`~constrained_servo.interop.pink.StereoServoTask` as generated C: its error
and Jacobian from the tool pose and the tool's LOCAL Jacobian, in one call.

The graph projects each point with :func:`~constrained_servo.compiled.projection.project_point`,
weighs its rows with the law's :meth:`~constrained_servo.laws.base.ClosedFormLaw.weigh_point`
(the epipolar projector for 'constrained', nothing for the unweighted laws) and keeps the
law's rows (:meth:`~constrained_servo.laws.base.ClosedFormLaw.rows`). It is compiled
through :mod:`constrained_servo.compiled.build` like the control steps, once per law, m
and nv, and cached.

Buffer layout: x = (tool pose 4x4 row-major, J_local 6 x n row-major, measured s (4m),
goal s* (4m), a flag: 1 when s is measured, 0 to predict it from q); p = (rig, points
(3m), the rows [I | -[t_i]x] (3m x 6)); out = (e (k), J (k x n) row-major, the smallest
squared epipolar gradient norm, 1 for an unweighted law).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from .._types import FloatArray
from ..exceptions import SolverError
from ..geometry.stereo import StereoRig
from ..laws.base import ClosedFormLaw, Sym
from .build import Entry, load_library, module_source
from .codegen import row_major
from .projection import RIG_SIZE, project_point, rig_parameters, rig_symbols
from .step import c_name


def task_function(law: ClosedFormLaw, m: int, n: int) -> ca.Function:
    """The task's error and Jacobian ``(x, p) -> out`` as one CasADi SX function."""
    x, p = ca.SX.sym("x", 16 + 6 * n + 8 * m + 1), ca.SX.sym("p", RIG_SIZE + 21 * m)
    Mh, J_local = row_major(x[:16], 4, 4), row_major(x[16 : 16 + 6 * n], 6, n)
    s_meas, s_goal = x[16 + 6 * n : 16 + 6 * n + 4 * m], x[16 + 6 * n + 4 * m : 16 + 6 * n + 8 * m]
    flag = x[16 + 6 * n + 8 * m]
    rig = rig_symbols(p[:RIG_SIZE])
    pts = row_major(p[RIG_SIZE : RIG_SIZE + 3 * m], m, 3)
    wt = row_major(p[RIG_SIZE + 3 * m :], 3 * m, 6)
    R, o = Mh[:3, :3], Mh[:3, 3]
    es, Js, min_n2 = [], [], None
    for i in range(m):
        seen = project_point(rig, R @ pts[i, :].T + o)
        sp = ca.vertcat(*seen.pixels)
        s = flag * s_meas[4 * i : 4 * i + 4] + (1 - flag) * sp
        e = s - s_goal[4 * i : 4 * i + 4]
        rate = ca.vertcat(*[a.T for a in seen.rates]) @ R  # per body-frame displacement
        J = rate @ (wt[3 * i : 3 * i + 3, :] @ J_local)
        J, e, n2 = law.weigh_point(J, e, s, rig.B, rig.b0)
        if n2 is not None:
            min_n2 = n2 if min_n2 is None else ca.fmin(min_n2, n2)
        es.append(e)
        Js.append(J)
    e_all: Sym = ca.vertcat(*es)
    J_all: Sym = ca.vertcat(*Js)
    rows = law.rows(m)
    if rows is not None:
        sel = rows.tolist()
        e_all, J_all = e_all[sel], J_all[sel, :]
    k = e_all.shape[0]
    out = ca.vertcat(e_all, ca.reshape(J_all.T, k * n, 1), 1.0 if min_n2 is None else min_n2)
    return ca.Function(f"cs_pink_task_{c_name(law)}_{m}_{n}", [x, p], [out])


class CompiledTask:
    """The task's error and Jacobian as generated C on one buffer.

    Args:
        law: The task's law.
        rig: The stereo rig.
        points_tool: (m, 3) control points in the tool frame [m].
        twist_rows: (3m, 6) [I | -[t_i]x] stacked.
        n: Number of joint velocities of the model.
    """

    def __init__(
        self,
        law: ClosedFormLaw,
        rig: StereoRig,
        points_tool: FloatArray,
        twist_rows: FloatArray,
        n: int,
    ) -> None:
        m = int(points_tool.shape[0])
        self.n, self.k = n, law.size(m)
        n_x, n_p = 16 + 6 * n + 8 * m + 1, RIG_SIZE + 21 * m
        n_out = self.k * (n + 1) + 1
        status = n_x + n_p + n_out  # one double left at zero: the entry's return value

        def build() -> tuple[list[Entry], int, dict[str, Any]]:
            f = task_function(law, m, n)
            return [Entry("cs_task", f, (0, n_x), n_x + n_p, status)], status + 1, {}

        lib = load_library(
            f"cs_pink_task_{c_name(law)}_{m}_{n}",
            build,
            f"pink_task {law!r} {m} {n}",
            ("compiled.pink_task", module_source(law)),
            ("cs_task",),
        )
        self._lib, self._fn, self._ptr = lib, lib.functions[0], lib.pointer
        mem = lib.mem
        mem[n_x : n_x + n_p] = np.concatenate(
            [rig_parameters(rig), points_tool.reshape(-1), twist_rows.reshape(-1)]
        )
        x = mem[:n_x]
        self.pose, self.jacobian = x[0:16], x[16 : 16 + 6 * n]
        self.s_meas = x[16 + 6 * n : 16 + 6 * n + 4 * m]
        self.s_goal = x[16 + 6 * n + 4 * m : 16 + 6 * n + 8 * m]
        self.flag = x[16 + 6 * n + 8 * m :]
        self._out = mem[n_x + n_p : n_x + n_p + n_out]

    def __call__(
        self, homogeneous: FloatArray, J_local: FloatArray
    ) -> tuple[FloatArray, FloatArray, float]:
        """(e, J, smallest squared epipolar gradient norm) from the tool pose and Jacobian."""
        np.copyto(self.pose, homogeneous.reshape(-1))
        np.copyto(self.jacobian, J_local.reshape(-1))
        if self._fn(self._ptr) != 0:
            raise SolverError("the compiled pink task reported an evaluation error")
        out, k = self._out, self.k
        return out[:k].copy(), out[k:-1].reshape(k, self.n).copy(), float(out[-1])
