import math

import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pipeline.conventions.dualquat import (
    dq_blend,
    dq_from_quat_t,
    dq_from_rt,
    dq_to_quat_t,
    dq_to_rt,
    dq_transform_points,
)
from pipeline.conventions.rotations import (
    matrix_to_quat,
    polar_decompose,
    quat_conjugate,
    quat_log,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    quat_to_matrix,
    so3_exp,
    so3_exp_quat,
    so3_log,
)

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
vec3 = arrays(np.float64, (3,), elements=st.floats(-3.0, 3.0))
quat_arr = arrays(np.float64, (4,), elements=finite).filter(lambda q: np.linalg.norm(q) > 1e-2)
mat3 = arrays(np.float64, (3, 3), elements=st.floats(-2.0, 2.0))


def _rodrigues(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w)
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx


@settings(max_examples=200, deadline=None)
@given(w=vec3)
def test_so3_exp_matches_rodrigues(w):
    R = so3_exp(torch.tensor(w)).numpy()
    np.testing.assert_allclose(R, _rodrigues(w), atol=1e-10)


@settings(max_examples=200, deadline=None)
@given(w=vec3)
def test_exp_log_round_trip_on_rotations(w):
    R = so3_exp(torch.tensor(w))
    R2 = so3_exp(so3_log(R))
    np.testing.assert_allclose(R2.numpy(), R.numpy(), atol=1e-9)
    # the log is the principal one: angle in [0, pi]
    assert np.linalg.norm(so3_log(R).numpy()) <= math.pi + 1e-9


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 2e-5), (torch.float64, 1e-12)])
@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 1e-3, 0.5, 3.0, math.pi - 1e-4, math.pi])
def test_log_is_stable_near_zero_and_pi(dtype, tol, angle):
    axis = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
    axis = axis / axis.norm()
    w = (axis * angle).to(dtype)
    R = so3_exp(w)
    w2 = so3_log(R)
    assert torch.isfinite(w2).all()
    if angle < math.pi - 1e-3:
        torch.testing.assert_close(
            w2, w, atol=tol * 10 + (1e-6 if dtype == torch.float32 else 0), rtol=0
        )
    else:  # at pi the axis sign is ambiguous; the rotation must agree
        torch.testing.assert_close(so3_exp(w2), R, atol=5e-5, rtol=0)


