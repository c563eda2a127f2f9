"""A miscalibrated rig: the extrinsics a controller believes, off by a seeded random error.

``--rig-error ROT_DEG,TRANS_MM[,SEED]``: each camera is rotated by ROT_DEG [deg] about a random
axis through its optical centre and shifted by TRANS_MM [mm] in a random direction (axes and
directions uniform on the sphere, drawn from SEED, default 0); intrinsics and lenses are kept.
The world's cameras stay true; only the believed rig changes (its F is recomputed from the
perturbed cameras).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from ..exceptions import InvalidInputError
from .camera import Camera
from .stereo import StereoRig

#: Valid ranges of a rig error: rotation [deg], translation [mm].
MAX_ROTATION_DEG = 10.0
MAX_TRANSLATION_MM = 100.0
RIG_ERROR_FORM = "ROT_DEG,TRANS_MM[,SEED] (rotation 0-10 deg, translation 0-100 mm, integer seed)"


class RigError(NamedTuple):
    """A rig's extrinsic error: each camera's rotation [deg], shift [mm] and the draw's seed."""

    rotation_deg: float
    translation_mm: float
    seed: int = 0


def parse_rig_error(text: str) -> RigError:
    """``"ROT_DEG,TRANS_MM[,SEED]"`` -> :class:`RigError`.

    Raises:
        InvalidInputError: not two or three numbers, a non-integer seed, a rotation outside
            0-10 deg or a translation outside 0-100 mm; the message names the spec and the form.
    """
    parts = text.split(",")
    try:
        rot, trans = float(parts[0]), float(parts[1])
        seed = int(parts[2]) if len(parts) == 3 else 0
        ok = len(parts) in (2, 3) and math.isfinite(rot) and math.isfinite(trans)
    except (ValueError, IndexError):
        ok = False
    if not ok:
        raise InvalidInputError(f"rig error {text!r} does not parse; valid form: {RIG_ERROR_FORM}")
    if not (0.0 <= rot <= MAX_ROTATION_DEG and 0.0 <= trans <= MAX_TRANSLATION_MM):
        raise InvalidInputError(
            f"rig error {text!r} out of range: rotation {rot:g} deg must be in "
            f"[0, {MAX_ROTATION_DEG:g}], translation {trans:g} mm in [0, {MAX_TRANSLATION_MM:g}]"
        )
    return RigError(rot, trans, seed)


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def perturb_camera(
    camera: Camera, rotation_deg: float, translation_m: float, rng: np.random.Generator
) -> Camera:
    """``camera`` turned by ``rotation_deg`` [deg] about a random axis through its centre and
    moved by ``translation_m`` [m] in a random direction (lens and intrinsics kept)."""
    axis, shift = _unit(rng), _unit(rng)
    T = camera.world_T_camera.copy()
    T[:3, :3] = pin.exp3(math.radians(rotation_deg) * axis) @ T[:3, :3]
    T[:3, 3] += translation_m * shift
    return Camera(camera.K, T, camera.width, camera.height, camera.distortion)


def apply_rig_error(rig: StereoRig, error: RigError) -> StereoRig:
    """The rig as a controller with extrinsic error ``error`` believes it (both cameras off).

    Zero error returns ``rig`` itself.
    """
    if error.rotation_deg == 0.0 and error.translation_mm == 0.0:
        return rig
    rng = np.random.default_rng(error.seed)
    cams = [
        perturb_camera(c, error.rotation_deg, 1e-3 * error.translation_mm, rng)
        for c in (rig.left, rig.right)
    ]
    return StereoRig(cams[0], cams[1])
