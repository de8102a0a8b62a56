"""Rotation and transform helpers beyond what scipy and roma give, in numpy.

Names follow docs/conventions.md: ``T_a_b`` (4x4) maps b coordinates to a, ``R_a_b`` (3x3)
likewise, quaternions are ``quat_wxyz`` (w, x, y, z) wherever they cross a file boundary.
Every function accepts leading batch dimensions.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def normalize(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Unit vectors along the last axis (zero vectors stay zero)."""
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, eps)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of 3-vectors along the last axis, broadcast, in a third of its time on
    the small arrays of the online path (``np.cross`` moves axes for general input)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _flat(x: np.ndarray, tail: int) -> tuple[np.ndarray, tuple[int, ...]]:
    """Flatten the leading dimensions of ``x`` (the roma flatten/unflatten pattern)."""
    lead = x.shape[: x.ndim - tail]
    return x.reshape((-1, *x.shape[x.ndim - tail :])), lead


def quat_wxyz_to_matrix(quat_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices."""
    q, lead = _flat(np.asarray(quat_wxyz, dtype=float), 1)
    m = Rotation.from_quat(q, scalar_first=True).as_matrix()
    return m.reshape((*lead, 3, 3))


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) quaternions (w, x, y, z) with w >= 0."""
    m, lead = _flat(np.asarray(R, dtype=float), 2)
    q = Rotation.from_matrix(m).as_quat(scalar_first=True)
    q = np.where(q[:, :1] < 0, -q, q)
    return q.reshape((*lead, 4))


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle vectors (radians) -> (..., 3, 3)."""
    r, lead = _flat(np.asarray(rotvec, dtype=float), 1)
    return Rotation.from_rotvec(r).as_matrix().reshape((*lead, 3, 3))


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) axis-angle vectors (radians).

    The log map in closed form, ``theta / sin(theta)`` times the skew part (scipy's
    ``Rotation`` costs 100 us for four matrices, this 36 us, on the online path's angular
    velocities); rotations within ~8 degrees of pi, where the skew part vanishes, go to scipy.
    """
    R = np.asarray(R, dtype=float)
    v = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                        R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    s = np.sqrt((v * v).sum(-1))
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    theta = np.arctan2(s, c)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(s > 1e-6, theta / s, 1.0 + theta * theta / 6.0)
    out = v * scale[..., None]
    near_pi = c < -0.99
    if np.any(near_pi):
        out[near_pi] = Rotation.from_matrix(R[near_pi]).as_rotvec()
    return out


def axis_angle(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotation about a unit ``axis`` (3,) or (..., 3) by ``angle`` radians -> (..., 3, 3)."""
    return rotvec_to_matrix(normalize(axis) * np.asarray(angle, dtype=float)[..., None])


def rot_x(a: np.ndarray | float) -> np.ndarray:
    return axis_angle(np.array([1.0, 0.0, 0.0]), a)


def rot_y(a: np.ndarray | float) -> np.ndarray:
    return axis_angle(np.array([0.0, 1.0, 0.0]), a)


def rot_z(a: np.ndarray | float) -> np.ndarray:
    return axis_angle(np.array([0.0, 0.0, 1.0]), a)


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle (radians) of rotations (..., 3, 3), robust near 0 and pi."""
    R = np.asarray(R, dtype=float)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    s = 0.5 * np.linalg.norm(
        np.stack(
            [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
            axis=-1,
        ),
        axis=-1,
    )
    return np.arctan2(s, c)


def relative_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle of ``R_a^T R_b`` (the orientation error of DESIGN.md), radians."""
    return rotation_angle(np.swapaxes(R_a, -1, -2) @ R_b)


def angle_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angle (radians) between vectors along the last axis."""
    u, v = normalize(u), normalize(v)
    return np.arctan2(np.linalg.norm(cross(u, v), axis=-1), np.sum(u * v, axis=-1))


def rotation_between(v1: np.ndarray, v2: np.ndarray) -> np.ndarray:
    """``R^{v2v}(v1, v2)`` of paper eq. 14: the smallest rotation taking direction v1 to v2.

    (..., 3), (..., 3) -> (..., 3, 3). Antiparallel inputs turn by pi about an axis
    orthogonal to v1.
    """
    a, b = normalize(v1), normalize(v2)
    a, b = np.broadcast_arrays(a, b)
    axis = cross(a, b)
    s = np.linalg.norm(axis, axis=-1)
    c = np.sum(a * b, axis=-1)
    angle = np.arctan2(s, c)
    # Antiparallel (or tiny) cross product: pick any axis orthogonal to a.
    fallback = cross(a, np.where(np.abs(a[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]))
    axis = np.where((s < 1e-9)[..., None], fallback, axis)
    return rotvec_to_matrix(normalize(axis) * angle[..., None])


def wahba(v_target: np.ndarray, v_source: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The rotation R minimising ``sum_t w_t ||v_target_t - R v_source_t||^2`` (paper eq. 10),
    by the SVD (Kabsch) solution with a determinant fix. (N, 3), (N, 3) -> (3, 3)."""
    v_target = np.asarray(v_target, dtype=float)
    v_source = np.asarray(v_source, dtype=float)
    if v_target.shape != v_source.shape or v_target.ndim != 2 or v_target.shape[1] != 3:
        raise ValueError(f"wahba needs two (N, 3) arrays, got {v_target.shape} and {v_source.shape}")
    w = np.ones(len(v_target)) if weights is None else np.asarray(weights, dtype=float)
    return wahba_from_matrix((v_target * w[:, None]).T @ v_source)


def wahba_from_matrix(B: np.ndarray) -> np.ndarray:
    """The rotation R maximising ``trace(R^T B)`` for ``B = sum_t w_t v_target_t v_source_t^T``
    (..., 3, 3): Wahba's problem from its attitude profile matrix (SVD with a determinant
    fix; batched over leading dimensions)."""
    U, _, Vt = np.linalg.svd(np.asarray(B, dtype=float))
    d = np.linalg.det(U @ Vt)
    U = U.copy()
    U[..., :, 2] *= np.where(d < 0, -1.0, 1.0)[..., None]
    return U @ Vt


def slerp_rotations(times: np.ndarray, R: np.ndarray, new_times: np.ndarray) -> np.ndarray:
    """Resample rotations (T, ..., 3, 3) given at ``times`` (T,) to ``new_times`` by slerp.
    New times outside the range are clamped to its ends."""
    T = R.shape[0]
    inner = R.shape[1:-2]
    flat = R.reshape(T, -1, 3, 3)
    t = np.clip(new_times, times[0], times[-1])
    out = np.empty((len(t), flat.shape[1], 3, 3))
    for k in range(flat.shape[1]):
        out[:, k] = Slerp(times, Rotation.from_matrix(flat[:, k]))(t).as_matrix()
    return out.reshape((len(t), *inner, 3, 3))


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous transforms (..., 4, 4) from rotations (..., 3, 3) and translations (..., 3)."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    lead = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros((*lead, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4)."""
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_T(R, -np.einsum("...ij,...j->...i", R, T[..., :3, 3]))


def transform_points(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """``p_a = T_a_b p_b`` for points (..., N, 3) and transforms (..., 4, 4)."""
    return np.einsum("...ij,...nj->...ni", T_a_b[..., :3, :3], p_b) + T_a_b[..., None, :3, 3]


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation to each (..., 3, 3) matrix (SVD), e.g. for a network's 9-vector output."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= d[..., None]  # U diag(1, 1, d) without the product
    return U @ Vt
