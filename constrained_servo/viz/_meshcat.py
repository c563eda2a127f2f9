"""Thin layer over meshcat: import guard, an in-process recording window, static HTML.

:class:`RecordingWindow` stands in for meshcat's ``ViewerWindow``: it keeps the scene tree
exactly as meshcat's server does, but in this process, so a replay file needs no server,
no port and no subprocess. :func:`scene_html` packs that tree into a self-contained page
the same way the server's ``get_scene`` does (viewer JavaScript inlined).
"""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..exceptions import BackendNotInstalledError

try:
    import meshcat
    import meshcat.geometry as mg
    import meshcat.transformations as mtf
    import umsgpack
    from meshcat.animation import Animation
except ImportError as _e:  # pragma: no cover - meshcat is a declared dependency
    raise BackendNotInstalledError(
        "the meshcat viewer needs the 'meshcat' package: pip install 'meshcat>=0.3.2'"
    ) from _e

__all__ = ["Animation", "RecordingWindow", "meshcat", "mg", "mtf", "scene_html", "viewer_js_path"]


def viewer_js_path() -> Path:
    """The bundled meshcat viewer script (``viewer/dist/main.min.js``)."""
    return Path(meshcat.__file__).resolve().parent / "viewer" / "dist" / "main.min.js"


class _Node(dict):  # type: ignore[type-arg]
    """One node of the recorded scene tree (same fields as meshcat's server tree)."""

    def __init__(self) -> None:
        super().__init__()
        self.object: bytes | None = None
        self.transform: bytes | None = None
        self.properties: list[bytes] = []

    def child(self, name: str) -> _Node:
        if name not in self:
            self[name] = _Node()
        node: _Node = self[name]
        return node


class RecordingWindow:
    """A meshcat window that records commands in memory instead of sending them.

    Use it as ``meshcat.Visualizer(window=RecordingWindow())``.
    """

    def __init__(self) -> None:
        self.tree = _Node()
        self.animation: bytes | None = None
        self.web_url = ""
        self.commands = 0

    def send(self, command: Any) -> None:
        """Record one meshcat command (``set_object``, ``set_transform``, ...)."""
        data = command.lower()
        packed = umsgpack.packb(data)
        self.commands += 1
        kind = data["type"]
        if kind == "set_animation":
            self.animation = packed
            return
        parts = [p for p in str(data["path"]).split("/") if p]
        if kind == "delete":
            self._delete(parts)
            return
        node = self.tree
        for p in parts:
            node = node.child(p)
        if kind == "set_object":
            node.object = packed
            node.properties = []
        elif kind == "set_transform":
            node.transform = packed
        elif kind == "set_property":
            node.properties.append(packed)

    def _delete(self, parts: list[str]) -> None:
        if not parts:
            self.tree = _Node()
            return
        node = self.tree
        for p in parts[:-1]:
            if p not in node:
                return
            node = node[p]
        node.pop(parts[-1], None)

    def node(self, path: str) -> _Node | None:
        """The recorded node at ``path`` ('/meshcat/a/b'), or None."""
        node = self.tree
        for p in (p for p in path.split("/") if p):
            if p not in node:
                return None
            node = node[p]
        return node

    def paths(self) -> list[str]:
        """Paths of every node holding an object, e.g. '/meshcat/constrained_servo/...'."""
        out: list[str] = []

        def walk(node: _Node, prefix: str) -> None:
            if node.object is not None:
                out.append(prefix)
            for k, v in node.items():
                walk(v, f"{prefix}/{k}")

        walk(self.tree, "")
        return out

    def messages(self) -> list[bytes]:
        """Every recorded message in replay order (objects, properties, transforms, animation)."""
        out: list[bytes] = []

        def walk(node: _Node) -> None:
            if node.object is not None:
                out.append(node.object)
            out.extend(node.properties)
            if node.transform is not None:
                out.append(node.transform)
            for v in node.values():
                walk(v)

        walk(self.tree)
        if self.animation is not None:
            out.append(self.animation)
        return out

    # ViewerWindow API used by meshcat.Visualizer / pinocchio, unused offline.
    def get_image(self) -> None:  # pragma: no cover
        """Not available offline."""
        return


