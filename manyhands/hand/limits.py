"""Joint limits of the parametric hand, and poses sampled within them.

Angles are radians, per joint (``JOINT_NAMES`` order) per DoF ``(abd, flex, twist)``,
measured from the flat rest pose of :mod:`manyhands.hand.shape` (fingers straight
and slightly splayed, thumb radial and a little palmar). Signs follow
:mod:`manyhands.hand.skeleton`: positive flexion curls towards the palm, positive
abduction turns the bone about the joint frame's z axis (towards the thumb for
the fingers).

The ranges are active ranges of motion of adult hands as tabulated in the
clinical literature (AAOS "Joint motion: method of measuring and recording",
1965; Hume et al. 1990, J. Hand Surg. "Functional range of motion of the joints of
the hand"; Cooney et al. 1981, J. Bone Joint Surg. on the thumb CMC joint), rounded
outwards a little: the limits serve the fit of noisy landmarks and the robot
model's joint ranges, so they must hold every real pose rather than the average one.
``PASSIVE_SIGMA`` gives the typical spread of the passive DoFs (twists, hinge
play) inside those limits, for sampling and for the pose fit's prior.
"""

from __future__ import annotations

import numpy as np

from manyhands.errors import UserError
from manyhands.hand.skeleton import JOINT_NAMES, N_JOINTS


def _deg(abd: tuple[float, float], flex: tuple[float, float], twist: tuple[float, float]) -> np.ndarray:
    """(2, 3) [lower; upper] x (abd, flex, twist) in radians from degree pairs."""
    return np.radians(np.array([[abd[0], flex[0], twist[0]], [abd[1], flex[1], twist[1]]]))


# Finger MCP: flexion 0..90 deg, active hyperextension up to 20-45 deg in the
# literature (-30 here); abduction about 20 deg each way, the index and little
# fingers a little more (they are the free edges of the palm); axial rotation is
# passive only, about 10-15 deg.
_MCP = {
    "index": _deg((-25.0, 30.0), (-30.0, 90.0), (-15.0, 15.0)),
    "middle": _deg((-25.0, 25.0), (-30.0, 90.0), (-15.0, 15.0)),
    "ring": _deg((-25.0, 25.0), (-30.0, 90.0), (-15.0, 15.0)),
    "little": _deg((-30.0, 30.0), (-30.0, 90.0), (-15.0, 15.0)),
}
# Finger PIP: a hinge, 0..100-110 deg; a few degrees of hyperextension and of
# lateral/axial laxity so that landmark noise does not pin the fit to a bound.
_PIP = _deg((-10.0, 10.0), (-5.0, 110.0), (-10.0, 10.0))
# Finger DIP: a hinge, 0..80 deg, with passive hyperextension of 10-20 deg common.
_DIP = _deg((-10.0, 10.0), (-15.0, 80.0), (-10.0, 10.0))
# Thumb CMC: a saddle joint modelled as a ball joint at MediaPipe's CMC landmark.
# Goniometric arcs (Cooney 1981: flexion-extension ~50 deg, abduction ~40 deg, axial
# rotation ~17 deg) are measured about the trapezium's anatomical axes; about our
# rest frame, opposition swings the metacarpal ~1.5 rad out of the palm plane
# (positive abd here: palmar) and pronates it, so the ranges are much wider.
_THUMB_CMC = _deg((-35.0, 95.0), (-35.0, 80.0), (-35.0, 35.0))
# Thumb MCP: flexion 0..55 deg with some hyperextension; small lateral play.
_THUMB_MCP = _deg((-15.0, 15.0), (-15.0, 65.0), (-15.0, 15.0))
# Thumb IP: a hinge, 0..80 deg; hyperextension of 20 deg or more is common.
_THUMB_IP = _deg((-10.0, 10.0), (-25.0, 85.0), (-10.0, 10.0))


def _build_limits() -> tuple[np.ndarray, np.ndarray]:
    """POSE_LOWER, POSE_UPPER (15, 3) in JOINT_NAMES order."""
    table = {"thumb_cmc": _THUMB_CMC, "thumb_mcp": _THUMB_MCP, "thumb_ip": _THUMB_IP}
    for finger, mcp in _MCP.items():
        table[f"{finger}_mcp"] = mcp
        table[f"{finger}_pip"] = _PIP
        table[f"{finger}_dip"] = _DIP
    stacked = np.stack([table[name] for name in JOINT_NAMES], axis=1)  # (2, 15, 3)
    return stacked[0].copy(), stacked[1].copy()


POSE_LOWER, POSE_UPPER = _build_limits()
POSE_LOWER.setflags(write=False)
POSE_UPPER.setflags(write=False)
assert POSE_LOWER.shape == (N_JOINTS, 3) and np.all(POSE_LOWER < 0.0) and np.all(POSE_UPPER > 0.0)


