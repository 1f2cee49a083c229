"""Checks of a world-landmark sequence from a file: a (T, 21, 3) array of a real hand, in metres.

Retargeting a wrong array does not fail: an empty one crashes deep in the solver,
zeros (a missing detection stored as 0) and millimetres or 1e30 are solved into a
trajectory with a kilometre-sized error. :func:`check_world_landmarks` refuses
them where the array enters; :func:`load_landmark_array` reads a ``.npy`` safely.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from manyhands.errors import UserError
from manyhands.hand.skeleton import N_LANDMARKS

# MediaPipe world landmarks are metres about the hand's centre: no landmark is a
# metre away. Larger values are another unit (mm) or garbage.
MAX_ABS_M = 1.0
# A frame whose landmarks all lie within this of their mean is no hand (a hand
# spans ~0.1 m even in a fist): a missing detection stored as zeros, or a single point.
MIN_SPREAD_M = 0.01


def check_world_landmarks(landmarks: np.ndarray, where: str = "landmarks") -> np.ndarray:
    """The array as float64 (T, 21, 3) if it is a plausible hand sequence in metres; else :class:`UserError`."""
    array = np.asarray(landmarks)
    if array.dtype == bool or not (np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)):
        raise UserError(f"{where}: expected real numbers, got an array of {array.dtype}")
    if array.ndim != 3 or array.shape[1:] != (N_LANDMARKS, 3):
        raise UserError(f"{where}: expected a (T, {N_LANDMARKS}, 3) array, got {array.shape}")
    if array.shape[0] == 0:
        raise UserError(f"{where}: the array has no frames (shape {array.shape})")
    array = array.astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(array).all(axis=(1, 2)))
    if bad.size:
        raise UserError(f"{where}: {bad.size} frame(s) contain NaN or inf (first: {bad[0]}); drop or fill them first")
    big = np.flatnonzero((np.abs(array) > MAX_ABS_M).any(axis=(1, 2)))
    if big.size:
        raise UserError(
            f"{where}: {big.size} frame(s) have coordinates beyond {MAX_ABS_M:g} m (first: frame {big[0]}, "
            f"{np.abs(array[big[0]]).max():.3g}); world landmarks are metres about the hand (millimetres?)"
        )
    spread = np.linalg.norm(array - array.mean(axis=1, keepdims=True), axis=2).max(axis=1)
    flat = np.flatnonzero(spread < MIN_SPREAD_M)
    if flat.size:
        raise UserError(
            f"{where}: {flat.size} frame(s) are no hand (all 21 landmarks within {100 * MIN_SPREAD_M:g} cm, first: "
            f"frame {flat[0]}), e.g. a missing detection stored as zeros; drop those frames first"
        )
    return array


def load_landmark_array(path: str | Path) -> np.ndarray:
    """Read a ``.npy`` world-landmark sequence (no pickles) and check it with :func:`check_world_landmarks`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no landmark file at {path}")
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        # numpy says "pickled data" for any file that is not a .npy: say what was expected.
        raise UserError(f"{path} is not a .npy array of landmarks ({type(exc).__name__})") from None
    if not isinstance(array, np.ndarray):  # an .npz archive
        array.close()
        raise UserError(f"{path} is an .npz archive; give a .npy (T, {N_LANDMARKS}, 3) array")
    return check_world_landmarks(array, str(path))
