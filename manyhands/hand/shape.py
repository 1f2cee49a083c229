"""Shape space of the parametric hand: shape parameters -> rest-pose skeleton.

The rest skeleton (bone offsets, finger base orientations) is a *linear* function
of the shape vector ``betas``: ``params = MEAN + BASIS @ betas``. Each shape
parameter is one standard deviation of an anthropometric variation, so a shape
drawn from N(0, I) is a plausible adult hand and ``betas = 0`` the average one.

Proportions: segment lengths as fractions of hand length after Buchholz, Armstrong
and Goldstein (1992, J. Biomech. "Anthropometric data for describing the
kinematics of the human hand"); hand length about 193 mm for adult men and 172 mm
for adult women (the paper's figures), so 182 mm at ``betas = 0`` with a standard
deviation of about 10 mm (5.5 %).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from manyhands.errors import UserError
from manyhands.hand.skeleton import FINGERS, N_JOINTS

# Average adult hand length (wrist crease to middle fingertip), metres.
MEAN_HAND_LENGTH = 0.1825

# Segment lengths / hand length, thumb to little, proximal to distal. The thumb's
# first entry is its metacarpal (CMC -> MCP); the others are phalanges (MCP -> PIP,
# PIP -> DIP, DIP -> tip). Buchholz et al. 1992, distal segments lengthened a
# little to reach the fingertip pad where MediaPipe puts the tip landmark.
_SEGMENT_RATIOS = np.array(
    [
        [0.251, 0.196, 0.170],  # thumb: metacarpal, proximal, distal
        [0.265, 0.143, 0.110],  # index
        [0.277, 0.170, 0.120],  # middle
        [0.259, 0.165, 0.117],  # ring
        [0.206, 0.117, 0.105],  # little
    ]
)

# Wrist landmark -> base joint (thumb CMC, finger MCPs) in the wrist frame, as a
# fraction of hand length. The middle knuckle sits on the x axis by definition.
_BASE_OFFSET_RATIOS = np.array(
    [
        [0.160, 0.130, -0.045],  # thumb CMC: radial and a little palmar
        [0.430, 0.118, 0.000],  # index MCP
        [0.433, 0.000, 0.000],  # middle MCP
        [0.405, -0.095, -0.004],  # ring MCP
        [0.365, -0.180, -0.010],  # little MCP
    ]
)

# Rest orientation of each finger's base frame in the wrist frame, as
# (yaw about z, pitch about y, roll about x), applied in that order. Fingers splay
# slightly; the thumb points radially-distally, dips palmar and is pronated so that
# its flexion curls it across the palm.
_BASE_ORIENTATION = np.radians(
    np.array(
        [
            [40.0, 15.0, -60.0],  # thumb
            [8.0, 0.0, 0.0],  # index
            [0.0, 0.0, 0.0],  # middle
            [-8.0, 0.0, 0.0],  # ring
            [-16.0, 0.0, 0.0],  # little
        ]
    )
)


@dataclass(frozen=True)
class ShapeComponent:
    """One shape parameter: what it varies and by how much per standard deviation."""

    name: str
    description: str


SHAPE_COMPONENTS: tuple[ShapeComponent, ...] = (
    ShapeComponent("size", "overall hand size (all lengths), 5.5 % per SD"),
    ShapeComponent("palm_breadth", "knuckle spread across the palm, 5 % per SD"),
    ShapeComponent("palm_length", "wrist-to-knuckle length, 4 % per SD"),
    ShapeComponent("finger_length", "phalanges of the four fingers, 4 % per SD"),
    ShapeComponent("thumb_length", "thumb metacarpal and phalanges, 6 % per SD"),
    ShapeComponent("thumb_base", "position of the thumb CMC joint, 8 % per SD"),
    ShapeComponent("index_length", "index proximal and middle phalanges, 3 % per SD"),
    ShapeComponent("middle_length", "middle proximal and middle phalanges, 2 % per SD"),
    ShapeComponent("ring_length", "ring proximal and middle phalanges, 3 % per SD"),
    ShapeComponent("little_length", "little proximal and middle phalanges, 5 % per SD"),
    ShapeComponent("phalanx_taper", "proximal phalanges longer, distal shorter, 4 % per SD"),
    ShapeComponent("palm_arch", "outer knuckles dropped palmar, 3 mm per SD at the little finger"),
)
N_SHAPE = len(SHAPE_COMPONENTS)
# Allowed range of a shape parameter read from a file or a command line, in
# standard deviations: +-5 SD spans every adult hand (size alone: 132 to 233 mm long),
# far beyond the +-3 SD that :meth:`HandShape.random` draws; 1e9 would be a 4-km hand.
MAX_ABS_BETA = 5.0
MAX_SHAPE_FILE_BYTES = 1 << 20  # a shape.json is a few hundred bytes


@dataclass(frozen=True)
class RestSkeleton:
    """The hand at its flat rest pose, in the kinematic-tree form FK and MJCF use.

    ``base_offsets[f]`` is finger f's base joint in the wrist frame;
    ``base_rotations[f]`` that joint's rest frame; ``segment_lengths[f, k]`` the
    length of the bone leaving the finger's k-th joint (the last one ends at the tip).
    """

    base_offsets: np.ndarray  # (5, 3) metres
    base_rotations: np.ndarray  # (5, 3, 3)
    segment_lengths: np.ndarray  # (5, 3) metres

    @property
    def hand_length(self) -> float:
        """Wrist landmark to middle fingertip at the flat rest pose, metres."""
        middle = FINGERS.index("middle")
        tip = self.base_offsets[middle] + self.base_rotations[middle] @ np.array(
            [self.segment_lengths[middle].sum(), 0.0, 0.0]
        )
        return float(np.linalg.norm(tip))

    def joint_offsets(self) -> np.ndarray:
        """(15, 3) offset of every joint in its parent frame (wrist frame for bases)."""
        out = np.zeros((N_JOINTS, 3))
        for f in range(5):
            out[3 * f] = self.base_offsets[f]
            out[3 * f + 1, 0] = self.segment_lengths[f, 0]
            out[3 * f + 2, 0] = self.segment_lengths[f, 1]
        return out

    def tip_offsets(self) -> np.ndarray:
        """(5, 3) offset of every fingertip in its last joint's frame."""
        out = np.zeros((5, 3))
        out[:, 0] = self.segment_lengths[:, 2]
        return out


