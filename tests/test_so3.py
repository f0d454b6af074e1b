"""so3's written-out conversions against scipy's Rotation (which the rest of so3 uses)."""

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.so3 import matrix_to_rotvec, quat_from_matrix, quat_to_rotvec, shortest_arc


def _rotations(n: int = 2000) -> Rotation:
    rng = np.random.default_rng(3)
    big = Rotation.random(n, random_state=rng)
    small = Rotation.from_rotvec(rng.normal(size=(n, 3)) * 10.0 ** rng.uniform(-9, -2, size=(n, 1)))
    half_turn = Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0 + np.pi * np.eye(3)[rng.integers(0, 3, n)])
    return Rotation.concatenate([big, small, half_turn, Rotation.identity(1)])


def test_matrices_give_scipys_quaternions_and_rotation_vectors():
    r = _rotations()
    M = r.as_matrix()
    q = quat_from_matrix(M)
    ref = r.as_quat(scalar_first=True)
    ref = np.where(ref[:, :1] < 0, -ref, ref)
    # Equal up to the sign of a quaternion with w = 0 (half turns): compare the rotations then.
    assert np.allclose(np.abs(np.sum(q * ref, axis=1)), 1.0, atol=1e-14)
    assert np.abs(Rotation.from_quat(q, scalar_first=True).as_matrix() - M).max() < 1e-14
    v = matrix_to_rotvec(M)
    assert np.abs(Rotation.from_rotvec(v).as_matrix() - M).max() < 1e-14
    ok = np.linalg.norm(v, axis=1) < np.pi - 1e-6  # away from the half turn's sign ambiguity
    assert np.abs(v[ok] - r.as_rotvec()[ok]).max() < 1e-14
    assert matrix_to_rotvec(M[:6].reshape(2, 3, 3, 3)).shape == (2, 3, 3)


def test_quaternion_logarithm_equals_scipys_small_and_large():
    r = _rotations()
    q = r.as_quat(scalar_first=True) * np.where(np.arange(len(r)) % 2, -1.0, 1.0)[:, None]  # both signs
    v = quat_to_rotvec(q)
    ok = np.linalg.norm(v, axis=1) < np.pi - 1e-6
    assert np.abs(v[ok] - r.as_rotvec()[ok]).max() < 1e-14


def test_shortest_arc_turns_b_onto_a_about_their_common_normal():
    rng = np.random.default_rng(5)
    for _ in range(200):
        a, b = rng.normal(size=3), rng.normal(size=3)
        R = shortest_arc(a, b)
        assert np.allclose(R @ (b / np.linalg.norm(b)), a / np.linalg.norm(a), atol=1e-14)
        ref, _ = Rotation.align_vectors([a], [b])
        assert np.abs(R - ref.as_matrix()).max() < 1e-12
    z = np.array([0.0, 0.0, 1.0])
    R = shortest_arc(z, -z)  # opposite directions: a half turn that still takes b onto a
    assert np.allclose(R @ -z, z) and np.allclose(R @ R.T, np.eye(3))
    assert np.allclose(shortest_arc(z, z), np.eye(3))
