"""The simulated world: a MuJoCo arm, a textured plate on its tool, two rendering cameras.

``MujocoWorld`` is the plant and the image source of image-in-the-loop runs; a controller
reads only its joint encoders and its images. Importing this package selects a headless
OpenGL backend for MuJoCo (``MUJOCO_GL=egl`` unless set, see ``_gl``).
"""

from .model import CameraParameters, camera_parameters, mujoco_urdf
from .plate import Plate, tag_image, tag_plate
from .world import MujocoWorld, StereoFrame, WorldOptions

__all__ = [
    "CameraParameters",
    "MujocoWorld",
    "Plate",
    "StereoFrame",
    "WorldOptions",
    "camera_parameters",
    "mujoco_urdf",
    "tag_image",
    "tag_plate",
]
