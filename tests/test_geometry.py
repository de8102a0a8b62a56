"""Geometry helpers against slow, obviously correct twins."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from egovip import geometry as g


def test_quaternion_order_is_wxyz():
    R = g.rot_z(np.pi / 2)
    q = g.matrix_to_quat_wxyz(R)
    assert np.allclose(q, [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    rng = np.random.default_rng(0)
    Rs = Rotation.random(20, random_state=1).as_matrix().reshape(4, 5, 3, 3)
    assert np.allclose(g.quat_wxyz_to_matrix(g.matrix_to_quat_wxyz(Rs)), Rs)
    del rng


def test_rotation_between_takes_v1_to_v2_by_the_smallest_angle():
    rng = np.random.default_rng(1)
    v1, v2 = rng.normal(size=(2, 100, 3))
    R = g.rotation_between(v1, v2)
    assert np.allclose(np.einsum("nij,nj->ni", R, g.normalize(v1)), g.normalize(v2))
    assert np.allclose(g.rotation_angle(R), g.angle_between(v1, v2))
    # Antiparallel.
    R = g.rotation_between(np.array([0, 0, 1.0]), np.array([0, 0, -1.0]))
    assert np.allclose(R @ [0, 0, 1.0], [0, 0, -1.0])


def test_wahba_recovers_a_known_rotation_and_matches_brute_force():
    rng = np.random.default_rng(2)
    R_true = Rotation.random(random_state=3).as_matrix()
    src = g.normalize(rng.normal(size=(200, 3)))
    dst = src @ R_true.T + 0.01 * rng.normal(size=src.shape)
    R = g.wahba(dst, src)
    assert np.degrees(g.relative_angle(R, R_true)) < 1.0
    # The slow twin: the cost at the solution is lower than at 2,000 random rotations nearby.
    cost = lambda M: np.sum((dst - src @ M.T) ** 2)  # noqa: E731
    trials = Rotation.from_rotvec(0.05 * rng.normal(size=(2000, 3))).as_matrix() @ R
    assert cost(R) <= min(cost(M) for M in trials) + 1e-12
    with pytest.raises(ValueError):
        g.wahba(np.zeros((3, 2)), np.zeros((3, 2)))


def test_rigid_transform_inverse_and_points():
    rng = np.random.default_rng(4)
    R = Rotation.random(5, random_state=5).as_matrix()
    T = g.make_T(R, rng.normal(size=(5, 3)))
    p = rng.normal(size=(5, 7, 3))
    back = g.transform_points(g.invert_T(T), g.transform_points(T, p))
    assert np.allclose(back, p)
    assert np.allclose(T @ g.invert_T(T), np.eye(4))


def test_slerp_resampling_hits_the_samples_and_the_midpoint():
    times = np.array([0.0, 1.0])
    R = np.stack([np.eye(3), g.rot_x(1.0)])
    out = g.slerp_rotations(times, R, np.array([0.0, 0.5, 1.0]))
    assert np.allclose(out[0], R[0]) and np.allclose(out[2], R[1])
    assert np.isclose(g.rotation_angle(out[1]), 0.5)


def test_project_to_so3():
    rng = np.random.default_rng(6)
    R = Rotation.random(10, random_state=7).as_matrix()
    noisy = R + 0.01 * rng.normal(size=R.shape)
    P = g.project_to_so3(noisy)
    assert np.allclose(np.linalg.det(P), 1.0)
    assert np.degrees(g.relative_angle(P, R)).max() < 2.0


def test_matrix_to_rotvec_matches_scipy_near_zero_and_near_pi():
    rng = np.random.default_rng(5)
    axis = g.normalize(rng.normal(size=(3000, 3)))
    angle = np.concatenate([rng.uniform(0, np.pi, 1000), np.pi - 10 ** rng.uniform(-9, -1, 1000),
                            10 ** rng.uniform(-12, -1, 1000), [0.0, np.pi]])
    rv = np.vstack([axis, axis[:2]]) * angle[:, None]
    R = Rotation.from_rotvec(rv).as_matrix()
    out = g.matrix_to_rotvec(R.reshape(1501, 2, 3, 3)).reshape(-1, 3)  # batch dims kept
    # The same rotation everywhere (at pi the axis sign is free), the same vector elsewhere.
    assert np.abs(Rotation.from_rotvec(out).as_matrix() - R).max() < 1e-12
    away = angle < np.pi - 0.2
    assert np.abs(out[away] - Rotation.from_matrix(R[away]).as_rotvec()).max() < 1e-12


def test_fast_cross_equals_numpy_cross_with_broadcasting():
    rng = np.random.default_rng(6)
    a, b = rng.normal(size=(4, 5, 3)), rng.normal(size=(5, 3))
    assert np.abs(g.cross(a, b) - np.cross(a, b)).max() < 1e-15
    assert np.abs(g.cross(b[0], a) - np.cross(b[0], a)).max() < 1e-15


def test_batched_wahba_equals_one_at_a_time_and_fixes_reflections():
    rng = np.random.default_rng(7)
    B = rng.normal(size=(6, 3, 3))
    B[0] = -np.eye(3)  # the unconstrained optimum is a reflection
    R = g.wahba_from_matrix(B)
    for k in range(6):
        assert np.abs(R[k] - g.wahba_from_matrix(B[k])).max() < 1e-12
    assert np.allclose(np.linalg.det(R), 1.0) and np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3))
