"""COLLADA (``.dae``) meshes as STL for MuJoCo, which decodes STL, OBJ and MSH only.

Many URDFs (Kinova's in example-robot-data) ship their collision meshes as COLLADA. The
reader here takes what those files hold: ``<triangles>`` (and ``<polylist>`` of triangles)
in ``<library_geometries>``, each geometry placed by the ``<matrix>`` of the node that
instantiates it (nested nodes compose), scaled by ``<asset><unit meter=...>``. Materials,
normals and textures are dropped: MuJoCo collides and renders the shape.
"""

from __future__ import annotations

import hashlib
import struct
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..exceptions import RobotConfigError

__all__ = ["dae_as_stl", "read_dae_triangles"]

FloatArray = NDArray[np.float64]


def _strip(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _by_id(root: ET.Element) -> dict[str, ET.Element]:
    return {e.get("id", ""): e for e in root.iter() if e.get("id")}


def _node_matrices(root: ET.Element) -> dict[str, list[FloatArray]]:
    """Geometry id -> the placements of its instances (4, 4)."""
    out: dict[str, list[FloatArray]] = {}

    def walk(node: ET.Element, parent: FloatArray) -> None:
        M = parent
        for child in node:
            if _strip(child.tag) == "matrix":
                M = M @ np.array(child.text.split(), float).reshape(4, 4)  # type: ignore[union-attr]
        for child in node:
            tag = _strip(child.tag)
            if tag == "instance_geometry":
                out.setdefault(child.get("url", "").lstrip("#"), []).append(M)
            elif tag == "node":
                walk(child, M)

    for scene in root.iter():
        if _strip(scene.tag) == "visual_scene":
            for node in scene:
                if _strip(node.tag) == "node":
                    walk(node, np.eye(4))
    return out


def read_dae_triangles(path: Path) -> FloatArray:
    """The triangles (t, 3, 3) of a COLLADA file [m], placed as its scene places them.

    Raises:
        RobotConfigError: not XML, or no triangles in it.
    """
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise RobotConfigError(f"mesh {path} is not a valid COLLADA file: {e}") from e
    ids = _by_id(root)
    scale = 1.0
    for el in root.iter():
        if _strip(el.tag) == "unit" and el.get("meter"):
            scale = float(el.get("meter", "1"))
            break
    placements = _node_matrices(root)
    tris: list[FloatArray] = []
    for geom in root.iter():
        if _strip(geom.tag) != "geometry":
            continue
        for prim in geom.iter():
            kind = _strip(prim.tag)
            if kind not in ("triangles", "polylist"):
                continue
            inputs = [i for i in prim if _strip(i.tag) == "input"]
            stride = 1 + max(int(i.get("offset", "0")) for i in inputs)
            vin = next(i for i in inputs if i.get("semantic") == "VERTEX")
            verts = ids[vin.get("source", "").lstrip("#")]
            pos_in = next(i for i in verts if i.get("semantic") == "POSITION")
            src = ids[pos_in.get("source", "").lstrip("#")]
            arr = next(e for e in src.iter() if _strip(e.tag) == "float_array")
            xyz = np.array((arr.text or "").split(), float).reshape(-1, 3)
            p = next((e for e in prim if _strip(e.tag) == "p"), None)
            if p is None or not p.text:
                continue
            idx = np.array(p.text.split(), int).reshape(-1, stride)[:, int(vin.get("offset", "0"))]
            if kind == "polylist":
                vc = next((e for e in prim if _strip(e.tag) == "vcount"), None)
                if vc is not None and vc.text and set(vc.text.split()) != {"3"}:
                    continue  # only triangles
            t = xyz[idx].reshape(-1, 3, 3)
            for M in placements.get(geom.get("id", ""), [np.eye(4)]):
                tris.append(t @ M[:3, :3].T + M[:3, 3])
    if not tris:
        raise RobotConfigError(f"mesh {path}: no triangles in the COLLADA file")
    return scale * np.concatenate(tris)


def dae_as_stl(path: Path) -> Path:
    """A binary STL of a COLLADA file, cached in the temporary folder by path and mtime."""
    path = Path(path).resolve()
    key = hashlib.sha1(f"{path}:{path.stat().st_mtime_ns}".encode()).hexdigest()[:16]
    out = Path(tempfile.gettempdir()) / "constrained_servo_meshes" / f"{path.stem}-{key}.stl"
    if out.is_file():
        return out
    tris = read_dae_triangles(path).astype(np.float32)
    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    body = np.zeros(len(tris), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    body["n"], body["v"] = normals, tris
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".{np.random.default_rng().integers(1 << 30)}.tmp")
    tmp.write_bytes(b"\0" * 80 + struct.pack("<I", len(tris)) + body.tobytes())
    tmp.replace(out)
    return out
