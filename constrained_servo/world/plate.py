r"""A thin textured plate rigidly fixed to the tool: AprilTags, a calibration board, any image.

Plate frame: origin at the centre of the textured face, :math:`+z` its outward normal (the
face the cameras must see), :math:`x` along the image's rows (left to right), :math:`y`
along its columns from bottom to top. Seen from the :math:`+z` side the image appears
upright and unmirrored.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple, cast

import cv2
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from .._types import FloatArray
from ..exceptions import InvalidInputError, RobotConfigError, UnknownNameError
from ..robot.setup import RobotSetup, TagSpec
from ._gl import mujoco

#: OpenCV dictionaries of the tag families the plate can print.
TAG_DICTIONARIES = {"tag36h11": cv2.aruco.DICT_APRILTAG_36h11}
#: Cells across a tag36h11 marker, black border included (6 data bits + 2 border cells).
TAG_CELLS = 8
#: White quiet zone around each tag's black square, in cells.
QUIET_CELLS = 2
#: Plate thickness [m] (the untextured back and sides).
THICKNESS = 0.003


@dataclass(frozen=True)
class Plate:
    r"""A thin plate whose ``+z`` face carries ``image``.

    Texture orientation (exact, for mapping a board's own coordinates to the tool frame): the
    image of ``H`` rows and ``W`` columns covers the face :math:`[-w/2, w/2] \times [-h/2,
    h/2]` of the plate frame with ``(w, h) = size``, pixel edges included, so that

    * the image's top-left corner (row 0, column 0, outer edge) is at :math:`(-w/2, +h/2, 0)`,
    * its top-right corner (row 0, column ``W - 1``) at :math:`(+w/2, +h/2, 0)`,
    * its bottom-left corner (row ``H - 1``, column 0) at :math:`(-w/2, -h/2, 0)`,
    * its bottom-right corner at :math:`(+w/2, -h/2, 0)`;

    in OpenCV pixel coordinates :math:`(u, v)` of the image (pixel centres at integers),
    the point :math:`(u, v)` lies at
    :math:`x = (u + \tfrac12)\,w/W - w/2`, :math:`y = h/2 - (v + \tfrac12)\,h/H`.

    Args:
        image: (H, W) uint8 grey image (or (H, W, 3) uint8 RGB).
        size: (width, height) of the face [m].
        tool_T_plate: Pose of the plate frame in the tool frame.
    """

    image: NDArray[np.uint8]
    size: tuple[float, float]
    tool_T_plate: pin.SE3

    def __post_init__(self) -> None:
        img = np.asarray(self.image)
        if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
            raise InvalidInputError(
                f"plate image must be (H, W) or (H, W, 3) uint8, got {img.shape} {img.dtype}"
            )
        if min(img.shape[:2]) < 2:
            raise InvalidInputError(f"plate image must be at least 2x2 pixels, got {img.shape}")
        w, h = (float(v) for v in self.size)
        if not (np.isfinite(w) and np.isfinite(h) and w > 0 and h > 0):
            raise InvalidInputError(f"plate size must be two positive lengths [m], got {self.size}")
        if not isinstance(self.tool_T_plate, pin.SE3):
            raise InvalidInputError("tool_T_plate must be a pinocchio.SE3")
        object.__setattr__(self, "image", img)
        object.__setattr__(self, "size", (w, h))

    def corners_plate(self) -> FloatArray:
        """(4, 3) face corners in the plate frame [m]: top-left, top-right, bottom-right,
        bottom-left."""
        w, h = self.size
        return np.array(
            [[-w / 2, h / 2, 0], [w / 2, h / 2, 0], [w / 2, -h / 2, 0], [-w / 2, -h / 2, 0]]
        )

    def to_tool(self, points_plate: Any) -> FloatArray:
        """Points (n, 3) of the plate frame [m] in the tool frame [m]."""
        p = np.atleast_2d(np.asarray(points_plate, float))
        T = self.tool_T_plate
        return p @ T.rotation.T + T.translation

    def add_to(self, spec: Any, body: Any) -> None:
        """Add the textured face and the plate's untextured back to ``body`` of ``spec``."""
        img = self.image if self.image.ndim == 3 else np.repeat(self.image[:, :, None], 3, axis=2)
        H, W = img.shape[:2]
        name = body.name
        # MuJoCo's texture row 0 is texture coordinate t = 0 (bottom of the quad below).
        tex = spec.add_texture(
            name=f"{name}_tex", type=mujoco.mjtTexture.mjTEXTURE_2D, width=W, height=H, nchannel=3
        )
        tex.data = np.ascontiguousarray(img[::-1]).tobytes()
        mat = spec.add_material(
            name=f"{name}_mat", rgba=[1, 1, 1, 1], specular=0.0, shininess=0.0, reflectance=0.0
        )
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"{name}_tex"
        w, h = self.size
        mesh = spec.add_mesh(name=f"{name}_face")
        mesh.uservert = [-w / 2, -h / 2, 0, w / 2, -h / 2, 0, w / 2, h / 2, 0, -w / 2, h / 2, 0]
        mesh.usertexcoord = [0, 0, 1, 0, 1, 1, 0, 1]
        mesh.userface = [0, 1, 2, 0, 2, 3]
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
        mesh.smoothnormal = False
        body.add_geom(
            name=f"{name}_face",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=f"{name}_face",
            material=f"{name}_mat",
            contype=0,
            conaffinity=0,
            mass=0.0,
        )
        # The back sits a hair behind the face so the two never fight for the same depth.
        body.add_geom(
            name=f"{name}_back",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[w / 2, h / 2, THICKNESS / 2],
            pos=[0, 0, -THICKNESS / 2 - 2e-4],
            rgba=[0.2, 0.2, 0.22, 1],
            contype=0,
            conaffinity=0,
            mass=0.0,
        )


def tag_image(family: str, tag_id: int, cell_px: int) -> NDArray[np.uint8]:
    """The black square of one tag, ``TAG_CELLS * cell_px`` pixels wide, from OpenCV."""
    if family not in TAG_DICTIONARIES:
        raise UnknownNameError(
            f"unknown tag family {family!r}; valid choices: {', '.join(TAG_DICTIONARIES)}"
        )
    dictionary = cv2.aruco.getPredefinedDictionary(TAG_DICTIONARIES[family])
    n = dictionary.bytesList.shape[0]
    if not 0 <= tag_id < n:
        raise InvalidInputError(f"tag id {tag_id} out of range for {family}: valid ids 0..{n - 1}")
    marker = cv2.aruco.generateImageMarker(
        dictionary, int(tag_id), TAG_CELLS * cell_px, borderBits=1
    )
    return cast(NDArray[np.uint8], marker)  # OpenCV draws markers as uint8


class _TagLayout(NamedTuple):
    R: FloatArray  # tool_R_plate: columns x, y (= up), z (= normal)
    centroid: FloatArray  # (3,) centroid of the control points in the tool frame [m]
    centres: NDArray[np.int_]  # (m, 2) tag centres on the texel grid, origin at the centroid
    texel: float  # [m]


def _tag_spec(setup: RobotSetup) -> TagSpec:
    if setup.tags is None:
        raise RobotConfigError(f"robot {setup.name!r} has no [tags] section")
    return setup.tags


def _layout(setup: RobotSetup, cell_px: int) -> _TagLayout:
    spec = _tag_spec(setup)
    if int(cell_px) < 1:
        raise InvalidInputError(f"cell_px must be >= 1, got {cell_px}")
    R = np.column_stack([np.cross(spec.up, spec.normal), spec.up, spec.normal])
    centroid = setup.points_tool.mean(axis=0)
    local = (setup.points_tool - centroid) @ R
    if np.abs(local[:, 2]).max() > 1e-6:
        raise RobotConfigError(f"robot {setup.name!r}: control points are not coplanar")
    texel = spec.size_m / (TAG_CELLS * int(cell_px))
    return _TagLayout(R, centroid, np.rint(local[:, :2] / texel).astype(int), texel)


def tag_corners(setup: RobotSetup, cell_px: int = 16) -> dict[int, FloatArray]:
    """Corners of each tag's black square in the tool frame, as :func:`tag_plate` draws them.

    Returns:
        ``{tag id: (4, 3) [m]}``, corners in OpenCV's marker order: the tag image's top-left,
        top-right, bottom-right, bottom-left.
    """
    lay = _layout(setup, cell_px)
    spec = _tag_spec(setup)
    half = 0.5 * spec.size_m
    x, y = lay.R[:, 0], lay.R[:, 1]
    out = {}
    for tag_id, c in zip(spec.ids, lay.centres):
        centre = lay.centroid + lay.R[:, :2] @ (c * lay.texel)
        out[int(tag_id)] = centre + half * np.array([-x + y, x + y, x - y, -x - y])
    return out


def tag_plate(setup: RobotSetup, cell_px: int = 16) -> Plate:
    """The plate of AprilTags of ``setup.tags``: tag ``ids[i]`` centred on control point i.

    The plate frame (origin at the centre of the plate image) has ``+z`` along
    ``setup.tags.normal`` (the tags' face) and ``+y`` along ``setup.tags.up`` (the top of every
    tag image). Tags are white-bordered by ``QUIET_CELLS`` cells; the plate extends
    ``margin_m`` beyond the outermost quiet zones. Each tag is drawn on the texel grid (texel
    = one cell / ``cell_px``): control points off that grid are drawn at the nearest texel,
    which moves a tag by at most half a texel.

    Args:
        setup: The robot setup (its ``points_tool`` and ``tags``).
        cell_px: Texels per tag cell.

    Raises:
        RobotConfigError: If the points are not coplanar, or two tags overlap.
    """
    spec = _tag_spec(setup)
    lay = _layout(setup, cell_px)
    R, centroid, centres, texel = lay
    local = (setup.points_tool - centroid) @ R
    half_px = (TAG_CELLS // 2 + QUIET_CELLS) * cell_px  # tag centre to the quiet zone's edge
    # The grid origin is at the centroid; the plate spans whole texels around the tags.
    for i in range(len(centres)):
        for j in range(i):
            if np.all(np.abs(centres[i] - centres[j]) < 2 * half_px):
                fits = (
                    np.abs(local[i, :2] - local[j, :2]).max()
                    * TAG_CELLS
                    / (TAG_CELLS + 2 * QUIET_CELLS)
                )
                raise RobotConfigError(
                    f"robot {setup.name!r}: tags {spec.ids[i]} and {spec.ids[j]} (with their quiet "
                    f"zones) overlap; make [tags].size smaller than {fits:.4f} m"
                )
    margin = int(np.ceil(spec.margin_m / texel))
    lo = centres.min(axis=0) - half_px - margin
    hi = centres.max(axis=0) + half_px + margin
    W, H = int(hi[0] - lo[0]), int(hi[1] - lo[1])
    image = np.full((H, W), 255, np.uint8)
    side = TAG_CELLS * cell_px
    for tag_id, c in zip(spec.ids, centres):
        col0 = int(c[0] - lo[0]) - side // 2
        row0 = int(hi[1] - c[1]) - side // 2
        image[row0 : row0 + side, col0 : col0 + side] = tag_image(spec.family, tag_id, cell_px)
    # The plate frame sits at the image centre, (lo + hi) / 2 on the centroid's grid.
    offset = 0.5 * (lo + hi) * texel
    tool_T_plate = pin.SE3(R, centroid + R[:, :2] @ offset)
    return Plate(image=image, size=(W * texel, H * texel), tool_T_plate=tool_T_plate)
