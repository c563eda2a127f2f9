"""A rig whose epipolar gradient vanishes (paper eq. 7), for the tests of its detection."""

import numpy as np

from constrained_servo import Camera, StereoRig, look_at


def degenerate_features(F: np.ndarray) -> np.ndarray:
    """Finite pixels whose two epipolar lines are both of the form (0, 0, c) (paper eq. 7)."""
    e3 = np.array([0.0, 0.0, 1.0])
    pix = []
    for M in (F.T, F):  # left pixel: F^T s~l ~ e3; right pixel: F s~r ~ e3
        x, *_ = np.linalg.lstsq(M, e3, rcond=None)
        assert np.allclose(M @ x, e3, atol=1e-9), "rig is not degenerate"
        pix.append(x[:2] / x[2])
    return np.concatenate(pix)


def degenerate_rig() -> StereoRig:
    """Each camera's focal point on the other's focal plane: axes normal to the baseline,
    turned about it relative to each other."""
    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    left = Camera(K, look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], up=[0, -1, 0]), 640, 480)
    right = Camera(K, look_at([0.3, 0.0, 0.0], [0.3, -0.8, 0.6], up=[0, -1, 0]), 640, 480)
    return StereoRig(left, right)