def _euler_zyx(yaw: float, pitch: float, roll: float) -> np.ndarray:
    cz, sz = np.cos(yaw), np.sin(yaw)
    cy, sy = np.cos(pitch), np.sin(pitch)
    cx, sx = np.cos(roll), np.sin(roll)
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return rz @ ry @ rx


BASE_ROTATIONS: np.ndarray = np.stack([_euler_zyx(*angles) for angles in _BASE_ORIENTATION])


def _build_linear_map() -> tuple[np.ndarray, np.ndarray]:
    """Mean and basis of the linear map betas -> (base offsets, segment lengths)."""
    offsets0 = _BASE_OFFSET_RATIOS * MEAN_HAND_LENGTH
    lengths0 = _SEGMENT_RATIOS * MEAN_HAND_LENGTH
    mean = np.concatenate([offsets0.ravel(), lengths0.ravel()])
    n_off = offsets0.size

    def component(d_offsets: np.ndarray, d_lengths: np.ndarray) -> np.ndarray:
        return np.concatenate([d_offsets.ravel(), d_lengths.ravel()])

    zero_o, zero_l = np.zeros_like(offsets0), np.zeros_like(lengths0)
    fingers = np.zeros((5, 1))
    fingers[1:] = 1.0
    columns = []
    # size
    columns.append(component(0.055 * offsets0, 0.055 * lengths0))
    # palm breadth: y of every base offset
    d = zero_o.copy()
    d[:, 1] = 0.05 * offsets0[:, 1]
    columns.append(component(d, zero_l))
    # palm length: x of the finger MCP offsets
    d = zero_o.copy()
    d[1:, 0] = 0.04 * offsets0[1:, 0]
    columns.append(component(d, zero_l))
    # finger length
    columns.append(component(zero_o, 0.04 * lengths0 * fingers))
    # thumb length
    d_l = zero_l.copy()
    d_l[0] = 0.06 * lengths0[0]
    columns.append(component(zero_o, d_l))
    # thumb base
    d = zero_o.copy()
    d[0] = 0.08 * offsets0[0]
    columns.append(component(d, zero_l))
    # per-finger relative lengths, on the proximal and middle phalanges only: scaling
    # all three made the four components sum exactly to ``finger_length`` (a null
    # direction of the basis, so betas were not unique for a given skeleton); the
    # distal phalanx varies least between hands. The middle finger's SD is 2 %, not
    # 3 %: at -3 SD of 3 % it fell shorter than the index finger, which hands
    # practically never show (the mean middle fingertip reaches 7 mm further).
    for finger, sd in (("index", 0.03), ("middle", 0.02), ("ring", 0.03), ("little", 0.05)):
        d_l = zero_l.copy()
        f = FINGERS.index(finger)
        d_l[f, :2] = sd * lengths0[f, :2]
        columns.append(component(zero_o, d_l))
    # phalanx taper (fingers only)
    d_l = zero_l.copy()
    d_l[1:, 0] = 0.04 * lengths0[1:, 0]
    d_l[1:, 2] = -0.04 * lengths0[1:, 2]
    columns.append(component(zero_o, d_l))
    # palm arch: outer knuckles palmar (-z)
    d = zero_o.copy()
    d[1:, 2] = -0.003 * np.array([0.5, 0.0, 0.5, 1.0])
    columns.append(component(d, zero_l))
    basis = np.stack(columns, axis=1)
    assert basis.shape == (mean.size, N_SHAPE) and n_off == 15
    return mean, basis


