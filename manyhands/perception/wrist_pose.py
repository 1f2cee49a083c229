"""Where the wrist is in the camera frame: from depth where there is depth, else by PnP.

Both methods take the fitted hand (its keypoints in the wrist frame) and the
detector's pixels. MediaPipe's world landmarks give the hand's shape and
orientation but no distance to the camera; depth or the calibrated hand's known
size supply it.
"""

from __future__ import annotations

import math

import numba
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
    iterations: int = 20,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Wrist pose (pos, rot) in the camera by PnP of the fitted hand; returns the RMS pixel error too.

    ``model_points`` (21, 3) are the fitted keypoints in the *wrist* frame;
    ``rotation_guess`` the wrist rotation from the pose fit (camera orientation).
    Levenberg-Marquardt on the reprojection error from the guess (the guess is
    kept if the fit would put the hand behind the camera).
    """
    ok = np.all(np.isfinite(uv), axis=1)
    obj = np.ascontiguousarray(model_points[ok], dtype=np.float64)
    img = np.ascontiguousarray(uv[ok, :2], dtype=np.float64)
    rot0 = np.ascontiguousarray(rotation_guess, dtype=np.float64)
    if translation_guess is None:
        translation_guess = translation_from_pixels(img, obj @ rot0.T, intrinsics)
    pos0 = np.ascontiguousarray(translation_guess, dtype=np.float64).reshape(3)
    k = np.ascontiguousarray(intrinsics, dtype=np.float64)
    pos, rot, rms = _refine_pnp(obj, img, k, rot0, pos0, int(iterations))
    return pos, rot, float(rms)


@numba.njit(cache=True)
def _reprojection(obj, img, k, rot, pos, residual, jac) -> bool:
    """Pixel residuals (2N,) and, where ``jac`` is given, their Jacobian (2N, 6) in
    (rotation left-increment, translation); False when a point is not in front of the camera."""
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    for i in range(obj.shape[0]):
        p = obj[i]
        x = rot[0, 0] * p[0] + rot[0, 1] * p[1] + rot[0, 2] * p[2]
        y = rot[1, 0] * p[0] + rot[1, 1] * p[1] + rot[1, 2] * p[2]
        z = rot[2, 0] * p[0] + rot[2, 1] * p[1] + rot[2, 2] * p[2]
        cam_x, cam_y, cam_z = x + pos[0], y + pos[1], z + pos[2]
        if not cam_z > 1e-6:
            return False
        inv = 1.0 / cam_z
        residual[2 * i] = fx * cam_x * inv + cx - img[i, 0]
        residual[2 * i + 1] = fy * cam_y * inv + cy - img[i, 1]
        if jac.shape[0] == 0:
            continue
        # d pixel / d camera point, then d point / d translation = I and
        # d point / d rotation increment w (R <- exp(w) R) = -[R p]x.
        du = (fx * inv, 0.0, -fx * cam_x * inv * inv)
        dv = (0.0, fy * inv, -fy * cam_y * inv * inv)
        for row, d in ((2 * i, du), (2 * i + 1, dv)):
            jac[row, 0] = d[2] * y - d[1] * z
            jac[row, 1] = d[0] * z - d[2] * x
            jac[row, 2] = d[1] * x - d[0] * y
            jac[row, 3], jac[row, 4], jac[row, 5] = d[0], d[1], d[2]
    return True


@numba.njit(cache=True)
def _rotation_increment(w) -> np.ndarray:
    """exp([w]x): the rotation by |w| about w (Rodrigues' formula)."""
    angle = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    out = np.eye(3)
    if angle < 1e-12:
        return out
    ax, ay, az = w[0] / angle, w[1] / angle, w[2] / angle
    c, s = math.cos(angle), math.sin(angle)
    t = 1.0 - c
    out[0, 0], out[0, 1], out[0, 2] = c + ax * ax * t, ax * ay * t - az * s, ax * az * t + ay * s
    out[1, 0], out[1, 1], out[1, 2] = ay * ax * t + az * s, c + ay * ay * t, ay * az * t - ax * s
    out[2, 0], out[2, 1], out[2, 2] = az * ax * t - ay * s, az * ay * t + ax * s, c + az * az * t
    return out


@numba.njit(cache=True)
def _refine_pnp(obj, img, k, rot0, pos0, iterations):
    """Levenberg-Marquardt over the wrist pose; returns (pos, rot, RMS pixels)."""
    n = obj.shape[0]
    residual = np.empty(2 * n)
    trial = np.empty(2 * n)
    jac = np.empty((2 * n, 6))
    no_jac = np.empty((0, 6))
    rot, pos = rot0.copy(), pos0.copy()
    if n == 0 or not _reprojection(obj, img, k, rot, pos, residual, jac):
        return pos0.copy(), rot0.copy(), np.inf
    cost = residual @ residual
    damping = 1e-3
    for _ in range(iterations):
        normal = jac.T @ jac
        grad = jac.T @ residual
        for j in range(6):
            normal[j, j] *= 1.0 + damping
        step = -np.linalg.solve(normal, grad)
        new_rot = _rotation_increment(step[:3]) @ rot
        new_pos = pos + step[3:]
        trial_cost = trial @ trial if _reprojection(obj, img, k, new_rot, new_pos, trial, no_jac) else np.inf
        if trial_cost < cost:
            gain = cost - trial_cost
            rot, pos = new_rot, new_pos
            _reprojection(obj, img, k, rot, pos, residual, jac)
            cost = residual @ residual
            damping = max(damping * 0.2, 1e-9)
            if gain <= 1e-10 * cost + 1e-12:
                break
        else:
            damping *= 10.0
            if damping > 1e8:
                break
    return pos, rot, math.sqrt(cost / n)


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
