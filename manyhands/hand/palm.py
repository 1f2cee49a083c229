"""Palm geometry of the human hand: the rigid palm points, the wrist frame fitted to them, the palm centre.

The palm (wrist, thumb CMC and the four finger MCPs) is the part of the hand that
moves rigidly, so a wrist frame is found by aligning an average palm to observed
palm landmarks (:func:`kabsch`, least-squares rigid fit). The palm centre
(:func:`palm_point`) is where the customized hand has its palm site: 55 % of the
way from the wrist to the finger knuckles' mean, centred on them sideways, on the
palmar surface. Retargeting anchors every robot hand's palm there; hand fitting
and the customized hand's model use the same definitions.
"""

from __future__ import annotations

import numba
import numpy as np

from manyhands.hand.shape import HandShape, RestSkeleton
from manyhands.hand.skeleton import BASE_LANDMARKS, WRIST

# The rigid palm: wrist, thumb CMC, index..little MCP.
PALM_LANDMARKS: tuple[int, ...] = (WRIST,) + BASE_LANDMARKS
KNUCKLE_LANDMARKS: tuple[int, ...] = BASE_LANDMARKS[1:]  # index..little MCP
# Half the customized hand's palm thickness (m): its palm site lies this far palmar of the bone plane.
PALM_HALF_THICKNESS = 0.011
PALM_X_FRACTION = 0.55  # the palm centre's distal position, as a fraction of the knuckles' mean

_PALM_INDEX = np.array(PALM_LANDMARKS)
_KNUCKLES = np.array(KNUCKLE_LANDMARKS)


def model_palm(skeleton: RestSkeleton) -> np.ndarray:
    """(6, 3) palm points (``PALM_LANDMARKS`` order) of a rest skeleton in its wrist frame."""
    return np.vstack([np.zeros(3), skeleton.base_offsets])


AVERAGE_PALM: np.ndarray = model_palm(HandShape().rest_skeleton())  # the average operator's palm
AVERAGE_PALM.flags.writeable = False


def _dense(array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=np.float64)


def kabsch(model: np.ndarray, observed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid fit observed (N, K, 3) ~ R @ model (K, 3) + t: returns R (N, 3, 3), t (N, 3), proper rotations."""
    return _kabsch_frames(_dense(model), _dense(observed))


@numba.njit(cache=True)
def _kabsch_frames(model, observed):
    """Compiled :func:`kabsch` (the live loop aligns one palm a frame; numpy's per-call cost dominated)."""
    n, k = observed.shape[0], observed.shape[1]
    mc = np.zeros(3)
    for p in range(k):
        mc += model[p]
    mc /= k
    rot = np.empty((n, 3, 3))
    trans = np.empty((n, 3))
    for f in range(n):
        oc = np.zeros(3)
        for p in range(k):
            oc += observed[f, p]
        oc /= k
        cov = np.zeros((3, 3))
        for p in range(k):
            for i in range(3):
                for j in range(3):
                    cov[i, j] += (model[p, i] - mc[i]) * (observed[f, p, j] - oc[j])
        u, _, vt = np.linalg.svd(cov)
        v = vt.T.copy()
        # A reflection would fit a mirrored hand: force a proper rotation.
        if np.linalg.det(v @ u.T) < 0:
            v[:, 2] *= -1.0
        rot[f] = v @ u.T
        trans[f] = oc - rot[f] @ mc
    return rot, trans


def wrist_frame(landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wrist position (T, 3) and rotation (T, 3, 3) of landmarks (T, 21, 3) by a Kabsch fit of the average palm."""
    landmarks = np.asarray(landmarks, dtype=float)
    rot, pos = kabsch(AVERAGE_PALM, landmarks[:, _PALM_INDEX])
    return pos, rot


def wrist_frame_one(landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`wrist_frame` of one frame (21, 3) -> (3,), (3, 3)."""
    rot, pos = _kabsch_frames(AVERAGE_PALM, _dense(landmarks[_PALM_INDEX])[None])
    return pos[0], rot[0]


def palm_centre(knuckles: np.ndarray) -> np.ndarray:
    """Palm centre (..., 3) in the wrist frame from the four finger knuckles (..., 4, 3) in that frame."""
    mean = np.asarray(knuckles, dtype=float).mean(axis=-2)
    out = np.empty(mean.shape)
    out[..., 0] = PALM_X_FRACTION * mean[..., 0]
    out[..., 1] = mean[..., 1]
    out[..., 2] = -PALM_HALF_THICKNESS
    return out


def palm_point(local_landmarks: np.ndarray) -> np.ndarray:
    """Palm centre (..., 3) of landmarks (..., 21, 3) in the wrist frame, where the customized hand has its palm site."""
    return palm_centre(np.asarray(local_landmarks)[..., _KNUCKLES, :])
