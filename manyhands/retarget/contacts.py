"""Contact preservation: where the operator's fingertip touched the object, the robot's fingertip goes too.

Keypoint targets are the operator's keypoints scaled about the palm (by the
robot's size), so on a grasp a bigger or differently built hand puts its
fingertips where the *scaled* operator's would be -- beside the object, or deep
inside it -- and a thumb that cannot follow the operator's (the SVH's) ends off
the object. The contact term adds, on each frame where an operator fingertip
touched the object,

    w_k * || f_k(x) - c_{k,t} ||^2

for that fingertip's robot keypoint ``f_k``, with ``c_{k,t}`` the object-surface
point the operator's fingertip touched, moved by the operator's press, unscaled,
relative to the wrist-anchored root (the frame of the keypoint targets). The press
is the operator's fingertip at its finger PD targets minus its simulated fingertip:
position-controlled fingers squeeze only by targets past the surface, and the
touched point alone is where the finger stopped, not where it was sent (in Flip
mug the Adroit's fingers then lifted the mug's inner wall too little and the mug
lagged the operator's by 20-40 degrees; see docs/translate/README.md). It is a
keypoint residual row like the
others with its own per-frame weight (zero off contact), so it lives in
:meth:`~manyhands.retarget.problem.KeypointProblem.evaluate` with the rest: cost,
gradient and solver share it.

The contacts come from the recorded simulator states of the operator's own hand
(:func:`fingertip_contacts`, run by :mod:`manyhands.retarget.episode_keypoints`):
MuJoCo's collision detection between each fingertip's distal body (the body of
its landmark site, with its children) and the object's geoms. Nothing about the
operator is assumed: a camera operator's episodes have the same states.
"""

from __future__ import annotations

import mujoco
import numpy as np

from manyhands.hand.skeleton import LANDMARK_NAMES

TIP_LANDMARKS: tuple[str, ...] = tuple(n for n in LANDMARK_NAMES if n.endswith("_tip"))
# A fingertip-object pair this close (m, signed distance) counts as a touch.
TOUCH_DISTANCE = 0.002


def fingertip_geoms(model: mujoco.MjModel, site_ids: dict[str, int]) -> dict[str, np.ndarray]:
    """Per fingertip landmark, the colliding geoms of its site's body and that body's children."""
    colliding = (model.geom_contype | model.geom_conaffinity) > 0
    out = {}
    for name, site in site_ids.items():
        body = int(model.site_bodyid[site])
        bodies = [b for b in range(model.nbody) if _descends(model, b, body)]
        out[name] = np.flatnonzero(colliding & np.isin(model.geom_bodyid, bodies))
    return out


def _descends(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = int(model.body_parentid[body])
    return ancestor == 0


def fingertip_contacts(
    data: mujoco.MjData, tips: dict[str, np.ndarray], object_geoms: np.ndarray, touch: float = TOUCH_DISTANCE
) -> np.ndarray:
    """Object-surface points (F, 3) each fingertip of ``tips`` touches in ``data``'s contacts, NaN where none.

    Reads ``data.contact`` as the last collision pass left it (its margins may
    report pairs farther apart: only those within ``touch`` count); of several
    pairs the closest wins. The point is on the object's surface: the contact
    midpoint moved half the distance along the normal.
    """
    out = np.full((len(tips), 3), np.nan)
    contacts = data.contact[: data.ncon]
    if not len(contacts):
        return out
    g1, g2, dist = contacts.geom1, contacts.geom2, contacts.dist
    normal = contacts.frame[:, :3]  # from geom1 to geom2
    obj1, obj2 = np.isin(g1, object_geoms), np.isin(g2, object_geoms)
    for k, geoms in enumerate(tips.values()):
        # Hand geom first: the object's surface lies half the distance along the normal.
        first = np.isin(g1, geoms) & obj2
        second = np.isin(g2, geoms) & obj1
        pairs = (first | second) & (dist <= touch)
        if not pairs.any():
            continue
        i = int(np.flatnonzero(pairs)[np.argmin(dist[pairs])])
        sign = 0.5 if first[i] else -0.5
        out[k] = contacts.pos[i] + sign * dist[i] * normal[i]
    return out


def contact_targets(points: np.ndarray, anchored: np.ndarray, wrist_rot: np.ndarray) -> np.ndarray:
    """Contact points (T, F, 3, world, NaN: none) in the frame of the keypoint targets (the wrist-anchored root)."""
    return np.einsum("tji,tfj->tfi", wrist_rot, points - anchored[:, None, :])
