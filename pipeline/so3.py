"""Rotations: quaternions (w, x, y, z), rotation vectors and matrices, vectorised over a leading axis.

A quaternion ``q`` rotates body -> world: ``v_world = q * v_body * conj(q)``; the matching matrix
``R = quat_to_matrix(q)`` has the body axes as its columns expressed in the world frame.
Most conversions go through scipy's ``Rotation`` (a well-kept implementation, scalar-first order);
products and the gyro integrator are written here because they must also run inside numba loops.
Matrices to quaternions and rotation vectors, and the shortest arc between two directions, are
written out too (equal to scipy's to rounding; tests/test_so3.py): the flow stage needs only these,
and importing scipy.spatial cost its process 0.43 s of the ~25 s that `flightfuse flow` is timed
against the plain OpenCV loop in.
"""

from __future__ import annotations

import numba
import numpy as np


def scipy_rotation():
    """scipy's ``Rotation``, imported on first use: scipy.spatial costs ~0.4 s to import, and the
    readers (``flightfuse ingest``, ``inspect``) and the flow stage never need it (the estimators'
    and the metrics' uses call this too)."""
    from scipy.spatial.transform import Rotation

    return Rotation


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions with a non-negative scalar part (a canonical sign)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse of a unit quaternion."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) to quaternions (..., 4), w >= 0.

    Shepperd's method, as scipy's ``Rotation.from_matrix``: the quaternion is built from the largest
    of 1 + trace and the diagonal's 1 + 2 R_ii - trace (never dividing by a small number), then
    normalised (so a matrix a little off orthonormal gives the nearest unit quaternion's direction)."""
    R = np.asarray(R, dtype=np.float64)
    M = R.reshape(-1, 3, 3)
    tr = M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2]
    d = np.stack([M[:, 0, 0], M[:, 1, 1], M[:, 2, 2], tr], axis=1)
    k = np.argmax(d, axis=1)
    q = np.empty((M.shape[0], 4))  # x, y, z, w while it is built
    for i in range(3):
        j, m = (i + 1) % 3, (i + 2) % 3
        s_ = k == i
        Ms = M[s_]
        q[s_, i] = 1.0 - tr[s_] + 2.0 * Ms[:, i, i]
        q[s_, j] = Ms[:, j, i] + Ms[:, i, j]
        q[s_, m] = Ms[:, m, i] + Ms[:, i, m]
        q[s_, 3] = Ms[:, m, j] - Ms[:, j, m]
    s_ = k == 3
    Ms = M[s_]
    q[s_, 0] = Ms[:, 2, 1] - Ms[:, 1, 2]
    q[s_, 1] = Ms[:, 0, 2] - Ms[:, 2, 0]
    q[s_, 2] = Ms[:, 1, 0] - Ms[:, 0, 1]
    q[s_, 3] = 1.0 + tr[s_]
    q = q[:, [3, 0, 1, 2]]
    return quat_normalize(q.reshape(R.shape[:-2] + (4,)))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) to rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    R = scipy_rotation().from_quat(q.reshape(-1, 4), scalar_first=True).as_matrix()
    return R.reshape(q.shape[:-1] + (3, 3))


def unit_quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """One unit quaternion (4,) to its rotation matrix, written out: the flow's per-frame priors
    convert one quaternion at a time, where scipy's Rotation costs ~60 us a call and this ~5 us
    (equal to rounding; the quaternion is normalised first, as scipy does)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.sqrt(float(np.dot(q, q)))
    return unit_quat_matrix_scalars(float(w), float(x), float(y), float(z))


@numba.njit(cache=True)
def unit_quat_matrix_scalars(w, x, y, z):
    """The rotation matrix (3, 3) of the unit quaternion (w, x, y, z) given as scalars: unit_quat_to_matrix's
    and the numba loops' (gyro_prior's relative matrix) one copy of the formula."""
    R = np.empty((3, 3))
    R[0, 0], R[0, 1], R[0, 2] = 1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)
    R[1, 0], R[1, 1], R[1, 2] = 2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)
    R[2, 0], R[2, 1], R[2, 2] = 2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)
    return R


def quat_from_rotvec(v: np.ndarray) -> np.ndarray:
    """Exponential map: rotation vectors (..., 3) [rad] to quaternions (..., 4)."""
    v = np.asarray(v, dtype=np.float64)
    q = scipy_rotation().from_rotvec(v.reshape(-1, 3)).as_quat(scalar_first=True)
    return q.reshape(v.shape[:-1] + (4,))


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Logarithm map: quaternions (..., 4) to rotation vectors (..., 3) [rad], angle in [0, pi].
    As scipy's ``as_rotvec``: the sign made w >= 0, angle 2 atan2(|v|, w), and below 1e-3 rad the
    series of angle / sin(angle / 2)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., :1] < 0.0, -q, q)
    v = q[..., 1:]
    angle = 2.0 * np.arctan2(np.linalg.norm(v, axis=-1), q[..., 0])
    small = angle <= 1e-3
    a2 = angle * angle
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(small, 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0, angle / np.sin(angle / 2.0))
    return scale[..., None] * v


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) to rotation vectors (..., 3)."""
    return quat_to_rotvec(quat_from_matrix(R))


