"""Calibration files in and out: ROS ``camera_info`` YAML, OpenCV ``FileStorage``, static TFs.

In: :func:`read_intrinsics` reads one camera's intrinsics (K, lens, image size) from

* a ROS ``camera_info`` YAML as ``camera_calibration`` writes it (``image_width``,
  ``image_height``, ``camera_name``, ``camera_matrix`` ``{rows, cols, data}``,
  ``distortion_model``, ``distortion_coefficients``, ``rectification_matrix``,
  ``projection_matrix``), or
* an OpenCV ``FileStorage`` file, YAML or XML (or JSON), as ``cv2.FileStorage`` and OpenCV's
  calibration sample write it: the matrix under ``camera_matrix``, ``cameraMatrix`` or
  ``K``, the lens under ``distortion_coefficients``, ``dist_coeffs``, ``distCoeffs`` or
  ``D``, the size under ``image_width``/``image_height`` (or ``width``/``height``, or
  ``image_size``/``imageSize`` = [w, h]); the size may be absent.

Lenses: OpenCV's five coefficients (k1, k2, p1, p2, k3) as the project's cameras use them;
four (k3 = 0) or none are taken too, and 8, 12 or 14 (``rational_polynomial`` and the
thin-prism terms) when every coefficient past the fifth is zero. Fisheye (``equidistant``)
lenses are refused.

Out: :func:`export_rig` writes a rig (a rig file or a robot file) as one ``camera_info`` YAML
per camera (``left.yaml``, ``right.yaml``; rectification = identity, projection = [K | 0]:
the undistorted pinhole pixels the laws work on), a URDF snippet with a fixed joint per
camera optical frame (REP 103/105 names: ``left_camera_optical_frame`` and
``right_camera_optical_frame``, children of the robot's base frame: the project's camera
frame is already the optical frame, z forward, x right, y down) and the command lines of
``ros2 run tf2_ros static_transform_publisher`` publishing the same transforms.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from ..exceptions import InvalidInputError
from ..geometry.camera import Camera
from ..geometry.stereo import StereoRig

FloatArray = NDArray[np.float64]

#: File suffixes :func:`read_intrinsics` reads.
INTRINSICS_SUFFIXES = (".yaml", ".yml", ".xml", ".json")
#: Keys of an OpenCV FileStorage file, in the order they are looked for.
K_KEYS = ("camera_matrix", "cameraMatrix", "K")
D_KEYS = ("distortion_coefficients", "dist_coeffs", "distCoeffs", "D")
WIDTH_KEYS = ("image_width", "width")
HEIGHT_KEYS = ("image_height", "height")
SIZE_KEYS = ("image_size", "imageSize")
#: Fields that make a plain YAML a camera_info (then every required one must be there).
CAMERA_INFO_FIELDS = frozenset(
    {"camera_matrix", "distortion_coefficients", "projection_matrix", "rectification_matrix"}
)
#: camera_info distortion models read (with how many coefficients at most).
DISTORTION_MODELS = {"plumb_bob": 5, "rational_polynomial": 8}
#: The files :func:`export_rig` writes.
URDF_FILE = "rig_snippet.urdf"
TF_FILE = "static_transforms.txt"
CAMERAS = ("left", "right")


class Intrinsics(NamedTuple):
    """One camera's intrinsics as read from a file."""

    K: FloatArray
    """(3, 3) intrinsics [px]."""
    distortion: FloatArray
    """(5,) OpenCV lens coefficients (k1, k2, p1, p2, k3) [-]."""
    width: int | None
    """Image width [px], None when the file does not give it."""
    height: int | None
    """Image height [px], None when the file does not give it."""
    path: Path
    """The file read."""
    format: str
    """``"camera_info"`` or ``"FileStorage"``."""
    name: str = ""
    """``camera_name`` of a camera_info file."""

    def check_size(self, size: tuple[int, int]) -> None:
        """Check the file's image size against ``(width, height)`` [px] (when it has one).

        Raises:
            InvalidInputError: the sizes differ, naming the file.
        """
        if self.width is None or self.height is None:
            return
        if (self.width, self.height) != (int(size[0]), int(size[1])):
            raise InvalidInputError(
                f"{self.path}: intrinsics for {self.width}x{self.height} images, but the "
                f"camera's images are {int(size[0])}x{int(size[1])}"
            )


# -- reading ---------------------------------------------------------------------------------
def _check_K(K: FloatArray, where: str) -> FloatArray:
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise InvalidInputError(f"{where}: the camera matrix must be 3x3 finite numbers")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise InvalidInputError(
            f"{where}: the camera matrix must have positive focal lengths and a last row "
            f"[0, 0, 1], got {K.tolist()}"
        )
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0:
        raise InvalidInputError(f"{where}: the camera matrix must be upper triangular")
    return K


