"""The keyframe pose graph: network between factors, reprojection factors, depth priors; iSAM2 + LM.

The graph is built in plain sight, gtsam style: node ``id`` is the variable ``X(id)`` (a
``Pose3``, ``T_w_id``: camera -> world), landmark ``id`` is ``L(id)`` (a ``Point3`` in the
world).  Relative poses are ``T_i->j = T_w_i^-1 T_w_j``, the measurement of
``BetweenFactorPose3(X(i), X(j))``.  Sigmas are 6-vectors in gtsam order ``[rot]*3 + [trans]*3``.

What goes in
    ``add_node`` (a node and its initial ``T_w`` guess; the first node gets a prior, which with
    the between factors fixes the monocular gauge), ``add_prior``, ``add_between`` (one relative
    pose), ``add_window`` (one pose-network window: its n-1 adjacent AND all composed
    non-adjacent pairs, so overlapping windows constrain each relative pose several times),
    ``add_landmark``, ``add_projection`` (``GenericProjectionFactorCal3_S2``), ``add_depth_prior``
    (:mod:`lvo.graph.factors`) and ``add_point_prior`` (a weak ``PriorFactorPoint3``).  Each
    factor kind has its own small record type (:mod:`lvo.graph.records`), which builds the gtsam
    factor when it enters iSAM2; the settings are :class:`lvo.graph.config.GraphConfig`.

Noise
    Network between factors get ``GraphConfig`` sigmas growing with the number of composed
    steps (``sigma_growth``), times a multiplier fixed when the factor is added (the pipeline's
    weighting by agreement), and a robust kernel by name (Cauchy by default).

Faults
    Everything is validated in Python BEFORE gtsam sees it, because gtsam keeps the factors of an
    update that raised: measurements, initial values and sigmas must be finite; rotations are
    orthonormal (small drift is re-orthonormalized, garbage rejected); every key must have been
    added; a landmark must be in front of the cameras that observe it.  A rejected factor is
    counted by reason (``stats()["rejected"]``, logged at debug level) and its ``add_*`` returns
    None.  Variables enter iSAM2 only once they are determined (a prior, a between factor to a
    determined pose, >= 3 projections to determined landmarks; a landmark needs 2 projections, or
    a projection and a depth prior); until then they and their factors wait (the monocular first
    update must be fully determined).  If an update raises anyway (or yields a non-finite
    estimate), iSAM2 is rebuilt from the committed factors kept in Python, the failed batch is
    dropped, counted and logged, and the graph stays usable.  No NaN ever reaches gtsam.

Solvers
    ``update()``: one iSAM2 step, returning the newest node's pose cheaply
    (``calculateEstimatePose3``).  ``factorization: auto`` (the default) starts with Cholesky, about
    twice as fast, and where Cholesky meets a system it finds indeterminate (a point seen with almost
    no parallax, or a long weakly-held chain: the normal equations square the condition number) the
    graph is rebuilt with QR from its committed factors, the same batch is solved again, and QR is
    kept (``stats()["qr_switches"]``); nothing is dropped.  A pose is relinearized once its rotation
    has moved one ``rot_sigma`` (:func:`relinearize_thresholds`: the robust kernels' weights are
    taken near the estimate), landmarks and translations past ``relinearize_threshold``.
    ``optimize_batch()``: Levenberg-Marquardt with ``MULTIFRONTAL_QR`` over all committed factors,
    started from the iSAM2 estimate; returns all node poses ``(N, 4, 4)`` in id order.
"""

from __future__ import annotations

import logging
import math
import re
from collections import Counter
from dataclasses import dataclass, field
from typing import Literal, cast

import gtsam
import numpy as np
from gtsam import Pose3
from gtsam.symbol_shorthand import L, X

