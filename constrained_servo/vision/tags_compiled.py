r"""The edge fit of :func:`~constrained_servo.vision.tags.refine_quads_in` as generated C.

The same steps as the numpy path (:func:`~constrained_servo.vision.tags._edge_fit`), per quad,
mapped over a fixed number of quads (:data:`CAPACITY`; more are done in several calls) and
compiled through :mod:`constrained_servo.compiled.build` (cached per profile length), so that
the numpy path's eighty-odd array operations on a few hundred numbers become two C calls:

1. ``cs_edge_samples``: the predicted quads (4 corners) -> the positions of every profile's
   samples (side, sample along it, step along its outward normal, x/y), the map
   ``cv2.remap`` samples the image at;
2. ``cs_edge_fit``: the quads, the sampled grey levels and per quad the image's last pixel
   centres and the search range -> per quad the corners where the sides' fitted lines meet
   and whether every check passed (1) or not (0).

Buffer: quads (CAPACITY x 8), per quad ``[w - 1, h - 1, search_px]`` (CAPACITY x 3), the grey
levels (CAPACITY x 4 x S x L), the samples' positions (CAPACITY x 4 x S x L x 2) and the fit
(CAPACITY x 9: corners, ok), each row-major (a quad's block contiguous).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray
from .tags import (
    _PROFILE_STEP,
    _RISE_SPAN,
    EDGE_SAMPLES,
    MAX_EDGE_RMS_PX,
    MAX_SHAPE_CHANGE_PX,
    MIN_EDGE_CONTRAST,
)

#: Quads per call (a stereo pair of a target of up to 8 tags in one call).
CAPACITY = 16


def _fractions() -> list[float]:
    return [(1.0 + j) / (EDGE_SAMPLES + 1.0) for j in range(EDGE_SAMPLES)]


def _steps(length: int) -> list[float]:
    half = (length - 1) // 2
    return [_PROFILE_STEP * (i - half) for i in range(length)]


def _geometry(q: Any) -> tuple[list[Any], list[Any], list[Any]]:
    """Corners, sides and outward unit normals ((x, y) pairs) of one quad (8,)."""
    p = [(q[2 * j], q[2 * j + 1]) for j in range(4)]
    t = [(p[(j + 1) % 4][0] - p[j][0], p[(j + 1) % 4][1] - p[j][1]) for j in range(4)]
    area = sum(p[j][0] * p[(j + 1) % 4][1] - p[j][1] * p[(j + 1) % 4][0] for j in range(4))
    sign = ca.if_else(area < 0.0, -1.0, 1.0)
    n = []
    for tx, ty in t:
        inv = sign / ca.sqrt(tx * tx + ty * ty)
        n.append((ty * inv, -tx * inv))
    return p, t, n


def samples_function(length: int) -> ca.Function:
    """``q (8) -> positions (4 S L 2)`` of one quad (see the module)."""
    q = ca.SX.sym("q", 8)
    p, t, n = _geometry(q)
    out = []
    for j in range(4):
        for f in _fractions():
            bx, by = p[j][0] + f * t[j][0], p[j][1] + f * t[j][1]
            for d in _steps(length):
                out += [bx + d * n[j][0], by + d * n[j][1]]
    return ca.Function("cs_edge_samples_1", [q], [ca.vertcat(*out)])


def fit_function(length: int) -> ca.Function:
    """``(q (8), limits (3), values (4 S L)) -> (corners (8), ok)`` of one quad."""
    q, lim, v = ca.SX.sym("q", 8), ca.SX.sym("lim", 3), ca.SX.sym("v", 4 * EDGE_SAMPLES * length)
    search = lim[2]
    p, t, n = _geometry(q)
    f = _fractions()
    d = _steps(length)
    h = _RISE_SPAN // 2
    rise_at = d[h : length - h]
    f_mean = sum(f) / len(f)
    fc = [x - f_mean for x in f]
    fc2 = sum(x * x for x in fc)
    dmax = d[-1]
    checks: list[Any] = []
    lines: list[Any] = []
    for j in range(4):
        offs = []
        for s in range(EDGE_SAMPLES):
            at = (j * EDGE_SAMPLES + s) * length
            prof = [v[at + i] for i in range(length)]
            rise = [prof[i + _RISE_SPAN] - prof[i] for i in range(length - _RISE_SPAN)]
            top = rise[0]
            for r in rise[1:]:
                top = ca.fmax(top, r)
            w = [ca.fmax(r, 0.0) ** 2 for r in rise]
            off = sum(dd * ww for dd, ww in zip(rise_at, w)) / sum(w)
            checks += [top >= MIN_EDGE_CONTRAST, ca.fabs(off) < search]
            offs.append(off)
        a = sum(offs) / len(offs)
        b = sum(c * o for c, o in zip(fc, offs)) / fc2
        res = sum((o - a - b * c) ** 2 for o, c in zip(offs, fc))
        checks.append(res <= len(offs) * MAX_EDGE_RMS_PX**2)
        # the band the side's profiles cover lies in the image
        for ff in (f[0], f[-1]):
            for dd in (-dmax, dmax):
                x = p[j][0] + ff * t[j][0] + dd * n[j][0]
                y = p[j][1] + ff * t[j][1] + dd * n[j][1]
                checks += [x >= 0.0, x <= lim[0], y >= 0.0, y <= lim[1]]
        mid = (p[j][0] + 0.5 * t[j][0] + a * n[j][0], p[j][1] + 0.5 * t[j][1] + a * n[j][1])
        direction = (t[j][0] + b * n[j][0], t[j][1] + b * n[j][1])
        lines.append((mid, direction))
    corners = []
    for j in range(4):
        (mp, dp), (mc, dc) = lines[(j + 3) % 4], lines[j]
        gx, gy = mc[0] - mp[0], mc[1] - mp[1]
        along = (dc[0] * gy - dc[1] * gx) / (dc[0] * dp[1] - dc[1] * dp[0])
        corners.append((mp[0] + along * dp[0], mp[1] + along * dp[1]))
    moves = [(c[0] - p[j][0], c[1] - p[j][1]) for j, c in enumerate(corners)]
    mx = sum(m[0] for m in moves) / 4.0
    my = sum(m[1] for m in moves) / 4.0
    for m in moves:
        checks.append(m[0] ** 2 + m[1] ** 2 <= (search + 1.0) ** 2)
        checks.append((m[0] - mx) ** 2 + (m[1] - my) ** 2 <= MAX_SHAPE_CHANGE_PX**2)
    ok = checks[0]
    for c in checks[1:]:
        ok = ca.logic_and(ok, c)
    out = ca.vertcat(*[x for c in corners for x in c], ok)
    return ca.Function("cs_edge_fit_1", [q, lim, v], [out])


class CompiledEdgeFit:
    """The edge fit for profiles of ``length`` samples as two C calls (see the module).

    Raises:
        BackendNotInstalledError: no C compiler and no library built before.
    """

    def __init__(self, length: int) -> None:
        from ..compiled.build import Entry, load_library

        self.length = length
        k, s = CAPACITY, EDGE_SAMPLES
        per = 4 * s * length
        self._o_q, self._o_lim = 0, 8 * k
        self._o_v = self._o_lim + 3 * k
        self._o_pos = self._o_v + per * k
        self._o_fit = self._o_pos + 2 * per * k
        status = self._o_fit + 9 * k
        self.per = per

        def build() -> tuple[list[Any], int, dict[str, Any]]:
            sample = samples_function(length).map(k, "serial")
            fit = fit_function(length).map(k, "serial")
            return (
                [
                    Entry("cs_edge_samples", sample, (self._o_q,), self._o_pos, status),
                    Entry(
                        "cs_edge_fit", fit, (self._o_q, self._o_lim, self._o_v), self._o_fit, status
                    ),
                ],
                status + 1,
                {},
            )

        lib = load_library(
            f"cs_edge_fit_{length}_{k}",
            build,
            f"edge fit {length} {k}",
            ("vision.tags_compiled",),
            ("cs_edge_samples", "cs_edge_fit"),
        )
        self._lib, self._ptr = lib, lib.pointer
        self._samples, self._fit = lib.functions
        mem = lib.mem
        self._q = mem[: 8 * k].reshape(k, 4, 2)
        self._lim = mem[self._o_lim : self._o_lim + 3 * k].reshape(k, 3)
        self._v = mem[self._o_v : self._o_v + per * k].reshape(k * 4 * s, length)
        self._pos = mem[self._o_pos : self._o_pos + 2 * per * k].reshape(k * 4 * s, length, 2)
        self._out = mem[self._o_fit : self._o_fit + 9 * k].reshape(k, 9)

    def __call__(
        self, images: Sequence[NDArray[np.uint8]], quads: list[FloatArray], search_px: float
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """(corners (k, 4, 2), ok (k,)) of every image's quads, in order (as ``_edge_fit``)."""
        import cv2

        owner = [i for i, q in enumerate(quads) for _ in range(len(q))]
        allq = np.concatenate(quads) if len(quads) > 1 else quads[0]
        total = len(allq)
        corners = np.empty((total, 4, 2))
        ok = np.zeros(total, bool)
        rows = 4 * EDGE_SAMPLES
        for start in range(0, total, CAPACITY):
            stop = min(start + CAPACITY, total)
            m = stop - start
            self._q[:m] = allq[start:stop]
            if self._samples(self._ptr) != 0:
                continue
            pos = self._pos[: m * rows].astype(np.float32)
            at = 0
            while at < m:  # the run of quads of one image
                image_index = owner[start + at]
                end = at
                while end < m and owner[start + end] == image_index:
                    end += 1
                image = images[image_index]
                hh, ww = image.shape[:2]
                self._lim[at:end] = (ww - 1.0, hh - 1.0, search_px)
                got = cv2.remap(image, pos[at * rows : end * rows], None, cv2.INTER_LINEAR)
                if got.ndim == 3:
                    got = cv2.cvtColor(got, cv2.COLOR_RGB2GRAY)
                self._v[at * rows : end * rows] = got
                at = end
            if self._fit(self._ptr) != 0:
                continue
            out = self._out[:m]
            corners[start:stop] = out[:, :8].reshape(m, 4, 2)
            ok[start:stop] = out[:, 8] > 0.5
        return corners, ok


_LOADED: dict[int, CompiledEdgeFit | None] = {}


def compiled_edge_fit(length: int) -> CompiledEdgeFit | None:
    """The compiled edge fit for profiles of ``length`` samples (built or loaded once per
    process), or None where it cannot be had (no C compiler and none built before)."""
    if length not in _LOADED:
        from ..exceptions import BackendNotInstalledError, SolverError

        try:
            _LOADED[length] = CompiledEdgeFit(length)
        except (BackendNotInstalledError, SolverError, OSError):
            _LOADED[length] = None
    return _LOADED[length]


def profile_length(search_px: float) -> int:
    """Samples of one profile for a search range [px] (as the numpy path's)."""
    steps = int(round(search_px / _PROFILE_STEP)) + _RISE_SPAN // 2
    return 2 * steps + 1 if math.isfinite(search_px) else 0
