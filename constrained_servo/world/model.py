r"""The MuJoCo model of a robot setup: URDF arm, tool plate, stereo cameras, servo actuators.

The arm comes from the setup's URDF through MuJoCo's URDF compiler: ``<visual>`` elements are
dropped (example-robot-data's Collada meshes do not load in MuJoCo) and the ``<collision>``
STL meshes, resolved like Pinocchio resolves ``package://`` URIs, are what the cameras see.
Locked joints become ``fixed`` joints, i.e. frozen at 0, which is ``pin.neutral`` for the
revolute and prismatic joints that URDF has.

Physics choices (binding for every world built here):

* **No contacts.** Every geom has ``contype = conaffinity = 0``: the links collide neither with
  each other nor with the (visual-only) floor, so a run fails only for servoing reasons.
  Joint limits stay active, as on a real arm.
* **Gravity on, compensated.** Every body has ``gravcomp = 1``: MuJoCo applies the exact
  gravity-cancelling passive force, as a real arm's gravity compensation would; Coriolis
  and inertial forces are left to the servo.
* **Velocity-tracking servo.** Joint j has two actuators sharing one control, the commanded
  velocity :math:`\dot q^*_j`: an integrated-velocity actuator whose activation
  :math:`q^{ref}_j = \int \dot q^*_j\,dt` (clamped to the joint range) is tracked with
  stiffness :math:`k_p`, and a velocity actuator of gain :math:`k_v`, so that
  :math:`\tau_j = k_p (q^{ref}_j - q_j) + k_v (\dot q^*_j - \dot q_j)`: a PD servo on the
  integrated command with velocity feed-forward, integrated implicitly in the velocity
  (``implicitfast``) at the ``physics_dt`` of the TOML's ``[world]`` section. An
  ``armature`` (rotor inertia) is added to every joint.

Cameras: see :func:`camera_parameters` for how K maps to MuJoCo's camera model. The rig given
here is pinhole; :class:`~constrained_servo.world.MujocoWorld` passes a lens's padded render
camera (:mod:`constrained_servo.world.lens`).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from .._types import FloatArray
from ..exceptions import RobotConfigError, RobotDataNotFoundError, WorldError
from ..geometry.camera import Camera
from ..geometry.stereo import StereoRig
from ..robot.setup import RobotSetup
from ._gl import mujoco
from .dae import dae_as_stl
from .plate import Plate

#: Names of the MuJoCo elements the world adds.
PLATE_BODY = "cs_plate"
CAMERA_NAMES = ("left", "right")

# MuJoCo cameras look along -z with y up; the optical frame looks along +z with y down.
_OPTICAL_TO_MUJOCO = np.diag([1.0, -1.0, -1.0])
# Pixel pitch of the virtual sensor [m]; any value works, K is given in pixels.
_PIXEL_PITCH = 1e-5


class CameraParameters(NamedTuple):
    """MuJoCo camera attributes equivalent to a
    :class:`~constrained_servo.geometry.camera.Camera`."""

    pos: FloatArray
    """(3,) optical centre in the world [m]."""
    quat: FloatArray
    """(4,) orientation (w, x, y, z) of MuJoCo's camera frame (x right, y up, looking along -z)."""
    resolution: tuple[int, int]
    """(width, height) [px]."""
    sensor_size: FloatArray
    """(2,) sensor width, height [m] (pitch 10 um, so that MuJoCo uses the intrinsics)."""
    focal_pixel: FloatArray
    """(2,) (fx, fy) [px]."""
    principal_pixel: FloatArray
    """(2,) principal point as an offset from the image centre [px], MuJoCo's convention."""


def camera_parameters(camera: Camera) -> CameraParameters:
    r"""MuJoCo camera attributes that render exactly what ``camera.project`` predicts.

    ``Camera.project`` follows OpenCV: pixel (0, 0)'s centre has coordinates (0, 0), so the
    image spans :math:`[-\tfrac12, W - \tfrac12]`. MuJoCo's frustum spans the pixel edges
    :math:`[0, W]`, and its ``principalpixel`` is the principal point's offset from the image
    centre, positive to the right and *down*. Hence, with :math:`K = [[f_x, 0, c_x], [0, f_y,
    c_y], [0, 0, 1]]`:

    * ``resolution = (W, H)``, ``sensorsize = (W, H)`` times a 10 um pitch, which makes MuJoCo
      use the intrinsics rather than ``fovy``;
    * ``focalpixel = (f_x, f_y)`` (non-square pixels allowed);
    * ``principalpixel = (c_x + 1/2 - W/2,\; c_y + 1/2 - H/2)``.

    Skew (``K[0, 1] != 0``) has no MuJoCo equivalent and raises.
    """
    K = camera.K
    if abs(K[0, 1]) > 1e-12:
        raise WorldError(f"MuJoCo cameras have no skew; K[0, 1] = {K[0, 1]} must be 0")
    R = camera.rotation @ _OPTICAL_TO_MUJOCO
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R).reshape(-1))
    W, H = camera.width, camera.height
    return CameraParameters(
        pos=camera.center.copy(),
        quat=quat,
        resolution=(W, H),
        sensor_size=np.array([W, H], float) * _PIXEL_PITCH,
        focal_pixel=np.array([K[0, 0], K[1, 1]]),
        principal_pixel=np.array([0.5 * W - K[0, 2] - 0.5, 0.5 * H - K[1, 2] - 0.5]),
    )


