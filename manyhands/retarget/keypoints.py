"""Source keypoints: the named 3D tracks retargeting starts from, and their wrist frame.

A source is a set of named 3D tracks -- MediaPipe landmark names, plus "palm" for
the palm centre -- in a world frame, with the wrist pose (the customized hand's
root body, or a perception estimate) when known. Raw MediaPipe world landmarks
carry no wrist pose: the wrist frame then comes from a Kabsch fit of the rigid
palm points to the average hand's palm (:func:`manyhands.hand.palm.wrist_frame`),
as hand fitting does.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from manyhands.errors import UserError
from manyhands.hand.palm import KNUCKLE_LANDMARKS, PALM_LANDMARKS, palm_point, wrist_frame
from manyhands.hand.skeleton import LANDMARK_NAMES, N_LANDMARKS
from manyhands.robots.base import RobotHand


@dataclass
class SourceKeypoints:
    """Named keypoint tracks (T, 3) in a world frame, with the wrist pose when it is known."""

    positions: dict[str, np.ndarray]  # landmark name (or "palm") -> (T, 3), metres
    wrist_pos: np.ndarray | None = None  # (T, 3) wrist frame origin
    wrist_rot: np.ndarray | None = None  # (T, 3, 3) wrist frame axes (x distal, y thumb, z dorsal)

    def __post_init__(self) -> None:
        if not self.positions:
            raise UserError("a source needs at least one keypoint track")
        self.positions = {k: np.asarray(v, dtype=float) for k, v in self.positions.items()}
        lengths = {v.shape[0] for v in self.positions.values()}
        if len(lengths) != 1 or any(v.ndim != 2 or v.shape[1] != 3 for v in self.positions.values()):
            raise UserError("every source track must be (T, 3) with the same T")
        unknown = [k for k in self.positions if k not in LANDMARK_NAMES and k != "palm"]
        if unknown:
            raise UserError(f"unknown source keypoint names {unknown}")
        if (self.wrist_pos is None) != (self.wrist_rot is None):
            raise UserError("give both wrist_pos and wrist_rot, or neither")
        if self.wrist_pos is not None:
            self.wrist_pos = np.asarray(self.wrist_pos, dtype=float)
            self.wrist_rot = np.asarray(self.wrist_rot, dtype=float)
            t = self.n_frames
            if self.wrist_pos.shape != (t, 3) or self.wrist_rot.shape != (t, 3, 3):
                raise UserError(f"wrist_pos must be ({t}, 3) and wrist_rot ({t}, 3, 3)")

    @property
    def n_frames(self) -> int:
        """Number of frames T."""
        return next(iter(self.positions.values())).shape[0]

    @property
    def has_wrist(self) -> bool:
        """Whether the wrist pose was given (rather than to be fitted)."""
        return self.wrist_pos is not None

    @classmethod
    def from_array(
        cls,
        keypoints: np.ndarray,
        names: Sequence[str],
        wrist_pos: np.ndarray | None = None,
        wrist_rot: np.ndarray | None = None,
    ) -> SourceKeypoints:
        """Tracks from an array (T, K, 3) and its K names."""
        keypoints = np.asarray(keypoints, dtype=float)
        if keypoints.ndim != 3 or keypoints.shape[1:] != (len(names), 3):
            raise UserError(f"keypoints must be (T, {len(names)}, 3), got {keypoints.shape}")
        return cls({n: keypoints[:, i] for i, n in enumerate(names)}, wrist_pos, wrist_rot)

    @classmethod
    def from_landmarks(cls, landmarks: np.ndarray) -> SourceKeypoints:
        """Tracks from MediaPipe landmarks (T, 21, 3); no wrist pose (it is fitted)."""
        landmarks = np.asarray(landmarks, dtype=float)
        if landmarks.ndim != 3 or landmarks.shape[1:] != (N_LANDMARKS, 3):
            raise UserError(f"landmarks must be (T, 21, 3), got {landmarks.shape}")
        return cls.from_array(landmarks, LANDMARK_NAMES)

    def wrist(self) -> tuple[np.ndarray, np.ndarray]:
        """The wrist pose (T, 3), (T, 3, 3): the given one, or a Kabsch fit of the palm landmarks."""
        if self.wrist_pos is not None:
            return self.wrist_pos, self.wrist_rot
        missing = [LANDMARK_NAMES[i] for i in PALM_LANDMARKS if LANDMARK_NAMES[i] not in self.positions]
        if missing:
            raise UserError(f"no wrist pose given and the palm landmarks {missing} are missing to fit one")
        # wrist_frame reads the palm landmarks by index: scatter them into a 21-landmark array.
        full = np.zeros((self.n_frames, N_LANDMARKS, 3))
        for i in PALM_LANDMARKS:
            full[:, i] = self.positions[LANDMARK_NAMES[i]]
        return wrist_frame(full)

    def local(self) -> dict[str, np.ndarray]:
        """Every track (T, 3) in the wrist frame, with ``palm`` added when the knuckles allow it."""
        pos, rot = self.wrist()
        out = {k: np.einsum("tji,tj->ti", rot, v - pos) for k, v in self.positions.items()}
        if "palm" not in out:
            knuckles = [LANDMARK_NAMES[i] for i in KNUCKLE_LANDMARKS]
            if any(k not in out for k in knuckles):
                raise UserError(f"no palm track and the knuckles {knuckles} are missing to place one")
            full = np.zeros((self.n_frames, N_LANDMARKS, 3))
            for i in KNUCKLE_LANDMARKS:
                full[:, i] = out[LANDMARK_NAMES[i]]
            out["palm"] = palm_point(full)
        return out


def source_from_customized(hand: RobotHand, qpos: np.ndarray) -> SourceKeypoints:
    """Landmark-site tracks and root-body pose of a customized hand over a trajectory qpos (T, nq)."""
    model = hand.compile()
    data = mujoco.MjData(model)
    qpos = np.atleast_2d(np.asarray(qpos, dtype=float))
    if qpos.shape[1] != model.nq:
        raise UserError(f"qpos must be (T, {model.nq}) for hand {hand.name!r}, got {qpos.shape}")
    names = [
        lm for lm in LANDMARK_NAMES + ("palm",) if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, lm) >= 0
    ]
    site_ids = np.array([model.site(n).id for n in names])
    root = model.body(hand.root_body).id
    t = qpos.shape[0]
    tracks = np.empty((t, len(names), 3))
    wrist_pos = np.empty((t, 3))
    wrist_rot = np.empty((t, 3, 3))
    for i in range(t):
        data.qpos[:] = qpos[i]
        mujoco.mj_kinematics(model, data)
        tracks[i] = data.site_xpos[site_ids]
        wrist_pos[i] = data.xpos[root]
        wrist_rot[i] = data.xmat[root].reshape(3, 3)
    return SourceKeypoints.from_array(tracks, names, wrist_pos, wrist_rot)


def palm_anchored_targets(
    local: Mapping[str, np.ndarray], landmarks: Sequence[str], anchor: np.ndarray, scale: float
) -> np.ndarray:
    """Targets (T, K, 3) in the root frame: the anchor plus the scaled source offsets from the source palm."""
    palm = local["palm"]
    missing = [lm for lm in landmarks if lm not in local]
    if missing:
        raise UserError(f"the source has no track for the keypoints {missing}")
    return anchor + scale * np.stack([local[lm] - palm for lm in landmarks], axis=1)


def as_source(
    source: SourceKeypoints | Mapping[str, np.ndarray] | np.ndarray | Any,
    names: Sequence[str] | None,
    wrist_pos: np.ndarray | None,
    wrist_rot: np.ndarray | None,
) -> SourceKeypoints:
    """A :class:`SourceKeypoints` from any accepted source form (see :func:`retarget_trajectory`)."""
    if isinstance(source, SourceKeypoints):
        if wrist_pos is not None:
            return SourceKeypoints(source.positions, wrist_pos, wrist_rot)
        return source
    if isinstance(source, Mapping):
        return SourceKeypoints(dict(source), wrist_pos, wrist_rot)
    if hasattr(source, "keypoints") and hasattr(source, "wrist_pos"):
        # A recorded source trajectory (landmark dict plus wrist pose), e.g. the translation stage's.
        if wrist_pos is None:
            wrist_pos, wrist_rot = source.wrist_pos, getattr(source, "wrist_rot", None)
        return SourceKeypoints(dict(source.keypoints), wrist_pos, wrist_rot)
    array = np.asarray(source, dtype=float)
    if names is None:
        if array.ndim == 3 and array.shape[1] == N_LANDMARKS:
            names = LANDMARK_NAMES
        else:
            raise UserError("an array source (T, K, 3) needs its K keypoint names")
    return SourceKeypoints.from_array(array, tuple(names), wrist_pos, wrist_rot)