def scene_html(
    window: RecordingWindow,
    title: str,
    overlay_html: str = "",
    progressive: Sequence[Mapping[str, Any]] = (),
    duration: float | None = None,
) -> str:
    """A self-contained HTML page replaying ``window``'s scene (no network access needed).

    Args:
        window: The recorded scene.
        title: Page title.
        overlay_html: HTML placed over the 3D view (e.g. a legend), bottom left.
        progressive: Paths revealed as the animation clock advances: mappings with ``path``
            (meshcat node), ``dt`` [s], ``base``, ``per_step`` and ``total`` (vertices), see
            :class:`~constrained_servo.viz.replay.ProgressivePath`.
        duration: Length of the animation [s]; with it, a time readout (``#cs-time``,
            top left) follows the animation clock.
    """
    js = viewer_js_path().read_text(encoding="utf-8")
    payload = ",\n".join('"' + base64.b64encode(m).decode("ascii") + '"' for m in window.messages())
    config = json.dumps({"progressive": [dict(p) for p in progressive], "duration": duration})
    # The commands are decoded synchronously (meshcat's own page uses fetch() of data: URLs,
    # which runs asynchronously and in arbitrary order).
    return f"""<!DOCTYPE html>
<html>
<head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>
body {{ margin: 0; }}
#meshcat-pane {{ width: 100vw; height: 100vh; overflow: hidden; }}
#cs-overlay {{ position: absolute; left: 8px; bottom: 8px; z-index: 10; pointer-events: none;
  font: 14px/1.35 sans-serif; color: #111; background: rgba(255,255,255,0.85);
  padding: 6px 10px; border-radius: 4px; }}
#cs-time {{ position: absolute; left: 8px; top: 8px; z-index: 10; pointer-events: none;
  font: bold 18px/1.3 monospace; color: #111; background: rgba(255,255,255,0.85);
  padding: 4px 10px; border-radius: 4px; }}
#cs-overlay .sw {{ display: inline-block; width: 14px; height: 14px; margin-right: 6px;
  vertical-align: -2px; border: 1px solid #333; }}
</style>
</head>
<body>
<div id="meshcat-pane"></div>
<div id="cs-overlay">{overlay_html}</div>
<div id="cs-time"{"" if duration is not None else " hidden"}></div>
<script>
{js}
</script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
(function () {{
  var messages = [
{payload}
  ];
  for (var i = 0; i < messages.length; i++) {{
    var bin = atob(messages[i]);
    var bytes = new Uint8Array(bin.length);
    for (var j = 0; j < bin.length; j++) bytes[j] = bin.charCodeAt(j);
    viewer.handle_command_bytearray(bytes);
  }}
  // replay.html#t=SECONDS or #t=end: show that instant of the animation, paused.
  var m = /[#&]t=([0-9.]+|end)/.exec(window.location.hash);
  var a = viewer.animator;
  if (m && a && a.actions.length > 0) {{
    a.pause();
    a.seek(m[1] === "end" ? a.duration : parseFloat(m[1]));
  }} else if (a && a.playing) {{
    // The animation started playing while the scene was decoded: start it now, from t = 0,
    // or the first frame's clock step (the decoding time) jumps it toward the end.
    a.reset();
    a.clock.start();
  }}
  // When a run ends, meshcat rewinds its actions (time 0) but leaves the final pose shown:
  // the readout and the paths then show the end, until the animation is played again.
  var finished = false;
  if (a && a.mixer) {{
    a.mixer.addEventListener("finished", function () {{ finished = true; }});
    ["play", "reset", "seek"].forEach(function (name) {{  // playing again, rewound, scrubbed
      var own = a[name].bind(a);
      a[name] = function (x) {{ finished = false; return own(x); }};
    }});
  }}
  // Follow the animation clock: the time readout and the paths drawn up to now.
  var config = {config};
  var readout = document.getElementById("cs-time");
  var paths = config.progressive.map(function (p) {{
    var parts = p.path.split("/").filter(function (x) {{ return x.length > 0; }});
    return {{spec: p, node: viewer.scene_tree.find(parts), drawn: -1}};
  }});
  function clock() {{
    if (!a || a.actions.length === 0) return 0;
    var t = a.actions.reduce(function (t, x) {{ return Math.max(t, x.time); }}, 0);
    // at its end, whether meshcat rewound the actions to 0 or left them on the last frame
    return finished && !a.playing ? a.duration : t;
  }}
  function follow() {{
    var t = clock();
    if (config.duration !== null) {{
      readout.textContent = "t = " + t.toFixed(2) + " s / " + config.duration.toFixed(2) + " s";
    }}
    var changed = false;
    paths.forEach(function (p) {{
      var s = p.spec;
      var n = Math.min(s.total, s.base + s.per_step * Math.floor(t / s.dt + 1e-6));
      if (n !== p.drawn) {{
        p.node.object.traverse(function (o) {{ if (o.geometry) o.geometry.setDrawRange(0, n); }});
        p.drawn = n;
        changed = true;
      }}
    }});
    if (changed) viewer.set_dirty();
    window.requestAnimationFrame(follow);
  }}
  follow();
}})();
</script>
</body>
</html>
"""