def _resolve_mesh(filename: str, urdf_path: Path, package_dirs: tuple[Path, ...]) -> Path:
    if filename.startswith("package://"):
        rel = filename[len("package://") :]
        candidates = [Path(d) / rel for d in package_dirs]
    elif filename.startswith("file://"):
        candidates = [Path(filename[len("file://") :])]
    else:
        candidates = [urdf_path.parent / filename]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    raise RobotDataNotFoundError(
        f"{urdf_path}: mesh {filename!r} not found (looked for "
        + ", ".join(str(c) for c in candidates)
        + ")"
    )


def mujoco_urdf(
    urdf_path: Path, package_dirs: tuple[Path, ...], locked_joints: tuple[str, ...]
) -> str:
    """URDF text that MuJoCo's URDF compiler accepts.

    Drops ``<visual>``, rewrites collision mesh filenames to absolute paths, makes the locked
    joints fixed and adds a ``<mujoco><compiler/></mujoco>`` block.

    Raises:
        RobotDataNotFoundError: If the URDF or one of its collision meshes does not exist.
        RobotConfigError: If the URDF is not valid XML or a locked joint is not in it.
    """
    try:
        root = ET.parse(urdf_path).getroot()
    except FileNotFoundError as e:
        raise RobotDataNotFoundError(f"URDF {urdf_path} does not exist") from e
    except ET.ParseError as e:
        raise RobotConfigError(f"URDF {urdf_path} is not valid XML: {e}") from e
    for link in root.iter("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
        for mesh in link.iter("mesh"):
            found = _resolve_mesh(mesh.get("filename", ""), urdf_path, package_dirs)
            if found.suffix.lower() == ".dae":  # MuJoCo decodes no COLLADA
                found = dae_as_stl(found)
            mesh.set("filename", str(found))
    joints = {j.get("name"): j for j in root.iter("joint")}
    for name in locked_joints:
        if name not in joints:
            raise RobotConfigError(f"URDF {urdf_path}: no joint {name!r} to lock")
        joint = joints[name]
        if joint.get("type") not in ("revolute", "continuous", "prismatic", "fixed"):
            raise RobotConfigError(
                f"URDF {urdf_path}: cannot lock joint {name!r} of type {joint.get('type')!r}; "
                "valid types: revolute, continuous, prismatic"
            )
        joint.set("type", "fixed")
    for old in root.findall("mujoco"):
        root.remove(old)
    extension = ET.SubElement(root, "mujoco")
    ET.SubElement(
        extension,
        "compiler",
        {
            "discardvisual": "false",
            "strippath": "false",
            "fusestatic": "false",
            "balanceinertia": "true",
            "boundmass": "1e-4",
            "boundinertia": "1e-8",
        },
    )
    return ET.tostring(root, encoding="unicode")


def _se3_pos_quat(T: pin.SE3) -> tuple[FloatArray, FloatArray]:
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(T.rotation).reshape(-1))
    return np.array(T.translation), quat


def tool_parent(setup: RobotSetup) -> tuple[str | None, pin.SE3]:
    """The URDF joint whose child body carries the tool frame, and joint_T_tool.

    ``None`` means the tool is fixed to the world (the MuJoCo world body).
    """
    model = setup.model
    frame = model.frames[model.getFrameId(setup.tool_frame)]
    joint = frame.parentJoint
    return (model.names[joint] if joint > 0 else None), pin.SE3(frame.placement)