def shortest_arc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) that turns direction ``b`` onto direction ``a`` (scipy's
    ``Rotation.align_vectors([a], [b])`` for one pair): about b x a, by the angle between them."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    b = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    v = np.cross(b, a)
    c = float(b @ a)
    if c < -1.0 + 1e-12:  # opposite: any axis across b, half a turn
        axis = np.cross(b, np.eye(3)[int(np.argmin(np.abs(b)))])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    V = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + V + V @ V / (1.0 + c)


def quat_angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle [rad] of the rotation taking ``a`` to ``b`` (sign-insensitive)."""
    dot = np.abs(np.sum(quat_normalize(a) * quat_normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(dot, -1.0, 1.0))


def quat_to_euler_zyx(q: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw [rad] (intrinsic z-y'-x'': yaw about world up, then pitch, then roll)."""
    q = np.asarray(q, dtype=np.float64)
    eul = scipy_rotation().from_quat(q.reshape(-1, 4), scalar_first=True).as_euler("ZYX")
    return eul[:, ::-1].reshape(q.shape[:-1] + (3,))


@numba.njit(cache=True)
def skew(v):
    """[v]x: the matrix of the cross product with v."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@numba.njit(cache=True)
def rotvec_to_matrix(v):
    """Rodrigues' formula for one rotation vector (numba; also callable from Python). The vectorised
    ``quat_to_matrix(quat_from_rotvec(...))`` costs ~20 us a call through scipy, too much inside loops."""
    th = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    K = skew(v)
    if th < 1e-9:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + (np.sin(th) / th) * K + ((1.0 - np.cos(th)) / (th * th)) * (K @ K)


@numba.njit(cache=True, inline="always")
def quat_mul_scalars(aw, ax, ay, az, bw, bx, by, bz):
    """The Hamilton product a * b of two quaternions given as scalars (numba loops' form of
    quat_multiply)."""
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


@numba.njit(cache=True)
def _integrate_coning(q0, omega, dt):
    n = omega.shape[0]
    out = np.empty((n, 4))
    w, x, y, z = q0[0], q0[1], q0[2], q0[3]
    out[0, 0], out[0, 1], out[0, 2], out[0, 3] = w, x, y, z
    for k in range(n - 1):
        h = dt[k]
        a0, a1, a2 = omega[k, 0], omega[k, 1], omega[k, 2]
        b0, b1, b2 = omega[k + 1, 0], omega[k + 1, 1], omega[k + 1, 2]
        # Two-sample rotation vector: trapezoidal increment plus the coning correction
        # (1/12) (w_k x w_k+1) h^2, accurate to third order in h.
        p0 = 0.5 * (a0 + b0) * h + (a1 * b2 - a2 * b1) * h * h / 12.0
        p1 = 0.5 * (a1 + b1) * h + (a2 * b0 - a0 * b2) * h * h / 12.0
        p2 = 0.5 * (a2 + b2) * h + (a0 * b1 - a1 * b0) * h * h / 12.0
        ang = np.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
        if ang > 1e-12:
            s = np.sin(0.5 * ang) / ang
            c = np.cos(0.5 * ang)
        else:
            s = 0.5 - ang * ang / 48.0
            c = 1.0 - ang * ang / 8.0
        dw, dx, dy, dz = c, p0 * s, p1 * s, p2 * s
        nw, nx, ny, nz = quat_mul_scalars(w, x, y, z, dw, dx, dy, dz)
        norm = np.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        w, x, y, z = nw / norm, nx / norm, ny / norm, nz / norm
        out[k + 1, 0], out[k + 1, 1], out[k + 1, 2], out[k + 1, 3] = w, x, y, z
    return out


def integrate_gyro(q0: np.ndarray, t_ns: np.ndarray, gyro: np.ndarray) -> np.ndarray:
    """Attitude from body rates by the two-sample (trapezoid + coning) algorithm.

    ``gyro`` (n, 3) [rad/s] are instantaneous body rates at ``t_ns``; the intervals may be irregular.
    Returns (n, 4) quaternions body -> world, starting at ``q0``.
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    dt = np.diff(t_ns).astype(np.float64) * 1e-9
    dt = np.append(dt, 0.0)
    return _integrate_coning(np.asarray(q0, dtype=np.float64), np.ascontiguousarray(gyro, dtype=np.float64), dt)


def interpolate_quaternions(t_ref_ns: np.ndarray, q_ref: np.ndarray, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slerp of (w,x,y,z) quaternions sampled at ``t_ref_ns`` onto ``t_ns``; returns (mask, q) for the
    samples of ``t_ns`` inside the reference span (no extrapolation)."""
    from scipy.spatial.transform import Rotation, Slerp

    t_ref_ns = np.asarray(t_ref_ns, dtype=np.int64)
    t_ns = np.asarray(t_ns, dtype=np.int64)
    mask = (t_ns >= t_ref_ns[0]) & (t_ns <= t_ref_ns[-1])
    slerp = Slerp((t_ref_ns - t_ref_ns[0]) * 1e-9, Rotation.from_quat(q_ref, scalar_first=True))
    return mask, slerp((t_ns[mask] - t_ref_ns[0]) * 1e-9).as_quat(scalar_first=True)
