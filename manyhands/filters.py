"""Filters for sampled signals: first-order low-pass (vectors, whole trajectories, rotations), One-Euro, jump guard.

One module below ``sim``, ``perception`` and ``retarget``, so the teleop target
filter, the hand tracker and the action computation share one low-pass.

The cutoff rule, everywhere here: a cutoff in Hz must be a positive finite
number; ``cutoff_hz=None`` says "no smoothing" explicitly (alpha = 1, the same
update rule, so each output is its input and the rate is still kept). Zero,
negative or NaN cutoffs raise :class:`~manyhands.errors.UserError` instead of
silently turning the filter off. Callers whose configuration uses 0 for "off"
(``teleop_filter_hz``, ``ActionConfig.cutoff_hz``) map it to None themselves.

Sample spacing: the low-pass filters take ``dt`` (seconds per sample),
keyword-only so that a rate in Hz cannot be passed by position by mistake.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from manyhands.errors import UserError
from manyhands.geometry import mat_to_quat, quat_to_mat


def _positive(value: object) -> bool:
    """True for a finite real number > 0 (numpy scalars included, booleans not)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value) and value > 0


def lowpass_alpha(cutoff_hz: float | None, *, dt: float) -> float:
    """Coefficient of the first-order low-pass ``y += alpha (x - y)`` at ``dt`` s per sample (None: 1, no smoothing)."""
    if not _positive(dt):
        raise UserError(f"a filter's sample spacing dt must be a positive number of seconds, got {dt!r}")
    if cutoff_hz is None:
        return 1.0
    if not _positive(cutoff_hz):
        raise UserError(f"a low-pass cutoff must be a positive frequency in Hz (None for no filtering), got {cutoff_hz!r}")
    dt, rc = float(dt), 1.0 / (2.0 * math.pi * float(cutoff_hz))
    return dt / (dt + rc)


class LowPassFilter:
    """First-order low-pass ``y_t = y_{t-1} + alpha (x_t - y_{t-1})``; the first sample passes through.

    NaN entries of a sample leave their outputs where they were (a lost hand
    holds still); the first sample must be finite. :attr:`rate` is dy/dt of the
    last update (the teleop controller feeds it forward).
    """

    def __init__(self, cutoff_hz: float | None, *, dt: float) -> None:
        self.alpha = lowpass_alpha(cutoff_hz, dt=dt)
        self.dt = float(dt)
        self.value: np.ndarray | None = None
        self.rate: np.ndarray | None = None

    def reset(self, value: np.ndarray | None = None) -> None:
        """Forget the state (or start from ``value``, at rest)."""
        self.value = None if value is None else np.array(value, dtype=float)
        self.rate = None if value is None else np.zeros_like(self.value)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Filter one sample; returns the filtered value (a copy)."""
        x = np.asarray(x, dtype=float)
        if self.value is None:
            if not np.all(np.isfinite(x)):
                raise UserError("the first sample of a low-pass filter must be finite")
            self.value = x.copy()
            self.rate = np.zeros_like(x)
            return x.copy()
        finite = np.isfinite(x)
        step = self.alpha * (x - self.value)
        if not finite.all():
            step[~finite] = 0.0
        self.value = self.value + step
        self.rate = step / self.dt
        return self.value.copy()


def filter_trajectory(x: np.ndarray, cutoff_hz: float | None, *, dt: float) -> np.ndarray:
    """Causal first-order low-pass of a whole trajectory (T, ...) along axis 0 (what :class:`LowPassFilter` gives sample by sample)."""
    x = np.asarray(x, dtype=float)
    out = np.empty_like(x)
    alpha = lowpass_alpha(cutoff_hz, dt=dt)
    if len(x) == 0:
        return out
    out[0] = x[0]
    for t in range(1, len(x)):
        out[t] = out[t - 1] + alpha * (x[t] - out[t - 1])
    return out


class RotationLowPass:
    """First-order low-pass on rotations: a step from the state towards each new sample (normalized lerp)."""

    def __init__(self, cutoff_hz: float | None, *, dt: float) -> None:
        self.alpha = lowpass_alpha(cutoff_hz, dt=dt)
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
    Parameterized by the sample rate (Hz), as in the paper.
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
        dt = 1.0 / self.rate_hz
        speed = (x - self.value) * self.rate_hz
        self._speed += lowpass_alpha(self.d_cutoff, dt=dt) * (speed - self._speed)
        cutoff = self.min_cutoff + self.beta * float(np.linalg.norm(self._speed))
        self.value += lowpass_alpha(cutoff, dt=dt) * (x - self.value)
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
