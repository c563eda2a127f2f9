"""The robot file's schema: every key of ``robots/NAME.toml``, its type, range and meaning.

:func:`~constrained_servo.robot.setup.load_robot` checks a file against :data:`ROBOT_SCHEMA`
as it reads it (:func:`constrained_servo.toml_io.read`), whichever world will use a value, so a
wrong type or range is one error line naming the file, the line and the key before anything is
built. What the schema cannot know without the model (vector lengths per joint, joint and
frame names, the tags' plane) is checked by ``load_robot`` after the URDF is loaded.
:func:`schema_markdown` is the table of keys in ``docs/robots.md``.

The upper bounds of gains, sizes and inertias are plausibility bounds (a typo's ``1e300``
must not reach a world): far beyond any arm this project drives, never a tuning limit.
"""

from __future__ import annotations

from pathlib import Path

from ..toml_io import Key, Table, markdown_table

#: Tag families a robot file may name: the keys of :data:`constrained_servo.vision.tags.FAMILIES`
#: (spelled out here because the robot layer does not import OpenCV; a test keeps them equal).
TAG_FAMILIES: tuple[str, ...] = (
    "tag36h11",
    "tag36h10",
    "tag25h9",
    "tag16h5",
    "aruco_original",
    "aruco_mip_36h12",
    *(f"{b}x{b}_{n}" for b in (4, 5, 6, 7) for n in (50, 100, 250, 1000)),
)

_POINT = "x, y, z"


def _camera(side: str) -> Table:
    return Table(
        {
            "width": Key("integer", "image width", "px", default="640", low=1, high=100_000),
            "height": Key("integer", "image height", "px", default="480", low=1, high=100_000),
            "K": Key(
                "matrix",
                "intrinsics (pinhole) of the undistorted pixels; or give fov_deg",
                "px",
                length=3,
                width=3,
            ),
            "fov_deg": Key(
                "number",
                "horizontal field of view, principal point at the image centre; or give K",
                "deg",
                low=0,
                high=180,
                low_open=True,
                high_open=True,
            ),
            "distortion": Key(
                "numbers", "lens distortion", length=5, form="[k1, k2, p1, p2, k3], OpenCV's order"
            ),
            "eye": Key("numbers", "optical centre (with target, up)", "m", length=3, form=_POINT),
            "target": Key("numbers", "a point on the optical axis", "m", length=3, form=_POINT),
            "up": Key("numbers", "world direction up in the image", default="[0, 0, 1]", length=3),
            "position": Key("numbers", "optical centre (with rotation)", "m", length=3),
            "rotation": Key(
                "matrix",
                "columns = the camera's x (right), y (down), z (forward) axes in the world",
                length=3,
                width=3,
                form="3x3 rotation",
            ),
            "world_T_camera": Key(
                "matrix", "the camera's pose in the world", "m", length=4, width=4, form="4x4 pose"
            ),
        },
        doc=f"the {side} camera: its size, K or fov_deg, and its pose as eye + target (+ up), "
        "position + rotation, or world_T_camera",
        required=True,
    )


