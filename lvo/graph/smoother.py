"""The keyframe pose graph: network between factors, reprojection factors, depth priors; iSAM2 + LM.

The graph is built in plain sight, gtsam style: keyframe ``id`` is the variable ``X(id)``
(a ``Pose3``, ``T_w_id``: camera -> world), landmark ``id`` is ``L(id)`` (a ``Point3`` in the
world), the optional per-sequence depth scale is ``S(0)`` (a double).  Measurements of
relative poses are ``T_i->j = T_w_i^-1 T_w_j``, the measurement of ``BetweenFactorPose3(X(i),
X(j))``.  Sigmas are 6-vectors in gtsam order ``[rot]*3 + [trans]*3`` (rad, m).

What goes in
    ``add_node`` (a keyframe and its initial ``T_w`` guess; the first node gets a prior, which
    with the between factors fixes the 7-DoF monocular gauge), ``add_between`` (one relative
    pose), ``add_window`` (one pose-network window: its n-1 adjacent AND all composed
    non-adjacent pairs, so overlapping windows constrain each relative pose several times),
    ``add_landmark`` / ``add_projection`` (``GenericProjectionFactorCal3_S2``) / ``add_depth_prior``
    (:mod:`lvo.graph.factors`), ``add_prior``, ``add_scale_variable``.

Noise
    Network between factors get ``GraphConfig`` sigmas growing with the number of composed steps
    (``sigma_growth``) or, with ``between_noise="spread"``, the spread of all estimates of the
    same pair (:func:`lvo.graph.noise.sigmas_from_spread`); a robust kernel by name (Cauchy by
    default).  Every factor also carries a sigma multiplier the pipeline can change at any time
    (:meth:`KeyframeGraph.set_sigma_scale`), e.g. to weight network priors by how well they agree
    with the feature geometry; a committed factor is then swapped in iSAM2 (removed and re-added).

Faults
    Everything is validated in Python BEFORE gtsam sees it, because gtsam keeps the factors of an
    update that raised: measurements, initial values and sigmas must be finite; rotations are
    orthonormal (small drift is re-orthonormalized, garbage rejected); every key must have been
    added; a landmark must be in front of the cameras that observe it.  A rejected factor is
    counted by reason (``stats()["rejected"]``) and its ``add_*`` returns None.  Variables enter
    iSAM2 only once they are determined (a prior, a between factor to a determined pose, >= 3
    projections to determined landmarks; a landmark needs 2 projections, or a projection and a
    depth prior); until then they and their factors wait in a buffer (the monocular first update
    must be fully determined).  If an update raises anyway (or yields a non-finite estimate),
    iSAM2 is rebuilt from the validated factors kept in Python, the failed batch is dropped and
    counted, and the graph stays usable.  No NaN ever reaches gtsam.

Solvers
    ``update()``: one iSAM2 step (QR factorization: Cholesky fails with an indeterminate system
    around 3,000 poses), returning the newest node's pose cheaply (``calculateEstimatePose3``).
    ``optimize_batch()``: Levenberg-Marquardt with ``MULTIFRONTAL_QR`` over all committed factors,
    started from the iSAM2 estimate; returns all node poses ``(N, 4, 4)`` in id order.
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import gtsam
from gtsam import Pose3
from gtsam.symbol_shorthand import L, S, X

from lvo.errors import InputError
from lvo.geometry import se3
from lvo.graph.factors import depth_prior_factor, depth_sigma
from lvo.graph.noise import between_sigmas, make_robust, sigmas_from_spread
from lvo.graph.window import window_pairs

__all__ = ["GraphConfig", "KeyframeGraph", "clean_pose"]

SCALE_KEY = S(0)


@dataclass
class GraphConfig:
    """Settings of the keyframe graph (all units SI; see the module docstring)."""

    rot_sigma: float = 0.01            # rad, one adjacent network prediction
    trans_sigma: float = 0.05          # m, one adjacent network prediction
    sigma_growth: str = "sqrt"         # composed over k steps: "sqrt" (x sqrt k), "linear" (x k), "none"
    between_noise: str = "config"      # "config" or "spread" (spread of overlapping estimates of a pair)
    spread_floor_rot: float = 2e-3     # rad, lower bound of spread sigmas
    spread_floor_trans: float = 2e-2   # m
    kernel: str = "cauchy"             # between factors: cauchy, huber, tukey, gemanmcclure, none
    kernel_param: float | None = None  # None: lvo.graph.noise.DEFAULT_KERNEL_PARAMS
    prior_rot_sigma: float = 1e-4      # rad, prior on the first node
    prior_trans_sigma: float = 1e-4    # m
    pixel_sigma: float = 1.0           # px, reprojection factors
    projection_kernel: str = "huber"
    projection_kernel_param: float | None = None
    depth_sigma_a: float = 0.05        # m, depth prior sigma = a + b d^2
    depth_sigma_b: float = 0.01        # 1/m
    depth_kernel: str = "huber"
    depth_kernel_param: float | None = None
    scale_prior_sigma: float = 0.1     # prior sigma on the scale variable S(0) when one is added
    relinearize_threshold: float = 0.1
    relinearize_skip: int = 10
    factorization: str = "QR"          # iSAM2: "QR" (robust on long chains) or "CHOLESKY"
    batch_max_iterations: int = 100
    batch_ordering: str = "COLAMD"     # LM ordering: COLAMD or METIS
    orthonormal_tol: float = 1e-6      # |R^T R - I| (Frobenius) above this: re-orthonormalize
    orthonormal_reject: float = 1e-2   # above this: reject as garbage
    min_pose_projections: int = 3      # projections to determined landmarks that determine a pose
    min_landmark_projections: int = 2  # projections that determine a landmark (without a depth prior)

    @classmethod
    def from_dict(cls, d: dict | None, path=None) -> "GraphConfig":
        """Build from a config mapping (e.g. the ``graph:`` section of a YAML); unknown keys -> InputError."""
        from lvo.config import from_dict  # unknown keys and wrong types, named with the file

        cfg = from_dict(cls, dict(d or {}), "<config>" if path is None else str(path), "graph.")
        cfg.validate(path)
        return cfg

    def validate(self, path=None) -> None:
        for name in ("rot_sigma", "trans_sigma", "spread_floor_rot", "spread_floor_trans", "prior_rot_sigma",
                     "prior_trans_sigma", "pixel_sigma", "depth_sigma_a", "scale_prior_sigma",
                     "relinearize_threshold", "orthonormal_tol", "orthonormal_reject"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"graph setting {name} must be a positive number, got {v!r}", path)
        if not (math.isfinite(self.depth_sigma_b) and self.depth_sigma_b >= 0):
            raise InputError(f"graph setting depth_sigma_b must be >= 0, got {self.depth_sigma_b!r}", path)
        if self.sigma_growth not in ("sqrt", "linear", "none"):
            raise InputError(f"graph setting sigma_growth must be sqrt, linear or none, got {self.sigma_growth!r}", path)
        if self.between_noise not in ("config", "spread"):
            raise InputError(f"graph setting between_noise must be config or spread, got {self.between_noise!r}", path)
        if str(self.factorization).upper() not in ("QR", "CHOLESKY"):
            raise InputError(f"graph setting factorization must be QR or CHOLESKY, got {self.factorization!r}", path)
        if str(self.batch_ordering).upper() not in ("COLAMD", "METIS"):
            raise InputError(f"graph setting batch_ordering must be COLAMD or METIS, got {self.batch_ordering!r}", path)
        for name in ("kernel", "projection_kernel", "depth_kernel"):
            try:
                make_robust(gtsam.noiseModel.Isotropic.Sigma(1, 1.0), getattr(self, name),
                            getattr(self, name + "_param"))
            except ValueError as exc:
                raise InputError(f"graph setting {name}: {exc}", path) from None
        for name in ("relinearize_skip", "batch_max_iterations", "min_pose_projections", "min_landmark_projections"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"graph setting {name} must be >= 1", path)


def clean_pose(T, tol: float = 1e-6, reject: float = 1e-2):
    """Validate a 4x4 rigid transform.  Returns ``(T_clean, status)``.

    ``status`` is "ok", "orthonormalized" (rotation drift in (tol, reject] re-projected onto
    SO(3) by SVD) or a rejection reason ("bad_shape", "non_finite", "not_rigid",
    "not_rotation"), in which case ``T_clean`` is None.
    """
    try:
        A = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        return None, "bad_shape"
    if A.shape != (4, 4):
        return None, "bad_shape"
    if not np.isfinite(A).all():
        return None, "non_finite"
    if abs(A[3, 0]) > 1e-6 or abs(A[3, 1]) > 1e-6 or abs(A[3, 2]) > 1e-6 or abs(A[3, 3] - 1.0) > 1e-6:
        return None, "not_rigid"
    R = A[:3, :3]
    D = R.T @ R
    D[0, 0] -= 1.0
    D[1, 1] -= 1.0
    D[2, 2] -= 1.0
    err = math.sqrt(float((D * D).sum()))
    det = (R[0, 0] * (R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1]) - R[0, 1] * (R[1, 0] * R[2, 2] - R[1, 2] * R[2, 0])
           + R[0, 2] * (R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0]))
    if err > reject or det <= 0:
        return None, "not_rotation"
    if err > tol:
        out = A.copy()
        out[:3, :3] = se3.orthonormalize(R)
        out[3] = [0.0, 0.0, 0.0, 1.0]
        return out, "orthonormalized"
    return A, "ok"


def _named_key(message: str) -> int | None:
    """The variable a gtsam IndeterminantLinearSystem message names ("Symbol: l1122"), if any."""
    import re

    m = re.search(r"Symbol: ([A-Za-z])(\d+)", message)
    return None if m is None else gtsam.symbol(m.group(1), int(m.group(2)))


@dataclass
class _Factor:
    handle: int
    kind: str                      # prior | between | projection | depth | custom
    keys: tuple
    data: dict
    sigmas: np.ndarray | None      # base sigmas (before the multiplier); None for custom
    sigma_scale: float = 1.0
    isam_index: int | None = None  # index in iSAM2's factor list when committed
    ever_committed: bool = False
    source: str = ""
    extra: dict = field(default_factory=dict)


class KeyframeGraph:
    """Keyframe pose graph with landmarks, solved incrementally by iSAM2 (see the module docstring).

    ``config``: :class:`GraphConfig` (or a mapping for :meth:`GraphConfig.from_dict`).
    ``calibration``: the camera for projection factors: an ``Intrinsics`` (lvo.geometry.camera),
    a 3x3 K, or a ``gtsam.Cal3_S2``; needed only for :meth:`add_projection`.
    """

    def __init__(self, config: GraphConfig | dict | None = None, calibration=None):
        if config is None:
            config = GraphConfig()
        elif isinstance(config, dict):
            config = GraphConfig.from_dict(config)
        config.validate()
        self.config = config
        self.calibration = None if calibration is None else self._to_cal(calibration)
        self._isam = self._new_isam()
        self._initial: dict[int, object] = {}        # gtsam key -> Pose3 / (3,) / float
        self._committed: set[int] = set()            # keys inside iSAM2
        self._nodes: dict[int, int] = {}             # node id -> key (insertion order)
        self._landmarks: dict[int, int] = {}         # landmark id -> key
        self._factors: dict[int, _Factor] = {}       # handle -> record (live factors)
        self._pending: dict[int, _Factor] = {}       # handle -> record waiting for iSAM2
        self._pairs: dict[tuple[int, int], list[int]] = {}   # (i, j) -> between handles
        self._var_factors: dict[int, set[int]] = {}  # key -> handles touching it
        self._remove: list[int] = []                 # iSAM2 indices to remove at the next update
        self._next_handle = 0
        self._newest: int | None = None              # key of the newest committed node
        self._newest_pose: np.ndarray | None = None
        self._batch: gtsam.Values | None = None
        self.rejected: Counter = Counter()
        self.orthonormalized = 0
        self.failed_updates = 0
        self.rebuilds = 0
        self.errors: list[str] = []
        self._kernels_ok: set = set()

    # ------------------------------------------------------------------ set-up helpers
    @staticmethod
    def _to_cal(c) -> gtsam.Cal3_S2:
        if isinstance(c, gtsam.Cal3_S2):
            return c
        if hasattr(c, "fx") and hasattr(c, "cy"):
            return gtsam.Cal3_S2(float(c.fx), float(c.fy), 0.0, float(c.cx), float(c.cy))
        K = np.asarray(c, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"calibration must be Intrinsics, a finite 3x3 K or Cal3_S2, got shape {K.shape}")
        return gtsam.Cal3_S2(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2])

    def _new_isam(self) -> gtsam.ISAM2:
        p = gtsam.ISAM2Params()
        p.setFactorization(str(self.config.factorization).upper())
        p.setRelinearizeThreshold(float(self.config.relinearize_threshold))
        p.relinearizeSkip = int(self.config.relinearize_skip)
        return gtsam.ISAM2(p)

    def _reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def _check_pose(self, T, reason_prefix: str):
        Tc, status = clean_pose(T, self.config.orthonormal_tol, self.config.orthonormal_reject)
        if Tc is None:
            self._reject(f"{reason_prefix}_{status}")
            return None
        if status == "orthonormalized":
            self.orthonormalized += 1
        return Tc

    def _check_sigmas(self, sigmas, n: int):
        s = np.asarray(sigmas, dtype=np.float64).ravel()
        if s.size == 1:
            s = np.full(n, float(s[0]))
        if s.shape != (n,) or not (np.isfinite(s).all() and (s > 0).all()):
            return None
        return s

    def _kernel_ok(self, kernel, param) -> bool:
        key = (kernel, param)
        if key not in self._kernels_ok:
            try:
                make_robust(gtsam.noiseModel.Isotropic.Sigma(1, 1.0), kernel, param)
            except (ValueError, TypeError):
                return False
            self._kernels_ok.add(key)
        return True

    def _add_record(self, kind: str, keys: tuple, data: dict, sigmas, source: str = "",
                    sigma_scale: float = 1.0) -> int:
        h = self._next_handle
        self._next_handle += 1
        rec = _Factor(h, kind, tuple(keys), data, sigmas, float(sigma_scale), source=source)
        self._factors[h] = rec
        self._pending[h] = rec
        for k in rec.keys:
            self._var_factors.setdefault(k, set()).add(h)
        return h

    # ------------------------------------------------------------------ variables
    def add_node(self, node_id: int, T_w, prior: bool | None = None) -> bool:
        """Add keyframe ``node_id`` (variable X(node_id)) with its initial guess ``T_w`` (4x4 T_w_id).

        ``prior``: put a prior (config prior sigmas) at the initial guess; by default only the
        first node gets one (the gauge).  Returns False, counting the reason, when ``T_w`` is
        not a valid rigid transform (the node is then not added).  A duplicate id is a ValueError.
        """
        node_id = int(node_id)
        if node_id < 0:
            raise ValueError(f"node ids must be >= 0, got {node_id}")
        if node_id in self._nodes:
            raise ValueError(f"node {node_id} already exists")
        Tc = self._check_pose(T_w, "node")
        if Tc is None:
            return False
        first = not self._nodes
        key = X(node_id)
        self._nodes[node_id] = key
        self._initial[key] = Pose3(Tc)
        if prior or (prior is None and first):
            self.add_prior(node_id, Tc)
        return True

    def add_landmark(self, landmark_id: int, p_w) -> bool:
        """Add landmark ``landmark_id`` (variable L(landmark_id)) at the initial world point ``p_w`` (3,)."""
        landmark_id = int(landmark_id)
        if landmark_id < 0:
            raise ValueError(f"landmark ids must be >= 0, got {landmark_id}")
        if landmark_id in self._landmarks:
            raise ValueError(f"landmark {landmark_id} already exists")
        p = np.asarray(p_w, dtype=np.float64).ravel()
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            self._reject("landmark_non_finite" if p.shape == (3,) else "landmark_bad_shape")
            return False
        key = L(landmark_id)
        self._landmarks[landmark_id] = key
        self._initial[key] = p.copy()
        return True

    def add_scale_variable(self, initial: float = 1.0, prior_sigma: float | None = None) -> bool:
        """Add the per-sequence depth scale S(0) (a double), with a prior at ``initial``.

        Depth priors added with ``scale=True`` then read ``z = s * d_net``.  ``prior_sigma``
        defaults to ``config.scale_prior_sigma``; a large sigma lets the geometry decide.
        """
        if SCALE_KEY in self._initial:
            raise ValueError("the scale variable already exists")
        s0 = float(initial)
        ps = self.config.scale_prior_sigma if prior_sigma is None else float(prior_sigma)
        if not (math.isfinite(s0) and s0 > 0 and math.isfinite(ps) and ps > 0):
            self._reject("scale_non_finite")
            return False
        self._initial[SCALE_KEY] = s0
        self._add_record("prior", (SCALE_KEY,), {"value": s0}, np.array([ps]), source="scale")
        return True

    # ------------------------------------------------------------------ factors
    def add_prior(self, node_id: int, T_w, sigmas=None) -> int | None:
        """A ``PriorFactorPose3`` on X(node_id) at ``T_w``; ``sigmas`` (6,) default: config prior sigmas."""
        key = self._nodes.get(int(node_id))
        if key is None:
            self._reject("unknown_key")
            return None
        Tc = self._check_pose(T_w, "prior")
        if Tc is None:
            return None
        if sigmas is None:
            sigmas = [self.config.prior_rot_sigma] * 3 + [self.config.prior_trans_sigma] * 3
        s = self._check_sigmas(sigmas, 6)
        if s is None:
            self._reject("bad_sigmas")
            return None
        return self._add_record("prior", (key,), {"T": Tc}, s, source="prior")

    def add_between(self, i: int, j: int, T_i_j, sigmas=None, *, steps: int = 1, sigma_scale: float = 1.0,
                    kernel: str | None = None, kernel_param: float | None = None,
                    source: str = "network", _clean: bool = False) -> int | None:
        """A ``BetweenFactorPose3(X(i), X(j), T_i->j)``; returns its handle, or None if rejected.

        ``T_i_j``: 4x4, frame j expressed in frame i.  ``sigmas``: (6,) ``[rot]*3 + [trans]*3``;
        default from the config for a pose composed of ``steps`` adjacent ones (or, with
        ``between_noise="spread"``, the spread of every estimate of the pair so far).
        ``sigma_scale``: multiplier of the sigmas (the pipeline's weighting hook, changeable
        later with :meth:`set_sigma_scale`).  ``kernel``: robust kernel name (default config).
        """
        ki, kj = self._nodes.get(int(i)), self._nodes.get(int(j))
        if ki is None or kj is None or ki == kj:
            self._reject("unknown_key" if ki is None or kj is None else "self_loop")
            return None
        Tc = T_i_j if _clean else self._check_pose(T_i_j, "between")
        if Tc is None:
            return None
        if not (math.isfinite(sigma_scale) and sigma_scale > 0):
            self._reject("bad_sigmas")
            return None
        cfg = self.config
        spread = sigmas is None and cfg.between_noise == "spread"
        if sigmas is None:
            sigmas = between_sigmas(int(steps), cfg.rot_sigma, cfg.trans_sigma, cfg.sigma_growth)
        s = self._check_sigmas(sigmas, 6)
        if s is None:
            self._reject("bad_sigmas")
            return None
        data = {"T": Tc, "kernel": cfg.kernel if kernel is None else kernel,
                "kernel_param": cfg.kernel_param if kernel is None else kernel_param, "steps": int(steps)}
        if not self._kernel_ok(data["kernel"], data["kernel_param"]):
            self._reject("bad_kernel")
            return None
        h = self._add_record("between", (ki, kj), data, s, source=source, sigma_scale=sigma_scale)
        self._factors[h].extra["spread"] = spread
        self._factors[h].extra["config_sigmas"] = s.copy()
        pair = (int(i), int(j))
        self._factors[h].extra["pair"] = pair
        self._pairs.setdefault(pair, []).append(h)
        if spread:
            self._refresh_spread(pair)
        return h

    def add_window(self, ids, adjacent, sigmas=None, *, sigma_scale: float = 1.0, translation_scale: float = 1.0,
                   pairs: str = "all", kernel: str | None = None, source: str = "network") -> list[int | None]:
        """One pose-network window over keyframes ``ids`` (n ids, in window order).

        ``adjacent``: ``(n-1, 4, 4)`` predictions ``T_ids[k]->ids[k+1]``.  Adds a between factor
        for every pair ``a < b`` of the window (``pairs="all"``: n-1 adjacent + the composed
        ``T_a->b = T_a->a+1 ... T_b-1->b``; ``"adjacent"``: only the n-1 predictions), with the
        config sigmas for ``b - a`` composed steps unless ``sigmas`` (6,) for one step is given
        (then grown the same way).  ``translation_scale`` multiplies the network translations
        (see :mod:`lvo.graph.scale`).  Returns the handles in the order a = 0.., b = a+1.., None
        where rejected (a garbage adjacent prediction rejects every pair composed through it).
        """
        ids = [int(k) for k in ids]
        n = len(ids)
        A = np.asarray(adjacent, dtype=np.float64) if np.ndim(adjacent) else None
        order = [(a, b) for a in range(n - 1) for b in range(a + 1, n) if pairs == "all" or b == a + 1]
        if pairs not in ("all", "adjacent"):
            raise ValueError(f"pairs must be 'all' or 'adjacent', got {pairs!r}")
        if n < 2 or A is None or A.shape != (n - 1, 4, 4):
            self.rejected["window_bad_shape"] += len(order)
            return [None] * len(order)
        if not (math.isfinite(translation_scale) and translation_scale > 0):
            self.rejected["window_bad_scale"] += len(order)
            return [None] * len(order)
        clean = []
        for T in A:
            Tc, status = clean_pose(T, self.config.orthonormal_tol, self.config.orthonormal_reject)
            if status == "orthonormalized":
                self.orthonormalized += 1
            clean.append(Tc)
        bad = [k for k, T in enumerate(clean) if T is None]
        good = [np.eye(4) if T is None else T for T in clean]
        composed = window_pairs(np.stack(good))
        base = None if sigmas is None else self._check_sigmas(sigmas, 6)
        if sigmas is not None and base is None:
            self.rejected["bad_sigmas"] += len(order)
            return [None] * len(order)
        cfg = self.config
        out: list[int | None] = []
        for a, b in order:
            if any(a <= k < b for k in bad):
                self._reject("between_" + clean_pose(A[next(k for k in bad if a <= k < b)])[1])
                out.append(None)
                continue
            T = composed[(a, b)]
            if translation_scale != 1.0:
                T[:3, 3] *= translation_scale
            s = None if base is None else base * between_sigmas(b - a, 1.0, 1.0, cfg.sigma_growth)
            # composed from validated rotations: re-checking each product is not needed
            out.append(self.add_between(ids[a], ids[b], T, s, steps=b - a, sigma_scale=sigma_scale,
                                        kernel=kernel, source=source, _clean=True))
        return out

    def add_projection(self, node_id: int, landmark_id: int, uv, pixel_sigma: float | None = None, *,
                       kernel: str | None = None) -> int | None:
        """A ``GenericProjectionFactorCal3_S2`` of landmark ``landmark_id`` seen at pixel ``uv`` (u, v)
        by keyframe ``node_id``; pixel sigma and kernel default to the config."""
        if self.calibration is None:
            raise ValueError("add_projection needs a calibration (KeyframeGraph(calibration=...))")
        kx, kl = self._nodes.get(int(node_id)), self._landmarks.get(int(landmark_id))
        if kx is None or kl is None:
            self._reject("unknown_key")
            return None
        z = np.asarray(uv, dtype=np.float64).ravel()
        if z.shape != (2,) or not np.all(np.isfinite(z)):
            self._reject("projection_non_finite")
            return None
        sigma = self.config.pixel_sigma if pixel_sigma is None else float(pixel_sigma)
        if not (math.isfinite(sigma) and sigma > 0):
            self._reject("bad_sigmas")
            return None
        # cheirality: rejected only when the point is behind the camera both for the caller's initial
        # guesses and for the current estimates (either may be stale or unconverged)
        if (self._initial[kx].transformTo(self._initial[kl])[2] <= 1e-6
                and self._current_pose(kx).transformTo(self._current_point(kl))[2] <= 1e-6):
            self._reject("behind_camera")
            return None
        kern = self.config.projection_kernel if kernel is None else kernel
        data = {"uv": z, "kernel": kern,
                "kernel_param": self.config.projection_kernel_param if kernel is None else None}
        return self._add_record("projection", (kx, kl), data, np.array([sigma, sigma]), source="geometry")

    def add_depth_prior(self, node_id: int, landmark_id: int, depth: float, sigma: float | None = None, *,
                        scale: bool = False, sigma_scale: float = 1.0) -> int | None:
        """The learned depth prior on (X(node_id), L(landmark_id)): ``z_cam - s * depth``
        (:mod:`lvo.graph.factors`), sigma default ``a + b depth^2`` from the config.
        ``scale=True`` uses the scale variable S(0) (:meth:`add_scale_variable`) as ``s``."""
        kx, kl = self._nodes.get(int(node_id)), self._landmarks.get(int(landmark_id))
        if kx is None or kl is None or (scale and SCALE_KEY not in self._initial):
            self._reject("unknown_key")
            return None
        d = float(depth) if np.ndim(depth) == 0 else float("nan")
        if not (math.isfinite(d) and d > 0):
            self._reject("depth_non_finite")
            return None
        sig = depth_sigma(d, self.config.depth_sigma_a, self.config.depth_sigma_b) if sigma is None else float(sigma)
        if not (math.isfinite(sig) and sig > 0):
            self._reject("bad_sigmas")
            return None
        if not (math.isfinite(sigma_scale) and sigma_scale > 0):
            self._reject("bad_sigmas")
            return None
        keys = (kx, kl, SCALE_KEY) if scale else (kx, kl)
        return self._add_record("depth", keys, {"depth": d}, np.array([sig]), source="network",
                                sigma_scale=sigma_scale)

    def add_custom_factor(self, factor: gtsam.NonlinearFactor, source: str = "custom") -> int | None:
        """Any other gtsam factor over variables already added (its noise is not re-weightable)."""
        keys = tuple(int(k) for k in factor.keys())
        if not keys or any(k not in self._initial for k in keys):
            self._reject("unknown_key")
            return None
        h = self._add_record("custom", keys, {"factor": factor}, None, source=source)
        return h

    # ------------------------------------------------------------------ weights
    def set_sigma_scale(self, handles, multiplier: float) -> int:
        """Set the sigma multiplier of factors (a handle or a list; None entries are skipped).

        ``multiplier > 1`` weakens a factor (its information drops by ``multiplier**2``).  A
        factor already in iSAM2 is swapped at the next :meth:`update`.  Returns how many changed.
        """
        m = float(multiplier)
        if not (math.isfinite(m) and m > 0):
            raise ValueError(f"sigma multiplier must be finite and > 0, got {multiplier!r}")
        if handles is None or np.ndim(handles) == 0:
            handles = [handles]
        n = 0
        for h in handles:
            rec = None if h is None else self._factors.get(int(h))
            if rec is None or rec.kind == "custom":
                continue
            if rec.sigma_scale != m:
                rec.sigma_scale = m
                self._requeue(rec)
                n += 1
        return n

    def sigma_scale(self, handle: int) -> float:
        return self._factors[int(handle)].sigma_scale

    def handles_for_pair(self, i: int, j: int) -> list[int]:
        """Handles of the between factors on (X(i), X(j))."""
        return list(self._pairs.get((int(i), int(j)), []))

    def pair_estimates(self, i: int, j: int) -> np.ndarray:
        """All measurements (m, 4, 4) of ``T_i->j`` added so far."""
        hs = self.handles_for_pair(i, j)
        return np.array([self._factors[h].data["T"] for h in hs]).reshape(-1, 4, 4)

    def _requeue(self, rec: _Factor) -> None:
        if rec.isam_index is not None:
            self._remove.append(rec.isam_index)
            rec.isam_index = None
            rec.ever_committed = True
        self._pending[rec.handle] = rec

    def _refresh_spread(self, pair) -> None:
        hs = [h for h in self._pairs[pair] if self._factors[h].extra.get("spread")]
        if not hs:
            return
        est = np.array([self._factors[h].data["T"] for h in hs])
        fallback = self._factors[hs[0]].extra["config_sigmas"]
        s = sigmas_from_spread(est, (self.config.spread_floor_rot, self.config.spread_floor_trans), fallback)
        for h in hs:
            rec = self._factors[h]
            if not np.allclose(rec.sigmas, s):
                rec.sigmas = s.copy()
                if rec.isam_index is not None:
                    self._requeue(rec)

    # ------------------------------------------------------------------ gtsam factors
    def _build(self, rec: _Factor) -> gtsam.NonlinearFactor:
        if rec.kind == "custom":
            return rec.data["factor"]
        s = rec.sigmas * rec.sigma_scale
        if rec.kind == "prior":
            if rec.keys[0] == SCALE_KEY:
                return gtsam.PriorFactorDouble(SCALE_KEY, rec.data["value"], gtsam.noiseModel.Isotropic.Sigma(1, s[0]))
            return gtsam.PriorFactorPose3(rec.keys[0], Pose3(rec.data["T"]), gtsam.noiseModel.Diagonal.Sigmas(s))
        if rec.kind == "between":
            noise = make_robust(gtsam.noiseModel.Diagonal.Sigmas(s), rec.data["kernel"], rec.data["kernel_param"])
            return gtsam.BetweenFactorPose3(rec.keys[0], rec.keys[1], Pose3(rec.data["T"]), noise)
        if rec.kind == "projection":
            noise = make_robust(gtsam.noiseModel.Isotropic.Sigma(2, s[0]), rec.data["kernel"], rec.data["kernel_param"])
            return gtsam.GenericProjectionFactorCal3_S2(rec.data["uv"], noise, rec.keys[0], rec.keys[1], self.calibration)
        if rec.kind == "depth":
            cfg = self.config
            return depth_prior_factor(rec.keys[0], rec.keys[1], rec.data["depth"], s[0], kernel=cfg.depth_kernel,
                                      kernel_param=cfg.depth_kernel_param,
                                      scale_key=rec.keys[2] if len(rec.keys) == 3 else None)
        raise AssertionError(rec.kind)

    def _current_pose(self, key: int) -> Pose3:
        if key in self._committed:
            P = self._isam.calculateEstimatePose3(key)
            if np.all(np.isfinite(P.matrix())):
                return P
        return self._initial[key]

    def _current_point(self, key: int) -> np.ndarray:
        if key in self._committed:
            p = self._isam.calculateEstimatePoint3(key)
            if np.all(np.isfinite(p)):
                return p
        return self._initial[key]

    # ------------------------------------------------------------------ determinacy
    def _is_pose(self, key: int) -> bool:
        return gtsam.Symbol(key).chr() == ord("x")

    def _ready(self) -> tuple[list[_Factor], list[int]]:
        """Pending factors whose variables are all determined, and the new variables they bring."""
        committed = self._committed
        new: set[int] = set()
        pend = list(self._pending.values())
        cand = {k for rec in pend for k in rec.keys if k not in committed}

        class _Det:  # committed | new without copying the (large) committed set
            def __contains__(self, k):
                return k in committed or k in new

        det = _Det()
        cfg = self.config
        changed = True
        while changed and cand:
            changed = False
            for v in list(cand):
                recs = [self._pending[h] for h in self._var_factors.get(v, ()) if h in self._pending]
                ok = False
                if v == SCALE_KEY:
                    ok = any(r.kind == "prior" for r in recs) or any(
                        r.kind == "depth" and r.keys[0] in det and r.keys[1] in det for r in recs)
                elif self._is_pose(v):
                    if any(r.kind == "prior" for r in recs):
                        ok = True
                    elif any(r.kind == "between" and (r.keys[1] if r.keys[0] == v else r.keys[0]) in det for r in recs):
                        ok = True
                    else:
                        ok = sum(r.kind == "projection" and r.keys[1] in det for r in recs) >= cfg.min_pose_projections
                else:   # landmark
                    proj = {r.keys[0] for r in recs if r.kind == "projection" and r.keys[0] in det}
                    dep = {r.keys[0] for r in recs if r.kind == "depth" and r.keys[0] in det
                           and (len(r.keys) == 2 or r.keys[2] in det)}
                    ok = len(proj) >= cfg.min_landmark_projections or bool(proj & dep)
                if ok:
                    new.add(v)
                    cand.discard(v)
                    changed = True
        ready = [r for r in pend if all(k in det for k in r.keys)]
        new_vars = sorted({k for r in ready for k in r.keys if k not in self._committed})
        return ready, new_vars

    # ------------------------------------------------------------------ solving
    def _values_for(self, keys, override: dict | None = None) -> gtsam.Values:
        v = gtsam.Values()
        for k in keys:
            x = override[k] if override and k in override else self._initial[k]
            if isinstance(x, Pose3):
                v.insert(k, x)
            elif isinstance(x, float):
                v.insert(k, x)
            else:
                v.insertPoint3(k, x)
        return v

    def _newest_committed(self) -> int | None:
        for key in reversed(self._nodes.values()):
            if key in self._committed:
                return key
        return None

    def update(self, extra_iterations: int = 0) -> np.ndarray | None:
        """Push every determined pending factor into iSAM2 (one iSAM2 step) and return the newest
        committed node's pose T_w (4x4), or None while nothing is determined yet.

        ``extra_iterations``: further iSAM2 steps without new data (each may relinearize; iSAM2
        relinearizes every ``relinearize_skip`` steps), e.g. after a poorly initialized start.

        Never raises for a gtsam failure: the graph is rebuilt from the committed factors, the
        failed batch is dropped (``stats()["rejected"]["update_failed"]``) and the message kept
        in ``errors``.
        """
        ready, new_vars = self._ready()
        if not ready and not self._remove and not (extra_iterations and self._committed):
            return self._newest_pose
        graph = gtsam.NonlinearFactorGraph()
        for rec in ready:
            graph.add(self._build(rec))
        values = self._values_for(new_vars)
        remove = list(self._remove)
        try:
            result = self._isam.update(graph, values, remove)
            indices = list(result.getNewFactorsIndices())
            self._committed.update(new_vars)
            for _ in range(int(extra_iterations)):
                self._isam.update()
            newest = self._newest_committed()
            pose = None if newest is None else self._isam.calculateEstimatePose3(newest).matrix()
            if pose is not None and not np.all(np.isfinite(pose)):
                raise RuntimeError("iSAM2 returned a non-finite estimate")
        except Exception as exc:  # gtsam raises RuntimeError; a Python factor may raise anything
            self._committed.difference_update(new_vars)
            self._recover(ready, new_vars, exc)
            return self._newest_pose
        for rec, idx in zip(ready, indices):
            rec.isam_index = int(idx)
            rec.ever_committed = True
            self._pending.pop(rec.handle, None)
        self._remove.clear()
        self._newest, self._newest_pose = newest, pose
        self._batch = None
        return pose

    def _recover(self, ready: list[_Factor], new_vars: list[int], exc: Exception) -> None:
        """Rebuild iSAM2 from the validated, previously committed factors; drop the failed batch."""
        self.failed_updates += 1
        self.errors.append(f"{type(exc).__name__}: {exc}")
        try:   # the linearization point: the last accepted state (the failed step's delta is not trusted)
            est = self._isam.getLinearizationPoint()
        except Exception:
            est = None
        # a factor that was good before (re-weighted) is kept; genuinely new factors of the batch are dropped
        for rec in ready:
            if not rec.ever_committed:
                self._drop(rec)
                self._reject("update_failed")
        committed = set(self._committed)
        keep = [r for r in self._factors.values() if r.ever_committed]
        start = {}
        for k in committed:
            x = self._read(est, k) if est is not None and est.exists(k) else None
            if x is not None:
                start[k] = x
        self._remove.clear()
        self._pending = {h: r for h, r in self._pending.items() if not r.ever_committed}
        self.rebuilds += 1
        for _attempt in range(8):
            keep = [r for r in self._factors.values() if r.ever_committed]
            self._isam = self._new_isam()
            self._committed = set()
            try:
                if keep:
                    graph = gtsam.NonlinearFactorGraph()
                    for rec in keep:
                        graph.add(self._build(rec))
                    result = self._isam.update(graph, self._values_for(sorted(committed), start))
                    for rec, idx in zip(keep, result.getNewFactorsIndices()):
                        rec.isam_index = int(idx)
                    self._committed = set(committed)
                newest = self._newest_committed()
                self._newest = newest
                self._newest_pose = None if newest is None else self._isam.calculateEstimatePose3(newest).matrix()
                break
            except Exception as again:  # the kept factors are ill-posed themselves: drop the variable named
                self.errors.append(f"{type(again).__name__} while rebuilding: {again}")
                key = _named_key(str(again))
                if key is None or key not in committed:
                    key = None
                culprits = [r for r in keep if key is not None and key in r.keys and
                            (r.kind in ("projection", "depth") or not self._is_pose(key))]
                if not culprits:  # nothing identifiable: fall back to the pose chain alone
                    culprits = [r for r in keep if r.kind in ("projection", "depth")]
                    if not culprits:
                        raise
                for rec in culprits:
                    self._drop(rec)
                    self._reject("dropped_ill_posed")
                orphan = {k for k in committed if not self._is_pose(k) and not self._var_factors.get(k)}
                committed -= orphan
        self._batch = None

    def _read(self, values: gtsam.Values, key: int):
        x0 = self._initial[key]
        if isinstance(x0, Pose3):
            P = values.atPose3(key)
            return P if np.all(np.isfinite(P.matrix())) else None
        if isinstance(x0, float):
            s = values.atDouble(key)
            return s if math.isfinite(s) else None
        p = np.asarray(values.atPoint3(key), dtype=np.float64)
        return p if np.all(np.isfinite(p)) else None

    def _drop(self, rec: _Factor) -> None:
        self._factors.pop(rec.handle, None)
        self._pending.pop(rec.handle, None)
        for k in rec.keys:
            self._var_factors.get(k, set()).discard(rec.handle)
        if rec.kind == "between":
            hs = self._pairs.get(rec.extra["pair"], [])
            if rec.handle in hs:
                hs.remove(rec.handle)

    def _safe_estimate(self) -> gtsam.Values:
        """iSAM2's full estimate; where back-substitution hits an ill-posed variable, each committed
        variable is read on its own and the ones that cannot be read keep their initial guess."""
        try:
            return self._isam.calculateEstimate()
        except RuntimeError as exc:
            self.errors.append(f"calculateEstimate: {str(exc).strip().splitlines()[0]}")
        out = gtsam.Values()
        for k in self._committed:
            x0 = self._initial[k]
            try:
                if isinstance(x0, Pose3):
                    out.insert(k, self._isam.calculateEstimatePose3(k))
                elif isinstance(x0, float):
                    out.insert(k, self._isam.calculateEstimateDouble(k))
                else:
                    out.insertPoint3(k, self._isam.calculateEstimatePoint3(k))
            except RuntimeError:
                if isinstance(x0, Pose3) or isinstance(x0, float):
                    out.insert(k, x0)
                else:
                    out.insertPoint3(k, np.asarray(x0, dtype=np.float64))
        return out

    def optimize_batch(self, max_iterations: int | None = None) -> np.ndarray:
        """Levenberg-Marquardt (MULTIFRONTAL_QR) over every committed factor, from the iSAM2 estimate.

        Flushes pending determined factors first (:meth:`update`).  Returns ``(N, 4, 4)`` T_w of all
        nodes in increasing id order (a node that never became determined keeps its initial guess;
        see ``stats()["uncommitted_nodes"]``).  The result is also kept for :meth:`landmarks` and
        :meth:`scale` with ``source="batch"``.
        """
        self.update()
        graph = gtsam.NonlinearFactorGraph()
        for rec in self._factors.values():
            if rec.isam_index is not None:
                graph.add(self._build(rec))
        if graph.size() == 0:
            return self._initial_poses()
        initial = self._safe_estimate()
        params = gtsam.LevenbergMarquardtParams()
        params.setLinearSolverType("MULTIFRONTAL_QR")
        params.setOrderingType(str(self.config.batch_ordering).upper())
        params.setMaxIterations(int(max_iterations or self.config.batch_max_iterations))
        try:
            result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
        except RuntimeError as exc:
            self.errors.append(f"batch LM: {exc}")
            self.failed_updates += 1
            result = initial
        if not all(self._read(result, k) is not None for k in self._committed):
            self.errors.append("batch LM: non-finite result, kept the iSAM2 estimate")
            result = initial
        self._batch = result
        return self._poses_from(result)

    # ------------------------------------------------------------------ results
    def _initial_poses(self) -> np.ndarray:
        return np.array([self._initial[self._nodes[i]].matrix() for i in sorted(self._nodes)]).reshape(-1, 4, 4)

    def _poses_from(self, values: gtsam.Values) -> np.ndarray:
        out = []
        for i in sorted(self._nodes):
            k = self._nodes[i]
            out.append(values.atPose3(k).matrix() if values.exists(k) else self._initial[k].matrix())
        return np.array(out).reshape(-1, 4, 4)

    def node_ids(self) -> list[int]:
        """All node ids in increasing order (the row order of :meth:`poses` / :meth:`optimize_batch`)."""
        return sorted(self._nodes)

    def landmark_ids(self) -> list[int]:
        return sorted(self._landmarks)

    def is_committed(self, node_id: int) -> bool:
        return self._nodes.get(int(node_id)) in self._committed

    def landmark_estimates(self, landmark_ids) -> tuple[np.ndarray, np.ndarray]:
        """Current iSAM2 estimates of the given landmarks that are in iSAM2 (cheap per landmark):
        ``(ids (K,), points (K, 3))``; unknown, uncommitted or unreadable ones are left out."""
        ids, pts = [], []
        for lid in np.asarray(landmark_ids, dtype=np.int64).ravel():
            k = self._landmarks.get(int(lid))
            if k is None or k not in self._committed:
                continue
            try:
                p = np.asarray(self._isam.calculateEstimatePoint3(k), dtype=np.float64)
            except RuntimeError:
                continue
            if np.all(np.isfinite(p)):
                ids.append(int(lid))
                pts.append(p)
        return np.array(ids, dtype=np.int64), np.array(pts, dtype=np.float64).reshape(-1, 3)

    def pose(self, node_id: int) -> np.ndarray:
        """Current iSAM2 estimate of T_w (4x4) of one node (cheap), the initial guess if uncommitted."""
        k = self._nodes[int(node_id)]
        if k in self._committed:
            return self._isam.calculateEstimatePose3(k).matrix()
        return self._initial[k].matrix()

    def poses(self) -> np.ndarray:
        """Current iSAM2 estimate of all nodes, (N, 4, 4) in id order (full calculateEstimate, O(N))."""
        if not self._committed:
            return self._initial_poses()
        return self._poses_from(self._safe_estimate())

    def landmarks(self, source: str = "isam") -> tuple[np.ndarray, np.ndarray]:
        """``(ids (M,), points (M, 3))`` of all landmarks from iSAM2 (or ``source="batch"``)."""
        vals = self._batch if source == "batch" and self._batch is not None else (
            self._safe_estimate() if self._committed else gtsam.Values())
        ids = np.array(self.landmark_ids(), dtype=np.int64)
        pts = [vals.atPoint3(self._landmarks[i]) if vals.exists(self._landmarks[i]) else self._initial[self._landmarks[i]]
               for i in ids]
        return ids, np.array(pts, dtype=np.float64).reshape(-1, 3)

    def scale(self, source: str = "isam") -> float | None:
        """Current value of the scale variable S(0), or None if there is none."""
        if SCALE_KEY not in self._initial:
            return None
        if source == "batch" and self._batch is not None and self._batch.exists(SCALE_KEY):
            return float(self._batch.atDouble(SCALE_KEY))
        if SCALE_KEY in self._committed:
            return float(self._isam.calculateEstimate().atDouble(SCALE_KEY))
        return float(self._initial[SCALE_KEY])

    @property
    def isam(self) -> gtsam.ISAM2:
        """The live iSAM2 object (read-only use: marginals, estimates)."""
        return self._isam

    def stats(self) -> dict:
        """Counts: nodes, landmarks, committed/pending factors and variables, rejected factors by reason,
        re-orthonormalized inputs, failed updates, iSAM2 rebuilds."""
        pend_vars = {k for r in self._pending.values() for k in r.keys if k not in self._committed}
        return {
            "nodes": len(self._nodes),
            "landmarks": len(self._landmarks),
            "factors_committed": sum(r.isam_index is not None for r in self._factors.values()),
            "factors_pending": len(self._pending),
            "variables_pending": len(pend_vars),
            "uncommitted_nodes": [i for i, k in self._nodes.items() if k not in self._committed],
            "rejected": dict(self.rejected),
            "rejected_total": int(sum(self.rejected.values())),
            "orthonormalized": self.orthonormalized,
            "failed_updates": self.failed_updates,
            "rebuilds": self.rebuilds,
        }
