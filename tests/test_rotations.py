"""Quaternion helpers (xyzw) against scipy.spatial.transform.Rotation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from dexfuture.geometry import rotations as rot

ATOL = 1e-9


def _random_quats(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Unit quaternions of shape (*shape, 4) mixing generic, near-identity, near-π and negative-w cases."""
    n = int(np.prod(shape))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    k = n // 4
    # near identity: tiny rotation vectors (down to 1e-10 rad)
    small = rng.normal(size=(k, 3)) * (10.0 ** rng.uniform(-10, -3, size=(k, 1)))
    q[:k] = Rotation.from_rotvec(small).as_quat()
    # near π: w ≈ 0, both signs
    axis = rng.normal(size=(k, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    ang = np.pi - 10.0 ** rng.uniform(-9, -3, size=(k, 1))
    q[k : 2 * k] = Rotation.from_rotvec(axis * ang).as_quat()
    # negative w: flip the third block into w < 0, and every other near-π / near-identity quaternion
    q[2 * k : 3 * k] *= -np.sign(q[2 * k : 3 * k, 3:4])
    q[: 2 * k : 2] *= -1.0
    return q.reshape(*shape, 4)


def _same_rotation(a: np.ndarray, b: np.ndarray, atol: float = ATOL) -> None:
    """Assert quaternions are equal up to sign."""
    dot = np.abs(np.sum(a * b, axis=-1))
    np.testing.assert_allclose(dot, 1.0, atol=atol)


@pytest.fixture(params=[(64,), (5, 3), (5, 3, 4)], ids=lambda s: "x".join(map(str, s)))
def shape(request) -> tuple[int, ...]:
    return request.param


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


def _flat(q: np.ndarray) -> np.ndarray:
    return q.reshape(-1, q.shape[-1])


def test_random_quats_cover_cases(rng):
    q = _random_quats(rng, (5, 3, 4))
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    assert (q[..., 3] < 0).sum() > 5
    ang = Rotation.from_quat(_flat(q)).magnitude()
    assert (ang < 1e-6).sum() >= 3 and (ang > np.pi - 1e-6).sum() >= 3


def test_wxyz_xyzw_roundtrip(rng, shape):
    q = _random_quats(rng, shape)
    wxyz = rot.xyzw_to_wxyz(q)
    np.testing.assert_array_equal(wxyz[..., 0], q[..., 3])
    np.testing.assert_array_equal(wxyz[..., 1:], q[..., :3])
    np.testing.assert_array_equal(rot.wxyz_to_xyzw(wxyz), q)
    np.testing.assert_allclose(_flat(wxyz), Rotation.from_quat(_flat(q)).as_quat(scalar_first=True), atol=ATOL)


def test_quat_normalize(rng, shape):
    q = _random_quats(rng, shape) * rng.uniform(0.1, 10.0, size=shape + (1,))
    n = rot.quat_normalize(q)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(n * np.linalg.norm(q, axis=-1, keepdims=True), q, atol=1e-12)


def test_quat_conj_is_inverse(rng, shape):
    q = _random_quats(rng, shape)
    inv = Rotation.from_quat(_flat(q)).inv().as_quat()
    _same_rotation(_flat(rot.quat_conj(q)), inv)
    np.testing.assert_allclose(rot.quat_conj(q)[..., 3], q[..., 3])


def test_quat_mul_matches_scipy(rng, shape):
    a = _random_quats(rng, shape)
    b = _random_quats(np.random.default_rng(1), shape)
    ab = rot.quat_mul(a, b)
    assert ab.shape == shape + (4,)
    expect = (Rotation.from_quat(_flat(a)) * Rotation.from_quat(_flat(b))).as_quat()
    _same_rotation(_flat(ab), expect)
    # exact Hamilton product (sign included): a ⊗ b = L(a) b with the xyzw left-multiplication matrix
    x, y, z, w = (a[..., i] for i in range(4))
    left = np.stack(
        [
            np.stack([w, -z, y, x], -1),
            np.stack([z, w, -x, y], -1),
            np.stack([-y, x, w, z], -1),
            np.stack([-x, -y, -z, w], -1),
        ],
        -2,
    )
    np.testing.assert_allclose(ab, np.einsum("...ij,...j->...i", left, b), atol=1e-15)


def test_quat_mul_broadcasts(rng):
    a = _random_quats(rng, (5, 1))
    b = _random_quats(rng, (1, 3))
    ab = rot.quat_mul(a, b)
    assert ab.shape == (5, 3, 4)
    for i in range(5):
        for j in range(3):
            np.testing.assert_allclose(ab[i, j], rot.quat_mul(a[i, 0], b[0, j]), atol=1e-15)


def test_quat_mul_order_apply_b_first():
    qa = Rotation.from_euler("z", 90, degrees=True).as_quat()
    qb = Rotation.from_euler("x", 90, degrees=True).as_quat()
    v = np.array([0.0, 1.0, 0.0])
    # b first: x-rotation takes y → z, then z-rotation leaves z
    np.testing.assert_allclose(rot.quat_rotate(rot.quat_mul(qa, qb), v), [0.0, 0.0, 1.0], atol=1e-12)


def test_quat_rotate(rng, shape):
    q = _random_quats(rng, shape)
    v = rng.normal(size=shape + (3,))
    out = rot.quat_rotate(q, v)
    assert out.shape == shape + (3,)
    np.testing.assert_allclose(_flat(out), Rotation.from_quat(_flat(q)).apply(_flat(v)), atol=ATOL)
    # negated quaternion = same rotation
    np.testing.assert_allclose(rot.quat_rotate(-q, v), out, atol=ATOL)


def test_quat_to_mat(rng, shape):
    q = _random_quats(rng, shape)
    m = rot.quat_to_mat(q)
    assert m.shape == shape + (3, 3)
    np.testing.assert_allclose(m.reshape(-1, 3, 3), Rotation.from_quat(_flat(q)).as_matrix(), atol=ATOL)
    # unnormalised input is normalised
    np.testing.assert_allclose(rot.quat_to_mat(3.0 * q), m, atol=ATOL)


def test_mat_to_quat(rng, shape):
    q = _random_quats(rng, shape)
    mats = Rotation.from_quat(_flat(q)).as_matrix().reshape(shape + (3, 3))
    out = rot.mat_to_quat(mats)
    assert out.shape == shape + (4,)
    assert np.all(out[..., 3] >= 0)
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-12)
    _same_rotation(out, q, atol=1e-9)
    np.testing.assert_allclose(rot.quat_to_mat(out), mats, atol=ATOL)


def test_mat_to_quat_special_matrices():
    for m in (np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])):
        q = rot.mat_to_quat(m)
        assert q.shape == (4,)
        _same_rotation(q, Rotation.from_matrix(m).as_quat(), atol=1e-12)