def _passive_mask() -> np.ndarray:
    """(15, 3) mask of the passive DoFs: every twist, and the hinges' sideways play.

    No muscle drives these on its own; the hinges are the finger PIP/DIP and the
    thumb MCP/IP joints.
    """
    mask = np.zeros((N_JOINTS, 3), dtype=bool)
    mask[:, 2] = True
    mask[[j for j, name in enumerate(JOINT_NAMES) if not name.endswith(("_mcp", "_cmc"))], 0] = True
    mask[JOINT_NAMES.index("thumb_mcp"), 0] = True
    return mask


# Passive DoFs sit near zero and reach their limits only under load: a typical
# hand holds them within N(0, PASSIVE_SIGMA^2), a sixth of their range (the range
# is +-3 sigma). Random poses sample them so, and the pose fit's prior uses it.
PASSIVE_DOF = _passive_mask()
PASSIVE_SIGMA = np.where(PASSIVE_DOF, (POSE_UPPER - POSE_LOWER) / 6.0, np.inf)
PASSIVE_DOF.setflags(write=False)
PASSIVE_SIGMA.setflags(write=False)


def flat_pose() -> np.ndarray:
    """The flat rest pose (15, 3): every angle zero, inside every limit."""
    return np.zeros((N_JOINTS, 3))


def clip_pose(pose: np.ndarray) -> np.ndarray:
    """Clip a pose (..., 15, 3) into the joint limits (NaN stays NaN)."""
    return np.clip(np.asarray(pose, dtype=float), POSE_LOWER, POSE_UPPER)


def within_limits(pose: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Whether each pose (..., 15, 3) lies inside the limits; shape (...)."""
    pose = np.asarray(pose, dtype=float)
    inside = (pose >= POSE_LOWER - tol) & (pose <= POSE_UPPER + tol)
    return np.all(inside, axis=(-2, -1))


def random_pose(rng: np.random.Generator | int, n: int | None = None, scale: float = 1.0) -> np.ndarray:
    """Plausible poses: (n, 15, 3), or (15, 3) when ``n`` is None, inside the limits.

    Active DoFs (flexion, knuckle and thumb-base abduction) are uniform over their
    range shrunk towards the flat pose by ``scale`` (1: the full range, 0: flat);
    passive ones (twist, hinge play) are N(0, (scale PASSIVE_SIGMA)^2) clipped to
    the limits. Each finger's distal flexion is tied loosely to its middle one
    (DIP follows PIP, as their shared tendon makes them), so samples look like hands
    rather than independent joint noise.
    """
    if not 0.0 <= scale <= 1.0:
        raise UserError(f"scale must lie in [0, 1], got {scale}")
    rng = np.random.default_rng(rng)
    shape = (1 if n is None else n, N_JOINTS, 3)
    u = rng.uniform(0.0, 1.0, shape)
    # Couple distal to middle-joint flexion: half shared, half independent.
    flex = u[..., 1].reshape(shape[0], 5, 3)
    flex[:, :, 2] = 0.5 * flex[:, :, 1] + 0.5 * flex[:, :, 2]
    u[..., 1] = flex.reshape(shape[0], N_JOINTS)
    active = POSE_LOWER + u * (POSE_UPPER - POSE_LOWER)
    passive = rng.normal(0.0, 1.0, shape) * np.where(PASSIVE_DOF, PASSIVE_SIGMA, 0.0)
    pose = clip_pose(scale * np.where(PASSIVE_DOF, passive, active))
    return pose[0] if n is None else pose


def random_pose_sequence(
    rng: np.random.Generator | int, n: int, n_keys: int = 4, scale: float = 1.0
) -> np.ndarray:
    """A smooth motion (n, 15, 3): cosine-eased blends between ``n_keys`` random poses.

    The box of limits is convex, so every blended pose stays inside it.
    """
    if n_keys < 2 or n < 1:
        raise UserError("a pose sequence needs n >= 1 frames and n_keys >= 2")
    keys = random_pose(rng, n_keys, scale)
    t = np.linspace(0.0, n_keys - 1.0, n)
    seg = np.minimum(t.astype(int), n_keys - 2)
    u = 0.5 - 0.5 * np.cos(np.pi * (t - seg))
    return keys[seg] * (1.0 - u)[:, None, None] + keys[seg + 1] * u[:, None, None]


def wrist_motion(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A wrist turning about z and x while drifting: positions (n, 3), rotations (n, 3, 3)."""
    t = np.linspace(0.0, 1.0, n)
    yaw, roll = 0.8 * np.sin(2 * np.pi * t), 0.6 * t
    cz, sz, cx, sx = np.cos(yaw), np.sin(yaw), np.cos(roll), np.sin(roll)
    rz = np.zeros((n, 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = cz, -sz, sz, cz, 1.0
    rx = np.zeros((n, 3, 3))
    rx[:, 0, 0], rx[:, 1, 1], rx[:, 1, 2], rx[:, 2, 1], rx[:, 2, 2] = 1.0, cx, -sx, sx, cx
    pos = np.stack([0.1 * np.sin(2 * np.pi * t), 0.05 * t, 0.4 + 0.0 * t], axis=1)
    return pos, rz @ rx