#: The robot file's schema (a rig file takes its ``[cameras]`` and ``[fundamental]`` tables).
ROBOT_SCHEMA = Table(
    {
        "name": Key("string", "the setup's name", default="the file's stem"),
        "urdf": Table(
            {
                "distribution": Key(
                    "string", "installed distribution holding the URDF (example-robot-data)"
                ),
                "path": Key(
                    "string",
                    "the URDF file: inside the distribution, else relative to the robot file",
                    required=True,
                ),
                "package_dirs": Key(
                    "strings",
                    "folders package:// URIs resolve against, relative to the robot file",
                    default='["."]',
                ),
            },
            doc="where the arm's URDF is",
            required=True,
        ),
        "model": Table(
            {
                "tool_frame": Key(
                    "string", "the frame the control points are fixed to", required=True
                ),
                "locked_joints": Key(
                    "strings",
                    "joints frozen at 0 (grippers, fingers)",
                    default="[]",
                    min_length=0,
                    distinct=True,
                ),
            },
            doc="the model built from the URDF",
            required=True,
        ),
        "points": Table(
            {
                "tool": Key(
                    "matrix",
                    "the control points in the tool frame",
                    "m",
                    required=True,
                    width=3,
                    form=_POINT,
                ),
            },
            doc="the control points",
            required=True,
        ),
        "tags": Table(
            {
                "family": Key(
                    "string", "AprilTag or ArUco family", default="tag36h11", choices=TAG_FAMILIES
                ),
                "ids": Key(
                    "integers",
                    "tag ids[i] is centred on control point i",
                    default="0, 1, ...",
                    low=0,
                    distinct=True,
                    per="control point",
                ),
                "size": Key(
                    "number",
                    "side of a tag's black square",
                    "m",
                    default="0.04",
                    low=0,
                    high=1,
                    low_open=True,
                ),
                "normal": Key(
                    "numbers",
                    "tool-frame normal of the tagged face (towards the cameras)",
                    default="the points' plane",
                    length=3,
                ),
                "up": Key(
                    "numbers",
                    "tool-frame direction of each tag image's top edge",
                    default="a tool axis in the plane",
                    length=3,
                ),
                "margin": Key(
                    "number",
                    "plate border beyond the tags' quiet zones",
                    "m",
                    default="0.01",
                    low=0,
                    high=1,
                ),
            },
            doc="the tags the simulated world prints on the plate and a tracker reads",
        ),
        "configurations": Table(
            {
                "start": Key("numbers", "start configuration", "rad", required=True, per="joint"),
                "goal": Key("numbers", "goal configuration", "rad", required=True, per="joint"),
                "rest": Key(
                    "numbers", "posture task's rest", "rad", default="mid-range", per="joint"
                ),
            },
            doc="joint angles, in the order of the model's joints",
            required=True,
        ),
        "control": Table(
            {
                "gain": Key(
                    "number", "task gain", "1/s", default="1.0", low=0, high=100, low_open=True
                ),
                "dt": Key(
                    "number", "control period", "s", default="0.01", low=0, high=1, low_open=True
                ),
                "damping": Key(
                    "number",
                    "damped least squares, tool screw -> joints",
                    default="1e-3",
                    low=0,
                    high=1,
                ),
            },
            doc="the controller's defaults (the command line's --gain and --dt override them)",
        ),
        "world": Table(
            {
                "physics_dt": Key(
                    "number", "physics step", "s", default="0.001", low=0, high=0.01, low_open=True
                ),
                "kp": Key(
                    "number_or_numbers",
                    "joint servo's position gain, one for all or one per joint",
                    "N m/rad",
                    default="4000.0",
                    low=0,
                    high=1e6,
                ),
                "kv": Key(
                    "number_or_numbers",
                    "joint servo's velocity gain, one for all or one per joint",
                    "N m s/rad",
                    default="200.0",
                    low=0,
                    high=1e5,
                ),
                "armature": Key(
                    "number",
                    "rotor inertia added to each joint",
                    "kg m^2",
                    default="0.1",
                    low=0,
                    high=100,
                ),
            },
            doc="the simulated plant: tau = kp (q_ref - q) + kv (qdot_cmd - qdot)",
        ),
        "cameras": Table(
            {"left": _camera("left"), "right": _camera("right")},
            doc="the stereo rig",
            required=True,
        ),
        "fundamental": Table(
            {
                "F": Key("matrix", "F of the calibration (stereoCalibrate)", length=3, width=3),
                "F_estimated": Key("matrix", "F from the correspondences alone", length=3, width=3),
            },
            doc="written by calibrate: [u_l v_l 1] F [u_r v_r 1]^T = 0",
        ),
        "calibration": Table(doc="written by calibrate (residuals, tool_T_board)", free=True),
        "target": Table(doc="an object to servo to (checked by its own parser)", free=True),
    }
)

#: The tables a rig file may hold (``load_rig``): a robot file is also a rig file.
RIG_SCHEMA = ROBOT_SCHEMA


def schema_markdown() -> str:
    """The table of keys of ``docs/robots.md``, rendered from :data:`ROBOT_SCHEMA`."""
    return markdown_table(ROBOT_SCHEMA)


#: Markers around the generated table in docs/robots.md.
DOC_BEGIN = "<!-- keys: generated by constrained_servo.robot.schema.update_doc -->"
DOC_END = "<!-- end of keys -->"


def update_doc(path: str | Path) -> bool:
    """Rewrite the table of keys between the markers of ``path``; whether it changed."""
    p = Path(path)
    text = p.read_text()
    head, _, rest = text.partition(DOC_BEGIN)
    _, _, tail = rest.partition(DOC_END)
    new = f"{head}{DOC_BEGIN}\n{schema_markdown()}{DOC_END}{tail}"
    if new != text:
        p.write_text(new)
    return new != text
