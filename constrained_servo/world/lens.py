r"""Rendering through a distorting lens: a padded pinhole render remapped with ``cv2.remap``.

MuJoCo renders pinhole images. A camera with lens coefficients (OpenCV's model, see
:mod:`constrained_servo.geometry.camera`) is rendered as a larger pinhole image with the
same focal lengths (the *render camera*: padded so that every ray of the distorted image
falls inside it) and then remapped: output pixel :math:`(u, v)` of the distorted image
takes the render's value at the pinhole pixel of the same ray,
:math:`\mathrm{undistort}(u, v) + \text{padding}` (``cv2.undistortPoints`` iterated to
1e-10, P = K). The maps are built once per camera; each frame costs one bilinear
``cv2.remap`` per camera. A feature then sits where :meth:`Camera.project` puts it, through
the lens, to within the bilinear resampling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray
from ..geometry.camera import Camera

#: Extra render pixels beyond the farthest ray, for the bilinear interpolation [px].
PAD_MARGIN = 2
#: Largest padding per side, a fraction of the image size (strong barrel lenses send the
#: image corners' rays towards infinity; past this the corners are left black).
MAX_PAD_FRACTION = 0.5


@dataclass(frozen=True)
class LensRemap:
    """The render camera and remap maps of one distorting camera.

    Args:
        render_camera: The padded pinhole camera MuJoCo renders.
        map_x: (H, W) float32, render column of each output pixel [px].
        map_y: (H, W) float32, render row of each output pixel [px].
    """

    render_camera: Camera
    map_x: NDArray[np.float32]
    map_y: NDArray[np.float32]

    def apply(self, image: NDArray) -> NDArray:
        """The distorted (H, W, ...) image from the render camera's image (same dtype)."""
        src = image if image.dtype in (np.uint8, np.float32) else image.astype(np.float32)
        return cv2.remap(
            src,
            self.map_x,
            self.map_y,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )


def _undistort_grid(camera: Camera, uv: FloatArray) -> FloatArray:
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    out = cv2.undistortPoints(
        uv.reshape(-1, 1, 2), camera.K, camera.distortion, None, camera.K, criteria=crit
    )
    return np.asarray(out, np.float64).reshape(-1, 2)


def lens_remap(camera: Camera) -> LensRemap | None:
    """The render camera and maps of ``camera``, None for a pinhole (nothing to do)."""
    if not camera.has_distortion:
        return None
    W, H = camera.width, camera.height
    # The rays of the image border bound the pinhole area the render must cover.
    u = np.arange(W, dtype=np.float64)
    v = np.arange(H, dtype=np.float64)
    border = np.concatenate(
        [
            np.column_stack([u, np.full(W, -0.5)]),
            np.column_stack([u, np.full(W, H - 0.5)]),
            np.column_stack([np.full(H, -0.5), v]),
            np.column_stack([np.full(H, W - 0.5), v]),
        ]
    )
    rim = _undistort_grid(camera, border)
    rim = rim[np.all(np.isfinite(rim), axis=1)]
    cap_x, cap_y = int(MAX_PAD_FRACTION * W), int(MAX_PAD_FRACTION * H)
    pad_x = min(
        cap_x,
        max(0, math.ceil(max(-rim[:, 0].min() - 0.5, rim[:, 0].max() - (W - 0.5)))) + PAD_MARGIN,
    )
    pad_y = min(
        cap_y,
        max(0, math.ceil(max(-rim[:, 1].min() - 0.5, rim[:, 1].max() - (H - 0.5)))) + PAD_MARGIN,
    )
    K = camera.K.copy()
    K[0, 2] += pad_x
    K[1, 2] += pad_y
    render = Camera(K, camera.world_T_camera, W + 2 * pad_x, H + 2 * pad_y)
    gu, gv = np.meshgrid(u, v)
    src = _undistort_grid(camera, np.column_stack([gu.ravel(), gv.ravel()]))
    map_x = (src[:, 0] + pad_x).reshape(H, W).astype(np.float32)
    map_y = (src[:, 1] + pad_y).reshape(H, W).astype(np.float32)
    return LensRemap(render, map_x, map_y)
