"""SE(3) / quaternion helpers: seeded invariants, known answers and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from softpipe.errors import ArgumentError
from softpipe.geometry import (
    canonical_quat_wxyz,
    check_rotation,
    check_transform,
    compose,
    invert_transform,
    matrix_from_quat_wxyz,
    pose7_from_transform,
    quat_wxyz_from_matrix,
    rotation_angle,
    skew,
    transform_from_mount,
    transform_from_pose7,
    transform_from_rt,
    transform_points,
)

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
vec3 = arrays(np.float64, 3, elements=finite)
# Quaternions away from zero norm (normalised inside the helpers).
quat = arrays(np.float64, 4, elements=st.floats(-1, 1, allow_nan=False)).filter(
    lambda q: np.linalg.norm(q) > 1e-3
)


def random_transforms(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return transform_from_rt(Rotation.random(n, random_state=seed).as_matrix(), rng.normal(0, 2, (n, 3)))


def assert_same_quaternion(a: np.ndarray, b: np.ndarray) -> None:
    if abs(b[0]) < 1e-9 and np.dot(a, b) < 0:
        b = -b
    np.testing.assert_allclose(a, b, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(quat, vec3)
def test_inverse_times_transform_is_identity(q: np.ndarray, t: np.ndarray) -> None:
    T = transform_from_rt(matrix_from_quat_wxyz(q), t)
    # Rounding in the translation grows with its size (here up to ~1.7e3 m).
    tol = 1e-14 * (1.0 + float(np.linalg.norm(t)))
    for P in (invert_transform(T) @ T, T @ invert_transform(T)):
        np.testing.assert_allclose(P[:3, :3], np.eye(3), atol=1e-14)
        np.testing.assert_allclose(P[:3, 3], 0.0, atol=tol)
        np.testing.assert_array_equal(P[3], [0.0, 0.0, 0.0, 1.0])
    # Agrees with the general matrix inverse (a value computed another way).
    np.testing.assert_allclose(invert_transform(T), np.linalg.inv(T), atol=10 * tol)


@settings(max_examples=100, deadline=None)
@given(quat)
def test_quaternion_roundtrip_and_sign(q: np.ndarray) -> None:
    R = matrix_from_quat_wxyz(q)
    check_rotation("R", R, atol=1e-12)
    back = quat_wxyz_from_matrix(R)
    assert back[0] >= 0.0
    assert np.linalg.norm(back) == pytest.approx(1.0, abs=1e-15)
    # Same rotation: q and -q both map to R; the canonical form has w >= 0, which leaves the
    # sign free only when w = 0 (a half turn).
    assert_same_quaternion(back, canonical_quat_wxyz(q))
    np.testing.assert_allclose(matrix_from_quat_wxyz(back), R, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(quat, vec3)
def test_pose7_roundtrip(q: np.ndarray, t: np.ndarray) -> None:
    pose = np.concatenate([t, canonical_quat_wxyz(q)])
    T = transform_from_pose7(pose)
    back = pose7_from_transform(T)
    np.testing.assert_allclose(back[:3], t, atol=0)
    assert back[3] >= 0.0
    assert_same_quaternion(back[3:], pose[3:])


@settings(max_examples=100, deadline=None)
@given(quat)
def test_rotation_angle_matches_scipy(q: np.ndarray) -> None:
    R = matrix_from_quat_wxyz(q)
    expected = Rotation.from_matrix(R).magnitude()
    assert rotation_angle(R) == pytest.approx(expected, abs=1e-7)


def test_rotation_angle_is_accurate_near_zero_and_pi() -> None:
    for angle in (0.0, 1e-9, 1e-5, 1.0, math.pi - 1e-6, math.pi):
        R = Rotation.from_rotvec([0.0, angle, 0.0]).as_matrix()
        assert rotation_angle(R) == pytest.approx(angle, abs=1e-15 + 1e-12 * angle)


def test_known_quaternion() -> None:
    # 90° about z: w = cos 45°, z = sin 45°; maps x to y.
    q = np.array([math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)])
    np.testing.assert_allclose(matrix_from_quat_wxyz(q) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(matrix_from_quat_wxyz(-q), matrix_from_quat_wxyz(q), atol=1e-15)
    np.testing.assert_allclose(canonical_quat_wxyz(-2 * q), q, atol=1e-15)


def test_compose_and_transform_points_vectorised() -> None:
    A, B, C = random_transforms(5, 1), random_transforms(5, 2), random_transforms(5, 3)
    ABC = compose(A, B, C)
    p = np.random.default_rng(4).normal(size=(5, 3))
    np.testing.assert_allclose(
        transform_points(ABC, p), transform_points(A, transform_points(B, transform_points(C, p))), atol=1e-12
    )
    np.testing.assert_allclose(compose(), np.eye(4))
    np.testing.assert_allclose(compose(A[0], np.eye(4)), A[0])


@settings(max_examples=100, deadline=None)
@given(vec3, vec3)
def test_skew_is_the_cross_product(v: np.ndarray, w: np.ndarray) -> None:
    np.testing.assert_allclose(
        skew(v) @ w, np.cross(v, w), atol=1e-9 * (1 + np.abs(v).max() * np.abs(w).max())
    )
    np.testing.assert_allclose(skew(v), -skew(v).T, atol=0)


def test_transform_from_mount() -> None:
    T = transform_from_mount([0.1, 0.0, -0.2], [0.0, 1.0, 0.0, 0.0])  # 180° about x
    np.testing.assert_allclose(T[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], [0.1, 0.0, -0.2])


def test_check_transform_accepts_rigid_and_returns_array() -> None:
    T = random_transforms(3)
    out = check_transform("T", T.tolist())
    assert isinstance(out, np.ndarray) and out.shape == (3, 4, 4)


# --- bad input -------------------------------------------------------------------------------


def test_bad_rotation() -> None:
    with pytest.raises(ArgumentError, match=r"R: not a rotation matrix"):
        check_rotation("R", np.diag([1.0, 1.0, 2.0]))
    with pytest.raises(ArgumentError, match=r"R: not a rotation matrix .*min det = -1"):
        check_rotation("R", np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ArgumentError, match=r"R: expected shape \(\.\.\., 3, 3\), found \(3, 4\)"):
        check_rotation("R", np.zeros((3, 4)))
    with pytest.raises(ArgumentError, match="R: found non-finite"):
        check_rotation("R", np.full((3, 3), np.nan))


def test_bad_transform_last_row() -> None:
    T = np.eye(4)
    T[3, 0] = 1.0
    with pytest.raises(ArgumentError, match=r"T: last row must be \(0, 0, 0, 1\)"):
        check_transform("T", T)


def test_bad_quaternion() -> None:
    with pytest.raises(ArgumentError, match="q_wxyz: found a zero quaternion"):
        matrix_from_quat_wxyz(np.zeros(4))
    with pytest.raises(ArgumentError, match=r"q_wxyz: expected shape \(\.\.\., 4\)"):
        canonical_quat_wxyz(np.zeros(3))


def test_bad_pose7_and_mount() -> None:
    with pytest.raises(ArgumentError, match=r"pose: expected shape \(\.\.\., 7\)"):
        transform_from_pose7(np.zeros(6))
    with pytest.raises(ArgumentError, match=r"translation_m: expected shape \(\.\.\., 3\)"):
        transform_from_mount([0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ArgumentError, match="rotation_wxyz: found non-finite"):
        transform_from_mount([0.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 0.0])
