"""Confidence from shape consistency (the paper's Sec. "Customized Robot Hand").

The shape calibrated from the best view is taken as the truth, s0. In each frame
the shape is estimated again from that frame's landmarks, s_t; when the view is
unreliable both the pose and this shape estimate go wrong, so the density of
s_t under N(s0, diag(sigma^2)) scores the frame. As in the paper's code, each
parameter's Gaussian density is clipped to [0, 1] and the product taken.

The per-frame shape estimate must cost microseconds, so it is linear: the
pose-invariant distances (phalanx lengths, and the rigid palm's wrist-to-knuckle
and knuckle-to-knuckle distances) are linear in the shape parameters (exactly for
phalanges, linearized at s0 for the palm), solved once as a ridge regression
matrix.
"""

from __future__ import annotations

import numpy as np

from manyhands.errors import UserError
from manyhands.hand.shape import N_SHAPE, SHAPE_BASIS, SHAPE_MEAN
from manyhands.hand.skeleton import BASE_LANDMARKS, FINGER_LANDMARKS, WRIST

# Neighbouring base joints whose distance the rigid palm keeps: thumb CMC-index,
# index-middle, middle-ring, ring-little.
_PALM_PAIRS = ((0, 1), (1, 2), (2, 3), (3, 4))
DEFAULT_SIGMA = 0.2  # per shape parameter, in standard deviations (docs/perception.md#confidence)
# The density is normalized as the paper's code does with sigma = 0.2: its peak
# 1 / (0.2 sqrt(2 pi)) ~ 2 is clipped to 1, so each parameter has a dead zone of
# about +-1.2 sigma at full confidence. Keeping that factor fixed when sigma is
# widened for a noisier camera keeps the dead zone in units of sigma.
_PEAK = 1.0 / (DEFAULT_SIGMA * np.sqrt(2.0 * np.pi))


def _distance_pairs() -> tuple[np.ndarray, np.ndarray]:
    """Landmark index pairs of :func:`observed_distances`, in its order."""
    pairs = [(chain[k], chain[k + 1]) for chain in FINGER_LANDMARKS for k in range(3)]
    pairs += [(WRIST, base) for base in BASE_LANDMARKS]
    pairs += [(BASE_LANDMARKS[a], BASE_LANDMARKS[b]) for a, b in _PALM_PAIRS]
    first, second = np.array(pairs).T
    return first, second


_PAIR_FIRST, _PAIR_SECOND = _distance_pairs()


def observed_distances(keypoints: np.ndarray) -> np.ndarray:
    """Pose-invariant distances of a frame (..., 21, 3) -> (..., 24) metres.

    Phalanx lengths (finger-major, proximal to distal), wrist to each base joint,
    then neighbouring base joints.
    """
    kp = np.asarray(keypoints, dtype=float)
    diff = kp[..., _PAIR_SECOND, :] - kp[..., _PAIR_FIRST, :]
    return np.sqrt(np.einsum("...i,...i->...", diff, diff))


def _model_distances_and_jacobian(betas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distances of ``observed_distances`` predicted by a shape, and d(distances)/d(betas)."""
    params = SHAPE_MEAN + SHAPE_BASIS @ betas
    offsets = params[:15].reshape(5, 3)
    d_offsets = SHAPE_BASIS[:15].reshape(5, 3, N_SHAPE)
    values = list(params[15:30])
    rows = list(SHAPE_BASIS[15:30])
    # Phalanx order in params (finger-major, proximal to distal) matches observed_distances.
    for f in range(5):
        norm = np.linalg.norm(offsets[f])
        values.append(norm)
        rows.append(offsets[f] @ d_offsets[f] / norm)
    for a, b in _PALM_PAIRS:
        diff = offsets[a] - offsets[b]
        norm = np.linalg.norm(diff)
        values.append(norm)
        rows.append(diff @ (d_offsets[a] - d_offsets[b]) / norm)
    return np.array(values), np.array(rows)


class ShapeConsistency:
    """Per-frame shape estimates and the confidence score p(t) against a calibrated shape."""

    def __init__(
        self,
        betas0: np.ndarray,
        sigma: np.ndarray | float = DEFAULT_SIGMA,
        noise_m: float = 0.005,
        prior_weight: float = 1.0,
    ):
        self.betas0 = np.asarray(betas0, dtype=float).reshape(N_SHAPE)
        self.sigma = np.broadcast_to(np.asarray(sigma, dtype=float), (N_SHAPE,)).copy()
        if np.any(self.sigma <= 0):
            raise UserError("confidence sigma must be positive")
        self.distances0, jac = _model_distances_and_jacobian(self.betas0)
        # Ridge regression: the N(0, I) prior keeps unobservable components at s0.
        weight = 1.0 / noise_m**2
        normal = weight * jac.T @ jac + prior_weight * np.eye(N_SHAPE)
        self._gain = np.linalg.solve(normal, weight * jac.T)

    def frame_betas(self, keypoints: np.ndarray) -> np.ndarray:
        """Shape estimate(s) from landmark frame(s) (..., 21, 3) -> (..., N_SHAPE)."""
        residual = observed_distances(keypoints) - self.distances0
        return self.betas0 + residual @ self._gain.T

    def confidence(self, betas: np.ndarray) -> np.ndarray:
        """p(t): product over parameters of clip(N(betas; s0, sigma) pdf, 0, 1); NaN -> 0."""
        betas = np.asarray(betas, dtype=float)
        z = (betas - self.betas0) / self.sigma
        pdf = _PEAK * np.exp(-0.5 * z**2)
        p = np.prod(np.clip(pdf, 0.0, 1.0), axis=-1)
        return np.where(np.isfinite(p), p, 0.0)

    def __call__(self, keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(confidence, betas) of landmark frame(s)."""
        betas = self.frame_betas(keypoints)
        return self.confidence(betas), betas


def calibrate_sigma(frame_betas: np.ndarray, betas0: np.ndarray, floor: float = DEFAULT_SIGMA,
                    spread: float = 2.5) -> np.ndarray:
    """Per-parameter sigma from the calibration frames: ``spread`` x their scatter, at least ``floor``.

    The detector's noise differs between cameras; scaling sigma with the scatter seen
    while the hand was flat and still keeps good frames at full confidence.
    """
    frame_betas = np.asarray(frame_betas, dtype=float)
    scatter = np.sqrt(np.nanmean((frame_betas - betas0) ** 2, axis=0))
    return np.maximum(floor, spread * np.nan_to_num(scatter, nan=floor))