def test_quat_positive_w(rng, shape):
    q = _random_quats(rng, shape)
    p = rot.quat_positive_w(q)
    assert np.all(p[..., 3] >= 0)
    _same_rotation(p, q, atol=1e-15)
    np.testing.assert_allclose(_flat(p), Rotation.from_quat(_flat(q)).as_quat(canonical=True), atol=ATOL)


def test_quat_align_sign(rng, shape):
    q = _random_quats(rng, shape)
    ref = _random_quats(np.random.default_rng(7), shape)
    out = rot.quat_align_sign(q, ref)
    assert np.all(np.sum(out * ref, axis=-1) >= 0)
    _same_rotation(out, q, atol=1e-15)


def test_axis_angle_to_quat(rng, shape):
    q = _random_quats(rng, shape)
    rv = Rotation.from_quat(_flat(q)).as_rotvec().reshape(shape + (3,))
    out = rot.axis_angle_to_quat(rv)
    assert out.shape == shape + (4,)
    np.testing.assert_allclose(_flat(out), Rotation.from_rotvec(_flat(rv)).as_quat(), atol=ATOL)


def test_axis_angle_to_quat_tiny_and_zero():
    rv = np.array([[0.0, 0.0, 0.0], [1e-12, -2e-12, 3e-12], [1e-9, 0.0, 0.0], [2e-8, 1e-8, -1e-8]])
    np.testing.assert_allclose(rot.axis_angle_to_quat(rv), Rotation.from_rotvec(rv).as_quat(), atol=1e-15)


def test_quat_to_axis_angle(rng, shape):
    q = _random_quats(rng, shape)
    out = rot.quat_to_axis_angle(q)
    assert out.shape == shape + (3,)
    expect = Rotation.from_quat(_flat(q)).as_rotvec()
    angle = np.linalg.norm(expect, axis=-1)
    ok = angle < np.pi - 1e-6  # at π, v and −v are the same rotation
    np.testing.assert_allclose(_flat(out)[ok], expect[ok], atol=1e-8)
    _same_rotation(_flat(rot.axis_angle_to_quat(out)), _flat(q), atol=1e-9)
    assert np.all(np.linalg.norm(out, axis=-1) <= np.pi + 1e-12)


def test_quat_to_axis_angle_tiny():
    rv = np.array([[1e-12, -2e-12, 3e-12], [1e-9, 0.0, 0.0], [0.0, 0.0, 0.0]])
    q = Rotation.from_rotvec(rv).as_quat()
    np.testing.assert_allclose(rot.quat_to_axis_angle(q), rv, atol=1e-18)
    np.testing.assert_allclose(rot.quat_to_axis_angle(-q), rv, atol=1e-18)


def test_quat_angle(rng, shape):
    q = _random_quats(rng, shape)
    out = rot.quat_angle(q)
    assert out.shape == shape
    np.testing.assert_allclose(_flat(out[..., None])[:, 0], Rotation.from_quat(_flat(q)).magnitude(), atol=ATOL)
    np.testing.assert_allclose(rot.quat_angle(-q), out, atol=1e-15)


