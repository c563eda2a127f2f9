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

Between the two, each image is sampled by a small C function of its own (:data:`SAMPLER_SOURCE`,
built beside them): bilinear on the grey levels (an RGB pixel weighted as OpenCV's
``COLOR_RGB2GRAY``, rounded), asking for every image row the samples read before reading any,
so that the cache misses on a frame just rendered or received overlap (measured: about 2.5
times faster than ``cv2.remap`` and ``cv2.cvtColor`` of the same samples on frames that are not
in the cache). Without it (no compiler), ``cv2.remap`` samples, as in the numpy path.

Buffer: quads (CAPACITY x 8), per quad ``[w - 1, h - 1, search_px]`` (CAPACITY x 3), the grey
levels (CAPACITY x 4 x S x L), the samples' positions (CAPACITY x 4 x S x L x 2) and the fit
(CAPACITY x 9: corners, ok), each row-major (a quad's block contiguous).
"""

from __future__ import annotations

import ctypes
import hashlib
import threading
from collections.abc import Sequence
from functools import cache
from typing import Any, NamedTuple

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray
from ..exceptions import BackendNotInstalledError, SolverError


class EdgeSettings(NamedTuple):
    """The edge fit's constants (:mod:`~constrained_servo.vision.tags`' ``EDGE_SAMPLES``,
    ``_PROFILE_STEP``, ``_RISE_SPAN``, ``MIN_EDGE_CONTRAST``, ``MAX_SHAPE_CHANGE_PX``,
    ``MAX_EDGE_RMS_PX``), baked into the generated code (and its cache key)."""

    samples: int
    """Profiles per side."""
    step: float
    """Step along a profile [px]."""
    span: int
    """Profile samples a rise is taken over."""
    min_contrast: float
    """Smallest rise of a profile [grey levels]."""
    max_shape_change: float
    """Largest move of a corner beyond the quad's mean move [px]."""
    max_rms: float
    """Largest RMS distance of a side's offsets from its line [px]."""


#: Quads per call (a stereo pair of a target of up to 8 tags in one call).
CAPACITY = 16
#: The numbers of quads an entry point is generated for (a call takes the smallest that holds
#: its quads; the unused slots still cost their share of the fit).
SIZES = (4, 8, 12, CAPACITY)


def _fractions(cfg: EdgeSettings) -> list[float]:
    return [(1.0 + j) / (cfg.samples + 1.0) for j in range(cfg.samples)]


def _steps(cfg: EdgeSettings, length: int) -> list[float]:
    half = (length - 1) // 2
    return [cfg.step * (i - half) for i in range(length)]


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


def samples_function(cfg: EdgeSettings, length: int) -> ca.Function:
    """``q (8) -> positions (4 S L 2)`` of one quad (see the module)."""
    q = ca.SX.sym("q", 8)
    p, t, n = _geometry(q)
    out = []
    for j in range(4):
        for f in _fractions(cfg):
            bx, by = p[j][0] + f * t[j][0], p[j][1] + f * t[j][1]
            for d in _steps(cfg, length):
                out += [bx + d * n[j][0], by + d * n[j][1]]
    return ca.Function("cs_edge_samples_1", [q], [ca.vertcat(*out)])


def fit_function(cfg: EdgeSettings, length: int) -> ca.Function:
    """``(q (8), limits (3), values (4 S L)) -> (corners (8), ok)`` of one quad."""
    q, lim, v = ca.SX.sym("q", 8), ca.SX.sym("lim", 3), ca.SX.sym("v", 4 * cfg.samples * length)
    search = lim[2]
    p, t, n = _geometry(q)
    f = _fractions(cfg)
    d = _steps(cfg, length)
    span = cfg.span
    h = span // 2
    rise_at = d[h : length - h]
    f_mean = sum(f) / len(f)
    fc = [x - f_mean for x in f]
    fc2 = sum(x * x for x in fc)
    dmax = d[-1]
    checks: list[Any] = []
    lines: list[Any] = []
    for j in range(4):
        offs = []
        for s in range(cfg.samples):
            at = (j * cfg.samples + s) * length
            prof = [v[at + i] for i in range(length)]
            rise = [prof[i + span] - prof[i] for i in range(length - span)]
            top = rise[0]
            for r in rise[1:]:
                top = ca.fmax(top, r)
            w = [ca.fmax(r, 0.0) ** 2 for r in rise]
            off = sum(dd * ww for dd, ww in zip(rise_at, w)) / sum(w)
            checks += [top >= cfg.min_contrast, ca.fabs(off) < search]
            offs.append(off)
        a = sum(offs) / len(offs)
        b = sum(c * o for c, o in zip(fc, offs)) / fc2
        res = sum((o - a - b * c) ** 2 for o, c in zip(offs, fc))
        checks.append(res <= len(offs) * cfg.max_rms**2)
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
        checks.append((m[0] - mx) ** 2 + (m[1] - my) ** 2 <= cfg.max_shape_change**2)
    ok = checks[0]
    for c in checks[1:]:
        ok = ca.logic_and(ok, c)
    out = ca.vertcat(*[x for c in corners for x in c], ok)
    return ca.Function("cs_edge_fit_1", [q, lim, v], [out])