from lvo.config import validate
from lvo.graph.config import GraphConfig
from lvo.graph.factors import depth_sigma
from lvo.graph.noise import between_sigmas, make_robust
from lvo.graph.records import (
    BetweenRecord,
    DepthRecord,
    PointPriorRecord,
    PriorRecord,
    ProjectionRecord,
    _Record,
    clean_pose,
    to_calibration,
)
from lvo.graph.window import window_pairs

logger = logging.getLogger(__name__)

__all__ = ["GraphConfig", "KeyframeGraph", "clean_pose", "to_calibration"]

Kernel = Literal["cauchy", "huber", "tukey", "gemanmcclure", "none"]


def _named_key(message: str) -> int | None:
    """The variable a gtsam IndeterminantLinearSystem message names ("Symbol: l1122"), if any."""
    m = re.search(r"Symbol: ([A-Za-z])(\d+)", message)
    return None if m is None else gtsam.symbol(m.group(1), int(m.group(2)))


def relinearize_thresholds(config: GraphConfig) -> float | gtsam.ISAM2ThresholdMap:
    """iSAM2's relinearization thresholds: per variable kind, pose rotations apart.

    A robust kernel's weight is computed where a factor is linearized, and iSAM2 relinearizes a
    variable only once its estimate has moved past the threshold.  A pose rotation left up to
    ``relinearize_threshold`` (0.1 rad, about 10 rotation sigmas) from its linearization point
    keeps the Cauchy weights of its between factors from that point (at 10 sigmas, 1/12 of the
    weight at the estimate): measurements that agree with the estimate barely count, and a chain
    can bend where they say it is straight, the bend then growing at each relinearization (the
    4,541-frame run's RANSAC seed 2, ``docs/experiments.md``).  So rotations relinearize past
    ``relinearize_rot_threshold`` (default: one ``rot_sigma``, a weight within 10 % of the
    estimate's); landmarks and translations past ``relinearize_threshold``.
    """
    th = float(config.relinearize_threshold)
    rot = float(config.rot_sigma if config.relinearize_rot_threshold is None else config.relinearize_rot_threshold)
    if rot == th:
        return th
    m = gtsam.ISAM2ThresholdMap()  # the graph holds only X (Pose3: [rot]*3 + [trans]*3) and L (Point3) keys
    m.insert(("x", np.array([rot] * 3 + [th] * 3, dtype=np.float64)))
    m.insert(("l", np.full(3, th, dtype=np.float64)))
    return m


def _is_pose(key: int) -> bool:
    return gtsam.Symbol(key).chr() == ord("x")


@dataclass
class _Counts:
    rejected: Counter = field(default_factory=Counter)
    orthonormalized: int = 0
    failed_updates: int = 0
    rebuilds: int = 0
    qr_switches: int = 0


