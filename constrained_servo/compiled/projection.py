r"""The stereo projection and its pixel rates as CasADi expressions: the one symbolic copy.

The numpy implementation is :meth:`constrained_servo.geometry.stereo.StereoRig.project_with_rates`;
this module writes the same algebra for the generated C of the compiled steps and of the pink
task. The rig enters as a parameter block of :data:`RIG_SIZE` numbers
(:func:`rig_parameters`), so one library serves every rig. Per camera c, a world point p has
homogeneous pixel :math:`h = K_c R_c^\top (p - c_c)`, depth :math:`Z = h_3` and pixel
:math:`h_{1:2} / Z`; its pixel velocity per world displacement (row k) is
:math:`a = (M_{c,k} - d_k\, r_{3,c}) / Z` with :math:`M_c = K_{2\times2} R_c^\top{}_{[0:2]}`,
d the pixel minus the principal point and :math:`r_{3,c}` the optical axis.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from .._types import FloatArray
from ..geometry.epipolar import gradient_operator
from ..geometry.stereo import StereoRig
from .codegen import Reader, row_major

#: A CasADi expression, SX or MX: its bundled hints keep the two apart, its graphs mix them.
Sym = Any

#: Size of the rig block: projections (18 + 6), pixel rows (2 x 6), optical axes (2 x 3),
#: principal points (2 x 2), epipolar gradient operator B (16) and b0 (4).
RIG_SIZE = 66


def rig_parameters(rig: StereoRig) -> FloatArray:
    """The rig block (:data:`RIG_SIZE`) of a library's parameters, in the order
    :func:`rig_symbols` reads it."""
    B, b0 = gradient_operator(rig.F)
    parts = [
        rig.projection_rows.reshape(-1),
        rig.projection_offsets,
        rig.pixel_rows[0].reshape(-1),
        rig.pixel_rows[1].reshape(-1),
        rig.optical_axes[0],
        rig.optical_axes[1],
        rig.principal_points[0],
        rig.principal_points[1],
        B.reshape(-1),
        b0,
    ]
    return np.concatenate([np.ravel(np.asarray(a, dtype=float)) for a in parts])


class RigSymbols(NamedTuple):
    """The rig block as symbolic pieces (see :func:`rig_symbols`)."""

    rows: Sym
    """(3, 6) linear part of both projections (as ``StereoRig.projection_rows``)."""
    offsets: Sym
    """(6,) constant part of both projections [px]."""
    pixel_rows: list[Sym]
    """Per camera, (2, 3) K_2x2 R^T[0:2] [px]."""
    axes: list[Sym]
    """Per camera, (3,) optical axis [-]."""
    centres: list[Sym]
    """Per camera, (2,) principal point [px]."""
    B: Sym
    """(4, 4) epipolar gradient operator: g = B^T s + b0 per point."""
    b0: Sym
    """(4,) its constant part."""


def rig_symbols(rig: Sym) -> RigSymbols:
    """The pieces of a symbolic rig block (:data:`RIG_SIZE`, as :func:`rig_parameters`)."""
    rd = Reader(rig)
    rows = row_major(rd.take(18), 3, 6)
    offsets = rd.take(6)
    M = [row_major(rd.take(6), 2, 3) for _ in range(2)]
    axes = [rd.take(3) for _ in range(2)]
    centres = [rd.take(2) for _ in range(2)]
    B = row_major(rd.take(16), 4, 4)
    b0 = rd.take(4)
    return RigSymbols(rows, offsets, M, axes, centres, B, b0)


class PointProjection(NamedTuple):
    """One point seen by both cameras, symbolically (see :func:`project_point`)."""

    pixels: list[Sym]
    """(u_l, v_l, u_r, v_r) [px], the feature layout."""
    depths: list[Sym]
    """(Z_l, Z_r) [m]."""
    rates: list[Sym]
    """Four (3,) column vectors: the pixel velocity of each feature per world displacement
    of the point [px/m], in the feature order."""


def project_point(rig: RigSymbols, p: Sym) -> PointProjection:
    """Pixels, depths and pixel rates of the world point p (3,) in both cameras."""
    pixels, depths, rates = [], [], []
    for c in range(2):
        h = rig.rows[:, 3 * c : 3 * c + 3].T @ p + rig.offsets[3 * c : 3 * c + 3]
        Z = h[2]
        depths.append(Z)
        for k in range(2):
            pixel = h[k] / Z
            pixels.append(pixel)
            d = pixel - rig.centres[c][k]
            rates.append((rig.pixel_rows[c][k, :].T - d * rig.axes[c]) / Z)
    return PointProjection(pixels, depths, rates)
