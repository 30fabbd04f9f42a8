"""Two-view and PnP geometry for the front end (OpenCV, numpy).

Conventions: ``T_a_b`` (4x4) is T_a->b, frame b expressed in frame a (``p_a = T_a_b p_b``).
OpenCV's two-view functions return ``(R, t)`` with ``x_b = R x_a + t``, i.e. T_b->a; its PnP
returns camera_T_world.  Everything here converts at once and hands back our convention.
Pixels ``uv`` are (column, row); ``K`` is 3x3 at the pixels' resolution.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares  # at import: not a 0.1-0.3 s stall at a run's first initialization

from ..geometry import se3

logger = logging.getLogger(__name__)


def _cv_reason(exc: Exception) -> str:
    """The last line of an OpenCV error (the failed assertion), for a debug line."""
    lines = str(exc).strip().splitlines()
    return lines[-1] if lines else type(exc).__name__


def _rt_to_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


def _opencv_rt(T_w_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A camera pose T_w_c -> OpenCV's (rvec, tvec) of camera_T_world."""
    T_c_w = se3.invert(np.asarray(T_w_c, np.float64))
    rvec, _ = cv2.Rodrigues(T_c_w[:3, :3])
    return rvec, T_c_w[:3, 3].reshape(3, 1).copy()