def _distortion(values: Any, where: str) -> FloatArray:
    d = np.asarray(values, dtype=np.float64).ravel()
    if not np.all(np.isfinite(d)):
        raise InvalidInputError(f"{where}: distortion coefficients must be finite")
    if len(d) not in (0, 4, 5, 8, 12, 14):
        raise InvalidInputError(
            f"{where}: {len(d)} distortion coefficients; expected OpenCV's 4, 5, 8, 12 or 14"
        )
    if len(d) > 5 and np.any(d[5:]):
        raise InvalidInputError(
            f"{where}: coefficients past (k1, k2, p1, p2, k3) are non-zero "
            f"({d[5:].tolist()}); only OpenCV's five-coefficient lens is supported"
        )
    out = np.zeros(5)
    out[: min(5, len(d))] = d[:5]
    return out


def _size(value: Any, where: str, key: str) -> int:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InvalidInputError(
            f"{where}: {key} must be a number of pixels, got {value!r}"
        ) from None
    if not (math.isfinite(v) and v == int(v) and v > 0):
        raise InvalidInputError(f"{where}: {key} must be a positive whole number, got {value!r}")
    return int(v)


def _matrix(node: Any, where: str, key: str, shape: tuple[int, int] | None) -> FloatArray:
    """A camera_info ``{rows, cols, data}`` matrix."""
    if not isinstance(node, dict) or "data" not in node:
        raise InvalidInputError(f"{where}: {key} must be a mapping with rows, cols and data")
    try:
        data = np.asarray(node["data"], dtype=np.float64).ravel()
        rows, cols = int(node.get("rows", 0)), int(node.get("cols", 0))
    except (TypeError, ValueError):
        raise InvalidInputError(f"{where}: {key}: rows, cols and data must be numbers") from None
    if rows * cols != len(data):
        raise InvalidInputError(
            f"{where}: {key} has {len(data)} numbers for rows x cols = {rows} x {cols}"
        )
    if shape is not None and (rows, cols) != shape:
        raise InvalidInputError(f"{where}: {key} must be {shape[0]}x{shape[1]}, got {rows}x{cols}")
    return data.reshape(rows, cols) if rows * cols else data