def test_gradients_are_finite_at_identity_and_match_numeric():
    w = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    so3_exp(w).sum().backward()
    assert torch.isfinite(w.grad).all()
    w = torch.tensor([[0.2, -0.1, 0.4], [1e-6, 2e-6, 0.0]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(so3_exp, (w,))
    q = quat_normalize(torch.tensor([[0.9, 0.1, -0.2, 0.3]], dtype=torch.float64))
    q.requires_grad_(True)
    assert torch.autograd.gradcheck(quat_log, (q,))


@settings(max_examples=200, deadline=None)
@given(q=quat_arr)
def test_quat_matrix_round_trip_and_sign_invariance(q):
    qt = quat_normalize(torch.tensor(q))
    R = quat_to_matrix(qt)
    np.testing.assert_allclose(R.numpy() @ R.numpy().T, np.eye(3), atol=1e-10)
    assert np.linalg.det(R.numpy()) == pytest.approx(1.0, abs=1e-10)
    np.testing.assert_allclose(quat_to_matrix(-qt).numpy(), R.numpy(), atol=1e-12)
    q2 = matrix_to_quat(R)
    assert abs(abs(float((q2 * qt).sum())) - 1.0) < 1e-9  # same up to sign
    assert q2[0] >= 0


@settings(max_examples=100, deadline=None)
@given(q1=quat_arr, q2=quat_arr, v=vec3)
def test_multiply_composes_rotations(q1, q2, v):
    a, b = quat_normalize(torch.tensor(q1)), quat_normalize(torch.tensor(q2))
    vt = torch.tensor(v)
    lhs = quat_rotate(quat_multiply(a, b), vt)
    rhs = quat_rotate(a, quat_rotate(b, vt))
    np.testing.assert_allclose(lhs.numpy(), rhs.numpy(), atol=1e-9)
    np.testing.assert_allclose(
        (quat_to_matrix(a) @ vt).numpy(), quat_rotate(a, vt).numpy(), atol=1e-9
    )
    ident = quat_multiply(a, quat_conjugate(a))
    np.testing.assert_allclose(ident.numpy(), [1, 0, 0, 0], atol=1e-12)


def test_exp_quat_and_log_are_inverse_batched_float32():
    g = torch.Generator().manual_seed(0)
    w = torch.randn(7, 5, 3, generator=g) * 1.2
    w = w * (w.norm(dim=-1, keepdim=True) < math.pi)
    q = so3_exp_quat(w)
    assert q.shape == (7, 5, 4) and q.dtype == torch.float32
    torch.testing.assert_close(quat_log(q), w, atol=1e-5, rtol=0)


@settings(max_examples=150, deadline=None)
@given(F=mat3)
def test_polar_decomposition_reproduces_the_matrix(F):
    Ft = torch.tensor(F)
    R, S = polar_decompose(Ft)
    np.testing.assert_allclose((R @ S).numpy(), F, atol=1e-9)
    np.testing.assert_allclose(R.numpy() @ R.numpy().T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R.numpy()) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(S.numpy(), S.numpy().T, atol=1e-9)
    if np.linalg.det(F) > 1e-6:
        assert np.linalg.eigvalsh(S.numpy()).min() > -1e-9


def test_polar_of_rotation_times_spd_recovers_both():
    R0 = so3_exp(torch.tensor([0.3, -0.7, 0.2], dtype=torch.float64))
    A = torch.tensor([[2.0, 0.3, 0.1], [0.3, 1.0, -0.2], [0.1, -0.2, 0.5]], dtype=torch.float64)
    R, S = polar_decompose(R0 @ A)
    torch.testing.assert_close(R, R0)
    torch.testing.assert_close(S, A)


@settings(max_examples=150, deadline=None)
@given(q=quat_arr, t=vec3, p=arrays(np.float64, (5, 3), elements=st.floats(-2, 2)))
def test_dual_quaternion_of_rigid_transform_is_exact(q, t, p):
    R = quat_to_matrix(quat_normalize(torch.tensor(q)))
    tt, pt = torch.tensor(t), torch.tensor(p)
    dq = dq_from_rt(R, tt)
    moved = dq_transform_points(dq.expand(5, 8), pt)
    np.testing.assert_allclose(moved.numpy(), (pt @ R.T + tt).numpy(), atol=1e-9)
    R2, t2 = dq_to_rt(dq)
    np.testing.assert_allclose(R2.numpy(), R.numpy(), atol=1e-9)
    np.testing.assert_allclose(t2.numpy(), t, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(q1=quat_arr, q2=quat_arr, t1=vec3, t2=vec3, w=st.floats(0.05, 0.95))
def test_blending_q_and_minus_q_gives_the_same_result(q1, q2, t1, t2, w):
    # two exactly orthogonal rotations (q1 · q2 = 0) lie on no common hemisphere: the sign
    # of the blend is undefined there, so the property only holds away from it
    d = float(np.dot(np.asarray(q1) / np.linalg.norm(q1), np.asarray(q2) / np.linalg.norm(q2)))
    assume(abs(d) > 1e-3)
    a = dq_from_quat_t(quat_normalize(torch.tensor(q1)), torch.tensor(t1))
    b = dq_from_quat_t(quat_normalize(torch.tensor(q2)), torch.tensor(t2))
    weights = torch.tensor([w, 1 - w], dtype=torch.float64)
    p = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    ref = dq_transform_points(dq_blend(weights, torch.stack([a, b])), p)
    for sa, sb in [(-1, 1), (1, -1), (-1, -1)]:
        got = dq_transform_points(dq_blend(weights, torch.stack([sa * a, sb * b])), p)
        np.testing.assert_allclose(got.numpy(), ref.numpy(), atol=1e-9)


def test_blend_of_identical_transforms_is_that_transform_and_rigid():
    q = quat_normalize(torch.tensor([0.8, 0.1, 0.5, -0.2], dtype=torch.float64))
    t = torch.tensor([0.1, 0.2, -0.3], dtype=torch.float64)
    dq = dq_from_quat_t(q, t)
    blended = dq_blend(
        torch.tensor([[0.2, 0.5, 0.3]], dtype=torch.float64), torch.stack([dq, -dq, dq])[None]
    )
    q2, t2 = dq_to_quat_t(blended)
    assert abs(abs(float((q2[0] * q).sum())) - 1) < 1e-12
    np.testing.assert_allclose(t2[0].numpy(), t.numpy(), atol=1e-12)


def test_shape_errors_name_the_argument():
    with pytest.raises(ValueError, match="q1_wxyz must have last dimension 4"):
        quat_multiply(torch.zeros(3), torch.zeros(4))
    with pytest.raises(ValueError, match=r"R must end in \(3, 3\)"):
        so3_log(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="weights must have shape"):
        dq_blend(torch.ones(3), torch.zeros(2, 8))
