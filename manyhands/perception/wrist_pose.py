"""Where the wrist is in the camera frame: from depth where there is depth, else by PnP.

Both methods take the fitted hand (its keypoints in the wrist frame) and the
detector's pixels. MediaPipe's world landmarks give the hand's shape and
orientation but no distance to the camera; depth or the calibrated hand's known
size supply it.
"""

from __future__ import annotations

import numpy as np

# A depth camera sees the skin; the joint centres MediaPipe's landmarks stand for
# lie about a finger's half-thickness behind it.
SKIN_TO_JOINT_DEPTH = 0.008  # metres


def default_intrinsics(width: int, height: int, horizontal_fov_deg: float = 60.0) -> np.ndarray:
    """A pinhole K for a camera whose intrinsics are unknown (a webcam's typical field of view)."""
    fx = 0.5 * width / np.tan(0.5 * np.radians(horizontal_fov_deg))
    return np.array([[fx, 0.0, 0.5 * width], [0.0, fx, 0.5 * height], [0.0, 0.0, 1.0]])


def backproject(uv: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) with depths (N,) -> camera-frame points (N, 3)."""
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    z = np.asarray(depth, dtype=float)
    return np.stack([(uv[:, 0] - cx) / fx * z, (uv[:, 1] - cy) / fy * z, z], axis=-1)


def project(points: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3) -> pixels (..., 2)."""
    points = np.asarray(points, dtype=float)
    uvw = points @ intrinsics.T
    return uvw[..., :2] / uvw[..., 2:3]


def wrist_from_depth(
    uv: np.ndarray,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    model_points: np.ndarray,
    min_points: int = 6,
    outlier_mads: float = 3.0,
) -> np.ndarray | None:
    """Wrist position from per-landmark depth; None when too few depths are usable.

    ``model_points`` (21, 3) are the fitted keypoints relative to the wrist, in the
    camera's orientation. Each landmark with a depth votes for a wrist position;
    the votes' median, then the mean of those within ``outlier_mads`` median
    absolute deviations of it, is robust to depth holes and edge pixels.
    """
    depth = np.asarray(depth, dtype=float)
    ok = np.isfinite(depth) & (depth > 0.05) & np.all(np.isfinite(uv), axis=1)
    if ok.sum() < min_points:
        return None
    surface = backproject(uv[ok], depth[ok], intrinsics)
    rays = surface / np.linalg.norm(surface, axis=1, keepdims=True)
    votes = surface + SKIN_TO_JOINT_DEPTH * rays - model_points[ok]
    centre = np.median(votes, axis=0)
    dist = np.linalg.norm(votes - centre, axis=1)
    mad = np.median(dist) + 1e-4
    inliers = dist <= outlier_mads * mad
    return votes[inliers].mean(axis=0)


def wrist_from_pnp(
    uv: np.ndarray,
    intrinsics: np.ndarray,
    model_points: np.ndarray,
    rotation_guess: np.ndarray,
    translation_guess: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Wrist pose (pos, rot) in the camera by PnP of the fitted hand; returns the RMS pixel error too.

    ``model_points`` (21, 3) are the fitted keypoints in the *wrist* frame;
    ``rotation_guess`` the wrist rotation from the pose fit (camera orientation).
    """
    import cv2

    ok = np.all(np.isfinite(uv), axis=1)
    obj = np.ascontiguousarray(model_points[ok], dtype=np.float64)
    img = np.ascontiguousarray(uv[ok, :2], dtype=np.float64)
    if translation_guess is None:
        translation_guess = translation_from_pixels(img, obj @ rotation_guess.T, intrinsics)
    rvec, _ = cv2.Rodrigues(np.asarray(rotation_guess, dtype=np.float64))
    tvec = np.asarray(translation_guess, dtype=np.float64).reshape(3, 1)
    found, rvec, tvec = cv2.solvePnP(
        obj, img, np.asarray(intrinsics, dtype=np.float64), None, rvec, tvec,
        useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE,
    )
    rot, _ = cv2.Rodrigues(rvec)
    pos = tvec.ravel()
    if not found or pos[2] <= 0:
        pos, rot = np.asarray(translation_guess, dtype=float), np.asarray(rotation_guess, dtype=float)
    reprojected = project(obj @ rot.T + pos, intrinsics)
    rms = float(np.sqrt(np.mean(np.sum((reprojected - img) ** 2, axis=1))))
    return pos, rot, rms


def translation_from_pixels(uv: np.ndarray, points: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Linear least-squares translation t such that K (points + t) projects onto uv."""
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    du, dv = uv[:, 0] - cx, uv[:, 1] - cy
    n = len(uv)
    a = np.zeros((2 * n, 3))
    b = np.zeros(2 * n)
    a[:n, 0], a[:n, 2], b[:n] = fx, -du, du * points[:, 2] - fx * points[:, 0]
    a[n:, 1], a[n:, 2], b[n:] = fy, -dv, dv * points[:, 2] - fy * points[:, 1]
    t, *_ = np.linalg.lstsq(a, b, rcond=None)
    if t[2] <= 0.05:  # behind or on the camera: fall back to half a metre away
        t = np.array([0.0, 0.0, 0.5])
    return t
