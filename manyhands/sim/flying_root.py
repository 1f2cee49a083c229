"""A flying hand's wrist as a rotation, not as Euler angles: exact palm-twist steps and unwrapped hinge targets.

A flying root is three slides and three hinges (x-y-z Euler angles ``R = R0 Rx(a)
Ry(b) Rz(c)``, ``R0`` the root body's rest rotation). Its hinges have no limits,
so any angle is a valid target; what must not happen is a wrap (a jump by 2 pi,
which the PD hinges would follow the long way round) or a clip at +-pi (which
stops the wrist mid-turn, as a flip needs more than half a turn about one axis).

:class:`FlyingRoot` therefore works on the wrist *pose*: a palm twist step is
applied as a rotation vector to the current target rotation (``R' = exp(w dt)
R``) and a translation of the palm site, exactly (no linearization through the
Jacobian, so no trouble at the hinges' gimbal lock, pitch +-pi/2), and the new
rotation is turned back into the Euler triple *nearest the current targets*
(:func:`nearest_euler_xyz`: both Euler branches, each angle within pi of the
current one). The inverse, :meth:`FlyingRoot.twist_between`, is the twist whose
step goes from one set of root targets to another: the rotation vector of the
relative rotation, the palm site's displacement.

Scalar ``math`` throughout: this runs every control step of every env.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * math.pi
_GIMBAL = 1e-9  # |cos b| below this: a and c are one angle (a +- c); a is kept


def _wrap_near(angle: float, ref: float) -> float:
    """``angle`` moved by whole turns to within pi of ``ref``."""
    return ref + (angle - ref + math.pi) % TWO_PI - math.pi


def euler_xyz_matrix(a: float, b: float, c: float) -> tuple[float, ...]:
    """``Rx(a) Ry(b) Rz(c)`` as 9 floats, row-major."""
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    return (cb * cc, -cb * sc, sb,
            ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb,
            sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb)


def _matmul(m: tuple[float, ...], n: tuple[float, ...]) -> tuple[float, ...]:
    m0, m1, m2, m3, m4, m5, m6, m7, m8 = m
    n0, n1, n2, n3, n4, n5, n6, n7, n8 = n
    return (m0 * n0 + m1 * n3 + m2 * n6, m0 * n1 + m1 * n4 + m2 * n7, m0 * n2 + m1 * n5 + m2 * n8,
            m3 * n0 + m4 * n3 + m5 * n6, m3 * n1 + m4 * n4 + m5 * n7, m3 * n2 + m4 * n5 + m5 * n8,
            m6 * n0 + m7 * n3 + m8 * n6, m6 * n1 + m7 * n4 + m8 * n7, m6 * n2 + m7 * n5 + m8 * n8)


def _matvec(m: tuple[float, ...], v) -> tuple[float, float, float]:
    return (m[0] * v[0] + m[1] * v[1] + m[2] * v[2], m[3] * v[0] + m[4] * v[1] + m[5] * v[2],
            m[6] * v[0] + m[7] * v[1] + m[8] * v[2])


def _transpose(m: tuple[float, ...]) -> tuple[float, ...]:
    return (m[0], m[3], m[6], m[1], m[4], m[7], m[2], m[5], m[8])


def rotvec_matrix(wx: float, wy: float, wz: float) -> tuple[float, ...]:
    """The rotation of rotation vector ``w`` (axis times angle, rad), 9 floats row-major (Rodrigues)."""
    angle = math.sqrt(wx * wx + wy * wy + wz * wz)
    if angle < 1e-12:
        return (1.0, -wz, wy, wz, 1.0, -wx, -wy, wx, 1.0)
    x, y, z = wx / angle, wy / angle, wz / angle
    s, c = math.sin(angle), math.cos(angle)
    t = 1.0 - c
    return (c + x * x * t, x * y * t - z * s, x * z * t + y * s,
            y * x * t + z * s, c + y * y * t, y * z * t - x * s,
            z * x * t - y * s, z * y * t + x * s, c + z * z * t)


def matrix_rotvec(m: tuple[float, ...]) -> tuple[float, float, float]:
    """The rotation vector (angle in [0, pi]) of a rotation matrix (9 floats, row-major)."""
    cos = max(-1.0, min(1.0, 0.5 * (m[0] + m[4] + m[8] - 1.0)))
    angle = math.acos(cos)
    vx, vy, vz = m[7] - m[5], m[2] - m[6], m[3] - m[1]  # 2 sin(angle) * axis
    if angle < 1e-6:
        return 0.5 * vx, 0.5 * vy, 0.5 * vz
    if angle < math.pi - 1e-6:
        k = angle / (2.0 * math.sin(angle))
        return k * vx, k * vy, k * vz
    # Near a half turn: the axis from the symmetric part (R + I)/2 = a a^T, its largest column.
    diag = (m[0], m[4], m[8])
    i = max(range(3), key=lambda k: diag[k])
    col = [0.5 * (m[3 * r + i] + m[3 * i + r]) for r in range(3)]
    col[i] = 0.5 * (diag[i] + 1.0)
    norm = math.sqrt(sum(v * v for v in col))
    axis = [v / norm for v in col]
    if axis[0] * vx + axis[1] * vy + axis[2] * vz < 0:  # the sign sin(angle) leaves
        axis = [-v for v in axis]
    return axis[0] * angle, axis[1] * angle, axis[2] * angle


def nearest_euler_xyz(m: tuple[float, ...], ref) -> tuple[float, float, float]:
    """The x-y-z Euler angles of ``m`` (9 floats) nearest ``ref`` (3,): of both branches, each angle within pi of ref's."""
    ra, rb, rc = float(ref[0]), float(ref[1]), float(ref[2])
    cb = math.hypot(m[0], m[1])
    b = math.atan2(m[2], cb)
    if cb < _GIMBAL:
        # Gimbal lock: only a +- c is defined; keep a, take c from Rx(a)^T m = Ry(b) Rz(c), whose
        # second row is (sin c, cos c, 0).
        ca, sa = math.cos(ra), math.sin(ra)
        c = math.atan2(ca * m[3] + sa * m[6], ca * m[4] + sa * m[7])
        return ra, _wrap_near(b, rb), _wrap_near(c, rc)
    a = math.atan2(-m[5], m[8])
    c = math.atan2(-m[1], m[0])
    best, best_d = None, math.inf
    for x, y, z in ((a, b, c), (a + math.pi, math.pi - b, c + math.pi)):
        x, y, z = _wrap_near(x, ra), _wrap_near(y, rb), _wrap_near(z, rc)
        d = (x - ra) ** 2 + (y - rb) ** 2 + (z - rc) ** 2
        if d < best_d:
            best, best_d = (x, y, z), d
    return best