SHAPE_MEAN, SHAPE_BASIS = _build_linear_map()


@dataclass(frozen=True)
class HandShape:
    """An operator's hand shape: ``N_SHAPE`` parameters in standard deviations."""

    betas: np.ndarray = field(default_factory=lambda: np.zeros(N_SHAPE))

    def __post_init__(self) -> None:
        betas = np.asarray(self.betas, dtype=float).reshape(-1)
        if betas.shape != (N_SHAPE,):
            raise UserError(f"a hand shape has {N_SHAPE} parameters, got {betas.shape[0]}")
        if not np.all(np.isfinite(betas)):
            raise UserError("hand shape parameters must be finite")
        object.__setattr__(self, "betas", betas)

    @classmethod
    def random(cls, rng: np.random.Generator | int, scale: float = 1.0) -> HandShape:
        """A shape drawn from the population, N(0, scale^2 I), clipped to +-3 SD."""
        rng = np.random.default_rng(rng)
        return cls(np.clip(rng.normal(0.0, scale, N_SHAPE), -3.0, 3.0))

    def rest_skeleton(self) -> RestSkeleton:
        """The flat rest-pose skeleton of this shape."""
        return rest_skeleton(self.betas)

    def to_dict(self) -> dict:
        """JSON-ready form (betas by component name, plus derived sizes)."""
        return {
            "betas": [float(b) for b in self.betas],
            "components": [c.name for c in SHAPE_COMPONENTS],
            "hand_length_m": self.rest_skeleton().hand_length,
        }

    def check_range(self, what: str = "hand shape") -> HandShape:
        """Refuse parameters beyond +-``MAX_ABS_BETA`` standard deviations (no human hand); returns self."""
        worst = int(np.argmax(np.abs(self.betas)))
        if abs(self.betas[worst]) > MAX_ABS_BETA:
            raise UserError(
                f"{what}: parameter {SHAPE_COMPONENTS[worst].name} is {self.betas[worst]:.4g} standard "
                f"deviations; each must lie within -{MAX_ABS_BETA:g} to +{MAX_ABS_BETA:g}"
            )
        return self

    @classmethod
    def from_dict(cls, data: dict, what: str = "hand shape") -> HandShape:
        """Inverse of :meth:`to_dict`; checks the parameter count, types and range (``what`` names the source)."""
        if not isinstance(data, dict) or "betas" not in data:
            raise UserError(f"{what}: needs a 'betas' list of {N_SHAPE} numbers")
        betas = data["betas"]
        if not isinstance(betas, list | tuple) or not all(
            isinstance(b, int | float) and not isinstance(b, bool) for b in betas
        ):
            raise UserError(f"{what}: 'betas' must be a list of {N_SHAPE} numbers, got {str(betas)[:80]}")
        if len(betas) != N_SHAPE:
            raise UserError(f"{what}: a hand shape has {N_SHAPE} parameters, got {len(betas)}")
        if not np.all(np.isfinite(betas)):
            raise UserError(f"{what}: hand shape parameters must be finite")
        return cls(np.asarray(betas, dtype=float)).check_range(what)

    def save(self, path: str | Path) -> None:
        """Write the shape as JSON."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> HandShape:
        """Read a shape written by :meth:`save`."""
        path = Path(path)
        if path.is_file() and path.stat().st_size > MAX_SHAPE_FILE_BYTES:
            raise UserError(f"{path}: {path.stat().st_size} bytes is too big for a hand shape file")
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise UserError(f"{path}: not a JSON hand shape ({exc})") from exc
        return cls.from_dict(data, str(path))


def shape_params(betas: np.ndarray) -> np.ndarray:
    """Linear map: betas (..., N_SHAPE) -> flat (base offsets, segment lengths) (..., 30)."""
    betas = np.asarray(betas, dtype=float)
    return SHAPE_MEAN + betas @ SHAPE_BASIS.T


def rest_skeleton(betas: np.ndarray) -> RestSkeleton:
    """Rest skeleton for one shape vector."""
    params = shape_params(np.asarray(betas, dtype=float).reshape(N_SHAPE))
    return RestSkeleton(
        base_offsets=params[:15].reshape(5, 3),
        base_rotations=BASE_ROTATIONS.copy(),
        segment_lengths=params[15:].reshape(5, 3),
    )