class KeyframeGraph:
    """Keyframe pose graph with landmarks, solved incrementally by iSAM2 (see the module docstring).

    ``config``: :class:`GraphConfig`.  ``calibration``: the camera of the projection factors (an
    ``Intrinsics``, a 3x3 K or a ``gtsam.Cal3_S2``; also :meth:`set_calibration`).
    """

    def __init__(self, config: GraphConfig | None = None, calibration=None):
        config = GraphConfig() if config is None else config
        validate(config, "graph config", "graph.")
        self.config = config
        self.calibration = None if calibration is None else to_calibration(calibration)
        self._factorization = "CHOLESKY" if config.factorization == "auto" else config.factorization
        self._isam = self._new_isam()
        self._initial: dict[int, Pose3 | np.ndarray] = {}  # gtsam key -> Pose3 / (3,) point
        self._committed: set[int] = set()  # keys inside iSAM2
        self._nodes: dict[int, int] = {}  # node id -> key (insertion order)
        self._landmarks: dict[int, int] = {}  # landmark id -> key
        self._factors: dict[int, _Record] = {}  # handle -> record (live factors)
        self._pending: dict[int, _Record] = {}  # handle -> record waiting for iSAM2
        self._var_factors: dict[int, set[int]] = {}  # key -> handles touching it
        self._next_handle = 0
        self._newest_pose: np.ndarray | None = None
        self._batch: gtsam.Values | None = None
        self._counts = _Counts()
        self.errors: list[str] = []

    # ------------------------------------------------------------------ set-up
    def set_calibration(self, calibration) -> None:
        """The camera of the projection factors (see :func:`to_calibration`)."""
        self.calibration = to_calibration(calibration)

    def _new_isam(self) -> gtsam.ISAM2:
        p = gtsam.ISAM2Params()
        p.setFactorization(self._factorization)
        p.setRelinearizeThreshold(relinearize_thresholds(self.config))
        p.relinearizeSkip = int(self.config.relinearize_skip)
        return gtsam.ISAM2(p)

    def _reject(self, reason: str, count: int = 1) -> None:
        self._counts.rejected[reason] += count
        logger.debug("graph: factor rejected (%s)", reason)

    def _check_pose(self, T, reason_prefix: str):
        Tc, status = clean_pose(T, self.config.orthonormal_tol, self.config.orthonormal_reject)
        if Tc is None:
            self._reject(f"{reason_prefix}_{status}")
            return None
        if status == "orthonormalized":
            self._counts.orthonormalized += 1
        return Tc

    def _check_sigmas(self, sigmas, n: int):
        s = np.asarray(sigmas, dtype=np.float64).ravel()
        if s.size == 1:
            s = np.full(n, float(s[0]))
        if s.shape != (n,) or not (np.isfinite(s).all() and (s > 0).all()):
            return None
        return s

    def _add(self, cls, keys: tuple[int, ...], **data) -> int:
        h = self._next_handle
        self._next_handle += 1
        rec = cls(handle=h, keys=keys, **data)
        self._factors[h] = rec
        self._pending[h] = rec
        for k in keys:
            self._var_factors.setdefault(k, set()).add(h)
        return h

    # ------------------------------------------------------------------ variables
    def add_node(self, node_id: int, T_w, prior: bool | None = None) -> bool:
        """Add node ``node_id`` (variable X(node_id)) with its initial guess ``T_w`` (4x4 T_w_id).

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

    def has_node(self, node_id: int) -> bool:
        return int(node_id) in self._nodes

    def has_landmark(self, landmark_id: int) -> bool:
        return int(landmark_id) in self._landmarks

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
        return self._add(PriorRecord, (key,), T=Tc, sigmas=s)

    def add_between(
        self,
        i: int,
        j: int,
        T_i_j,
        sigmas=None,
        *,
        steps: int = 1,
        sigma_scale: float = 1.0,
        kernel: str | None = None,
        kernel_param: float | None = None,
        source: str = "network",
        _clean: bool = False,
    ) -> int | None:
        """A ``BetweenFactorPose3(X(i), X(j), T_i->j)``; returns its handle, or None if rejected.

        ``T_i_j``: 4x4, frame j expressed in frame i.  ``sigmas``: (6,) ``[rot]*3 + [trans]*3``;
        default from the config for a pose composed of ``steps`` adjacent ones.  ``sigma_scale``:
        a multiplier of the sigmas.  ``kernel``: robust kernel name (default config).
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
        if sigmas is None:
            sigmas = between_sigmas(int(steps), cfg.rot_sigma, cfg.trans_sigma, cfg.sigma_growth)
        s = self._check_sigmas(sigmas, 6)
        if s is None:
            self._reject("bad_sigmas")
            return None
        kern, param = (cfg.kernel, cfg.kernel_param) if kernel is None else (kernel, kernel_param)
        try:
            make_robust(gtsam.noiseModel.Isotropic.Sigma(1, 1.0), kern, param)
        except (ValueError, TypeError):
            self._reject("bad_kernel")
            return None
        return self._add(
            BetweenRecord,
            (ki, kj),
            T=Tc,
            sigmas=s,
            sigma_scale=float(sigma_scale),
            kernel=kern,
            kernel_param=param,
            source=source,
        )

    def add_window(
        self,
        ids,
        adjacent,
        sigmas=None,
        *,
        sigma_scale: float = 1.0,
        translation_scale: float = 1.0,
        pairs: str = "all",
        kernel: str | None = None,
        source: str = "network",
    ) -> list[int | None]:
        """One pose-network window over nodes ``ids`` (n ids, in window order).

        ``adjacent``: ``(n-1, 4, 4)`` predictions ``T_ids[k]->ids[k+1]``.  Adds a between factor
        for every pair ``a < b`` of the window (``pairs="all"``: n-1 adjacent + the composed
        ``T_a->b = T_a->a+1 ... T_b-1->b``; ``"adjacent"``: only the n-1 predictions), with the
        config sigmas for ``b - a`` composed steps unless ``sigmas`` (6,) for one step is given
        (then grown the same way).  ``translation_scale`` multiplies the network translations.
        Returns the handles in the order a = 0.., b = a+1.., None where rejected (a garbage
        adjacent prediction rejects every pair composed through it).
        """
        if pairs not in ("all", "adjacent"):
            raise ValueError(f"pairs must be 'all' or 'adjacent', got {pairs!r}")
        ids = [int(k) for k in ids]
        n = len(ids)
        A = np.asarray(adjacent, dtype=np.float64) if np.ndim(adjacent) else None
        order = [(a, b) for a in range(n - 1) for b in range(a + 1, n) if pairs == "all" or b == a + 1]
        if n < 2 or A is None or A.shape != (n - 1, 4, 4):
            self._reject("window_bad_shape", len(order))
            return [None] * len(order)
        if not (math.isfinite(translation_scale) and translation_scale > 0):
            self._reject("window_bad_scale", len(order))
            return [None] * len(order)
        clean = []
        for T in A:
            Tc, status = clean_pose(T, self.config.orthonormal_tol, self.config.orthonormal_reject)
            if status == "orthonormalized":
                self._counts.orthonormalized += 1
            clean.append(Tc)
        bad = [k for k, T in enumerate(clean) if T is None]
        composed = window_pairs(np.stack([np.eye(4) if T is None else T for T in clean]))
        base = None if sigmas is None else self._check_sigmas(sigmas, 6)
        if sigmas is not None and base is None:
            self._reject("bad_sigmas", len(order))
            return [None] * len(order)
        out: list[int | None] = []
        for a, b in order:
            if any(a <= k < b for k in bad):
                self._reject("between_" + clean_pose(A[next(k for k in bad if a <= k < b)])[1])
                out.append(None)
                continue
            T = composed[(a, b)]
            if translation_scale != 1.0:
                T[:3, 3] *= translation_scale
            s = None if base is None else base * between_sigmas(b - a, 1.0, 1.0, self.config.sigma_growth)
            # composed from validated rotations: re-checking each product is not needed
            out.append(
                self.add_between(
                    ids[a],
                    ids[b],
                    T,
                    s,
                    steps=b - a,
                    sigma_scale=sigma_scale,
                    kernel=kernel,
                    source=source,
                    _clean=True,
                )
            )
        return out

    def add_projection(
        self, node_id: int, landmark_id: int, uv, pixel_sigma: float | None = None, *, kernel: str | None = None
    ) -> int | None:
        """A ``GenericProjectionFactorCal3_S2`` of landmark ``landmark_id`` seen at pixel ``uv`` (u, v)
        by node ``node_id``; pixel sigma and kernel default to the config."""
        if self.calibration is None:
            raise ValueError("add_projection needs a calibration (set_calibration)")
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
        if (
            self._initial_pose(kx).transformTo(self._initial_point(kl))[2] <= 1e-6
            and self._current_pose(kx).transformTo(self._current_point(kl))[2] <= 1e-6
        ):
            self._reject("behind_camera")
            return None
        kern = self.config.projection_kernel if kernel is None else kernel
        param = self.config.projection_kernel_param if kernel is None else None
        return self._add(ProjectionRecord, (kx, kl), uv=z, sigma=sigma, kernel=kern, kernel_param=param)

    def add_depth_prior(self, node_id: int, landmark_id: int, depth: float, sigma: float | None = None) -> int | None:
        """The learned depth prior on (X(node_id), L(landmark_id)): ``z_cam - depth``
        (:mod:`lvo.graph.factors`), sigma default ``a + b depth^2`` from the config."""
        kx, kl = self._nodes.get(int(node_id)), self._landmarks.get(int(landmark_id))
        if kx is None or kl is None:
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
        return self._add(DepthRecord, (kx, kl), depth=d, sigma=sig)

    def add_point_prior(self, landmark_id: int, p_w, sigma: float) -> int | None:
        """A weak isotropic prior (``sigma``) on landmark L(landmark_id) at ``p_w``: a regularizer that keeps
        nearly degenerate points from making the system indeterminate (it does not determine the landmark)."""
        kl = self._landmarks.get(int(landmark_id))
        if kl is None:
            self._reject("unknown_key")
            return None
        p = np.asarray(p_w, dtype=np.float64).ravel()
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            self._reject("point_prior_non_finite")
            return None
        if not (math.isfinite(sigma) and sigma > 0):
            self._reject("bad_sigmas")
            return None
        return self._add(PointPriorRecord, (kl,), point=p, sigma=float(sigma))

    # ------------------------------------------------------------------ determinacy
    def _initial_pose(self, key: int) -> Pose3:
        return cast(Pose3, self._initial[key])  # pose keys (X) always hold a Pose3

    def _initial_point(self, key: int) -> np.ndarray:
        return cast(np.ndarray, self._initial[key])  # landmark keys (L) always hold a (3,) array

    def _current_pose(self, key: int) -> Pose3:
        if key in self._committed:
            P = self._isam.calculateEstimatePose3(key)
            if np.all(np.isfinite(P.matrix())):
                return P
        return self._initial_pose(key)

    def _current_point(self, key: int) -> np.ndarray:
        if key in self._committed:
            p = self._isam.calculateEstimatePoint3(key)
            if np.all(np.isfinite(p)):
                return p
        return self._initial_point(key)

    def _determined(self, v: int, recs: list[_Record], det) -> bool:
        """Whether variable ``v`` is determined by its pending factors ``recs`` and the variables ``det``."""
        cfg = self.config
        if _is_pose(v):
            if any(r.kind == "prior" for r in recs):
                return True
            if any(r.kind == "between" and (r.keys[1] if r.keys[0] == v else r.keys[0]) in det for r in recs):
                return True
            return sum(r.kind == "projection" and r.keys[1] in det for r in recs) >= cfg.min_pose_projections
        proj = {r.keys[0] for r in recs if r.kind == "projection" and r.keys[0] in det}
        dep = {r.keys[0] for r in recs if r.kind == "depth" and r.keys[0] in det}
        return len(proj) >= cfg.min_landmark_projections or bool(proj & dep)

    def _ready(self) -> tuple[list[_Record], list[int]]:
        """Pending factors whose variables are all determined, and the new variables they bring."""
        committed = self._committed
        new: set[int] = set()
        pend = list(self._pending.values())
        cand = {k for rec in pend for k in rec.keys if k not in committed}

        class _Det:  # committed | new without copying the (large) committed set
            def __contains__(self, k):
                return k in committed or k in new

        det = _Det()
        changed = True
        while changed and cand:
            changed = False
            for v in list(cand):
                recs = [self._pending[h] for h in self._var_factors.get(v, ()) if h in self._pending]
                if self._determined(v, recs, det):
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
            else:
                v.insertPoint3(k, x)
        return v

    def _newest_committed(self) -> int | None:
        for key in reversed(self._nodes.values()):
            if key in self._committed:
                return key
        return None

    def update(self) -> np.ndarray | None:
        """Push every determined pending factor into iSAM2 (one iSAM2 step) and return the newest
        committed node's pose T_w (4x4), or None while nothing is determined yet.

        Never raises for a gtsam failure.  Under ``factorization: auto`` an indeterminate system met
        by Cholesky rebuilds the graph with QR and solves the same batch again (nothing dropped);
        any other failure rebuilds the graph from the committed factors and drops the failed batch
        (``stats()["rejected"]["update_failed"]``), the message kept in ``errors`` and logged.
        """
        ready, new_vars = self._ready()
        if not ready:
            return self._newest_pose
        graph = gtsam.NonlinearFactorGraph()
        for rec in ready:
            graph.add(rec.build(self))
        try:
            result = self._isam.update(graph, self._values_for(new_vars))
            indices = list(result.getNewFactorsIndices())
            self._committed.update(new_vars)
            newest = self._newest_committed()
            pose = None if newest is None else self._isam.calculateEstimatePose3(newest).matrix()
            if pose is not None and not np.all(np.isfinite(pose)):
                raise RuntimeError("iSAM2 returned a non-finite estimate")
        except Exception as exc:  # gtsam raises RuntimeError; a Python factor may raise anything
            self._committed.difference_update(new_vars)
            if self._to_qr(exc):  # iSAM2 rebuilt with QR from the committed factors, the same batch again
                self._rebuild()
                return self.update()
            self._recover(ready, exc)
            return self._newest_pose
        for rec, idx in zip(ready, indices):
            rec.isam_index = int(idx)
            self._pending.pop(rec.handle, None)
        self._newest_pose = pose
        self._batch = None
        return pose

    def _to_qr(self, exc: Exception) -> bool:
        """Under ``factorization: auto``, ``exc`` an indeterminate system met by Cholesky: the graph
        goes on with QR from here (the caller rebuilds iSAM2).  False where that does not apply."""
        if not (
            self.config.factorization == "auto"
            and self._factorization == "CHOLESKY"
            and re.search("indetermin", str(exc), re.IGNORECASE) is not None
        ):
            return False
        self._factorization = "QR"
        self._counts.qr_switches += 1
        logger.info(
            "graph: Cholesky met an indeterminate system (%s); rebuilt with QR, which the graph keeps",
            str(exc).strip().splitlines()[0],
        )
        return True

    def _recover(self, ready: list[_Record], exc: Exception) -> None:
        """Rebuild iSAM2 from the previously committed factors; drop the failed batch."""
        self._counts.failed_updates += 1
        self.errors.append(f"{type(exc).__name__}: {exc}")
        logger.warning(
            "graph: iSAM2 update failed, %d new factors dropped and the graph rebuilt: %s",
            len(ready),
            str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__,
        )
        for rec in ready:
            self._drop(rec)
            self._reject("update_failed")
        self._rebuild()

    def _rebuild(self) -> None:
        """A new iSAM2 from the committed factors, started from the last linearization point (the
        failed step's delta is not trusted); kept factors that are ill-posed themselves are dropped."""
        try:
            est = self._isam.getLinearizationPoint()
        except Exception:
            est = None
        committed = set(self._committed)
        start = {}
        for k in committed:
            x = self._read(est, k) if est is not None and est.exists(k) else None
            if x is not None:
                start[k] = x
        self._counts.rebuilds += 1
        for _attempt in range(8):
            keep = [r for r in self._factors.values() if r.isam_index is not None]
            self._isam = self._new_isam()
            self._committed = set()
            try:
                if keep:
                    graph = gtsam.NonlinearFactorGraph()
                    for rec in keep:
                        graph.add(rec.build(self))
                    result = self._isam.update(graph, self._values_for(sorted(committed), start))
                    for rec, idx in zip(keep, result.getNewFactorsIndices()):
                        rec.isam_index = int(idx)
                    self._committed = set(committed)
                newest = self._newest_committed()
                self._newest_pose = None if newest is None else self._isam.calculateEstimatePose3(newest).matrix()
                break
            except Exception as again:  # the kept factors are ill-posed themselves: drop the variable named
                if self._to_qr(again):  # under auto: QR first, nothing dropped
                    continue
                self.errors.append(f"{type(again).__name__} while rebuilding: {again}")
                logger.debug("graph: rebuild failed (%s: %s)", type(again).__name__, str(again).strip()[:200])
                key = _named_key(str(again))
                if key is None or key not in committed:
                    key = None
                culprits = [
                    r
                    for r in keep
                    if key is not None and key in r.keys and (r.kind in ("projection", "depth") or not _is_pose(key))
                ]
                if not culprits:  # nothing identifiable: fall back to the pose chain alone
                    culprits = [r for r in keep if r.kind in ("projection", "depth")]
                    if not culprits:
                        raise
                for rec in culprits:
                    self._drop(rec)
                    self._reject("dropped_ill_posed")
                orphan = {k for k in committed if not _is_pose(k) and not self._var_factors.get(k)}
                committed -= orphan
        self._batch = None

    def _read(self, values: gtsam.Values, key: int):
        if isinstance(self._initial[key], Pose3):
            P = values.atPose3(key)
            return P if np.all(np.isfinite(P.matrix())) else None
        p = np.asarray(values.atPoint3(key), dtype=np.float64)
        return p if np.all(np.isfinite(p)) else None

    def _drop(self, rec: _Record) -> None:
        self._factors.pop(rec.handle, None)
        self._pending.pop(rec.handle, None)
        for k in rec.keys:
            self._var_factors.get(k, set()).discard(rec.handle)

    def _safe_estimate(self) -> gtsam.Values:
        """iSAM2's full estimate; where back-substitution hits an ill-posed variable, each committed
        variable is read on its own and the ones that cannot be read keep their initial guess."""
        try:
            return self._isam.calculateEstimate()
        except RuntimeError as exc:
            self.errors.append(f"calculateEstimate: {str(exc).strip().splitlines()[0]}")
            logger.debug("graph: full estimate failed, reading variables one by one: %s", self.errors[-1])
        out = gtsam.Values()
        for k in self._committed:
            x0 = self._initial[k]
            pose = isinstance(x0, Pose3)
            try:
                if pose:
                    out.insert(k, self._isam.calculateEstimatePose3(k))
                else:
                    out.insertPoint3(k, self._isam.calculateEstimatePoint3(k))
            except RuntimeError:
                logger.debug("graph: variable %s unreadable, its initial guess is kept", gtsam.DefaultKeyFormatter(k))
                if isinstance(x0, Pose3):  # == pose
                    out.insert(k, x0)
                else:
                    out.insertPoint3(k, np.asarray(x0, dtype=np.float64))
        return out

    def optimize_batch(self, max_iterations: int | None = None) -> np.ndarray:
        """Levenberg-Marquardt (MULTIFRONTAL_QR) over every committed factor, from the iSAM2 estimate.

        Flushes pending determined factors first (:meth:`update`).  Returns ``(N, 4, 4)`` T_w of all
        nodes in increasing id order (a node that never became determined keeps its initial guess;
        see ``stats()["uncommitted_nodes"]``).  The result is also kept for ``landmarks("batch")``.
        """
        self.update()
        graph = gtsam.NonlinearFactorGraph()
        for rec in self._factors.values():
            if rec.isam_index is not None:
                graph.add(rec.build(self))
        if graph.size() == 0:
            return self._initial_poses()
        initial = self._safe_estimate()
        params = gtsam.LevenbergMarquardtParams()
        params.setLinearSolverType("MULTIFRONTAL_QR")
        params.setOrderingType(self.config.batch_ordering)
        params.setMaxIterations(int(max_iterations or self.config.batch_max_iterations))
        try:
            result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
        except RuntimeError as exc:
            self.errors.append(f"batch LM: {exc}")
            logger.warning("graph: batch LM failed, the iSAM2 estimate is kept: %s", exc)
            self._counts.failed_updates += 1
            result = initial
        if not all(self._read(result, k) is not None for k in self._committed):
            self.errors.append("batch LM: non-finite result, kept the iSAM2 estimate")
            logger.warning("graph: batch LM gave a non-finite result, the iSAM2 estimate is kept")
            result = initial
        self._batch = result
        return self._poses_from(result)

    # ------------------------------------------------------------------ results
    def _initial_poses(self) -> np.ndarray:
        return np.array([self._initial_pose(self._nodes[i]).matrix() for i in sorted(self._nodes)]).reshape(-1, 4, 4)

    def _poses_from(self, values: gtsam.Values) -> np.ndarray:
        out = []
        for i in sorted(self._nodes):
            k = self._nodes[i]
            out.append(values.atPose3(k).matrix() if values.exists(k) else self._initial_pose(k).matrix())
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
            except RuntimeError as exc:
                logger.debug("graph: landmark %d unreadable, left out: %s", lid, str(exc).strip()[:200])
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
        return self._initial_pose(k).matrix()

    def poses(self) -> np.ndarray:
        """Current iSAM2 estimate of all nodes, (N, 4, 4) in id order (full calculateEstimate, O(N))."""
        if not self._committed:
            return self._initial_poses()
        return self._poses_from(self._safe_estimate())

    def committed_poses(self) -> dict[int, np.ndarray]:
        """``{node id: T_w}`` of the committed nodes (one full estimate)."""
        return {i: T for i, T in zip(self.node_ids(), self.poses()) if self.is_committed(i)}

    def landmarks(self, source: str = "isam") -> tuple[np.ndarray, np.ndarray]:
        """``(ids (M,), points (M, 3))`` of all landmarks from iSAM2 (or ``source="batch"``)."""
        vals = (
            self._batch
            if source == "batch" and self._batch is not None
            else (self._safe_estimate() if self._committed else gtsam.Values())
        )
        ids = np.array(self.landmark_ids(), dtype=np.int64)
        pts = [
            vals.atPoint3(self._landmarks[i]) if vals.exists(self._landmarks[i]) else self._initial[self._landmarks[i]]
            for i in ids
        ]
        return ids, np.array(pts, dtype=np.float64).reshape(-1, 3)

    @property
    def isam(self) -> gtsam.ISAM2:
        """The live iSAM2 object (read-only use: marginals, estimates)."""
        return self._isam

    def stats(self) -> dict:
        """Counts: nodes, landmarks, committed/pending factors and variables, rejected factors by reason,
        re-orthonormalized inputs, failed updates, iSAM2 rebuilds; the factorization in use and how
        often ``auto`` switched to QR."""
        pend_vars = {k for r in self._pending.values() for k in r.keys if k not in self._committed}
        c = self._counts
        return {
            "nodes": len(self._nodes),
            "landmarks": len(self._landmarks),
            "factors_committed": sum(r.isam_index is not None for r in self._factors.values()),
            "factors_pending": len(self._pending),
            "variables_pending": len(pend_vars),
            "uncommitted_nodes": [i for i, k in self._nodes.items() if k not in self._committed],
            "rejected": dict(c.rejected),
            "rejected_total": int(sum(c.rejected.values())),
            "orthonormalized": c.orthonormalized,
            "failed_updates": c.failed_updates,
            "rebuilds": c.rebuilds,
            "factorization": self._factorization,
            "qr_switches": c.qr_switches,
        }
