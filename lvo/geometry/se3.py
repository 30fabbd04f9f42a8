"""SE(3) in numpy, batched over leading dimensions.

All functions accept arrays of shape ``(..., 4, 4)`` (or ``(..., 6)`` for vectors) and
broadcast over the leading dimensions.  See :mod:`lvo.geometry` for the conventions.
"""
from __future__ import annotations

import numpy as np

_EPS = 1e-10


def skew(w: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    w = np.asarray(w, dtype=np.float64)
    z = np.zeros(w.shape[:-1])
    return np.stack(
        [
            np.stack([z, -w[..., 2], w[..., 1]], -1),
            np.stack([w[..., 2], z, -w[..., 0]], -1),
            np.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: axis-angle (..., 3) -> rotation (..., 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    W = skew(w)
    W2 = W @ W
    small = theta < 1e-6
    t = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(t) / t)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t**2)
    return np.eye(3) + a * W + b * W2


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation (..., 3, 3) -> axis-angle (..., 3), valid over the whole range [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    vee = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = np.sin(theta)
    small = theta < 1e-6
    scale = np.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * np.where(small, 1.0, sin)))
    w = scale[..., None] * vee
    # Near pi the antisymmetric part vanishes: recover the axis from the symmetric part.
    near_pi = theta > np.pi - 1e-3
    if np.any(near_pi):
        Rs = R[near_pi]
        th = theta[near_pi]
        B = (Rs + np.swapaxes(Rs, -1, -2)) / 2.0 - np.cos(th)[:, None, None] * np.eye(3)
        B = B / (1.0 - np.cos(th))[:, None, None]
        diag = np.clip(np.diagonal(B, axis1=-2, axis2=-1), 0.0, None)
        k = np.argmax(diag, axis=-1)
        axis = B[np.arange(len(k)), k] / np.sqrt(np.maximum(diag[np.arange(len(k)), k], _EPS))[:, None]
        v = vee[near_pi]
        sign = np.where(np.sum(axis * v, -1) < 0, -1.0, 1.0)
        axis = axis * sign[:, None]
        axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
        w[near_pi] = axis * th[:, None]
    return w


def make(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Assemble (..., 4, 4) from rotation (..., 3, 3) and translation (..., 3)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def identity(n: int | None = None) -> np.ndarray:
    return np.eye(4) if n is None else np.tile(np.eye(4), (n, 1, 1))


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b``: T_i->k = compose(T_i->j, T_j->k)."""
    return np.asarray(a, dtype=np.float64) @ np.asarray(b, dtype=np.float64)


def invert(T: np.ndarray) -> np.ndarray:
    """Closed-form inverse of rigid transforms."""
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def relative(T_w_i: np.ndarray, T_w_j: np.ndarray) -> np.ndarray:
    """T_i->j = T_w_i^-1 @ T_w_j (gtsam ``Pose3(T_w_i).between(Pose3(T_w_j))``)."""
    return invert(T_w_i) @ np.asarray(T_w_j, dtype=np.float64)


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply T (4, 4) to points (..., 3)."""
    T = np.asarray(T, dtype=np.float64)
    return np.asarray(p) @ T[:3, :3].T + T[:3, 3]


def vec_to_mat(vec: np.ndarray) -> np.ndarray:
    """Pose vector ``[tx ty tz rx ry rz]`` (..., 6) -> (..., 4, 4); rotation by Rodrigues."""
    vec = np.asarray(vec, dtype=np.float64)
    return make(so3_exp(vec[..., 3:]), vec[..., :3])


def mat_to_vec(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> pose vector ``[tx ty tz rx ry rz]``."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[..., :3, 3], so3_log(T[..., :3, :3])], -1)


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    W = skew(w)
    small = theta < 1e-6
    t = np.where(small, 1.0, theta)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t**2)
    c = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (t - np.sin(t)) / t**3)
    return np.eye(3) + b * W + c * (W @ W)


def exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) exponential of the twist ``[v, w]`` (..., 6) -> (..., 4, 4)."""
    xi = np.asarray(xi, dtype=np.float64)
    v, w = xi[..., :3], xi[..., 3:]
    return make(so3_exp(w), (_left_jacobian(w) @ v[..., None])[..., 0])


def log(T: np.ndarray) -> np.ndarray:
    """SE(3) logarithm (..., 4, 4) -> twist ``[v, w]`` (..., 6)."""
    T = np.asarray(T, dtype=np.float64)
    w = so3_log(T[..., :3, :3])
    v = np.linalg.solve(_left_jacobian(w), T[..., :3, 3:4])[..., 0]
    return np.concatenate([v, w], -1)


def twist_to_gtsam(xi: np.ndarray) -> np.ndarray:
    """Our twist ``[v, w]`` -> gtsam's tangent ``[w, v]`` (rotation first)."""
    xi = np.asarray(xi, dtype=np.float64)
    return np.concatenate([xi[..., 3:], xi[..., :3]], -1)


def twist_from_gtsam(xi_gtsam: np.ndarray) -> np.ndarray:
    """gtsam's tangent ``[w, v]`` -> our twist ``[v, w]``."""
    xi_gtsam = np.asarray(xi_gtsam, dtype=np.float64)
    return np.concatenate([xi_gtsam[..., 3:], xi_gtsam[..., :3]], -1)


def rotation_angle(T_or_R: np.ndarray) -> np.ndarray:
    """Rotation angle in radians of (..., 4, 4) or (..., 3, 3)."""
    R = np.asarray(T_or_R)[..., :3, :3]
    return np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0))


def chain(relatives: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """Accumulate relative poses T_i->i+1 (N, 4, 4) into absolute poses T_w_i (N+1, 4, 4)."""
    relatives = np.asarray(relatives, dtype=np.float64)
    out = np.empty((len(relatives) + 1, 4, 4))
    out[0] = np.eye(4) if start is None else start
    for k, rel in enumerate(relatives):
        out[k + 1] = out[k] @ rel
    return out


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation (SVD) to (..., 3, 3)."""
    U, _, Vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(U.shape[:-1])
    D[..., -1] = d
    return (U * D[..., None, :]) @ Vt


def interpolate(known_t: np.ndarray, known_T: np.ndarray, query_t: np.ndarray) -> np.ndarray:
    """Poses at ``query_t`` from poses ``known_T`` (K, 4, 4) at sorted times ``known_t`` (K,).

    Between two known poses the relative motion is interpolated on SE(3) (``A @ exp(a log(A^-1 B))``,
    constant twist); outside the known range the nearest known pose is held.
    """
    known_t = np.asarray(known_t, dtype=np.float64)
    known_T = np.asarray(known_T, dtype=np.float64)
    query_t = np.asarray(query_t, dtype=np.float64)
    if len(known_t) == 0:
        raise ValueError("no known poses to interpolate from")
    out = np.empty((len(query_t), 4, 4))
    idx = np.searchsorted(known_t, query_t, side="right") - 1
    for q, (t, i) in enumerate(zip(query_t, idx)):
        if i < 0:
            out[q] = known_T[0]
        elif i >= len(known_t) - 1:
            out[q] = known_T[-1]
        elif t == known_t[i]:
            out[q] = known_T[i]
        else:
            a = (t - known_t[i]) / (known_t[i + 1] - known_t[i])
            rel = relative(known_T[i], known_T[i + 1])
            out[q] = known_T[i] @ exp(a * log(rel))
    return out
