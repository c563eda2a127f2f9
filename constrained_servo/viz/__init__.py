"""meshcat views: the robot, the stereo rig, the control points and their trajectories.

- :func:`write_replay_html`: recorded runs as a self-contained animated HTML page.
- :class:`LiveViewer`: animate a run as it is computed, in a loopback meshcat server.
- :func:`screenshot_html`: render such a page in headless Chromium to a PNG.
"""

from __future__ import annotations

from .browser import find_chromium, screenshot_html
from .live import LiveViewer
from .replay import write_replay_html
from .scene import SceneBuilder

__all__ = ["LiveViewer", "SceneBuilder", "find_chromium", "screenshot_html", "write_replay_html"]
