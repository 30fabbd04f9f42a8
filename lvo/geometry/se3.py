"""SE(3) in numpy, batched over leading dimensions.

All functions accept arrays of shape ``(..., 4, 4)`` (or ``(..., 6)`` for vectors) and
broadcast over the leading dimensions.  See :mod:`lvo.geometry` for the conventions.

The Lie-group maps come from the libraries; only plain matrix algebra is written here:

* SO(3) exp/log (and so the pose vector's axis-angle part): ``scipy.spatial.transform.Rotation``
  (``from_rotvec``/``as_matrix``, ``from_matrix``/``as_rotvec``), batched.
* SE(3) exp/log and the interpolation between two poses: gtsam ``Pose3.Expmap``/``Logmap``
  (gtsam's tangent is ``[w, v]``; ours ``[v, w]``, see :func:`twist_to_gtsam`).
* The nearest rotation: gtsam ``Rot3.ClosestTo`` (SVD projection onto SO(3)).
* :func:`rotation_angle` stays the trace formula in numpy: it runs per frame, and scipy's
  ``Rotation.from_matrix(R).magnitude()`` is about 10x slower on one matrix (see
  ``tools/bench_se3.py``).

``make``, ``invert``, ``compose``, ``relative``, ``transform_points``, ``chain`` and ``skew`` are
numpy matrix algebra.
"""

from __future__ import annotations

import logging

import numpy as np
from gtsam import Pose3, Rot3
from scipy.spatial.transform import Rotation

logger = logging.getLogger(__name__)


def _check_trailing(a: np.ndarray, shape: tuple[int, ...], name: str) -> None:
    if a.shape[-len(shape) :] != shape:
        raise ValueError(f"{name} must have shape (..., {', '.join(map(str, shape))}), got {a.shape}")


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
    """Rodrigues: axis-angle (..., 3) -> rotation (..., 3, 3) (scipy ``Rotation.from_rotvec``)."""
    w = np.asarray(w, dtype=np.float64)
    _check_trailing(w, (3,), "axis-angle")
    if w.ndim == 1:
        return Rotation.from_rotvec(w).as_matrix()
    # flattened to one batch dimension: Rotation holds N-d stacks only from scipy 1.17
    return Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(w.shape[:-1] + (3, 3))


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation (..., 3, 3) -> axis-angle (..., 3) of angle in [0, pi] (scipy ``Rotation.as_rotvec``).

    A matrix that is not exactly orthonormal is first projected onto the nearest rotation
    (scipy's SVD step); a non-finite matrix gives NaN; one with determinant <= 0 (a reflection,
    no rotation at all) raises ``ValueError``.
    """
    R = np.asarray(R, dtype=np.float64)
    _check_trailing(R, (3, 3), "rotation")
    if R.ndim == 2 and np.isfinite(R).all():
        return Rotation.from_matrix(R).as_rotvec()
    flat = R.reshape(-1, 3, 3)
    finite = np.isfinite(flat).all(axis=(1, 2))
    out = np.full((len(flat), 3), np.nan)
    if finite.any():
        out[finite] = Rotation.from_matrix(flat[finite]).as_rotvec()
    return out.reshape(R.shape[:-2] + (3,))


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
    _check_trailing(vec, (6,), "pose vector")
    return make(so3_exp(vec[..., 3:]), vec[..., :3])


def mat_to_vec(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> pose vector ``[tx ty tz rx ry rz]`` (rotation as in :func:`so3_log`)."""
    T = np.asarray(T, dtype=np.float64)
    _check_trailing(T, (4, 4), "pose")
    return np.concatenate([T[..., :3, 3], so3_log(T[..., :3, :3])], -1)


def exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) exponential of the twist ``[v, w]`` (..., 6) -> (..., 4, 4) (gtsam ``Pose3.Expmap``).

    A batch is a Python loop over gtsam (a few microseconds per pose): much faster than numpy
    on one pose, a few times slower on thousands (``tools/bench_se3.py``); lvo calls it per pose.
    """
    xi = np.asarray(xi, dtype=np.float64)
    _check_trailing(xi, (6,), "twist")
    flat = twist_to_gtsam(xi).reshape(-1, 6)
    out = np.empty((len(flat), 4, 4))
    for k, x in enumerate(flat):
        out[k] = Pose3.Expmap(x).matrix()
    return out.reshape(xi.shape[:-1] + (4, 4))


def log(T: np.ndarray) -> np.ndarray:
    """SE(3) logarithm (..., 4, 4) -> twist ``[v, w]`` (..., 6) (gtsam ``Pose3.Logmap``).

    Within about 1e-2 rad of a half turn gtsam's ``v`` is correct to about 3e-8 relative to |v|
    (1e-15 elsewhere); scipy's ``RigidTransform.as_exp_coords`` is exact there but
    about 15x slower on one pose.
    """
    T = np.asarray(T, dtype=np.float64)
    _check_trailing(T, (4, 4), "pose")
    flat = T.reshape(-1, 4, 4)
    out = np.empty((len(flat), 6))
    for k, M in enumerate(flat):
        out[k] = Pose3.Logmap(Pose3(M))
    return twist_from_gtsam(out).reshape(T.shape[:-2] + (6,))


def twist_to_gtsam(xi: np.ndarray) -> np.ndarray:
    """Our twist ``[v, w]`` -> gtsam's tangent ``[w, v]`` (rotation first)."""
    xi = np.asarray(xi, dtype=np.float64)
    return np.concatenate([xi[..., 3:], xi[..., :3]], -1)


def twist_from_gtsam(xi_gtsam: np.ndarray) -> np.ndarray:
    """gtsam's tangent ``[w, v]`` -> our twist ``[v, w]``."""
    xi_gtsam = np.asarray(xi_gtsam, dtype=np.float64)
    return np.concatenate([xi_gtsam[..., 3:], xi_gtsam[..., :3]], -1)


def rotation_angle(T_or_R: np.ndarray) -> np.ndarray:
    """Rotation angle in radians of (..., 4, 4) or (..., 3, 3), from ``cos = (trace R - 1) / 2``.

    Kept in numpy: the tracker and the pipeline call it once or twice per frame on one matrix,
    where scipy's ``Rotation.from_matrix(R).magnitude()`` is about 10x slower
    (``tools/bench_se3.py``).  The arccos is ill-conditioned at the ends of its range: within
    about 1e-7 rad of 0 or pi the result is correct to about 3e-8 rad only.
    """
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
    """Nearest rotation (Frobenius norm, SVD) to (..., 3, 3): gtsam ``Rot3.ClosestTo``.

    A matrix of negative determinant maps to the nearest proper rotation (the SVD's smallest
    direction flipped); a non-finite matrix gives NaN.  (scipy's ``Rotation.from_matrix`` does
    the same projection for positive determinants but refuses the others.)
    """
    R = np.asarray(R, dtype=np.float64)
    _check_trailing(R, (3, 3), "matrix")
    flat = R.reshape(-1, 3, 3)
    out = np.full(flat.shape, np.nan)
    for k, M in enumerate(flat):
        if np.isfinite(M).all():
            out[k] = Rot3.ClosestTo(M).matrix()
    return out.reshape(R.shape)


def interpolate(known_t: np.ndarray, known_T: np.ndarray, query_t: np.ndarray) -> np.ndarray:
    """Poses at ``query_t`` from poses ``known_T`` (K, 4, 4) at sorted times ``known_t`` (K,).

    Between two known poses A, B the relative motion is interpolated on SE(3), a constant twist
    (screw motion): ``A @ exp(a log(A^-1 B))``, with gtsam's ``Pose3`` maps.  Its rotation part is
    the spherical linear interpolation of the two rotations (scipy's ``Slerp``); its translation
    follows the screw, not the straight line between the two positions.  Outside the known
    range the nearest known pose is held; a query at a known time returns that pose.
    """
    known_t = np.asarray(known_t, dtype=np.float64)
    known_T = np.asarray(known_T, dtype=np.float64)
    query_t = np.asarray(query_t, dtype=np.float64)
    if len(known_t) == 0:
        raise ValueError("no known poses to interpolate from")
    out = np.empty((len(query_t), 4, 4))
    idx = np.searchsorted(known_t, query_t, side="right") - 1
    segments: dict[int, tuple[Pose3, np.ndarray]] = {}  # i -> (Pose3(A), Logmap(A^-1 B))
    for q, (t, i) in enumerate(zip(query_t, idx)):
        if i < 0:
            out[q] = known_T[0]
        elif i >= len(known_t) - 1:
            out[q] = known_T[-1]
        elif t == known_t[i]:
            out[q] = known_T[i]
        else:
            if i not in segments:
                A = Pose3(known_T[i])
                segments[i] = (A, Pose3.Logmap(A.between(Pose3(known_T[i + 1]))))
            A, xi = segments[i]
            a = (t - known_t[i]) / (known_t[i + 1] - known_t[i])
            out[q] = A.compose(Pose3.Expmap(a * xi)).matrix()
    return out
