"""Trajectory measures shared by the simulation, the demo and the studies."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from .._types import FloatArray


def path_straightness(path: ArrayLike) -> float:
    """Chord length over path length of a polyline (n, d): 1 for a straight path.

    A path that does not move counts as straight.
    """
    x = np.asarray(path, dtype=np.float64)
    length = float(np.linalg.norm(np.diff(x, axis=0), axis=1).sum())
    if length < 1e-12:
        return 1.0
    return float(np.linalg.norm(x[-1] - x[0]) / length)


def image_straightness(features: ArrayLike) -> FloatArray:
    """Straightness of every point's image trajectory, shape (m, 2) [left, right].

    Args:
        features: (n, 4m) feature history [px].
    """
    f = np.asarray(features, dtype=np.float64)
    m = f.shape[1] // 4
    tracks = f.reshape(f.shape[0], m, 2, 2)
    out = np.empty((m, 2))
    for i in range(m):
        for c in range(2):
            out[i, c] = path_straightness(tracks[:, i, c, :])
    return out


def path_deviation(path: ArrayLike) -> float:
    """Largest distance of a polyline (n, d) from the segment joining its ends.

    0 for a straight path; in the path's units (px for an image path).
    """
    x = np.asarray(path, dtype=np.float64)
    a, b = x[0], x[-1]
    ab = b - a
    den = float(ab @ ab)
    t = np.zeros(len(x)) if den < 1e-24 else np.clip((x - a) @ ab / den, 0.0, 1.0)
    return float(np.linalg.norm(x - (a + t[:, None] * ab), axis=1).max())


def image_deviation(features: ArrayLike) -> FloatArray:
    """:func:`path_deviation` of every point's image trajectory, shape (m, 2) [left, right] [px].

    Args:
        features: (n, 4m) feature history [px].
    """
    f = np.asarray(features, dtype=np.float64)
    tracks = f.reshape(f.shape[0], f.shape[1] // 4, 2, 2)
    return np.array(
        [[path_deviation(tracks[:, i, c, :]) for c in range(2)] for i in range(tracks.shape[1])]
    )


def settling_step(values: ArrayLike, fraction: float = 0.01) -> int:
    """First index after which |x_k - x_final| stays below ``fraction`` of |x_0 - x_final|.

    Args:
        values: (n, d) history, e.g. the tool position [m].
    """
    x = np.asarray(values, dtype=np.float64)
    x = x.reshape(x.shape[0], -1)
    dist = np.linalg.norm(x - x[-1], axis=1)
    tol = fraction * dist[0]
    outside = np.flatnonzero(dist > tol)
    return int(outside[-1] + 1) if outside.size else 0


def rms_pixel_error(error: ArrayLike) -> float:
    """Root-mean-square image distance per point and camera [px] of a (4m,) error."""
    e = np.asarray(error, dtype=np.float64).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))