def build_spec(
    setup: RobotSetup, rig: StereoRig, plate: Plate, floor: bool = True, light: float = 1.0
) -> mujoco.MjSpec:
    """The MuJoCo model of the setup as an ``MjSpec``, ready to ``compile()``.

    Raises:
        WorldError: If MuJoCo cannot compile the URDF (a mesh it cannot read, for instance).
    """
    text = mujoco_urdf(setup.urdf_path, setup.package_dirs, setup.locked_joints)
    try:
        spec = mujoco.MjSpec.from_string(text)
    except Exception as e:  # noqa: BLE001 -- MuJoCo raises ValueError with its own message
        raise WorldError(f"MuJoCo cannot load the URDF {setup.urdf_path}: {e}") from e
    world = setup.world
    spec.option.timestep = world.physics_dt
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    spec.visual.quality.shadowsize = 0
    # Multisampling only smooths silhouettes (tag edges are texture edges) and costs 3-4x
    # on Mesa's software rasteriser.
    spec.visual.quality.offsamples = 0
    spec.visual.headlight.active = 0
    spec.visual.map.znear = 0.01
    spec.stat.extent = 2.0
    spec.stat.center = [0.5, 0.0, 0.5]

    for body in spec.bodies:
        body.gravcomp = 1.0
    for geom in spec.geoms:
        geom.contype = 0
        geom.conaffinity = 0
        geom.rgba = [0.82, 0.83, 0.85, 1.0]

    # -- lights and floor (visual only) -------------------------------------------------
    light_scale = float(light)
    for light_pos, diffuse in (
        ((1.5, 1.0, 2.5), 0.55),
        ((1.5, -1.0, 2.5), 0.45),
        ((-0.5, 0.0, 3.0), 0.25),
    ):
        lamp = spec.worldbody.add_light(pos=light_pos, castshadow=False)
        lamp.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
        d = -np.asarray(light_pos, float)
        lamp.dir = d / np.linalg.norm(d)
        lamp.diffuse = [diffuse * light_scale] * 3
        lamp.specular = [0.0] * 3
        lamp.ambient = [0.15 * light_scale] * 3
    if floor:
        # size[2] is the spacing of the quads MuJoCo draws a plane with: a fine grid costs
        # four times the whole arm on a software rasteriser.
        spec.worldbody.add_geom(
            name="cs_floor",
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=[2.0, 2.0, 1.0],
            rgba=[0.45, 0.47, 0.5, 1.0],
            contype=0,
            conaffinity=0,
        )

    # -- the plate on the tool -------------------------------------------------------------
    joint_name, joint_T_tool = tool_parent(setup)
    if joint_name is None:
        parent = spec.worldbody
    else:
        joint = spec.joint(joint_name)
        if joint is None:
            raise WorldError(
                f"joint {joint_name!r} of the Pinocchio model is not in the MuJoCo model"
            )
        parent = joint.parent
    pos, quat = _se3_pos_quat(joint_T_tool * plate.tool_T_plate)
    body = parent.add_body(name=PLATE_BODY, pos=pos, quat=quat)
    body.explicitinertial = True
    body.mass = 1e-3
    body.inertia = [1e-8, 1e-8, 1e-8]
    body.gravcomp = 1.0
    plate.add_to(spec, body)

    # -- cameras ------------------------------------------------------------------------------
    # The offscreen buffer must hold the largest camera image (a lens's padded render).
    spec.visual.global_.offwidth = max(640, rig.left.width, rig.right.width)
    spec.visual.global_.offheight = max(480, rig.left.height, rig.right.height)
    for name, cam in zip(CAMERA_NAMES, (rig.left, rig.right)):
        p = camera_parameters(cam)
        c = spec.worldbody.add_camera(name=name, pos=p.pos, quat=p.quat)
        c.resolution = list(p.resolution)
        c.sensor_size = list(p.sensor_size)
        c.focal_pixel = list(p.focal_pixel)
        c.principal_pixel = list(p.principal_pixel)

    # -- actuators --------------------------------------------------------------------------
    names = setup.joint_names
    kp = np.broadcast_to(np.asarray(world.kp, float), (len(names),))
    kv = np.broadcast_to(np.asarray(world.kv, float), (len(names),))
    for j, name in enumerate(names):
        joint = spec.joint(name)
        if joint is None:
            raise WorldError(f"joint {name!r} of the Pinocchio model is not in the MuJoCo model")
        joint.armature = world.armature
        pos_act = spec.add_actuator(name=f"{name}_ref", target=name)
        pos_act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        # a continuous joint is a hinge without range: its reference is not bounded either
        limited = setup.model.joints[setup.model.getJointId(name)].nq == 1
        pos_act.set_to_intvelocity(kp=float(kp[j]), kv=0.0, inheritrange=1.0 if limited else 0.0)
        vel_act = spec.add_actuator(name=f"{name}_vel", target=name)
        vel_act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        vel_act.set_to_velocity(kv=float(kv[j]))
    return spec
