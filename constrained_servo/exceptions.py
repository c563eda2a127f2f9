"""One exception tree for the whole toolkit.

Every class also inherits the matching builtin, so ``except ValueError`` in user
code keeps working while ``except ConstrainedServoError`` catches everything
raised by this package.
"""

from __future__ import annotations


class ConstrainedServoError(Exception):
    """Base class of every exception raised by ``constrained_servo``."""


class InvalidInputError(ConstrainedServoError, ValueError):
    """An argument has the wrong shape, a non-finite value or an invalid value."""


class ShapeError(InvalidInputError):
    """An array argument has the wrong shape or length."""


class NonFiniteError(InvalidInputError):
    """An array argument contains NaN or infinity."""


class CameraError(InvalidInputError):
    """A camera is ill-defined (singular intrinsics, invalid pose or size)."""


class VisibilityError(InvalidInputError):
    """A point is behind a camera or outside its image."""


class UnreachableGoalError(InvalidInputError):
    """A goal configuration outside the joint limits, or whose control points a camera cannot
    see: refused before any work (``--allow-unreachable`` runs it anyway, with a warning)."""


class DegenerateRigError(ConstrainedServoError, ArithmeticError):
    """The stereo geometry is degenerate: F undefined or G rank deficient."""


class SingularTaskError(ConstrainedServoError, ArithmeticError):
    """A task matrix is singular, so the requested law has no unique solution."""


class PoseEstimationError(ConstrainedServoError, RuntimeError):
    """The tool pose could not be estimated from the images."""


class RobotConfigError(ConstrainedServoError, ValueError):
    """A robot setup file or model is invalid, or a robot/frame name is unknown."""


class RobotDataNotFoundError(RobotConfigError, FileNotFoundError):
    """The robot description files (URDF, meshes) cannot be found."""


class UnknownNameError(InvalidInputError, KeyError):
    """A name (law, backend, secondary task, study, ...) is not one of the valid choices."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class BackendNotInstalledError(ConstrainedServoError, ImportError):
    """An optional backend was requested but its package is not installed."""


class ViewerError(ConstrainedServoError, RuntimeError):
    """A viewer failed: the meshcat server did not start or a headless browser did not render."""


class SolverError(ConstrainedServoError, RuntimeError):
    """A numerical solver failed or reported an infeasible problem."""


class InfeasibleProblemError(SolverError):
    """The QP has no feasible point."""


class TargetNotSetError(ConstrainedServoError, RuntimeError):
    """A task was evaluated before its target was set."""


class CalibrationError(ConstrainedServoError, RuntimeError):
    """A calibration did not converge: too few views or corners, or an OpenCV routine failed."""


class WorldError(ConstrainedServoError, RuntimeError):
    """The simulated world cannot be built or stepped (e.g. a mesh MuJoCo cannot load)."""


class LoopAbortedError(ConstrainedServoError, RuntimeError):
    """A servo loop ended abnormally (its world, controller, tracker or a callback raised).
    The arm was commanded to zero velocity before the error left the loop; the original
    exception is chained as ``__cause__``."""


class RenderError(WorldError):
    """Offscreen rendering is unavailable (no EGL or OSMesa OpenGL library)."""


class OutputPathError(InvalidInputError):
    """An output path cannot be written: a folder where a file is expected, a file where a
    folder is expected, a parent that cannot be created, no permission, or a non-empty
    folder that would be overwritten."""


class UnsafeQPDataError(SolverError):
    """QP data that is not finite or absurdly scaled, rejected before it reaches a solver."""


class CompiledSolveFailed(SolverError):
    """The compiled QP step's solve failed: the cycle is redone by the numpy QP law, whose
    fallback chain (stage 1, closed form, zero) decides the command. Internal: never leaves
    :meth:`StereoServoController.compute`."""


class DeviceError(ConstrainedServoError, OSError):
    """A camera or robot cannot be opened, or its driver failed: a video file or device that
    does not open, a driver class that cannot be imported or lacks a protocol method."""


class LogFormatError(InvalidInputError):
    """A run log is not a ROS 2 bag of the runtime (missing, unreadable, or without its topics)."""


class TagDetectionWarning(ConstrainedServoError, UserWarning):
    """A detected tag was left out of the servo's measurement (seen twice, or decoded weakly)."""