class CompiledEdgeFit:
    """The edge fit with ``cfg`` for profiles of ``length`` samples as two C calls (see the
    module).

    Raises:
        BackendNotInstalledError: no C compiler and no library built before.
    """

    def __init__(self, cfg: EdgeSettings, length: int) -> None:
        from ..compiled.build import Entry, load_library

        self.length = length
        k, s = CAPACITY, cfg.samples
        self._rows = rows = 4 * s  # profiles per quad
        per = rows * length
        o_lim = 8 * k
        o_v = o_lim + 3 * k
        o_pos = o_v + per * k
        o_fit = o_pos + 2 * per * k
        status = o_fit + 9 * k

        def build() -> tuple[list[Any], int, dict[str, Any]]:
            one_s, one_f = samples_function(cfg, length), fit_function(cfg, length)
            entries = []
            for c in SIZES:  # the first c quads' slots: the same buffer for every size
                entries += [
                    Entry(f"cs_edge_samples_{c}", one_s.map(c, "serial"), (0,), o_pos, status),
                    Entry(
                        f"cs_edge_fit_{c}", one_f.map(c, "serial"), (0, o_lim, o_v), o_fit, status
                    ),
                ]
            return entries, status + 1, {}

        names = tuple(f"cs_edge_{kind}_{c}" for c in SIZES for kind in ("samples", "fit"))
        lib = load_library(
            f"cs_edge_fit_{length}_{k}",
            build,
            f"edge fit {length} {SIZES} {tuple(cfg)}",
            ("vision.tags_compiled",),
            names,
        )
        _sampler()  # built now too, not in the first call
        self._lib, self._ptr = lib, lib.pointer
        fns = lib.functions
        self._calls = {c: (fns[2 * i], fns[2 * i + 1]) for i, c in enumerate(SIZES)}
        self._size = [next(c for c in SIZES if c >= m) for m in range(k + 1)]
        mem = lib.mem
        addr = mem.ctypes.data
        self._pos_at = addr + 8 * o_pos  # byte addresses of the positions and grey levels
        self._v_at = addr + 8 * o_v
        self._q = mem[: 8 * k].reshape(k, 4, 2)
        self._lim = mem[o_lim : o_lim + 3 * k].reshape(k, 3)
        self._v = mem[o_v : o_v + per * k].reshape(k * rows, length)
        self._pos = mem[o_pos : o_pos + 2 * per * k].reshape(k * rows, length, 2)
        self._out = mem[o_fit : o_fit + 9 * k].reshape(k, 9)

    def __call__(
        self,
        images: Sequence[NDArray[np.uint8]],
        counts: Sequence[int],
        quads: FloatArray,
        search_px: float,
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """(corners (k, 4, 2), ok (k,)) of the quads (k, 4, 2), ``counts[i]`` of them image
        i's, in order (as :func:`~constrained_servo.vision.tags._edge_fit`)."""
        total = len(quads)
        if total <= CAPACITY:
            return self._chunk(images, counts, quads, 0, search_px)
        corners, ok = np.empty((total, 4, 2)), np.empty(total, bool)
        for start in range(0, total, CAPACITY):
            stop = min(start + CAPACITY, total)
            corners[start:stop], ok[start:stop] = self._chunk(
                images, counts, quads[start:stop], start, search_px
            )
        return corners, ok

    def _chunk(
        self,
        images: Sequence[NDArray[np.uint8]],
        counts: Sequence[int],
        quads: FloatArray,
        start: int,
        search_px: float,
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Quads ``start``.. of all (at most CAPACITY) in one pass."""
        m = len(quads)
        samples, fit = self._calls[self._size[m]]
        self._q[:m] = quads
        if samples(self._ptr) != 0:
            return quads.copy(), np.zeros(m, bool)
        sampler = _sampler()
        rows, length = self._rows, self.length
        first = 0  # the image's first quad among all
        for image, n in zip(images, counts):
            a, b = max(first, start) - start, min(first + n, start + m) - start
            first += n
            if a >= b:
                continue
            h, w = image.shape[:2]
            self._lim[a:b] = (w - 1.0, h - 1.0, search_px)
            if sampler is not None:
                channels = 1 if image.ndim == 2 else image.shape[2]
                if image.strides[-1] != 1 or image.strides[1] != channels:
                    image = np.ascontiguousarray(image)
                count = rows * length * a
                sampler(
                    image.ctypes.data,
                    h,
                    w,
                    channels,
                    image.strides[0],
                    self._pos_at + 16 * count,
                    rows * length * (b - a),
                    self._v_at + 8 * count,
                )
            else:
                import cv2

                pos = self._pos[rows * a : rows * b].astype(np.float32)
                got = cv2.remap(image, pos, None, cv2.INTER_LINEAR)
                if got.ndim == 3:
                    got = cv2.cvtColor(got, cv2.COLOR_RGB2GRAY)
                self._v[rows * a : rows * b] = got
        if fit(self._ptr) != 0:
            return quads.copy(), np.zeros(m, bool)
        out = self._out[:m]
        return out[:, :8].reshape(m, 4, 2).copy(), out[:, 8] > 0.5


#: The sampler between the two calls (see the module).
SAMPLER_SOURCE = r"""
/* grey levels of a uint8 grey or RGB image at n points (x, y), bilinear, pixel centres at
   integers; an RGB pixel weighted as OpenCV's RGB2GRAY (fixed point, rounded) first; a point
   outside the image gives 0 */
static inline double cs_grey_at(const unsigned char* p, long channels) {
  if (channels == 1) return (double) p[0];
  return (double) ((p[0] * 4899 + p[1] * 9617 + p[2] * 1868 + 8192) >> 14);
}
int cs_sample_grey(const unsigned char* img, long rows, long cols, long channels, long stride,
                   const double* pos, long n, double* out) {
  long i;
  int inside = rows >= 2 && cols >= 2;
  if (inside) {
    for (i = 0; i < n; ++i) { /* every row a sample reads, asked for first: misses overlap */
      double x = pos[2 * i], y = pos[2 * i + 1];
      if (x >= 0.0 && y >= 0.0 && x <= cols - 1 && y <= rows - 1) {
        const unsigned char* p = img + (long) y * stride + (long) x * channels;
        __builtin_prefetch(p);
        __builtin_prefetch(p + stride);
      }
    }
  }
  for (i = 0; i < n; ++i) {
    double x = pos[2 * i], y = pos[2 * i + 1];
    long x0, y0;
    double fx, fy, a, b, c, d, top, bottom;
    const unsigned char* p;
    if (!(inside && x >= 0.0 && y >= 0.0 && x <= cols - 1 && y <= rows - 1)) {
      out[i] = 0.0;
      continue;
    }
    x0 = (long) x;
    y0 = (long) y;
    if (x0 > cols - 2) x0 = cols - 2;
    if (y0 > rows - 2) y0 = rows - 2;
    fx = x - x0;
    fy = y - y0;
    p = img + y0 * stride + x0 * channels;
    a = cs_grey_at(p, channels);
    b = cs_grey_at(p + channels, channels);
    c = cs_grey_at(p + stride, channels);
    d = cs_grey_at(p + stride + channels, channels);
    top = a + (b - a) * fx;
    bottom = c + (d - c) * fx;
    out[i] = top + (bottom - top) * fy;
  }
  return 0;
}
"""


@cache
def _sampler() -> Any:
    """``cs_sample_grey`` (see :data:`SAMPLER_SOURCE`) loaded with ctypes, or None where it
    cannot be built (no C compiler) nor was built before."""
    from ..compiled.build import build_shared_library, cache_dir, compiler_identity, find_compiler

    digest = hashlib.sha256(SAMPLER_SOURCE.encode()).hexdigest()[:16]
    built = sorted(cache_dir().glob(f"cs_sample_grey_{digest}-*.so"))
    try:
        if find_compiler() is not None:
            who = hashlib.sha256(compiler_identity().encode()).hexdigest()[:8]
            path = cache_dir() / f"cs_sample_grey_{digest}-{who}.so"
            if not path.exists():
                build_shared_library(SAMPLER_SOURCE, path)
        elif built:
            path = built[-1]
        else:
            return None
        fn = ctypes.CDLL(str(path)).cs_sample_grey
    except (OSError, SolverError, BackendNotInstalledError):
        return None
    c_long, ptr = ctypes.c_long, ctypes.c_void_p
    fn.argtypes = [ptr, c_long, c_long, c_long, c_long, ptr, c_long, ptr]
    fn.restype = ctypes.c_int
    return fn


#: Per thread (each has its own buffer: ctypes lets go of the interpreter lock in a call):
#: profile length -> the compiled fit, or None where it cannot be had.
_LOADED = threading.local()


def compiled_edge_fit(cfg: EdgeSettings, length: int) -> CompiledEdgeFit | None:
    """The compiled edge fit with ``cfg`` for profiles of ``length`` samples (built or loaded
    once per process, a buffer per thread), or None where it cannot be had (no C compiler and
    none built before)."""
    fits: dict[tuple[EdgeSettings, int], CompiledEdgeFit | None] | None = getattr(
        _LOADED, "fits", None
    )
    if fits is None:
        fits = _LOADED.fits = {}
    key = (cfg, length)
    if key not in fits:
        try:
            fits[key] = CompiledEdgeFit(cfg, length)
        except (BackendNotInstalledError, SolverError, OSError):
            fits[key] = None
    return fits[key]
