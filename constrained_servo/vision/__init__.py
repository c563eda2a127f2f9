"""Perception: images -> tag corners, stereo features, fundamental matrix, calibration.

Built on the AprilTag library (``pupil-apriltags``) and OpenCV (``cv2.aruco``,
``findFundamentalMat``, ``calibrateCamera``, ...). This layer never imports the simulated
world: it sees images and numbers only, so the same code runs on a real rig's frames.
"""

from __future__ import annotations

from .features import (
    POINT_KINDS,
    TagFeatures,
    quad_centre,
    stereo_features,
    undistort_corners,
    undistort_pixels,
    undistort_tags,
)
from .fundamental import (
    METHODS,
    FundamentalEstimate,
    estimate_fundamental,
    estimate_fundamental_with_inliers,
    normalise_fundamental,
    refine_fundamental,
    sampson_distances,
)
from .tags import (
    BACKENDS,
    DEFAULT_REFINEMENT,
    FAMILIES,
    FULL_SEARCH,
    REFINEMENTS,
    TRACKED_SEARCH,
    AprilTagSettings,
    DetectionLog,
    TagDetection,
    as_grey_image,
    default_backend,
    detect_all,
    detect_tags,
    dictionary,
)
from .tracker import TagTracker

__all__ = [
    "BACKENDS",
    "DEFAULT_REFINEMENT",
    "FAMILIES",
    "FULL_SEARCH",
    "METHODS",
    "POINT_KINDS",
    "REFINEMENTS",
    "TRACKED_SEARCH",
    "AprilTagSettings",
    "DetectionLog",
    "FundamentalEstimate",
    "TagDetection",
    "TagFeatures",
    "TagTracker",
    "as_grey_image",
    "default_backend",
    "detect_all",
    "detect_tags",
    "dictionary",
    "estimate_fundamental",
    "estimate_fundamental_with_inliers",
    "normalise_fundamental",
    "quad_centre",
    "refine_fundamental",
    "sampson_distances",
    "stereo_features",
    "undistort_corners",
    "undistort_pixels",
    "undistort_tags",
]
