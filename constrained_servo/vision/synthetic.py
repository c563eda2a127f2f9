r"""Synthetic images of planar textures (tags, boards) under a known homography.

Ground truth for the detectors without a renderer: a texture is mapped onto a quadrilateral
by a homography, supersampled and box-filtered (like an anti-aliased renderer), then
optionally blurred and corrupted by Gaussian noise. Pixel centres sit at integer
coordinates (OpenCV's convention, the one :meth:`Camera.project` uses).
"""

from __future__ import annotations

from typing import Any, NamedTuple, cast

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._checks import as_array
from .._types import FloatArray
from ..exceptions import InvalidInputError
from .tags import dictionary


class Texture(NamedTuple):
    """A grey texture and the pixel coordinates of its reference corners."""

    image: NDArray[np.uint8]
    """(h, w) uint8 texture."""
    corners: FloatArray
    """(4, 2) texture coordinates [px] of the reference corners (tag outer corners, in
    OpenCV's order: top-left, top-right, bottom-right, bottom-left)."""


def tag_texture(family: str, tag_id: int, cell_px: int = 32, quiet_cells: int = 2) -> Texture:
    """A tag drawn by ``cv2.aruco.generateImageMarker`` with a white quiet zone.

    Args:
        family: Tag family (see :data:`constrained_servo.vision.tags.FAMILIES`).
        tag_id: Tag id within the family.
        cell_px: Texture pixels per tag cell (bit).
        quiet_cells: Width of the white margin around the tag [cells].
    """
    d = dictionary(family)
    cells = d.markerSize + 2  # data bits plus one black border bit on each side
    side = cells * cell_px
    marker = cv2.aruco.generateImageMarker(d, int(tag_id), side, borderBits=1)
    pad = quiet_cells * cell_px
    img = cv2.copyMakeBorder(marker, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    # Outer edges of the black border: pixel pad starts at pad - 0.5 (centres at integers).
    a, b = pad - 0.5, pad + side - 0.5
    corners = np.array([[a, a], [b, a], [b, b], [a, b]])
    return Texture(cast(NDArray[np.uint8], img), corners)  # the marker's uint8, padded


def homography(src: ArrayLike, dst: ArrayLike) -> FloatArray:
    """The 3x3 homography mapping four points ``src`` (4, 2) onto ``dst`` (4, 2)."""
    s = as_array(src, "src", (4, 2)).astype(np.float32)
    d = as_array(dst, "dst", (4, 2)).astype(np.float32)
    return cv2.getPerspectiveTransform(s, d).astype(np.float64)


def apply_homography(H: ArrayLike, points: ArrayLike) -> FloatArray:
    """Map (n, 2) points through a homography."""
    H = as_array(H, "H", (3, 3))
    p = as_array(points, "points", (None, 2))
    q = p @ H[:, :2].T + H[:, 2]
    return q[:, :2] / q[:, 2:3]


def render_textures(
    textures: list[tuple[NDArray[np.uint8], FloatArray]],
    size: tuple[int, int],
    background: int = 110,
    supersample: int = 4,
    blur_sigma: float = 0.0,
    noise_sigma: float = 0.0,
    rng: np.random.Generator | None = None,
) -> NDArray[np.uint8]:
    r"""Render grey textures warped by homographies into one image.

    Args:
        textures: (texture (h, w) uint8, H (3, 3)) pairs; H maps texture pixels to image
            pixels. Later textures cover earlier ones.
        size: Image (width, height) [px].
        background: Grey level outside the textures.
        supersample: Samples per pixel along each axis (box filter, like MSAA).
        blur_sigma: Gaussian blur of the final image [px] (defocus); 0 for none.
        noise_sigma: Standard deviation of additive Gaussian noise [grey levels].
        rng: Random generator for the noise.

    Returns:
        (height, width) uint8 image.
    """
    width, height = int(size[0]), int(size[1])
    k = int(supersample)
    if width <= 0 or height <= 0 or k < 1:
        raise InvalidInputError(f"size must be positive and supersample >= 1, got {size}, {k}")
    # Fine pixel x_f covers coarse x_c = (x_f + 0.5) / k - 0.5.
    to_fine = np.array([[k, 0.0, 0.5 * (k - 1)], [0.0, k, 0.5 * (k - 1)], [0.0, 0.0, 1.0]])
    canvas: NDArray[np.floating[Any]] = np.full(
        (height * k, width * k), float(background), dtype=np.float32
    )
    for tex, H in textures:
        Hf = to_fine @ as_array(H, "H", (3, 3))
        warped = cv2.warpPerspective(
            tex.astype(np.float32),
            Hf,
            (width * k, height * k),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0.0,
        )
        mask = cv2.warpPerspective(
            np.ones(tex.shape, np.float32),
            Hf,
            (width * k, height * k),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0.0,
        )
        canvas = canvas * (1.0 - mask) + warped
    img = cv2.resize(canvas, (width, height), interpolation=cv2.INTER_AREA) if k > 1 else canvas
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), float(blur_sigma))
    if noise_sigma > 0:
        gen = rng if rng is not None else np.random.default_rng(0)
        img = img + gen.normal(0.0, float(noise_sigma), img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


class Scene(NamedTuple):
    """A synthetic photograph of tags and where they are."""

    image: NDArray[np.uint8]
    """(height, width) uint8 image, JPEG-compressed."""
    tags: list[tuple[int, FloatArray]]
    """(tag id, (4, 2) true corners [px] in OpenCV's order), one per tag drawn."""


def photo_scene(
    rng: np.random.Generator,
    ids: list[int],
    family: str = "tag36h11",
    size: tuple[int, int] = (800, 533),
    side_px: tuple[float, float] = (24.0, 70.0),
    jpeg_quality: int = 70,
) -> Scene:
    """A stand-in for a photograph of printed tags: tags of random size, roll and projective
    distortion on a textured background, defocus, sensor noise, uneven light, JPEG.

    Args:
        rng: Random generator (layout, blur, noise, texture).
        ids: Tag ids to draw, one tag each (repeat an id to draw it several times); at most 12.
        family: Tag family.
        size: Image (width, height) [px].
        side_px: Range of the tags' side [px].
        jpeg_quality: JPEG quality (0-100) of the compression the image goes through.
    """
    cols, rows = 4, 3
    if len(ids) > cols * rows:
        raise InvalidInputError(f"at most {cols * rows} tags fit in a scene, got {len(ids)}")
    width, height = int(size[0]), int(size[1])
    cells = [(c, r) for r in range(rows) for c in range(cols)]
    order = rng.permutation(len(cells))
    textures, tags = [], []
    square = 0.5 * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    for tag_id, k in zip(ids, order):
        c, r = cells[k]
        a = rng.uniform(0.0, 2.0 * np.pi)
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        uv = (rng.uniform(*side_px) * square @ rot.T) * (1.0 + rng.uniform(-0.2, 0.2, (4, 1)))
        uv += [(c + 0.5) * width / cols, (r + 0.5) * height / rows] + rng.uniform(-20, 20, 2)
        tex = tag_texture(family, int(tag_id))
        textures.append((tex.image, homography(tex.corners, uv)))
        tags.append((int(tag_id), uv))
    img = render_textures(
        textures,
        (width, height),
        background=140,
        blur_sigma=rng.uniform(0.6, 1.2),
        noise_sigma=3.0,
        rng=rng,
    )
    grain = cv2.GaussianBlur(rng.normal(0.0, 25.0, (height, width)).astype(np.float32), (0, 0), 3)
    yy, xx = np.mgrid[0:height, 0:width]
    light = 0.55 + 0.5 * (xx / width) * (0.6 + 0.4 * yy / height)
    lit = np.clip((img + grain * (img > 100)) * light, 0, 255).astype(np.uint8)
    _, buf = cv2.imencode(".jpg", lit, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    return Scene(np.asarray(cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE), dtype=np.uint8), tags)


class DetectionMatch(NamedTuple):
    """Detections matched to a scene's true tags (:func:`match_detections`)."""

    pairs: list[tuple[Any, NDArray[np.float64]]]
    """(detection, its true corners (4, 2) [px])."""
    false: list[Any]
    """Detections that match no true tag: false positives."""
    missed: int
    """True tags no detection matched."""


def match_detections(
    found: list[Any], truth: list[tuple[int, NDArray[np.float64]]], tol_px: float = 3.0
) -> DetectionMatch:
    """Match detections to true tags: the same id and centres within ``tol_px`` [px], each
    true tag used once (a scene may show an id several times)."""
    from .features import quad_centre

    used: set[int] = set()
    pairs: list[tuple[Any, NDArray[np.float64]]] = []
    false: list[Any] = []
    for d in found:
        near = [
            k
            for k, (i, uv) in enumerate(truth)
            if i == d.id and k not in used and np.linalg.norm(quad_centre(uv) - d.center) < tol_px
        ]
        if near:
            used.add(near[0])
            pairs.append((d, truth[near[0]][1]))
        else:
            false.append(d)
    return DetectionMatch(pairs, false, len(truth) - len(used))