def _pose_from_opencv(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """OpenCV's (rvec, tvec) of camera_T_world -> the camera pose T_w_c."""
    R, _ = cv2.Rodrigues(rvec)
    return se3.invert(_rt_to_T(R, tvec))


def finite_pose(T: np.ndarray | None) -> bool:
    """True for a 4x4 rigid transform with finite entries and a rotation block."""
    if T is None:
        return False
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    # np.allclose(R R^T, I, atol=1e-6) written out (it costs ~0.1 ms, called several times a frame)
    if not bool((np.abs(R @ R.T - _EYE3) <= _ORTHO_TOL).all()):
        return False
    return bool(np.linalg.det(R) > 0)


_EYE3 = np.eye(3)
_ORTHO_TOL = 1e-6 + 1e-5 * _EYE3  # allclose's atol + rtol * |I|


def ransac_order(n: int, rng: np.random.Generator | None) -> np.ndarray | None:
    """The order in which ``n`` correspondences are handed to an OpenCV RANSAC, or None (as given).

    OpenCV's RANSAC draws its samples from a generator re-seeded identically on every call, so a
    run is deterministic; handing the same correspondences in a seeded random order draws other
    samples: the run-to-run spread of a RANSAC-based system, made reproducible by the seed
    (``FrontendConfig.ransac_seed``)."""
    return None if rng is None else rng.permutation(n)


def essential_ransac(
    uv_a: np.ndarray,
    uv_b: np.ndarray,
    K: np.ndarray,
    threshold_px: float = 1.5,
    prob: float = 0.999,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray | None, np.ndarray]:
    """Essential matrix with RANSAC (cv2.findEssentialMat); ``rng``: see :func:`ransac_order`.

    Returns:
        (E 3x3 or None, inlier mask (N,) bool).
    """
    n = len(uv_a)
    if n < 8:
        return None, np.zeros(n, bool)
    order = ransac_order(n, rng)
    if order is not None:
        E, mask = essential_ransac(uv_a[order], uv_b[order], K, threshold_px, prob)
        out = np.zeros(n, bool)
        out[order] = mask
        return E, out
    try:  # degenerate input (e.g. identical images: zero motion) can make OpenCV's solver assert
        E, mask = cv2.findEssentialMat(
            uv_a.astype(np.float64),
            uv_b.astype(np.float64),
            K,
            method=cv2.RANSAC,
            prob=prob,
            threshold=float(threshold_px),
        )
    except cv2.error as exc:
        logger.debug("essential_ransac: OpenCV refused %d matches: %s", n, _cv_reason(exc))
        return None, np.zeros(n, bool)
    if E is None or mask is None:
        return None, np.zeros(n, bool)
    if E.shape != (3, 3):  # several solutions stacked: keep the first
        E = E[:3]
    if not np.all(np.isfinite(E)):
        return None, np.zeros(n, bool)
    return E, mask.ravel().astype(bool)


def recover_pose(
    E: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray, mask: np.ndarray
) -> np.ndarray | None:
    """Decompose E with the cheirality test (cv2.recoverPose) -> T_a->b with unit translation."""
    if mask.sum() < 5:
        return None
    try:
        _, R, t, _ = cv2.recoverPose(
            E, uv_a.astype(np.float64), uv_b.astype(np.float64), K, mask=mask.astype(np.uint8).reshape(-1, 1).copy()
        )
    except cv2.error as exc:
        logger.debug("recover_pose: OpenCV failed: %s", _cv_reason(exc))
        return None
    T_b_a = _rt_to_T(R, t)
    if not finite_pose(T_b_a):
        return None
    T = se3.invert(T_b_a)
    nrm = np.linalg.norm(T[:3, 3])
    if nrm < 1e-12:
        return None
    T[:3, 3] /= nrm
    return T


def _sampson(F: np.ndarray, ha: np.ndarray, hb: np.ndarray, dF: np.ndarray | None = None):
    """Sampson distances of homogeneous pixel pairs (N, 3) under F; with ``dF`` (k, 3, 3), also their
    derivatives (N, k) along each of the k directions of F."""
    Fa = ha @ F.T
    Fb = hb @ F
    num = np.sum(hb * Fa, 1)
    den = np.maximum(np.sqrt(Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Fb[:, 0] ** 2 + Fb[:, 1] ** 2), 1e-12)
    r = num / den
    if dF is None:
        return r, None
    dFa = ha @ dF.transpose(0, 2, 1)  # (k, N, 3): dF @ ha
    dFb = hb @ dF  # dF^T @ hb
    dnum = np.sum(hb * dFa, 2)
    dden = (Fa[:, 0] * dFa[..., 0] + Fa[:, 1] * dFa[..., 1] + Fb[:, 0] * dFb[..., 0] + Fb[:, 1] * dFb[..., 1]) / den
    return r, (dnum / den - num * dden / den**2).T


def _homogeneous(uv: np.ndarray) -> np.ndarray:
    return np.hstack([uv, np.ones((len(uv), 1))])


def sampson_errors(T_a_b: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Sampson distances (pixels, signed) of matches under the relative pose T_a->b."""
    T_b_a = se3.invert(np.asarray(T_a_b, np.float64))
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ se3.skew(T_b_a[:3, 3]) @ T_b_a[:3, :3] @ Kinv
    return _sampson(F, _homogeneous(uv_a), _homogeneous(uv_b))[0]


def _so3_right_jacobian(w: np.ndarray) -> np.ndarray:
    """J_r(w): exp(w + d) = exp(w) exp(J_r(w) d) to first order."""
    theta = float(np.linalg.norm(w))
    W = se3.skew(w)
    if theta < 1e-8:
        return np.eye(3) - 0.5 * W
    return np.eye(3) - (1 - np.cos(theta)) / theta**2 * W + (theta - np.sin(theta)) / theta**3 * (W @ W)


def refine_relative_pose(
    T_a_b: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray, loss_scale_px: float = 1.0
) -> np.ndarray:
    """Refine a unit-translation relative pose T_a->b on inlier matches: robust (Huber)
    least squares of the Sampson distances over the 5 degrees of freedom (rotation and
    translation direction; OpenCV's RANSAC does no local optimization), with their exact
    Jacobian.  Returns the input if the refinement fails or does not lower the cost."""
    T0 = np.asarray(T_a_b, np.float64)
    if len(uv_a) < 8:
        return T0
    t0 = T0[:3, 3] / np.linalg.norm(T0[:3, 3])
    # tangent basis of the unit sphere at t0
    e = np.eye(3)[np.argmin(np.abs(t0))]
    b1 = np.cross(t0, e)
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(t0, b1)
    Kinv = np.linalg.inv(K)
    ha, hb = _homogeneous(np.asarray(uv_a, np.float64)), _homogeneous(np.asarray(uv_b, np.float64))

    def parts(x):
        """The rotation and the unnormalized translation direction at ``x``."""
        return T0[:3, :3] @ se3.so3_exp(x[:3]), t0 + x[3] * b1 + x[4] * b2

    def pose(x):
        T = np.eye(4)
        R, u = parts(x)
        T[:3, :3] = R
        T[:3, 3] = u / np.linalg.norm(u)
        return T

    def sampson(x, derivatives: bool):
        # T_b->a = inv(T_a->b) = (R^T, -R^T t), so E = [-R^T t]x R^T = -R^T [t]x
        R, u = parts(x)
        nu = np.linalg.norm(u)
        t = u / nu
        Tx = se3.skew(t)
        F = -Kinv.T @ R.T @ Tx @ Kinv
        if not derivatives:
            return _sampson(F, ha, hb)[0]
        dE = np.empty((5, 3, 3))
        # rotation: dR = R [J_r e_k]x, so dE = [a_k]x R^T [t]x
        A = se3.skew(_so3_right_jacobian(x[:3]).T)  # rows of J_r^T: the columns a_k of J_r
        dE[:3] = A @ (R.T @ Tx)
        # translation direction: dt = (I - t t^T) b_j / |u|, dE = -R^T [dt]x
        P = (np.eye(3) - np.outer(t, t)) / nu
        dE[3:] = -R.T @ se3.skew(np.stack([P @ b1, P @ b2]))
        return _sampson(F, ha, hb, Kinv.T @ dE @ Kinv)[1]

    def fun(x):
        return sampson(x, False)

    def jac(x):
        return sampson(x, True)

    try:
        sol = least_squares(fun, np.zeros(5), jac=jac, loss="huber", f_scale=loss_scale_px, max_nfev=100)
    except (ValueError, np.linalg.LinAlgError) as exc:
        logger.debug("refine_relative_pose: least squares failed (%s), the pose is kept", exc)
        return T0
    T = pose(sol.x)
    if not finite_pose(T) or sol.cost > 0.5 * np.sum(_huber(fun(np.zeros(5)), loss_scale_px)):
        return T0
    return T


def _huber(r: np.ndarray, s: float) -> np.ndarray:
    z = (r / s) ** 2
    return s * s * np.where(z <= 1, z, 2 * np.sqrt(z) - 1)


@dataclass
class Triangulation:
    """Points triangulated from two views, in frame a, with their quality.

    Attributes:
        points_a: (N, 3) points in frame a.
        depth_a, depth_b: (N,) z in each camera.
        err_a, err_b: (N,) reprojection errors in pixels.
        parallax_deg: (N,) angle between the two viewing rays, degrees.
    """

    points_a: np.ndarray
    depth_a: np.ndarray
    depth_b: np.ndarray
    err_a: np.ndarray
    err_b: np.ndarray
    parallax_deg: np.ndarray

    def good(self, max_err_px: float, min_parallax_deg: float = 0.0) -> np.ndarray:
        """Mask of points in front of both cameras, reprojecting within ``max_err_px`` in both
        views, with at least ``min_parallax_deg`` parallax; never true for non-finite points."""
        fin = np.all(np.isfinite(self.points_a), axis=1)
        with np.errstate(invalid="ignore"):
            return (
                fin
                & (self.depth_a > 0)
                & (self.depth_b > 0)
                & (self.err_a < max_err_px)
                & (self.err_b < max_err_px)
                & (self.parallax_deg >= min_parallax_deg)
            )


def triangulate(uv_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray, T_a_b: np.ndarray) -> Triangulation:
    """Linear triangulation (cv2.triangulatePoints) of matched pixels seen from a and b."""
    uv_a = np.asarray(uv_a, np.float64).reshape(-1, 2)
    uv_b = np.asarray(uv_b, np.float64).reshape(-1, 2)
    n = len(uv_a)
    if n == 0:
        z = np.zeros(0)
        return Triangulation(np.zeros((0, 3)), z, z, z, z, z)
    T_b_a = se3.invert(np.asarray(T_a_b, np.float64))
    P_a = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P_b = K @ T_b_a[:3, :4]
    X = cv2.triangulatePoints(P_a, P_b, uv_a.T.copy(), uv_b.T.copy())
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = (X[:3] / X[3]).T
    pts = np.where(np.isfinite(pts), pts, np.nan)
    pb = pts @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    err_a = _reproj_err(pts, uv_a, K)
    err_b = _reproj_err(pb, uv_b, K)
    c_b = T_a_b[:3, 3]
    ra = pts
    rb = pts - c_b
    with np.errstate(divide="ignore", invalid="ignore"):
        cosang = np.sum(ra * rb, 1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1))
    par = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    par = np.where(np.isfinite(par), par, 0.0)
    return Triangulation(pts, pts[:, 2], pb[:, 2], err_a, err_b, par)


def _reproj_err(points_cam: np.ndarray, uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel error of the viewing ray through the point (sign of z ignored: a far point with
    tiny parallax may triangulate behind the cameras; cheirality is tested separately)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        z = points_cam[:, 2]
        u = K[0, 0] * points_cam[:, 0] / z + K[0, 2]
        v = K[1, 1] * points_cam[:, 1] / z + K[1, 2]
        e = np.hypot(u - uv[:, 0], v - uv[:, 1])
    return np.where(np.isfinite(e), e, np.inf)


def project_world(points_w: np.ndarray, T_w_c: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) seen from camera pose T_w_c -> pixels (N, 2) and depth z (N,);
    points behind the camera get NaN pixels."""
    T_c_w = se3.invert(np.asarray(T_w_c, np.float64))
    pc = points_w @ T_c_w[:3, :3].T + T_c_w[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = np.where(z > 1e-6, z, np.nan)
        uv = np.stack([K[0, 0] * pc[:, 0] / zs + K[0, 2], K[1, 1] * pc[:, 1] / zs + K[1, 2]], 1)
    return uv, z


def reprojection_errors(points_w: np.ndarray, uv: np.ndarray, T_w_c: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel distance between observed ``uv`` and the projection of ``points_w`` (inf behind)."""
    p, _ = project_world(points_w, T_w_c, K)
    e = np.hypot(p[:, 0] - uv[:, 0], p[:, 1] - uv[:, 1])
    return np.where(np.isfinite(e), e, np.inf)


def pnp_ransac(
    points_w: np.ndarray,
    uv: np.ndarray,
    K: np.ndarray,
    threshold_px: float = 2.5,
    iterations: int = 300,
    T_w_guess: np.ndarray | None = None,
    min_inliers: int = 6,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray | None, np.ndarray]:
    """Camera pose from 3-D-2-D matches: cv2.solvePnPRansac with AP3P hypotheses, then
    Levenberg-Marquardt refinement on the inliers (cv2.solvePnPRefineLM) and a final inlier test.
    Where the refined pose has lost most of RANSAC's consensus set (explains under half of it), the
    set is solved again with SQPnP and the pose that explains more is kept.

    Args:
        points_w: (N, 3) world points; uv: (N, 2) their pixels in the camera.
        T_w_guess: optional pose T_w_c, passed to OpenCV as the extrinsic guess; OpenCV uses it
            only with SOLVEPNP_ITERATIVE, so with AP3P it does not change the result (the guess
            matters upstream, where it steers the guided matching).
        rng: the order of the matches handed to RANSAC (:func:`ransac_order`).
    Returns:
        (T_w_c 4x4 or None, inlier mask (N,) bool).  OpenCV's camera_T_world is inverted here.
    """
    n = len(points_w)
    none = (None, np.zeros(n, bool))
    if n < max(6, min_inliers):
        return none
    obj = np.ascontiguousarray(points_w, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(uv, np.float64).reshape(-1, 1, 2)
    if not (np.all(np.isfinite(obj)) and np.all(np.isfinite(img))):
        return none
    # AP3P hypotheses (half the time of EPnP's here); the LM refinements below polish the pose
    kw: dict[str, Any] = dict(
        iterationsCount=int(iterations),
        reprojectionError=float(threshold_px),
        confidence=0.999,
        flags=cv2.SOLVEPNP_AP3P,
    )
    order = ransac_order(n, rng)
    o_obj, o_img = (obj, img) if order is None else (obj[order], img[order])
    try:
        if T_w_guess is not None and finite_pose(T_w_guess):
            rvec0, tvec0 = _opencv_rt(T_w_guess)
            ok, rvec, tvec, inl = cv2.solvePnPRansac(o_obj, o_img, K, None, rvec0, tvec0, True, **kw)
        else:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(o_obj, o_img, K, None, **kw)
    except cv2.error as exc:
        logger.debug("pnp_ransac: OpenCV failed on %d matches: %s", n, _cv_reason(exc))
        return none
    if not ok or inl is None or len(inl) < min_inliers:
        return none
    inl = inl.ravel() if order is None else np.sort(order[inl.ravel()])
    T_w_c, mask, rvec, tvec = _refined_on(obj, img, points_w, uv, K, inl, rvec, tvec, threshold_px)
    if T_w_c is None or 2 * mask.sum() < len(inl):
        # OpenCV's pose is its final fit (EPnP) to the consensus set, not the hypothesis that found
        # it, and that fit can lose most of the set (on TUM fr1/rpy 14 of 365 calls explained under
        # half their own set; the median call explains 1.02-1.04 of it): the set solved again with
        # SQPnP, the pose explaining more kept
        try:
            ok2, rvec2, tvec2 = cv2.solvePnP(obj[inl], img[inl], K, None, flags=cv2.SOLVEPNP_SQPNP)
        except cv2.error as exc:
            logger.debug("pnp_ransac: SQPnP on the consensus set failed: %s", _cv_reason(exc))
            ok2 = False
        if ok2:
            T2, mask2, rvec2, tvec2 = _refined_on(obj, img, points_w, uv, K, inl, rvec2, tvec2, threshold_px)
            if T2 is not None and (T_w_c is None or mask2.sum() > mask.sum()):
                T_w_c, mask, rvec, tvec = T2, mask2, rvec2, tvec2
    if T_w_c is None or mask.sum() < min_inliers:
        return none
    if mask.sum() >= 6:  # second refinement on the final inlier set
        T2, m2, _, _ = _refined_on(obj, img, points_w, uv, K, mask, rvec, tvec, threshold_px)
        if T2 is not None and m2.sum() >= mask.sum():
            T_w_c, mask = T2, m2
    return T_w_c, mask


def _refined_on(obj, img, points_w, uv, K, rows, rvec, tvec, threshold_px: float):
    """A pose ``(rvec, tvec)`` (OpenCV's camera_T_world) Levenberg-Marquardt refined on the matches
    ``rows``: ``(T_w_c or None when not finite, inlier mask at threshold_px over all matches, the
    refined rvec, tvec)``."""
    try:
        rvec, tvec = cv2.solvePnPRefineLM(obj[rows], img[rows], K, None, rvec.copy(), tvec.copy())
    except cv2.error as exc:
        logger.debug("pnp_ransac: LM refinement failed, the pose is kept unrefined: %s", _cv_reason(exc))
    T_w_c = _pose_from_opencv(rvec, tvec)
    if not finite_pose(T_w_c):
        return None, np.zeros(len(points_w), bool), rvec, tvec
    return T_w_c, reprojection_errors(points_w, uv, T_w_c, K) < threshold_px, rvec, tvec


def pnp_refine(
    points_w: np.ndarray,
    uv: np.ndarray,
    K: np.ndarray,
    T_w_guess: np.ndarray,
    threshold_px: float = 2.5,
    min_inliers: int = 6,
    schedule: tuple[float, ...] = (3.0, 2.0, 1.5, 1.0),
) -> tuple[np.ndarray | None, np.ndarray]:
    """Refine a nearly right pose on new matches without RANSAC: the matches within
    ``schedule[k] * threshold_px`` of their projection are the inliers of round k, on which the
    pose is Levenberg-Marquardt refined (cv2.solvePnPRefineLM); the shrinking gate lets a pose a
    few pixels off reach the matches it first misses.  For the second pass of tracking, where
    the first pass's RANSAC pose already explains most matches.

    Returns:
        (T_w_c or None, inlier mask (N,) bool at ``threshold_px``): None when fewer than
        ``min_inliers`` agree.
    """
    n = len(points_w)
    none = (None, np.zeros(n, bool))
    if n < max(6, min_inliers) or not finite_pose(T_w_guess):
        return none
    obj = np.ascontiguousarray(points_w, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(uv, np.float64).reshape(-1, 1, 2)
    T_w_c = np.asarray(T_w_guess, np.float64)
    for gate in schedule:
        mask = reprojection_errors(points_w, uv, T_w_c, K) < gate * threshold_px
        if mask.sum() < 6:
            return none
        try:
            rvec, tvec = cv2.solvePnPRefineLM(obj[mask], img[mask], K, None, *_opencv_rt(T_w_c))
        except cv2.error as exc:
            logger.debug("pnp_refine: LM failed at gate %s: %s", gate, _cv_reason(exc))
            return none
        T_w_c = _pose_from_opencv(rvec, tvec)
        if not finite_pose(T_w_c):
            return none
    mask = reprojection_errors(points_w, uv, T_w_c, K) < threshold_px
    if mask.sum() < min_inliers:
        return none
    return T_w_c, mask