def test_quat_angle_between(rng, shape):
    a = _random_quats(rng, shape)
    b = _random_quats(np.random.default_rng(3), shape)
    out = rot.quat_angle_between(a, b)
    assert out.shape == shape
    ra, rb = Rotation.from_quat(_flat(a)), Rotation.from_quat(_flat(b))
    expect = (ra.inv() * rb).magnitude()
    np.testing.assert_allclose(out.reshape(-1), expect, atol=1e-7)
    np.testing.assert_allclose(rot.quat_angle_between(a, -b), out, atol=1e-12)
    np.testing.assert_allclose(rot.quat_angle_between(a, a), 0.0, atol=1e-6)


def test_quat_angle_between_precision_near_zero():
    """arccos(|a·b|) loses precision near 0: about 1e-8 rad absolute, documented tolerance."""
    a = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_quat()
    for eps in (1e-4, 1e-6):
        b = (Rotation.from_quat(a) * Rotation.from_rotvec([eps, 0.0, 0.0])).as_quat()
        assert abs(rot.quat_angle_between(a, b) - eps) < 5e-8


@pytest.mark.parametrize("t", [0.0, 0.25, 0.5, 0.9, 1.0])
def test_quat_slerp_scalar_t(rng, t):
    a = _random_quats(rng, (40,))
    b = _random_quats(np.random.default_rng(5), (40,))
    out = rot.quat_slerp(a, b, t)
    for i in range(40):
        s = Slerp([0.0, 1.0], Rotation.from_quat(np.stack([a[i], b[i]])))
        # scipy's Slerp takes the shortest arc too (it works on the relative rotation)
        _same_rotation(out[i], s([t]).as_quat()[0], atol=1e-8)


def test_quat_slerp_batched_t_and_shape(rng):
    a = _random_quats(rng, (5, 3, 4))
    b = _random_quats(np.random.default_rng(9), (5, 3, 4))
    t = rng.uniform(size=(5, 3, 4))
    out = rot.quat_slerp(a, b, t)
    assert out.shape == (5, 3, 4, 4)
    fa, fb, ft, fo = _flat(a), _flat(b), t.reshape(-1), _flat(out)
    for i in range(fa.shape[0]):
        s = Slerp([0.0, 1.0], Rotation.from_quat(np.stack([fa[i], fb[i]])))
        _same_rotation(fo[i], s([ft[i]]).as_quat()[0], atol=1e-8)


def test_quat_slerp_endpoints_midpoint_and_near_equal():
    a = Rotation.from_euler("z", 10, degrees=True).as_quat()
    b = Rotation.from_euler("z", 70, degrees=True).as_quat()
    _same_rotation(rot.quat_slerp(a, b, 0.0), a, atol=1e-15)
    _same_rotation(rot.quat_slerp(a, b, 1.0), b, atol=1e-15)
    _same_rotation(rot.quat_slerp(a, -b, 0.5), Rotation.from_euler("z", 40, degrees=True).as_quat(), 1e-12)
    c = (Rotation.from_quat(a) * Rotation.from_rotvec([1e-9, 0, 0])).as_quat()
    out = rot.quat_slerp(a, c, 0.5)
    assert np.all(np.isfinite(out))
    _same_rotation(out, a, atol=1e-12)


def test_angular_velocity_from_quats(rng, shape):
    q0 = _random_quats(rng, shape)
    omega = rng.normal(size=shape + (3,))  # rad/s, |ω dt| < π
    dt = 1.0 / 60.0
    q1 = (Rotation.from_rotvec(_flat(omega) * dt) * Rotation.from_quat(_flat(q0))).as_quat()  # world frame
    q1 = q1.reshape(shape + (4,))
    q1[..., ::2, :] *= -1.0  # sign of q_next must not matter
    out = rot.angular_velocity_from_quats(q0, q1, dt)
    assert out.shape == shape + (3,)
    np.testing.assert_allclose(out, omega, atol=1e-6)


def test_euler_xyz_to_quat(rng, shape):
    e = rng.uniform(-np.pi, np.pi, size=shape + (3,))
    out = rot.euler_xyz_to_quat(e)
    assert out.shape == shape + (4,)
    _same_rotation(_flat(out), Rotation.from_euler("XYZ", _flat(e)).as_quat(), atol=ATOL)


def test_quat_from_two_vectors(rng):
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        q = rot.quat_from_two_vectors(a, b)
        np.testing.assert_allclose(np.linalg.norm(q), 1.0, atol=1e-12)
        np.testing.assert_allclose(rot.quat_rotate(q, a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-9)
        # shortest arc: the angle equals the angle between the vectors
        ang = np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))
        np.testing.assert_allclose(Rotation.from_quat(q).magnitude(), ang, atol=1e-7)
    for a in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.3, -0.4])):
        q = rot.quat_from_two_vectors(a, -a)
        np.testing.assert_allclose(rot.quat_rotate(q, a), -a, atol=1e-12)
