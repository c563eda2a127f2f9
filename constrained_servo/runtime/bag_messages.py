"""The ROS 2 messages of a runtime log: topics, QoS, the typestore and message builders.

Every type is a standard ROS 2 type (the same definitions in Humble and Jazzy) except
``foxglove_msgs/msg/ImageAnnotations`` and its parts, registered here from their ``.msg``
text (Foxglove's ``ros_foxglove_msgs`` package; the bag carries the definitions, so a reader
needs no package installed).

Frames (REP 103 / REP 105): the robot's base is the URDF's root link (the frame the rig's
camera poses are given in); each camera's optical frame is ``{side}_camera_optical_frame``
(z forward, x right, y down, as :func:`~constrained_servo.geometry.camera.look_at` builds
it); the links are the URDF's link names.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray
from ..geometry.camera import Camera, distort_normalized

SIDES = ("left", "right")

TOPICS: dict[str, str] = {
    "/camera/left/image_raw": "sensor_msgs/msg/Image",
    "/camera/left/camera_info": "sensor_msgs/msg/CameraInfo",
    "/camera/left/annotations": "foxglove_msgs/msg/ImageAnnotations",
    "/camera/right/image_raw": "sensor_msgs/msg/Image",
    "/camera/right/camera_info": "sensor_msgs/msg/CameraInfo",
    "/camera/right/annotations": "foxglove_msgs/msg/ImageAnnotations",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/robot_description": "std_msgs/msg/String",
    "/servo/frame": "std_msgs/msg/Float64MultiArray",
    "/joint_states": "sensor_msgs/msg/JointState",
    "/servo/command": "sensor_msgs/msg/JointState",
    "/servo/cycle": "std_msgs/msg/Float64MultiArray",
    "/servo/features": "std_msgs/msg/Float64MultiArray",
    "/servo/mask": "std_msgs/msg/UInt8MultiArray",
    "/servo/status": "std_msgs/msg/String",
    "/servo/goal": "std_msgs/msg/Float64MultiArray",
    "/servo/target_goal": "std_msgs/msg/Float64MultiArray",
    "/servo/config": "std_msgs/msg/String",
}
"""Topic -> message type of a runtime log."""

#: Topics written once and offered "latched" (transient local, depth 1), as
#: ``robot_state_publisher`` offers ``/robot_description`` and tf2 ``/tf_static``.
LATCHED = ("/tf_static", "/robot_description", "/servo/config", "/servo/goal")

# -- foxglove_msgs, from their .msg definitions -------------------------------------------
FOXGLOVE_MSGS: dict[str, str] = {
    "foxglove_msgs/msg/Point2": "float64 x\nfloat64 y\n",
    "foxglove_msgs/msg/Color": "float64 r\nfloat64 g\nfloat64 b\nfloat64 a\n",
    "foxglove_msgs/msg/CircleAnnotation": (
        "builtin_interfaces/Time timestamp\n"
        "foxglove_msgs/Point2 position\n"
        "float64 diameter\n"
        "float64 thickness\n"
        "foxglove_msgs/Color fill_color\n"
        "foxglove_msgs/Color outline_color\n"
    ),
    "foxglove_msgs/msg/PointsAnnotation": (
        "builtin_interfaces/Time timestamp\n"
        "uint8 UNKNOWN=0\n"
        "uint8 POINTS=1\n"
        "uint8 LINE_LOOP=2\n"
        "uint8 LINE_STRIP=3\n"
        "uint8 LINE_LIST=4\n"
        "uint8 type\n"
        "foxglove_msgs/Point2[] points\n"
        "foxglove_msgs/Color outline_color\n"
        "foxglove_msgs/Color[] outline_colors\n"
        "foxglove_msgs/Color fill_color\n"
        "float64 thickness\n"
    ),
    "foxglove_msgs/msg/TextAnnotation": (
        "builtin_interfaces/Time timestamp\n"
        "foxglove_msgs/Point2 position\n"
        "string text\n"
        "float64 font_size\n"
        "foxglove_msgs/Color text_color\n"
        "foxglove_msgs/Color background_color\n"
    ),
    "foxglove_msgs/msg/ImageAnnotations": (
        "foxglove_msgs/CircleAnnotation[] circles\n"
        "foxglove_msgs/PointsAnnotation[] points\n"
        "foxglove_msgs/TextAnnotation[] labels\n"
    ),
}
"""The Foxglove annotation types a log uses, as ``.msg`` text (``foxglove/schemas``)."""

#: Typestores a log is checked against (``rosbags.typesys.Stores`` names).
DISTRIBUTIONS = ("ROS2_HUMBLE", "ROS2_JAZZY")


def typestore(distribution: str = "ROS2_HUMBLE") -> Any:
    """A ``rosbags`` typestore of ``distribution`` with the Foxglove annotation types added."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(getattr(Stores, distribution))
    types: dict[str, Any] = {}
    for name, text in FOXGLOVE_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def qos_profiles(topic: str) -> list[Any]:
    """The QoS a log's topic is offered with (reliable; latched topics transient local)."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    zero = QosTime(0, 0)  # "default" in every distribution's rmw
    latched = topic in LATCHED
    return [
        Qos(
            QosHistory.KEEP_LAST,
            1 if latched else 10,
            QosReliability.RELIABLE,
            QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
            zero,
            zero,
            QosLiveliness.AUTOMATIC,
            zero,
            False,
        )
    ]


def optical_frame(side: str) -> str:
    """REP 105 name of a camera's optical frame: ``left_camera_optical_frame``."""
    return f"{side}_camera_optical_frame"


