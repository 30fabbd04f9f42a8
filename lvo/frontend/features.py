"""ORB features: grid-bucketed detection, descriptor matching, projection-guided search.

Pixel convention (as :mod:`lvo.geometry.camera`): ``uv = (column, row)``, centre of the top-left
pixel at (0, 0).  Descriptors are ORB's 256-bit strings, ``uint8 (N, 32)``; distances are
Hamming distances in bits (0..256).

The front end works at its own resolution (``FrontendConfig.size``), which need not be the
network's: :func:`prepare_frame` resizes the gray image and scales the intrinsics with
:meth:`Intrinsics.resized`; feature pixels are always at the front-end resolution.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ..config import Annotated, Check, at_least, doc, positive
from ..geometry.camera import Intrinsics
from ..recent import Recent

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrontendConfig:
    """Settings of detection and matching (shared by the initializer and the tracker).

    Attributes:
        size: (height, width) the front end works at; None = each frame's own resolution.
        n_features: target number of keypoints per frame (spread over ``grid``).
        grid: (rows, cols) of detection buckets; each bucket keeps its strongest keypoints.
        fast_threshold / min_fast_threshold: FAST threshold; buckets left short of keypoints
            are refilled from a second detection at the lower threshold (as ORB-SLAM does).
        n_levels, scale_factor, patch_size: ORB pyramid and patch (patch_size is also the
            border left free of keypoints).
        ratio: Lowe ratio for global matching (best < ratio * second best).
        max_hamming: largest accepted Hamming distance for global matching.
        cross_check: keep only mutual best matches.
        guided_ratio / guided_max_hamming / guided_radius: projection-guided search
            (ORB-SLAM's SearchByProjection): a landmark projected with a pose hypothesis is
            matched to the best keypoint within ``guided_radius`` pixels (a fraction of the
            image width when < 1) among its ``guided_max_candidates`` nearest keypoints there
            (the cap bounds the work of the tracker's wide first pass at 3x the radius).
    """

    size: Annotated[
        tuple[int, int] | None, at_least(16, "(height, width) of the front end; null: each frame's own")
    ] = None
    n_features: Annotated[int, at_least(50, "target keypoints per frame, spread over the grid")] = 1000
    grid: Annotated[tuple[int, int], at_least(1, "(rows, cols) of detection buckets")] = (4, 8)
    fast_threshold: Annotated[int, at_least(1, "FAST threshold")] = 20
    min_fast_threshold: Annotated[int, at_least(1, "FAST threshold of the refill of short buckets")] = 7
    n_levels: Annotated[int, at_least(1, "ORB pyramid levels")] = 4
    scale_factor: Annotated[float, Check(gt=1, doc="ORB pyramid scale step")] = 1.2
    patch_size: Annotated[int, at_least(2, "ORB patch (and the keypoint-free border), px")] = 31
    ratio: Annotated[float, Check(gt=0, le=1, doc="Lowe ratio of global matching")] = 0.8
    max_hamming: Annotated[int, Check(ge=0, le=256, doc="largest Hamming distance of global matching")] = 64
    cross_check: Annotated[bool, doc("global matching keeps only mutual best matches")] = True
    guided_ratio: Annotated[float, Check(gt=0, le=1, doc="Lowe ratio of projection-guided matching")] = 0.9
    guided_max_hamming: Annotated[int, Check(ge=0, le=256, doc="largest Hamming distance, guided")] = 80
    guided_radius: Annotated[float, positive("guided search radius: px, or a fraction of the width if < 1")] = 0.02
    guided_max_candidates: Annotated[int, at_least(1, "nearest keypoints examined per projected landmark")] = 32
    ransac_seed: Annotated[
        int, at_least(0, "0: OpenCV's fixed RANSAC sampling; k: matches shuffled with seed k first (run-to-run spread)")
    ] = 0

    def ransac_rng(self, *stream: int) -> np.random.Generator | None:
        """The generator of the RANSAC input order (None with ``ransac_seed`` 0); ``stream``: the key of
        an independent generator of the same seed (a pair's own, whoever measures it and when)."""
        if not self.ransac_seed:
            return None
        return np.random.default_rng((self.ransac_seed, *stream) if stream else self.ransac_seed)

    def guided_radius_px(self, width: int) -> float:
        """The guided search radius in pixels for an image ``width`` wide (``guided_radius``: pixels, or
        a fraction of the width below 1)."""
        r = self.guided_radius
        return float(r * width if r < 1 else r)


@dataclass
class Features:
    """Keypoints of one image.

    Attributes:
        uv: (N, 2) float64 pixel positions at the front-end resolution.
        descriptors: (N, 32) uint8 ORB descriptors.
        octave: (N,) int pyramid level of each keypoint.
        response: (N,) float32 detector response.
    """

    uv: np.ndarray
    descriptors: np.ndarray
    octave: np.ndarray
    response: np.ndarray

    def __len__(self) -> int:
        return len(self.uv)

    @classmethod
    def empty(cls) -> Features:
        return cls(np.zeros((0, 2)), np.zeros((0, 32), np.uint8), np.zeros(0, int), np.zeros(0, np.float32))

    def subset(self, idx) -> Features:
        return Features(self.uv[idx], self.descriptors[idx], self.octave[idx], self.response[idx])


@dataclass
class FrontFrame:
    """One frame as the front end sees it (front-end resolution).

    Attributes:
        index: the source frame's index.
        gray: uint8 (h, w) at the front-end resolution.
        image: RGB float32 (H, W, 3) in [0, 1] at the source resolution (what ``depth_fn`` gets).
        intrinsics: intrinsics of ``gray``.
        features: ORB keypoints of ``gray``.
    """

    index: int
    gray: np.ndarray
    image: np.ndarray
    intrinsics: Intrinsics
    features: Features = field(default_factory=Features.empty)


def _to_gray_u8(frame) -> np.ndarray:
    gray = getattr(frame, "gray", None)
    if gray is None:
        img = np.asarray(frame.image)
        img8 = np.clip(np.nan_to_num(img) * 255.0 + 0.5, 0, 255).astype(np.uint8) if img.dtype != np.uint8 else img
        gray = cv2.cvtColor(img8, cv2.COLOR_RGB2GRAY) if img8.ndim == 3 else img8
    gray = np.asarray(gray)
    if gray.dtype != np.uint8:
        gray = np.clip(np.nan_to_num(gray.astype(np.float64)), 0, 255).astype(np.uint8)
    return gray


def prepare_frame(frame, config: FrontendConfig, detector: OrbDetector) -> FrontFrame:
    """Resize a :class:`lvo.data.frames.Frame` (anything with ``index``, ``image``, ``gray``,
    ``intrinsics``) to the front-end resolution and detect its features."""
    gray = _to_gray_u8(frame)
    intr: Intrinsics = frame.intrinsics
    if config.size is not None:
        h, w = config.size
        if gray.shape != (h, w):
            interp = cv2.INTER_AREA if w < gray.shape[1] else cv2.INTER_LINEAR
            gray = cv2.resize(gray, (w, h), interpolation=interp)
        if (intr.width, intr.height) != (w, h):
            intr = intr.resized(w, h)
    elif (intr.width, intr.height) != (gray.shape[1], gray.shape[0]):
        intr = intr.resized(gray.shape[1], gray.shape[0])
    ff = FrontFrame(int(frame.index), gray, frame.image, intr)
    ff.features = detector.detect(gray)
    return ff


class FrameFeatures:
    """:func:`prepare_frame` that remembers: the front frame of each of the last ``keep`` frames.

    A frame is known by its ``index`` and its ``image`` object (the same array, not equal pixels),
    so the start-up check, the initializer and the tracker, which see the same frames, detect
    each frame's features once.  The cached :class:`FrontFrame` is shared: its users only read it.
    """

    def __init__(self, config: FrontendConfig, detector: OrbDetector | None = None, keep: int = 32):
        self._frames: Recent[int, FrontFrame] = Recent(keep)
        self.config = config
        self.detector = detector if detector is not None else OrbDetector(config)
        self.hits = 0
        self.misses = 0

    def __call__(self, frame) -> FrontFrame:
        key = int(frame.index)
        ff = self._frames.get(key)
        if ff is not None and ff.image is frame.image:
            self.hits += 1
            return ff
        self.misses += 1
        ff = prepare_frame(frame, self.config, self.detector)
        self.put(ff)
        return ff

    def cached(self, index: int) -> FrontFrame | None:
        """The remembered frame of that index, if any (not counted as a hit; nothing is detected)."""
        return self._frames.get(int(index))

    def put(self, ff: FrontFrame) -> None:
        """Remember ``ff`` under its frame's index (also a frame prepared ahead, with another detector:
        :mod:`lvo.pipeline.prefetch`)."""
        self._frames.put(int(ff.index), ff)

    def trim(self, keep: int) -> None:
        """Remember at most ``keep`` frames from now on (the oldest go first)."""
        self._frames.trim(keep)


class OrbDetector:
    """Grid-bucketed ORB detection (cv2.ORB.create) so keypoints spread over the image."""

    def __init__(self, config: FrontendConfig = FrontendConfig()):
        self.config = config
        c = config
        edge = max(3, int(c.patch_size))
        self._cap = 4 * c.n_features  # the keypoints each ORB pass keeps at most
        self._orb_hi = cv2.ORB.create(
            nfeatures=self._cap,
            scaleFactor=c.scale_factor,
            nlevels=c.n_levels,
            edgeThreshold=edge,
            patchSize=edge,
            fastThreshold=c.fast_threshold,
        )
        self._orb_lo = cv2.ORB.create(
            nfeatures=self._cap,
            scaleFactor=c.scale_factor,
            nlevels=c.n_levels,
            edgeThreshold=edge,
            patchSize=edge,
            fastThreshold=c.min_fast_threshold,
        )

    def detect(self, gray: np.ndarray) -> Features:
        """Keypoints and descriptors of a uint8 gray image (h, w); an empty, flat, black or
        saturated image gives zero features (never an exception)."""
        gray = np.ascontiguousarray(gray)
        c = self.config
        h, w = gray.shape[:2]
        if h < 2 * c.patch_size + 2 or w < 2 * c.patch_size + 2 or gray.max() == gray.min():
            return Features.empty()
        rows, cols = c.grid
        per_cell = max(1, int(np.ceil(c.n_features / (rows * cols))))
        kps = list(self._orb_hi.detect(gray, None))
        _, cell, resp, key = _keypoint_arrays(kps, rows, cols, h, w)
        counts = np.bincount(cell, minlength=rows * cols)
        # a first pass that filled ORB's cap had corners to spare at its own threshold: the lower
        # threshold's extra corners compete for the same cap, and measured they hardly make it
        # (kitti_mini seq1: 0-5 keypoints a frame at 1226x370, for 11 ms), so the refill is skipped
        capped = len(kps) >= self._cap
        if c.min_fast_threshold < c.fast_threshold and np.any(counts < per_cell) and not capped:
            # refill the buckets left short from a detection at the lower FAST threshold
            lo = list(self._orb_lo.detect(gray, None))
            _, cell_lo, resp_lo, key_lo = _keypoint_arrays(lo, rows, cols, h, w)
            take = (counts[cell_lo] < per_cell) & ~np.isin(key_lo, key)
            idx = np.flatnonzero(take)
            kps += [lo[i] for i in idx]
            cell = np.concatenate([cell, cell_lo[idx]])
            resp = np.concatenate([resp, resp_lo[idx]])
        # the strongest per_cell keypoints of every bucket
        order = np.lexsort((-resp, cell))
        sorted_cell = cell[order]
        first = np.searchsorted(sorted_cell, sorted_cell, side="left")
        rank = np.arange(len(order)) - first
        chosen = [kps[i] for i in order[rank < per_cell]]
        if not chosen:
            return Features.empty()
        described, desc = self._orb_hi.compute(gray, chosen)
        if desc is None or len(described) == 0:
            return Features.empty()
        n = len(described)
        uv = np.asarray(cv2.KeyPoint.convert(described), dtype=np.float64).reshape(n, 2)  # float32 pixels, exactly
        octave = np.fromiter((k.octave for k in described), int, n)
        resp = np.fromiter((k.response for k in described), np.float32, n)
        return Features(uv, np.ascontiguousarray(desc, dtype=np.uint8), octave, resp)


def _keypoint_arrays(kps, rows: int, cols: int, h: int, w: int):
    """Pixels, grid cell, response and a (position, octave) identity key of cv2 keypoints."""
    if not kps:
        z = np.zeros(0, np.int64)
        return np.zeros((0, 2)), z, np.zeros(0), z
    uv = np.asarray(cv2.KeyPoint.convert(kps), dtype=np.float64).reshape(-1, 2)
    resp = np.fromiter((k.response for k in kps), np.float64, len(kps))
    octave = np.fromiter((k.octave for k in kps), np.int64, len(kps))
    r = np.minimum(rows - 1, (uv[:, 1] * rows / h).astype(np.int64))
    q = np.minimum(cols - 1, (uv[:, 0] * cols / w).astype(np.int64))
    tenths = np.round(uv * 10.0).astype(np.int64)
    key = (tenths[:, 0] * 1_000_003 + tenths[:, 1]) * 64 + (octave & 63)
    return uv, r * cols + q, resp, key


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamming distances of two (N, 32) uint8 descriptor arrays -> (N,) int."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape[-1] % 8 == 0 and a.dtype == np.uint8 and b.dtype == np.uint8:
        # eight bytes at a time
        a = np.ascontiguousarray(a).view(np.uint64)
        b = np.ascontiguousarray(b).view(np.uint64)
    return np.bitwise_count(np.bitwise_xor(a, b)).sum(axis=-1).astype(np.int64)


def match_descriptors(
    desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.8, max_hamming: int = 64, cross_check: bool = True
) -> np.ndarray:
    """Global matching (brute force, Hamming: cv2.batchDistance, BFMatcher's search): Lowe ratio
    test, distance cap, optional mutual check.

    Args:
        desc_a: (Na, 32) uint8; desc_b: (Nb, 32) uint8.
    Returns:
        (K, 2) int64 index pairs ``(i_a, i_b)``, sorted by ``i_a``.
    """
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros((0, 2), np.int64)
    # cv2.BFMatcher's knnMatch and match are cv2.batchDistance underneath: called directly, the two
    # nearest (and, for the mutual check, the nearest the other way) come back as arrays, not as
    # DMatch objects walked in Python (the same pairs, ties to the lower index as there)
    a = np.ascontiguousarray(desc_a, np.uint8)
    b = np.ascontiguousarray(desc_b, np.uint8)
    dist, nidx = cv2.batchDistance(a, b, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=2)
    best, second = dist[:, 0].astype(np.float64), dist[:, 1].astype(np.float64)
    ok = (nidx[:, 1] >= 0) & (best <= max_hamming) & (best < ratio * second)
    ia = np.flatnonzero(ok)
    if len(ia) == 0:
        return np.zeros((0, 2), np.int64)
    pairs = np.stack([ia, nidx[ia, 0]], axis=1).astype(np.int64)
    if cross_check:
        _, back = cv2.batchDistance(b, a, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=1)
        pairs = pairs[back[pairs[:, 1], 0] == pairs[:, 0]]
    else:
        # still one-to-one: a keypoint of b keeps only its closest a (the distances batchDistance gave)
        pairs = _unique_by_distance(pairs, dist[ia, 0].astype(np.int64))
    return pairs[np.argsort(pairs[:, 0])]


def lexsort_int(minor: np.ndarray, major: np.ndarray) -> np.ndarray:
    """``np.lexsort((minor, major))`` (by ``major``, then ``minor``, ties in input order) for
    non-negative integer arrays, as one stable argsort of a combined key: several times faster on
    the tens of thousands of candidate matches of a frame."""
    minor, major = np.asarray(minor), np.asarray(major)
    if len(major) == 0:
        return np.zeros(0, np.intp)
    if minor.dtype.kind not in "iu" or major.dtype.kind not in "iu" or minor.min() < 0 or major.min() < 0:
        return np.lexsort((minor, major))
    span = int(minor.max()) + 1
    if int(major.max()) >= np.iinfo(np.int64).max // span:
        return np.lexsort((minor, major))
    return np.argsort(major.astype(np.int64) * span + minor.astype(np.int64), kind="stable")


def _unique_by_distance(pairs: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Keep, for every second index, the pair with the smallest distance."""
    if len(pairs) == 0:
        return pairs
    order = lexsort_int(dist, pairs[:, 1])
    p = pairs[order]
    first = np.ones(len(p), bool)
    first[1:] = p[1:, 1] != p[:-1, 1]
    return p[first]


def guided_match(
    pred_uv: np.ndarray,
    desc_a: np.ndarray,
    feats: Features,
    radius: float,
    max_hamming: int = 80,
    ratio: float = 0.9,
    valid: np.ndarray | None = None,
    max_candidates: int = 32,
) -> np.ndarray:
    """Projection-guided matching: each predicted pixel takes the best keypoint within ``radius``
    (of its ``max_candidates`` nearest keypoints there).

    Args:
        pred_uv: (Na, 2) predicted pixels of the items to match (landmarks projected with a pose
            hypothesis); rows with non-finite values or ``valid == False`` are skipped.
        desc_a: (Na, 32) their descriptors.
        feats: the keypoints to search.
        radius: search radius in pixels (keypoints closer than it).
        max_candidates: at most this many nearest keypoints within the radius are compared.
    Returns:
        (K, 2) int64 pairs ``(i_a, i_feature)``, one-to-one (a keypoint claimed twice keeps the
        closer descriptor).
    """
    if max_candidates < 1:
        raise ValueError(f"max_candidates must be at least 1, got {max_candidates}")
    if len(feats) == 0 or len(pred_uv) == 0:
        return np.zeros((0, 2), np.int64)
    ok = np.all(np.isfinite(pred_uv), axis=1)
    if valid is not None:
        ok &= valid
    idx_a = np.nonzero(ok)[0]
    if len(idx_a) == 0:
        return np.zeros((0, 2), np.int64)
    k = min(len(feats), max_candidates)
    _, nb = cKDTree(feats.uv).query(pred_uv[idx_a], k=k, distance_upper_bound=radius)
    nb = nb.reshape(len(idx_a), k)
    hit = nb < len(feats)  # missing neighbours come back as len(feats)
    if not hit.any():
        return np.zeros((0, 2), np.int64)
    qa = np.broadcast_to(idx_a[:, None], nb.shape)[hit].astype(np.int64)
    qb = nb[hit].astype(np.int64)
    d = hamming(desc_a[qa], feats.descriptors[qb])
    # best and second best per item a
    order = lexsort_int(d, qa)
    qa, qb, d = qa[order], qb[order], d[order]
    first = np.ones(len(qa), bool)
    first[1:] = qa[1:] != qa[:-1]
    starts = np.nonzero(first)[0]
    best_a, best_b, best_d = qa[starts], qb[starts], d[starts]
    second_d = np.full(len(starts), np.inf)
    has_second = np.zeros(len(starts), bool)
    nxt = starts + 1
    inb = nxt < len(qa)
    has_second[inb] = qa[nxt[inb]] == best_a[inb]
    second_d[has_second] = d[nxt[has_second]]
    keep = (best_d <= max_hamming) & (best_d < ratio * second_d)
    pairs = np.stack([best_a[keep], best_b[keep]], 1)
    pairs = _unique_by_distance(pairs, best_d[keep])
    return pairs[np.argsort(pairs[:, 0])]