@dataclass(frozen=True, eq=False)
class FlyingRoot:
    """A flying hand's root: its rest frame in the world and where the palm site sits on the root body."""

    origin: np.ndarray  # (3,) root body rest position (world)
    rot: np.ndarray  # (3, 3) root body rest rotation R0
    palm: np.ndarray  # (3,) palm site in the root body frame (it moves rigidly with the root)

    def __post_init__(self) -> None:
        for name in ("origin", "rot", "palm"):
            value = np.array(getattr(self, name), dtype=float)
            value.flags.writeable = False
            object.__setattr__(self, name, value)
        object.__setattr__(self, "_turned", not np.array_equal(self.rot, np.eye(3)))
        object.__setattr__(self, "_r0", tuple(self.rot.ravel().tolist()))
        object.__setattr__(self, "_r0t", _transpose(self._r0))
        object.__setattr__(self, "_origin", tuple(self.origin.tolist()))
        object.__setattr__(self, "_palm", tuple(self.palm.tolist()))

    def __eq__(self, other: object) -> bool:
        """Same frame and palm (by value)."""
        if not isinstance(other, FlyingRoot):
            return NotImplemented
        return all(np.array_equal(getattr(self, n), getattr(other, n)) for n in ("origin", "rot", "palm"))

    __hash__ = None

    def palm_pose(self, root: np.ndarray) -> tuple[tuple[float, float, float], tuple[float, ...]]:
        """World palm position and root rotation (9 floats, row-major) of root targets (6,)."""
        rot = euler_xyz_matrix(float(root[3]), float(root[4]), float(root[5]))
        slide = (float(root[0]), float(root[1]), float(root[2]))
        if self._turned:
            rot, slide = _matmul(self._r0, rot), _matvec(self._r0, slide)
        arm = _matvec(rot, self._palm)
        o = self._origin
        return (o[0] + slide[0] + arm[0], o[1] + slide[1] + arm[1], o[2] + slide[2] + arm[2]), rot

    def step(self, root: np.ndarray, step: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Root targets after a palm twist step ``step`` (6,: m, then a world rotation vector, rad) from ``root``; into ``out``."""
        out[:] = self.step_values(np.asarray(root, dtype=float).tolist(), np.asarray(step, dtype=float).tolist())
        return out

    def step_values(self, root: Sequence[float], step: Sequence[float]) -> tuple[float, ...]:
        """:meth:`step` on plain floats (6 of each), returning the 6 new root targets.

        The per-step path of every flying-hand env: :meth:`palm_pose`,
        :func:`rotvec_matrix` and :func:`nearest_euler_xyz` written out in one
        function, operation for operation (the same numbers), without their calls.
        """
        x0, x1, x2, a0, b0, c0 = root
        s0, s1, s2, wx, wy, wz = step
        # palm_pose(root): R = Rx(a) Ry(b) Rz(c) (R0 R when turned), palm = origin + slide + R p.
        ca, sa, cb, sb, cc, sc = math.cos(a0), math.sin(a0), math.cos(b0), math.sin(b0), math.cos(c0), math.sin(c0)
        rot = (cb * cc, -cb * sc, sb,
               ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb,
               sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb)
        slide = (x0, x1, x2)
        if self._turned:
            rot, slide = _matmul(self._r0, rot), _matvec(self._r0, slide)
        p0, p1, p2 = self._palm
        o0, o1, o2 = self._origin
        pos0 = o0 + slide[0] + (rot[0] * p0 + rot[1] * p1 + rot[2] * p2)
        pos1 = o1 + slide[1] + (rot[3] * p0 + rot[4] * p1 + rot[5] * p2)
        pos2 = o2 + slide[2] + (rot[6] * p0 + rot[7] * p1 + rot[8] * p2)
        # rotvec_matrix(w) @ rot.
        angle = math.sqrt(wx * wx + wy * wy + wz * wz)
        if angle < 1e-12:
            turn = (1.0, -wz, wy, wz, 1.0, -wx, -wy, wx, 1.0)
        else:
            x, y, z = wx / angle, wy / angle, wz / angle
            s, c = math.sin(angle), math.cos(angle)
            t = 1.0 - c
            turn = (c + x * x * t, x * y * t - z * s, x * z * t + y * s,
                    y * x * t + z * s, c + y * y * t, y * z * t - x * s,
                    z * x * t - y * s, z * y * t + x * s, c + z * z * t)
        m = _matmul(turn, rot)
        slide = (pos0 + s0 - (m[0] * p0 + m[1] * p1 + m[2] * p2) - o0,
                 pos1 + s1 - (m[3] * p0 + m[4] * p1 + m[5] * p2) - o1,
                 pos2 + s2 - (m[6] * p0 + m[7] * p1 + m[8] * p2) - o2)
        if self._turned:
            slide, m = _matvec(self._r0t, slide), _matmul(self._r0t, m)
        # nearest_euler_xyz(m, root[3:6]).
        cb = math.hypot(m[0], m[1])
        b = math.atan2(m[2], cb)
        if cb < _GIMBAL:
            euler = nearest_euler_xyz(m, (a0, b0, c0))
        else:
            a = math.atan2(-m[5], m[8])
            c = math.atan2(-m[1], m[0])
            pi = math.pi
            # Both branches, each angle moved by whole turns to within pi of the current one (_wrap_near).
            xa, ya, za = (a0 + (a - a0 + pi) % TWO_PI - pi, b0 + (b - b0 + pi) % TWO_PI - pi,
                          c0 + (c - c0 + pi) % TWO_PI - pi)
            xb, yb, zb = (a0 + ((a + pi) - a0 + pi) % TWO_PI - pi, b0 + ((pi - b) - b0 + pi) % TWO_PI - pi,
                          c0 + ((c + pi) - c0 + pi) % TWO_PI - pi)
            da = (xa - a0) ** 2 + (ya - b0) ** 2 + (za - c0) ** 2
            db = (xb - a0) ** 2 + (yb - b0) ** 2 + (zb - c0) ** 2
            euler = (xb, yb, zb) if db < da else (xa, ya, za)
        return slide[0], slide[1], slide[2], euler[0], euler[1], euler[2]

    def twist_between(self, root: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The palm twist step (6,: m, rad) whose :meth:`step` from ``root`` reaches the pose of ``target``."""
        p0, r0 = self.palm_pose(root)
        p1, r1 = self.palm_pose(target)
        w = matrix_rotvec(_matmul(r1, _transpose(r0)))
        return np.array([p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2], w[0], w[1], w[2]])
