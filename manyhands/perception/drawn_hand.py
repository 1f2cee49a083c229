"""A drawn open hand that MediaPipe detects: test and benchmark imagery made without a camera.

A flat, shaded, skin-coloured hand with a forearm, drawn with OpenCV on known
landmark pixels, so tests can check positive detections and benchmarks can time
the detector on realistic frames.
"""

from __future__ import annotations

import cv2
import numpy as np

SKIN = (224, 172, 140)


def open_hand_landmarks(centre: tuple[float, float] = (320, 420), scale: float = 1.0) -> np.ndarray:
    """21 pixel landmarks (MediaPipe order) of an open hand, fingers up, thumb to the image's right."""
    pts = np.zeros((21, 2))
    pts[1:5] = [(40, -30), (75, -70), (100, -100), (120, -125)]  # thumb CMC..tip
    mcps = [(45, -155), (10, -162), (-23, -155), (-52, -135)]  # index..little
    phalanges = [(52, 32, 26), (58, 36, 28), (53, 34, 27), (42, 26, 23)]
    splay = np.radians([8, 0, -8, -18])
    for f in range(4):
        p = np.array(mcps[f], float)
        pts[5 + 4 * f] = p
        direction = np.array([np.sin(splay[f]), -np.cos(splay[f])])
        for k, length in enumerate(phalanges[f]):
            p = p + length * direction
            pts[6 + 4 * f + k] = p
    return pts * scale + np.asarray(centre, dtype=float)


def draw_open_hand(
    pts: np.ndarray, background: tuple[int, int, int] = (70, 80, 100), seed: int = 0,
    size: tuple[int, int] = (640, 480),
) -> tuple[np.ndarray, np.ndarray]:
    """An RGB image (``size`` = width, height) of a skin-coloured hand on those landmarks, and its mask."""
    WIDTH, HEIGHT = size
    mask = np.zeros((HEIGHT, WIDTH), np.uint8)
    s = np.linalg.norm(pts[9] - pts[0]) / 160.0
    wrist = pts[0]
    up = (pts[9] - wrist) / np.linalg.norm(pts[9] - wrist)
    side = np.array([-up[1], up[0]])

    def poly(points: list[np.ndarray]) -> None:
        cv2.fillConvexPoly(mask, np.round(np.array(points)).astype(np.int32), 255)

    poly([wrist + 38 * s * side + 15 * s * up, wrist - 38 * s * side + 15 * s * up,
          wrist - 45 * s * side - 300 * s * up, wrist + 45 * s * side - 300 * s * up])  # forearm
    palm = [wrist + 45 * s * side, pts[1], pts[2], pts[5], pts[9], pts[13], pts[17],
            wrist - 48 * s * side + 20 * s * up, pts[5] + 12 * s * up, pts[17] - 14 * s * side]
    cv2.fillConvexPoly(mask, cv2.convexHull(np.round(np.array(palm)).astype(np.int32)), 255)
    chains = [[1, 2, 3, 4]] + [[5 + 4 * f + k for k in range(4)] for f in range(4)]
    for f, chain in enumerate(chains):
        for k in range(3):
            width = ((26, 22, 20) if f == 0 else (21, 19, 17))[k] * (0.85 if f == 4 else 1.0) * s
            a, b = pts[chain[k]], pts[chain[k + 1]]
            if k == 2:  # the rounded tip ends at the tip landmark
                b = b - (b - a) / np.linalg.norm(b - a) * 0.45 * width
            a_px, b_px = tuple(np.round(a).astype(int)), tuple(np.round(b).astype(int))
            cv2.line(mask, a_px, b_px, 255, round(width), cv2.LINE_AA)
            cv2.circle(mask, b_px, round(width / 2), 255, -1, cv2.LINE_AA)
    # Shade by distance to the outline, so fingers look round; soft edges; a little sensor noise.
    inside = mask > 127
    dist = cv2.distanceTransform(inside.astype(np.uint8), cv2.DIST_L2, 5)
    shade = np.sqrt(np.clip(dist / (10 * s), 0, 1))
    image = np.empty((HEIGHT, WIDTH, 3), np.float32)
    image[:] = background
    image *= (0.8 + 0.4 * np.linspace(0, 1, HEIGHT))[:, None, None]
    skin = np.array(SKIN, np.float32) * (0.55 + 0.45 * shade[..., None])
    alpha = cv2.GaussianBlur(mask.astype(np.float32) / 255, (5, 5), 0)[..., None]
    image = alpha * skin + (1 - alpha) * image + np.random.default_rng(seed).normal(0, 4, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8), inside