def read_camera_info(path: str | Path) -> Intrinsics:
    """Intrinsics from a ROS ``camera_info`` YAML (the ``camera_calibration`` format).

    Raises:
        InvalidInputError: a missing file, YAML that does not parse, a missing or malformed
            field (named), an unsupported distortion model.
    """
    import yaml

    p = _existing(path)
    try:
        doc = yaml.safe_load(p.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise InvalidInputError(f"{p}: not a YAML file: {' '.join(str(e).split())}") from e
    return _camera_info(doc, p)


def _camera_info(doc: Any, p: Path) -> Intrinsics:
    if not isinstance(doc, dict):
        raise InvalidInputError(f"{p}: a camera_info YAML must be a mapping")
    for key in ("image_width", "image_height", "camera_matrix", "distortion_coefficients"):
        if key not in doc:
            raise InvalidInputError(
                f"{p}: camera_info field {key} is missing "
                f"(fields found: {', '.join(map(str, doc))})"
            )
    K = _check_K(
        _matrix(doc["camera_matrix"], str(p), "camera_matrix", (3, 3)), f"{p}: camera_matrix"
    )
    model = str(doc.get("distortion_model", "plumb_bob"))
    if model not in DISTORTION_MODELS:
        raise InvalidInputError(
            f"{p}: distortion_model {model!r} is not supported; expected "
            f"{' or '.join(DISTORTION_MODELS)} (OpenCV's pinhole lens)"
        )
    D = _matrix(doc["distortion_coefficients"], str(p), "distortion_coefficients", None)
    for key, shape in (("rectification_matrix", (3, 3)), ("projection_matrix", (3, 4))):
        if key in doc:
            _matrix(doc[key], str(p), key, shape)
    return Intrinsics(
        K,
        _distortion(D, f"{p}: distortion_coefficients"),
        _size(doc["image_width"], str(p), "image_width"),
        _size(doc["image_height"], str(p), "image_height"),
        p,
        "camera_info",
        str(doc.get("camera_name", "")),
    )


def read_filestorage(path: str | Path) -> Intrinsics:
    """Intrinsics from an OpenCV ``FileStorage`` file (YAML, XML or JSON).

    Raises:
        InvalidInputError: a missing file, a file OpenCV cannot read, no camera matrix or no
            distortion key (naming the keys found), a malformed value.
    """
    import cv2

    p = _existing(path)
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except cv2.error as e:
        raise InvalidInputError(
            f"{p}: OpenCV FileStorage cannot read it: {' '.join(str(e).split())[:200]}"
        ) from e
    try:
        if not fs.isOpened():
            raise InvalidInputError(f"{p}: OpenCV FileStorage cannot open it")
        keys = list(fs.root().keys())

        def first(names: tuple[str, ...]) -> tuple[str, Any] | None:
            for n in names:
                node = fs.getNode(n)
                if not node.empty():
                    return n, node
            return None

        found = ", ".join(keys) or "none"
        k = first(K_KEYS)
        d = first(D_KEYS)
        if k is None or d is None:
            missing = "camera matrix" if k is None else "distortion coefficients"
            names = K_KEYS if k is None else D_KEYS
            raise InvalidInputError(
                f"{p}: no {missing} (looked for {', '.join(names)}; keys found: {found})"
            )
        K_raw = k[1].mat()
        if K_raw is None:
            raise InvalidInputError(f"{p}: {k[0]} is not a matrix")
        K = _check_K(np.asarray(K_raw, np.float64), f"{p}: {k[0]}")
        D_raw = d[1].mat()
        if D_raw is None:
            if not d[1].isSeq():
                raise InvalidInputError(f"{p}: {d[0]} is not a matrix or a list of numbers")
            D_raw = [d[1].at(i).real() for i in range(d[1].size())]
        D = _distortion(D_raw, f"{p}: {d[0]}")
        w = first(WIDTH_KEYS)
        h = first(HEIGHT_KEYS)
        s = first(SIZE_KEYS)
        width = height = None
        if w is not None and h is not None:
            width = _size(w[1].real(), str(p), w[0])
            height = _size(h[1].real(), str(p), h[0])
        elif s is not None:
            node = s[1]
            vals = (
                np.asarray(node.mat()).ravel()
                if node.isMap() or node.mat() is not None
                else np.array([node.at(i).real() for i in range(node.size())])
            )
            if len(vals) != 2:
                raise InvalidInputError(f"{p}: {s[0]} must be [width, height]")
            width, height = _size(vals[0], str(p), s[0]), _size(vals[1], str(p), s[0])
        return Intrinsics(K, D, width, height, p, "FileStorage")
    finally:
        fs.release()


def _existing(path: str | Path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise InvalidInputError(f"{p}: no such file")
    return p


def read_intrinsics(path: str | Path) -> Intrinsics:
    """One camera's intrinsics from a ``camera_info`` YAML or an OpenCV ``FileStorage`` file.

    The format is told by the content: XML and JSON files, and YAML with OpenCV's
    ``!!opencv-matrix`` tags or its ``%YAML:1.0`` header, are read by ``cv2.FileStorage``;
    other YAML must be a ``camera_info``.

    Raises:
        InvalidInputError: a missing file, another suffix than :data:`INTRINSICS_SUFFIXES`,
            or a file of neither format (naming the keys found).
    """
    p = _existing(path)
    suffix = p.suffix.lower()
    if suffix not in INTRINSICS_SUFFIXES:
        raise InvalidInputError(
            f"{p}: intrinsics must be a camera_info YAML or an OpenCV FileStorage file "
            f"({', '.join(INTRINSICS_SUFFIXES)})"
        )
    if suffix in (".xml", ".json"):
        return read_filestorage(p)
    try:
        text = p.read_text()
    except UnicodeDecodeError:
        raise InvalidInputError(f"{p}: not a text file") from None
    if "!!opencv-matrix" in text or text.lstrip().startswith("%YAML:"):
        return read_filestorage(p)
    import yaml

    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError:
        return read_filestorage(p)  # OpenCV's YAML dialect, or nothing either reads
    if isinstance(doc, dict) and CAMERA_INFO_FIELDS & set(doc):
        return _camera_info(doc, p)
    found = ", ".join(map(str, doc)) if isinstance(doc, dict) else type(doc).__name__
    raise InvalidInputError(
        f"{p}: neither a camera_info YAML (camera_matrix: {{rows, cols, data}}, ...) nor an "
        f"OpenCV FileStorage file (camera_matrix or K, distortion_coefficients or D); found: "
        f"{found}"
    )


# -- writing ---------------------------------------------------------------------------------
def camera_info_dict(camera: Camera, name: str) -> dict[str, Any]:
    """The ``camera_info`` YAML fields of a camera (rectification = identity, P = [K | 0])."""
    K = np.asarray(camera.K, float)
    P = np.hstack([K, np.zeros((3, 1))])
    return {
        "image_width": int(camera.width),
        "image_height": int(camera.height),
        "camera_name": name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": [float(x) for x in K.ravel()]},
        "distortion_model": "plumb_bob",
        "distortion_coefficients": {
            "rows": 1,
            "cols": 5,
            "data": [float(x) for x in camera.distortion],
        },
        "rectification_matrix": {
            "rows": 3,
            "cols": 3,
            "data": [float(x) for x in np.eye(3).ravel()],
        },
        "projection_matrix": {"rows": 3, "cols": 4, "data": [float(x) for x in P.ravel()]},
    }


def write_camera_info(path: str | Path, camera: Camera, name: str) -> Path:
    """Write a camera as a ROS ``camera_info`` YAML (full float precision); returns the path."""
    import yaml

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(camera_info_dict(camera, name), sort_keys=False, default_flow_style=None)
    p.write_text(text)
    return p


def optical_frame(name: str) -> str:
    """The REP 103/105 name of a camera's optical frame: ``left_camera_optical_frame``."""
    return f"{name}_camera_optical_frame"


def _num(x: float) -> str:
    return repr(float(x)) if x != 0 else "0.0"


def urdf_snippet(rig: StereoRig, base_frame: str, robot_name: str = "stereo_rig") -> str:
    """A URDF holding the base link and one fixed joint per camera optical frame.

    Parsable alone (the base link is declared); to add the cameras to a robot's URDF, paste
    the two camera links and joints into it.
    """
    lines = [
        '<?xml version="1.0"?>',
        "<!-- Stereo rig from constrained-servo export-rig: each camera's optical frame",
        "     (REP 103: z forward, x right, y down) fixed in the robot's base frame.",
        f"     Paste the camera links and joints into the robot's URDF (its {base_frame!r}",
        "     link exists there). -->",
        f'<robot name="{robot_name}">',
        f'  <link name="{base_frame}"/>',
    ]
    for name in CAMERAS:
        cam = getattr(rig, name)
        T = np.asarray(cam.world_T_camera, float)
        rpy = pin.rpy.matrixToRpy(T[:3, :3])
        child = optical_frame(name)
        lines += [
            f'  <link name="{child}"/>',
            f'  <joint name="{name}_camera_optical_joint" type="fixed">',
            f'    <parent link="{base_frame}"/>',
            f'    <child link="{child}"/>',
            f'    <origin xyz="{" ".join(_num(v) for v in T[:3, 3])}" '
            f'rpy="{" ".join(_num(v) for v in rpy)}"/>',
            "  </joint>",
        ]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def static_transform_args(camera: Camera, base_frame: str, child: str) -> list[str]:
    """The arguments of ``ros2 run tf2_ros static_transform_publisher`` (new style)."""
    T = np.asarray(camera.world_T_camera, float)
    q = pin.Quaternion(T[:3, :3]).normalized().coeffs()  # (x, y, z, w)
    out: list[str] = []
    for flag, v in zip(("--x", "--y", "--z"), T[:3, 3]):
        out += [flag, _num(v)]
    for flag, v in zip(("--qx", "--qy", "--qz", "--qw"), q):
        out += [flag, _num(v)]
    return out + ["--frame-id", base_frame, "--child-frame-id", child]


class ExportedRig(NamedTuple):
    """The files :func:`export_rig` wrote."""

    camera_info: dict[str, Path]
    """"left"/"right" -> its camera_info YAML."""
    urdf: Path
    static_transforms: Path
    base_frame: str


def export_rig(rig: StereoRig, out: str | Path, base_frame: str) -> ExportedRig:
    """Write ``left.yaml``, ``right.yaml``, :data:`URDF_FILE` and :data:`TF_FILE` into ``out``.

    Args:
        rig: The calibrated rig (camera poses in the robot's base frame).
        out: The folder (created).
        base_frame: The robot's base frame (the URDF's root link), parent of the cameras.

    Raises:
        InvalidInputError: an empty or malformed frame name.
    """
    if not base_frame or any(c.isspace() or c in "\"'<>&" for c in base_frame):
        raise InvalidInputError(f"--base-frame: {base_frame!r} is not a valid frame name")
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    infos = {
        name: write_camera_info(d / f"{name}.yaml", getattr(rig, name), f"{name}_camera")
        for name in CAMERAS
    }
    urdf = d / URDF_FILE
    urdf.write_text(urdf_snippet(rig, base_frame))
    lines = [
        "# Static transforms of the stereo rig (constrained-servo export-rig), one command per",
        "# camera: the camera's optical frame (z forward, x right, y down) in the base frame.",
    ]
    for name in CAMERAS:
        args = static_transform_args(getattr(rig, name), base_frame, optical_frame(name))
        lines.append("ros2 run tf2_ros static_transform_publisher " + " ".join(args))
    tf = d / TF_FILE
    tf.write_text("\n".join(lines) + "\n")
    return ExportedRig(infos, urdf, tf, base_frame)


__all__ = [
    "CAMERAS",
    "INTRINSICS_SUFFIXES",
    "TF_FILE",
    "URDF_FILE",
    "ExportedRig",
    "Intrinsics",
    "camera_info_dict",
    "export_rig",
    "optical_frame",
    "read_camera_info",
    "read_filestorage",
    "read_intrinsics",
    "static_transform_args",
    "urdf_snippet",
    "write_camera_info",
]
