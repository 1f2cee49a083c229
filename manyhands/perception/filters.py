"""Filters for noisy per-frame estimates: first-order low-pass (vectors, rotations), jump guard."""

from __future__ import annotations

import numpy as np

from manyhands.errors import UserError
from manyhands.geometry import mat_to_quat, quat_to_mat


def lowpass_alpha(cutoff_hz: float, rate_hz: float) -> float:
    """Smoothing factor of a discrete first-order low-pass (RC) filter."""
    if cutoff_hz <= 0 or rate_hz <= 0:
        raise UserError("cutoff and rate must be positive")
    rc = 1.0 / (2.0 * np.pi * cutoff_hz)
    dt = 1.0 / rate_hz
    return dt / (rc + dt)


class LowPassFilter:
    """y <- y + alpha (x - y); NaN entries of x leave y unchanged (the hand holds still)."""

    def __init__(self, cutoff_hz: float = 5.0, rate_hz: float = 50.0):
        self.alpha = lowpass_alpha(cutoff_hz, rate_hz)
        self.value: np.ndarray | None = None

    def reset(self, value: np.ndarray | None = None) -> None:
        """Forget the state (or start from ``value``)."""
        self.value = None if value is None else np.array(value, dtype=float)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Filter one sample; returns the filtered value (a copy)."""
        x = np.asarray(x, dtype=float)
        if self.value is None:
            if not np.all(np.isfinite(x)):
                raise UserError("the first sample of a low-pass filter must be finite")
            self.value = x.copy()
        else:
            ok = np.isfinite(x)
            self.value[ok] += self.alpha * (x[ok] - self.value[ok])
        return self.value.copy()


def filter_trajectory(x: np.ndarray, cutoff_hz: float, rate_hz: float) -> np.ndarray:
    """Causal first-order low-pass of a whole trajectory (T, ...) along axis 0."""
    x = np.asarray(x, dtype=float)
    out = np.empty_like(x)
    alpha = lowpass_alpha(cutoff_hz, rate_hz)
    out[0] = x[0]
    for t in range(1, len(x)):
        out[t] = out[t - 1] + alpha * (x[t] - out[t - 1])
    return out


class RotationLowPass:
    """First-order low-pass on rotations: slerp from the state towards each new sample."""

    def __init__(self, cutoff_hz: float = 5.0, rate_hz: float = 50.0):
        self.alpha = lowpass_alpha(cutoff_hz, rate_hz)
        self.quat: np.ndarray | None = None

    def reset(self, rot: np.ndarray | None = None) -> None:
        """Forget the state (or start from ``rot``)."""
        self.quat = None if rot is None else mat_to_quat(rot)

    def __call__(self, rot: np.ndarray) -> np.ndarray:
        """Filter one rotation matrix; NaN input holds the state."""
        rot = np.asarray(rot, dtype=float)
        if not np.all(np.isfinite(rot)):
            if self.quat is None:
                raise UserError("the first rotation of a filter must be finite")
            return quat_to_mat(self.quat)
        q = mat_to_quat(rot)
        if self.quat is None:
            self.quat = q
        else:
            if np.dot(q, self.quat) < 0:  # same rotation, nearer hemisphere
                q = -q
            # Normalized lerp: for the small steps of a 5 Hz filter it equals slerp.
            self.quat = self.quat + self.alpha * (q - self.quat)
            self.quat /= np.linalg.norm(self.quat)
        return quat_to_mat(self.quat)


class JumpGuard:
    """Rejects a sample that moved further than ``max_step`` from the last accepted one."""

    def __init__(self, max_step: float, max_rejections: int = 5):
        self.max_step = max_step
        self.max_rejections = max_rejections
        self.last: np.ndarray | None = None
        self.rejected = 0

    def reset(self) -> None:
        """Accept the next sample whatever it is."""
        self.last, self.rejected = None, 0

    def accept(self, x: np.ndarray) -> bool:
        """True if ``x`` is plausible; after ``max_rejections`` in a row the new place is taken."""
        x = np.asarray(x, dtype=float)
        if self.last is None or np.linalg.norm(x - self.last) <= self.max_step or (
            self.rejected >= self.max_rejections
        ):
            self.last, self.rejected = x.copy(), 0
            return True
        self.rejected += 1
        return False


class OneEuroFilter:
    """The One-Euro filter (Casiez et al., CHI 2012): a low-pass whose cutoff rises with speed.

    Still hands get a low cutoff (little jitter), fast ones a high cutoff (little
    lag): what a teleoperated grasp needs, since a held object is shaken loose by
    jitter, a reach is spoiled by lag. Works on vectors; NaN input holds the state.
    """

    def __init__(self, rate_hz: float, min_cutoff: float = 1.0, beta: float = 1.0, d_cutoff: float = 1.0):
        if rate_hz <= 0 or min_cutoff <= 0 or d_cutoff <= 0 or beta < 0:
            raise UserError("rate and cutoffs must be positive, beta >= 0")
        self.rate_hz, self.min_cutoff, self.beta, self.d_cutoff = rate_hz, min_cutoff, beta, d_cutoff
        self.value: np.ndarray | None = None
        self._speed: np.ndarray | None = None

    def reset(self, value: np.ndarray | None = None) -> None:
        """Forget the state (or start from ``value``)."""
        self.value = None if value is None else np.array(value, dtype=float)
        self._speed = None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Filter one sample; returns the filtered value (a copy)."""
        x = np.asarray(x, dtype=float)
        if self.value is None:
            if not np.all(np.isfinite(x)):
                raise UserError("the first sample of a One-Euro filter must be finite")
            self.value, self._speed = x.copy(), np.zeros_like(x)
            return x.copy()
        if not np.all(np.isfinite(x)):
            return self.value.copy()
        speed = (x - self.value) * self.rate_hz
        self._speed += lowpass_alpha(self.d_cutoff, self.rate_hz) * (speed - self._speed)
        cutoff = self.min_cutoff + self.beta * float(np.linalg.norm(self._speed))
        self.value += lowpass_alpha(cutoff, self.rate_hz) * (x - self.value)
        return self.value.copy()


class RotationOneEuro:
    """One-Euro filtering of rotations, on the quaternion (kept in one hemisphere, renormalized)."""

    def __init__(self, rate_hz: float, min_cutoff: float = 1.0, beta: float = 1.0, d_cutoff: float = 1.0):
        self._filter = OneEuroFilter(rate_hz, min_cutoff, beta, d_cutoff)

    def reset(self) -> None:
        """Forget the state."""
        self._filter.reset()

    def __call__(self, rot: np.ndarray) -> np.ndarray:
        """Filter one rotation matrix; NaN input holds the state."""
        rot = np.asarray(rot, dtype=float)
        if not np.all(np.isfinite(rot)):
            if self._filter.value is None:
                raise UserError("the first rotation of a filter must be finite")
            return quat_to_mat(self._filter.value)
        q = mat_to_quat(rot)
        if self._filter.value is not None and np.dot(q, self._filter.value) < 0:
            q = -q  # the same rotation, on the filter state's side
        return quat_to_mat(self._filter(q))
