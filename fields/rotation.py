"""The one rotation helper of the project.

Conventions (PAPER.md): world NED, body FRD, rotation matrices map body to world,
quaternions are ``[w, x, y, z]`` (Hamilton, body-to-NED, as MAVLink sends them), Euler
angles are Z-Y-X: ``R = Rz(psi) @ Ry(theta) @ Rx(phi)`` and are passed as
``(phi, theta, psi)`` (roll, pitch, yaw) in radians.

Every function accepts a single value or a stack (leading axes) and works on numpy
arrays; scipy's ``Rotation`` (scalar-last) is used only through :func:`to_scipy` /
:func:`from_scipy` so the element order is converted in exactly one place.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "quat_to_matrix", "quat_to_rows", "matrix_to_quat", "quat_multiply", "quat_product", "quat_conjugate", "quat_rotate",
    "euler_to_quat", "euler_to_quat_parts", "quat_to_euler", "quat_to_euler_parts", "euler_to_matrix", "matrix_to_euler", "quat_normalize",
    "hat", "vee", "to_scipy", "from_scipy", "axis_angle_to_quat", "quat_to_rotvec",
]


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) with w >= 0 (the same rotation, one canonical sign)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply b first, then a)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.ndim == 1 and b.ndim == 1:  # one pair: plain floats beat numpy's per-call cost
        return np.array(quat_product(a.tolist(), b.tolist()))
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_product(a, b) -> tuple[float, float, float, float]:
    """Hamilton product ``a * b`` of two quaternions given as four floats each, as floats
    (the per-tick form: no numpy)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (body to world) of unit quaternion(s) ``[w, x, y, z]``."""
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        w, x, y, z = q.tolist()
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    w, x, y, z = np.moveaxis(q, -1, 0)
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def quat_to_rows(q) -> tuple:
    """:func:`quat_to_matrix` of one quaternion on plain floats: the rows of R (body to
    world) as three 3-tuples, the same values -- for per-sample callers, where building
    an array costs more than the arithmetic."""
    w, x, y, z = q
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return ((1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)),
            (2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)),
            (2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)))


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vector(s) v (body) into the world frame by quaternion(s) q."""
    return np.einsum("...ij,...j->...i", quat_to_matrix(q), np.asarray(v, dtype=float))


def to_scipy(q: np.ndarray) -> Rotation:
    """scipy Rotation from ``[w, x, y, z]`` quaternion(s)."""
    q = np.asarray(q, dtype=float)
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], axis=-1))


def from_scipy(rot: Rotation) -> np.ndarray:
    """``[w, x, y, z]`` quaternion(s), w >= 0, from a scipy Rotation."""
    xyzw = rot.as_quat()
    return quat_normalize(np.concatenate([xyzw[..., 3:], xyzw[..., :3]], axis=-1))


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """``[w, x, y, z]`` (w >= 0) of rotation matrix/matrices (robust, via scipy)."""
    return from_scipy(Rotation.from_matrix(np.asarray(r, dtype=float)))


def euler_to_quat_parts(phi, theta, psi, xp=np):
    """``(w, x, y, z)`` of Z-Y-X Euler angles (rad), q = qz(psi) qy(theta) qx(phi), as
    separate components; ``xp`` is ``math`` for plain floats (the per-tick path, where
    numpy's per-call overhead dominates) or ``numpy`` for arrays."""
    cr, sr = xp.cos(0.5 * phi), xp.sin(0.5 * phi)
    cp, sp = xp.cos(0.5 * theta), xp.sin(0.5 * theta)
    cy, sy = xp.cos(0.5 * psi), xp.sin(0.5 * psi)
    return (cy * cp * cr + sy * sp * sr, cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr, sy * cp * cr - cy * sp * sr)


def euler_to_quat(phi, theta, psi) -> np.ndarray:
    """Z-Y-X Euler angles (rad) to ``[w, x, y, z]``: q = qz(psi) qy(theta) qx(phi)."""
    parts = euler_to_quat_parts(np.asarray(phi, dtype=float), np.asarray(theta, dtype=float),
                                np.asarray(psi, dtype=float))
    return np.stack(np.broadcast_arrays(*parts), axis=-1)


def euler_to_matrix(phi, theta, psi) -> np.ndarray:
    return quat_to_matrix(euler_to_quat(phi, theta, psi))


def matrix_to_euler(r: np.ndarray) -> np.ndarray:
    """(phi, theta, psi) of body-to-world matrices, Z-Y-X; stacked on the last axis."""
    r = np.asarray(r, dtype=float)
    phi = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    theta = np.arctan2(-r[..., 2, 0], np.hypot(r[..., 2, 1], r[..., 2, 2]))
    psi = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return np.stack([phi, theta, psi], axis=-1)


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """(phi, theta, psi) in rad of ``[w, x, y, z]`` quaternion(s), Z-Y-X."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    phi = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    theta = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    psi = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([phi, theta, psi], axis=-1)


def quat_to_euler_parts(q) -> tuple[float, float, float]:
    """:func:`quat_to_euler` of one ``[w, x, y, z]`` quaternion on plain floats (rad,
    Z-Y-X): for per-message callers, where numpy's overhead is most of the cost."""
    w, x, y, z = (float(c) for c in q)
    return (math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
            math.asin(min(max(2 * (w * y - z * x), -1.0), 1.0)),
            math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def axis_angle_to_quat(rotvec: np.ndarray) -> np.ndarray:
    """Quaternion of rotation vector(s) (axis * angle, rad); exact for small angles too."""
    v = np.asarray(rotvec, dtype=float)
    if v.ndim == 1:
        x, y, z = v.tolist()
        angle = math.sqrt(x * x + y * y + z * z)
        k = math.sin(0.5 * angle) / angle if angle > 1e-8 else 0.5 - angle * angle / 48.0
        return np.array([math.cos(0.5 * angle), x * k, y * k, z * k])
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle -> 0.5 as angle -> 0; the series avoids 0/0.
    k = np.where(angle > 1e-8, np.sin(half) / np.where(angle > 1e-8, angle, 1.0),
                 0.5 - angle * angle / 48.0)
    return np.concatenate([np.cos(half), v * k], axis=-1)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, |angle| <= pi) of ``[w, x, y, z]`` quaternion(s)."""
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        w, x, y, z = q.tolist()
        n = math.sqrt(w * w + x * x + y * y + z * z)
        if w < 0:
            n = -n
        w, x, y, z = w / n, x / n, y / n, z / n
        s = math.sqrt(x * x + y * y + z * z)
        k = 2.0 * math.atan2(s, w) / s if s > 1e-12 else 2.0
        return np.array([x * k, y * k, z * k])
    q = quat_normalize(q)
    w = np.clip(q[..., :1], -1.0, 1.0)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    k = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return q[..., 1:] * k


def hat(v: np.ndarray) -> np.ndarray:
    """Skew matrix ``[v]x`` with ``hat(a) @ b == cross(a, b)``."""
    v = np.asarray(v, dtype=float)
    if v.ndim == 1:
        x, y, z = v.tolist()
        return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    x, y, z = np.moveaxis(v, -1, 0)
    o = np.zeros_like(x)
    return np.stack([np.stack([o, -z, y], -1), np.stack([z, o, -x], -1),
                     np.stack([-y, x, o], -1)], -2)


def vee(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat` (antisymmetric part taken, so slightly non-skew input is fine)."""
    m = np.asarray(m, dtype=float)
    return 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                           m[..., 1, 0] - m[..., 0, 1]], axis=-1)