def image_pixels(camera: Camera, pixels: FloatArray) -> FloatArray:
    """Undistorted (pinhole) pixels (m, 2) -> where they appear in the camera's image."""
    if not camera.has_distortion:
        return pixels
    ones = np.ones((len(pixels), 1))
    xy = (np.hstack([pixels, ones]) @ camera.K_inv.T)[:, :2]
    d = distort_normalized(xy, camera.distortion)
    return (np.hstack([d, ones]) @ np.asarray(camera.K).T)[:, :2]


class Messages:
    """Builders of a log's messages from one typestore; stamps are wall-clock [ns]."""

    def __init__(self, store: Any) -> None:
        self.store = store
        T = store.types
        self.T = T
        self.Time, self.Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
        self.Image, self.JointState = T["sensor_msgs/msg/Image"], T["sensor_msgs/msg/JointState"]
        self.F64, self.U8 = T["std_msgs/msg/Float64MultiArray"], T["std_msgs/msg/UInt8MultiArray"]
        self.Layout, self.Dim = (
            T["std_msgs/msg/MultiArrayLayout"],
            T["std_msgs/msg/MultiArrayDimension"],
        )
        self.String = T["std_msgs/msg/String"]

    def time(self, ns: int) -> Any:
        return self.Time(sec=ns // 10**9, nanosec=ns % 10**9)

    def header(self, ns: int, frame_id: str = "") -> Any:
        return self.Header(stamp=self.time(ns), frame_id=frame_id)

    def f64(self, data: Any, label: str) -> Any:
        arr = np.ascontiguousarray(data, dtype=np.float64).reshape(-1)
        return self.F64(
            layout=self.Layout(
                dim=[self.Dim(label=label, size=arr.size, stride=arr.size)], data_offset=0
            ),
            data=arr,
        )

    def u8(self, data: Any, label: str) -> Any:
        arr = np.ascontiguousarray(data, dtype=np.uint8).reshape(-1)
        return self.U8(
            layout=self.Layout(
                dim=[self.Dim(label=label, size=arr.size, stride=arr.size)], data_offset=0
            ),
            data=arr,
        )

    def image(self, img: NDArray[np.uint8], ns: int, frame_id: str, encoding: str) -> Any:
        if encoding == "mono8":
            from ..vision import as_grey_image

            img = as_grey_image(img)
        elif img.ndim == 2:  # rgb8 asked for, grey given
            img = np.repeat(img[:, :, None], 3, axis=2)
        img = np.ascontiguousarray(img, dtype=np.uint8)
        h, w = img.shape[:2]
        return self.Image(
            header=self.header(ns, frame_id),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=img.strides[0],
            data=img.reshape(-1),
        )

    def camera_info(self, camera: Camera, ns: int, frame_id: str) -> Any:
        """K, D (OpenCV's plumb_bob: k1, k2, p1, p2, k3), R = I, P = [K | 0], the size."""
        K = np.asarray(camera.K, np.float64)
        return self.T["sensor_msgs/msg/CameraInfo"](
            header=self.header(ns, frame_id),
            height=camera.height,
            width=camera.width,
            distortion_model="plumb_bob",
            d=np.asarray(camera.distortion, np.float64).copy(),
            k=K.reshape(-1).copy(),
            r=np.eye(3).reshape(-1),
            p=np.hstack([K, np.zeros((3, 1))]).reshape(-1),
            binning_x=0,
            binning_y=0,
            roi=self.T["sensor_msgs/msg/RegionOfInterest"](
                x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
            ),
        )

    def transform(self, ns: int, parent: str, child: str, T: FloatArray) -> Any:
        """A ``geometry_msgs/TransformStamped``: ``child``'s pose (4x4) in ``parent``."""
        import pinocchio as pin

        q = pin.Quaternion(np.asarray(T[:3, :3], np.float64))
        q.normalize()
        G = self.T
        return G["geometry_msgs/msg/TransformStamped"](
            header=self.header(ns, parent),
            child_frame_id=child,
            transform=G["geometry_msgs/msg/Transform"](
                translation=G["geometry_msgs/msg/Vector3"](
                    x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])
                ),
                rotation=G["geometry_msgs/msg/Quaternion"](
                    x=float(q.x), y=float(q.y), z=float(q.z), w=float(q.w)
                ),
            ),
        )

    def tf(self, transforms: list[Any]) -> Any:
        return self.T["tf2_msgs/msg/TFMessage"](transforms=transforms)

    def joints(self, ns: int, names: list[str], position: Any = (), velocity: Any = ()) -> Any:
        return self.JointState(
            header=self.header(ns),
            name=list(names),
            position=np.asarray(position, np.float64),
            velocity=np.asarray(velocity, np.float64),
            effort=np.zeros(0, np.float64),
        )

    def annotations(
        self,
        ns: int,
        camera: Camera,
        goal: FloatArray,
        seen: FloatArray | None,
    ) -> Any:
        """Goals (red rings), detections (green discs), a line from each seen point to its
        goal and the point's index, drawn where they appear in the (distorted) image.

        Args:
            ns: The image's stamp [ns].
            camera: The camera the pixels are in (its lens puts them on the image).
            goal: (m, 2) goal pixels [px] (undistorted, as the laws use them; NaN: not drawn,
                e.g. a target not seen yet).
            seen: (m, 2) detected pixels [px] (undistorted, NaN where lost), or None.
        """
        T = self.T
        P2, Color = T["foxglove_msgs/msg/Point2"], T["foxglove_msgs/msg/Color"]
        stamp = self.time(ns)
        red, green = Color(r=1.0, g=0.2, b=0.2, a=1.0), Color(r=0.1, g=0.9, b=0.2, a=1.0)
        clear, white = Color(r=0.0, g=0.0, b=0.0, a=0.0), Color(r=1.0, g=1.0, b=1.0, a=1.0)
        back = Color(r=0.0, g=0.0, b=0.0, a=0.6)
        Circle, Text = (
            T["foxglove_msgs/msg/CircleAnnotation"],
            T["foxglove_msgs/msg/TextAnnotation"],
        )
        circles, labels, segments = [], [], []
        goal = np.asarray(goal, float)
        g_ok = np.all(np.isfinite(goal), axis=1)  # a target not seen yet: no goal to draw
        g_img = np.full_like(goal, math.nan)
        if g_ok.any():
            g_img[g_ok] = image_pixels(camera, goal[g_ok])
        for u, v in g_img[g_ok]:
            circles.append(
                Circle(
                    timestamp=stamp,
                    position=P2(x=float(u), y=float(v)),
                    diameter=14.0,
                    thickness=2.0,
                    fill_color=clear,
                    outline_color=red,
                )
            )
        if seen is not None:
            ok = np.all(np.isfinite(seen), axis=1)
            s_img = np.full_like(seen, math.nan)
            if ok.any():
                s_img[ok] = image_pixels(camera, seen[ok])
            for i in np.flatnonzero(ok):
                u, v = (float(x) for x in s_img[i])
                circles.append(
                    Circle(
                        timestamp=stamp,
                        position=P2(x=u, y=v),
                        diameter=8.0,
                        thickness=1.0,
                        fill_color=green,
                        outline_color=green,
                    )
                )
                if g_ok[i]:
                    segments += [P2(x=u, y=v), P2(x=float(g_img[i, 0]), y=float(g_img[i, 1]))]
                labels.append(
                    Text(
                        timestamp=stamp,
                        position=P2(x=u + 8.0, y=v - 8.0),
                        text=str(i),
                        font_size=14.0,
                        text_color=white,
                        background_color=back,
                    )
                )
        Points = T["foxglove_msgs/msg/PointsAnnotation"]
        points = (
            [
                Points(
                    timestamp=stamp,
                    type=Points.LINE_LIST,
                    points=segments,
                    outline_color=green,
                    outline_colors=[],
                    fill_color=clear,
                    thickness=1.0,
                )
            ]
            if segments
            else []
        )
        return T["foxglove_msgs/msg/ImageAnnotations"](
            circles=circles, points=points, labels=labels
        )
