r"""Geometry, the lowest layer: pinhole cameras, the stereo rig, the epipolar constraint, poses.

Nothing here knows about robots or control. A new camera model or feature type goes here.

* :mod:`.camera`: :class:`Camera` (intrinsics, pose, projection, image Jacobian of a point).
* :mod:`.stereo`: :class:`StereoRig`, the feature layout :math:`s_i = (u_l, v_l, u_r, v_r)`.
* :mod:`.epipolar`: :math:`F`, the residual :math:`h`, its gradient :math:`G`, the projector
  :math:`P` (eq. 9) and the goal correction.
* :mod:`.pose`: tool pose from images (triangulation + rigid fit, monocular PnP).
"""

from .camera import Camera, Projection, look_at
from .stereo import CAMERA_NAMES, StereoRig, camera_rows

__all__ = ["CAMERA_NAMES", "Camera", "Projection", "StereoRig", "camera_rows", "look_at"]
