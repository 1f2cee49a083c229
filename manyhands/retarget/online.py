"""Online retargeting for live teleoperation: MediaPipe landmarks (21, 3) -> one robot hand's finger joints.

Each frame: fit the wrist frame to the palm landmarks (Kabsch, as the offline
path does for landmark sources), express the landmarks in it, build the mode's
residual targets, and run a few warm-started projected Levenberg-Marquardt
iterations of :class:`~manyhands.retarget.problem.KeypointProblem`, stopping at
``config.online.max_iters`` iterations or ``config.online.time_budget_ms``,
whichever comes first (the time per frame is bounded; a cold frame -- the first,
or the first after :meth:`OnlineRetargeter.reset` -- tries three starts within
ten times that budget).

Modes (the costs the peers offer; ``s`` = ``config.scale``):

* ``position`` -- the offline cost: every keypoint at ``palm^R + offset + s (p - palm^H)``.
* ``vector`` -- wrist-to-keypoint vectors (tips and middle phalanges) scaled by
  ``s`` (the robot's root is the human wrist, so a wrist-anchored vector is a
  root-frame position), plus middle-phalanx-to-tip vectors (finger shape).
* ``dexpilot`` -- ``vector`` plus thumb-tip-to-fingertip vectors, switched as
  DexPilot does: scaled as usual while the human thumb and finger are apart; once
  they come closer than ``config.pinch.threshold`` the pair is pinching, and the
  robot is asked to bring them to ``config.pinch.distance`` with weight
  ``config.pinch.weight``, until they part beyond ``config.pinch.release``
  (hysteresis: a pair hovering at the threshold does not flicker between the two
  targets from frame to frame). A human pinch so becomes a robot pinch even on a
  bigger hand. (DexPilot's second set of vectors, between two fingers pinching
  the thumb at once, is not included.)

``position`` is the default: on the synthetic streams of
``benchmarks/retarget_speed.py`` it has the lowest keypoint error on every hand at
the same cost per frame; wrist-anchored vectors suffer where a robot's palm is
proportioned unlike a human's (Adroit), and ``dexpilot`` trades keypoint error for
closed pinches (Allegro thumb-index gap 45 -> 10 mm on a 1 cm human pinch).

Only finger joints are returned: the wrist pose of live teleoperation drives the
root elsewhere (the palm-velocity action of the env).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from manyhands.errors import UserError
from manyhands.hand.fitting import mirror_left
from manyhands.hand.palm import palm_point, wrist_frame_one
from manyhands.hand.skeleton import LANDMARK_NAMES, N_LANDMARKS
from manyhands.retarget.config import MODES, RetargetConfig
from manyhands.retarget.kinematics import HandKinematics
from manyhands.retarget.problem import DAMPING_START, KeypointProblem
from manyhands.retarget.trajectory import RetargetResult
from manyhands.robots.base import RobotHand

_LM_INDEX = {name: i for i, name in enumerate(LANDMARK_NAMES)}


@dataclass
class OnlineFrame:
    """Diagnostics of the last retargeted frame."""

    iterations: int
    cost: float
    keypoint_error: np.ndarray  # (K,) metres, robot keypoints to palm-anchored scaled targets (any mode)
    ms: float  # wall time of the frame, milliseconds


class OnlineRetargeter:
    """Per-frame, warm-started retargeting of MediaPipe landmarks to one hand's finger joints."""

    def __init__(
        self,
        hand: RobotHand | str,
        mode: str = "position",
        config: RetargetConfig | None = None,
        left: bool = False,
    ) -> None:
        from manyhands.robots.registry import build_hand

        if mode not in MODES:
            raise UserError(f"mode must be one of {MODES}, got {mode!r}")
        self.hand = build_hand(hand) if isinstance(hand, str) else hand
        self.config = (config or RetargetConfig(hand=self.hand.name)).resolve(self.hand)
        self.mode = mode
        self.left = left
        cfg = self.config
        self.landmarks = tuple(lm for _, lm in cfg.keypoints)
        self.sites = tuple(s for s, _ in cfg.keypoints)
        kin = HandKinematics(self.hand, self.sites)
        self._lm_idx = np.array([_LM_INDEX.get(lm, -1) for lm in self.landmarks])  # -1: the palm
        k_of = {lm: k for k, lm in enumerate(self.landmarks)}
        self._palm_k = k_of["palm"]

        # Residual rows: (task keypoint, origin keypoint or -1, weight, kind).
        rows: list[tuple[int, int, float, str]] = []
        movable = [k for k, lm in enumerate(self.landmarks) if lm != "palm"]
        kind = "palm" if mode == "position" else "wrist"
        rows += [(k, -1, cfg.weight_of(self.landmarks[k]), kind) for k in movable]
        if mode != "position":
            for finger in self.hand.fingers:
                mid = "thumb_mcp" if finger == "thumb" else f"{finger}_pip"
                tip = f"{finger}_tip"
                if mid in k_of and tip in k_of:
                    rows.append((k_of[tip], k_of[mid], cfg.keypoint_weights.middle, "vector"))
        if mode == "dexpilot" and "thumb_tip" in k_of:
            for finger in self.hand.fingers[1:]:
                if f"{finger}_tip" in k_of:
                    rows.append((k_of[f"{finger}_tip"], k_of["thumb_tip"], cfg.keypoint_weights.tip, "pinch"))
        task, origin, weights, kinds = zip(*rows)
        self._task, self._origin = np.array(task), np.array(origin)
        self._kinds = np.array(kinds)
        self._base_weights = np.array(weights, dtype=float)
        self._pinch_rows = np.flatnonzero(self._kinds == "pinch")
        self.problem = KeypointProblem(kin, task, origin, weights, cfg.solver.alpha)
        self._x_default = kin.default_free()
        # Where the source palm centre maps (robot palm site + the per-hand offset).
        self.anchor = self.problem.local_positions(self._x_default)[self._palm_k] + np.asarray(
            cfg.palm_offset
        )
        self.joint_names: tuple[str, ...] = kin.joint_names
        wrist_frame_one(np.zeros((N_LANDMARKS, 3)))  # load the compiled palm fit now, not in the first frame
        self.reset()

    def reset(self) -> None:
        """Forget the previous frame (the next one starts cold, from the rest pose and two curled poses)."""
        self._x_prev: np.ndarray | None = None
        self._damping = DAMPING_START
        self._pinching = np.zeros(len(self._pinch_rows), dtype=bool)  # DexPilot's switch, per thumb-finger pair
        self.last: OnlineFrame | None = None

    # --------------------------------------------------------------- targets

    def local_landmarks(self, landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Landmarks (21, 3) in the fitted wrist frame, and their palm centre (3,)."""
        lm = np.asarray(landmarks, dtype=float)
        if lm.shape != (N_LANDMARKS, 3):
            raise UserError(f"landmarks must be (21, 3), got {lm.shape}")
        if self.left:
            lm = mirror_left(lm)
        pos, rot = wrist_frame_one(lm)
        local = (lm - pos) @ rot
        return local, palm_point(local)

    def _source_points(self, local: np.ndarray, palm: np.ndarray) -> np.ndarray:
        """Source keypoints (K, 3) in the wrist frame, config order (the palm from its formula)."""
        points = local[np.maximum(self._lm_idx, 0)]
        points[self._palm_k] = palm
        return points

    def targets(self, landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residual targets (R, 3) and weights (R,) of the mode for one frame of landmarks (advances the pinch switch)."""
        local, palm = self.local_landmarks(landmarks)
        return self._targets(self._source_points(local, palm), palm)

    def _targets(self, src: np.ndarray, palm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cfg, s = self.config, self.config.scale
        task, origin, kinds = self._task, self._origin, self._kinds
        out = np.empty((len(task), 3))
        weights = self._base_weights.copy()
        is_palm = kinds == "palm"
        out[is_palm] = self.anchor + s * (src[task[is_palm]] - palm)
        is_wrist = kinds == "wrist"
        out[is_wrist] = s * src[task[is_wrist]]  # the robot root is the human wrist
        rel = ~(is_palm | is_wrist)
        out[rel] = s * (src[task[rel]] - src[origin[rel]])
        if self._pinch_rows.size:
            vec = src[task[self._pinch_rows]] - src[origin[self._pinch_rows]]
            dist = np.linalg.norm(vec, axis=1)
            # Hysteresis: a pair starts pinching below the threshold and stops only above the release distance.
            pinch = np.where(self._pinching, dist <= cfg.pinch.release, dist < cfg.pinch.threshold)
            self._pinching = pinch
            if pinch.any():
                rows = self._pinch_rows[pinch]
                unit = vec[pinch] / np.maximum(dist[pinch], 1e-9)[:, None]
                out[rows] = cfg.pinch.distance * unit
                weights[rows] = cfg.pinch.weight * cfg.keypoint_weights.tip
        return out, weights

    # ----------------------------------------------------------------- solve

    def retarget(self, landmarks: np.ndarray) -> np.ndarray:
        """Finger joint values (n_finger_joints,) for one frame of MediaPipe landmarks (21, 3), couplings applied."""
        start = time.perf_counter()
        cfg = self.config
        local, palm = self.local_landmarks(landmarks)
        src = self._source_points(local, palm)
        targets, weights = self._targets(src, palm)
        online = cfg.online
        budget = online.time_budget_ms
        if self._x_prev is None:
            sol = self.problem.solve_multistart(
                self.problem.cold_starts(), targets, None, weights, damping=self._damping,
                max_iters=cfg.solver.cold_iters, tol=online.tol, rtol=online.rtol,
                # A cold frame (the first, or after reset) may take ten frames' budget.
                deadline=None if budget is None else start + 1e-2 * budget,
            )
        else:
            sol = self.problem.solve(
                self._x_prev, targets, self._x_prev, weights, damping=self._damping,
                max_iters=online.max_iters, tol=online.tol, rtol=online.rtol,
                deadline=None if budget is None else start + 1e-3 * budget,
            )
        self._damping = sol.damping
        self._x_prev = sol.x
        q = self.problem.kin.full(sol.x)
        ms = 1e3 * (time.perf_counter() - start)
        # Report every mode's result in the offline (palm-anchored position) metric, so modes compare.
        error = np.linalg.norm(sol.positions - (self.anchor + cfg.scale * (src - palm)), axis=1)
        self.last = OnlineFrame(sol.iterations, sol.cost, error, ms)
        return q

    def retarget_sequence(self, landmarks: np.ndarray, reset: bool = True) -> RetargetResult:
        """Run :meth:`retarget` over landmarks (T, 21, 3), as a live stream would; per-frame times included."""
        landmarks = np.asarray(landmarks, dtype=float)
        if landmarks.ndim != 3 or landmarks.shape[1:] != (N_LANDMARKS, 3):
            raise UserError(f"landmarks must be (T, 21, 3), got {landmarks.shape}")
        if reset:
            self.reset()
        n = landmarks.shape[0]
        q = np.empty((n, len(self.joint_names)))
        err = np.empty((n, len(self.landmarks)))
        iterations = np.empty(n, dtype=int)
        ms = np.empty(n)
        for t in range(n):
            q[t] = self.retarget(landmarks[t])
            err[t], iterations[t], ms[t] = self.last.keypoint_error, self.last.iterations, self.last.ms
        return RetargetResult(
            q,
            self.joint_names,
            err,
            self.landmarks,
            self.sites,
            iterations,
            ms,
            self.config,
            False,
            {"mode": self.mode, "scale": self.config.scale},
        )
