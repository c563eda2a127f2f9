"""Import MuJoCo with a headless OpenGL backend and open offscreen renderers.

``MUJOCO_GL`` selects MuJoCo's OpenGL backend once, when MuJoCo is first imported. When
the user has not chosen one, this module picks ``egl`` (Mesa's EGL works headless), or
``osmesa`` when no EGL library is installed but OSMesa is.
"""

from __future__ import annotations

import ctypes.util
import os
import sys
from typing import Any

from ..exceptions import RenderError

#: Debian packages that provide the headless OpenGL libraries.
GL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri (EGL), or libosmesa6 (OSMesa)"


def _choose_backend() -> str:
    if "MUJOCO_GL" in os.environ or "mujoco" in sys.modules:
        return os.environ.get("MUJOCO_GL", "")
    backend = "egl"
    if ctypes.util.find_library("EGL") is None and ctypes.util.find_library("OSMesa") is not None:
        backend = "osmesa"
    os.environ["MUJOCO_GL"] = backend
    # PyOpenGL picks its platform from this variable; it must agree with MuJoCo's context.
    os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


BACKEND = _choose_backend()

import mujoco  # noqa: E402


def make_renderer(model: Any, height: int, width: int) -> Any:
    """A ``mujoco.Renderer`` of ``width`` x ``height`` pixels.

    Raises:
        RenderError: If no OpenGL context can be created, naming the packages to install.
    """
    try:
        return mujoco.Renderer(model, height, width)
    except Exception as e:  # noqa: BLE001 -- any GL failure means: no usable backend
        raise RenderError(
            f"offscreen rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}: "
            f"{e}; install the Debian packages {GL_PACKAGES} (and set MUJOCO_GL=egl or "
            "MUJOCO_GL=osmesa before anything imports mujoco)"
        ) from e
