"""The run-time pipeline: frames -> networks -> front end -> graph -> trajectories.

:class:`Pipeline` takes one frame at a time (:meth:`Pipeline.push`) and hands back its pose;
:meth:`Pipeline.finish` closes the graph and returns the trajectories.  Each frame goes through
the stages in order (:meth:`Pipeline._step`):

1. **networks** (:mod:`lvo.pipeline.networks`): the pose network's window of the last n frames;
2. **front end** (:mod:`lvo.pipeline.frontend`): initialize (Algorithm 1) or track;
3. **graph** (:meth:`Pipeline._graph_step`): node X(t), the network window's adjacent and composed
   between factors (its translations; each pair's rotation enters once, fused over the windows that
   predicted it and weighted by their spread: ``fusion.network_rotations``), the PnP relative pose
   of consecutive tracked frames, and on keyframes the reprojection factors and depth priors
   (:mod:`lvo.pipeline.landmarks`); one iSAM2 step; the graph is closed every
   ``graph.segment_frames`` frames (:mod:`lvo.graph.segments`);
4. **trajectories** (:meth:`Pipeline.finish`): the optimized poses (frames no factor reached are
   interpolated and counted), with network poses in the graph their translation detail from the
   network (:mod:`lvo.pipeline.detail`), the raw network chain, run statistics.

Before the first frame is processed, the networks are checked against two-view geometry on the
first frames (:mod:`lvo.pipeline.domain`); those frames are held until the check has decided the
:class:`~lvo.pipeline.types.Mode` and then processed in order, so a stream and
:func:`run_sequence` give the same result.

**One scale.** The map's unit is the depth network's: the depth-aided initializer seeds the first
landmarks with the predicted depth and the depth priors measure ``z = d_net`` in that unit, so
every keyframe pulls the map back to it and the tracker's scale drift is corrected (optimized
landmarks go back into the tracker's map).  The pose network, trained jointly with the depth
network, predicts translations in the same unit (:mod:`lvo.graph.scale` for networks trained
apart).  Network priors are weighted by their agreement with the geometry
(:mod:`lvo.pipeline.weighting`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import resource
import time
from collections.abc import Generator
from pathlib import Path
from typing import Any

import numpy as np

from ..config import validate
from ..data.frames import Frame
from ..data.kitti import KittiOdometrySequence
from ..data.source import evaluation_reference
from ..data.trajectory import Trajectory
from ..errors import InputError
from ..frontend.depth import sanitize_depth
from ..frontend.features import FrameFeatures
from ..geometry import se3
from ..graph.segments import SegmentedGraph
from .config import RunConfig, load_run_config
from .detail import network_detail
from .domain import DomainCheck, check_frames
from .frontend import NO_GRAY, NO_IMAGE, Tracking
from .landmarks import LandmarkAdmission
from .metric import MetricScale
from .networks import DepthCache, NetInputs, PoseWindows, SensorDepth
from .prefetch import Prefetch, Prepared
from .rotation_gain import PairRotations, apply_rotation_gain, rotation_gain
from .threads import one_blas_thread
from .types import FrameKind, FrontendResult, Mode, PoseEstimate, Predictor, RunResult, Sequence
from .weighting import Weighting

logger = logging.getLogger(__name__)

#: rad: the rotation sigma of the window factors under ``fusion.network_rotations: pairs`` (1000
#: nominal sigmas: they constrain the translations alone; each pair's rotation enters once)
FREE_ROT_SIGMA = 10.0
#: the pair rotation factors' translation sigma, in nominal translation sigmas (free: the windows carry it)
FREE_TRANS_SIGMA = 1000.0

__all__ = [
    "Pipeline",
    "run_sequence",
    "open_sequence",
    "load_predictor",
    "render_demo_sequence",
    "peak_memory_mb",
    "DEMO_SEQUENCE",
    "DEMO_FRAMES",
]


def peak_memory_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class Pipeline:
    """One run over one stream of frames.

    ``predictor``: the networks (None: geometry only).  ``mode``: None decides it with the start-up
    domain check (the first frames are held until it has); give it to skip the check.
    ``depth_source``: "network", or "sensor" (every frame carries ``Frame.depth`` in metres: RGB-D
    mode, the map metric; the pose network's factors only where its poses pass the check).
    ``camera_height``: metres; the trajectory comes out metric through the ground plane
    (:mod:`lvo.pipeline.metric`).  ``adapter``: an :class:`lvo.adapt.OnlineAdapter` on ``predictor``
    (one optimizer step between frames).  ``report_updates``: fill :attr:`PoseEstimate.updated` (one full
    graph estimate per frame).
    """

    def __init__(
        self,
        predictor: Predictor | None,
        config: RunConfig | None = None,
        *,
        name: str = "seq",
        mode: Mode | None = None,
        report_updates: bool = False,
        depth_source: str = "network",
        camera_height: float | None = None,
        adapter: Any = None,
    ):
        self.config = config if config is not None else load_run_config()
        validate(self.config, "run config")
        one_blas_thread()  # small products only: threads that spin cost more than they share (lvo.pipeline.threads)
        if depth_source not in ("network", "sensor"):
            raise ValueError(f"depth_source must be network or sensor, got {depth_source!r}")
        self.predictor = predictor
        self.name = name
        self.report_updates = report_updates
        self.sensor_depth = depth_source == "sensor"
        # online adaptation (lvo.adapt.OnlineAdapter): sees every frame, steps between frames, swaps the
        # predictor's weights as it goes
        self.adapter = adapter
        self.adapt_steps_per_frame = 1
        self.metric = MetricScale(camera_height) if camera_height is not None else None
        self.domain: dict = {"in_domain": predictor is not None, "rot_deg": None, "dir_deg": None, "pairs": 0}
        if predictor is None:
            mode = Mode.RGBD if self.sensor_depth else Mode.GEOMETRY_ONLY
        self.mode: Mode | None = mode
        dc = self.config.domain
        n = predictor.n_frames if predictor is not None else 0
        # frames the start-up check reads at most (none when it is off; fewer once its decision is settled)
        self._check_frames = max(1, check_frames(dc, n))
        self._held: list[Frame] = []
        self._check: DomainCheck | None = None  # the start-up check, while it reads the held frames
        # each frame's features and pose-network input, computed once for the check and the run
        keep = self._check_frames
        self.features = FrameFeatures(self.config.frontend, keep=keep)
        self.net_inputs = NetInputs(predictor, keep=keep) if predictor is not None else None
        self.times: list[float] = []
        self._t0: float | None = None
        self._reported: dict[int, np.ndarray] = {}
        self._pending: list[
            tuple[Frame, np.ndarray | None, np.ndarray | None]
        ] = []  # graph steps waiting for the first map (frame, window, motion)
        self._net_frames: set[int] = set()  # frames a network between factor reached
        self._detail_weights: dict | None = None  # the graph's and the network's weights per detail band
        fu = self.config.fusion
        # two-view rotations of frame pairs: the reference of the final trajectory's rotation gain
        self.pair_rotations = PairRotations(self.config.frontend, fu.rotation_gain_gap) if fu.rotation_gain else None
        self._rotation_gain: dict | None = None
        self._fill: dict[int, np.ndarray] = {}  # frames before the first localized one: extrapolated poses
        self._last_estimate: PoseEstimate | None = None
        self._windows_ahead: dict[int, np.ndarray] = {}  # pose-network windows predicted ahead, by last frame
        self.prepared_ahead = 0  # frames prepared on a second core (lvo.pipeline.prefetch)
        self.prefetch_balance: dict | None = None  # how that second core's work went (Prefetch.frames)
        if mode is not None:
            self._build(mode, pose_ok=mode is Mode.FULL)

    # ------------------------------------------------------------------ set-up
    def _build(self, mode: Mode, pose_ok: bool, detail: bool | None = None) -> None:
        """The stages for ``mode``; ``pose_ok``: the pose network passed the start-up check (its motion
        guides tracking and enters the graph).  ``detail``: the final trajectory takes its translation
        detail with the network's (:mod:`lvo.pipeline.detail`; default: where its factors are in)."""
        cfg = self.config
        self.mode = mode
        depth_on = mode in (Mode.FULL, Mode.RGBD)  # depth-aided initialization, seeded landmarks, priors
        self.guided = pose_ok and self.predictor is not None  # network motion as guesses and weights
        self.depth_priors = depth_on and cfg.fusion.use_depth_priors
        self.use_net = self.guided and cfg.fusion.use_network_poses
        self.net_detail = self.use_net if detail is None else bool(detail and self.predictor is not None)
        tracker_cfg = cfg.tracker
        if not depth_on:  # without depth seeding, triangulation is the only source of landmarks
            # and their tracks the only hold on the map's scale: the ones descriptor matching misses
            # are followed by optical flow (docs/experiments.md, 2026-12-25)
            tracker_cfg = dataclasses.replace(
                tracker_cfg,
                triangulate_min_parallax_deg=float(cfg.tracking.parallax_without_depth_deg),
                flow=tracker_cfg.flow or cfg.tracking.flow_without_depth,
            )
        if mode is Mode.RGBD:  # the sensor's depth is metric: it sets the map's unit, it is not rescaled to it
            tracker_cfg = dataclasses.replace(tracker_cfg, metric_depth=True)
        if not depth_on and self.pair_rotations is not None:
            # the rotation gain is a depth-seeded map's (lvo.pipeline.rotation_gain): a triangulated map's
            # rotations are the two-view geometry's own, so no pair is measured for it
            self.pair_rotations.stop()
        self.depth_fn: DepthCache | SensorDepth | None = None
        if mode is Mode.RGBD:
            self.depth_fn = SensorDepth()
        elif mode is Mode.FULL and self.predictor is not None:
            self.depth_fn = DepthCache(self.predictor)
        # the metric scale reads depth even where the run does not use it (geometry first)
        self.metric_depth: DepthCache | SensorDepth | None = None
        if self.metric is not None:
            self.metric_depth = (
                self.depth_fn if self.depth_fn is not None or self.predictor is None else DepthCache(self.predictor)
            )
        self.windows = (
            PoseWindows(self.predictor, self.net_inputs, ahead=self._windows_ahead)
            if self.predictor is not None
            else None
        )
        self.n_win = self.predictor.n_frames if self.predictor is not None else 0
        self.tracking = Tracking(
            cfg.tracking, cfg.frontend, cfg.init, tracker_cfg, self.depth_fn, depth_on, self.guided, self.features
        )
        self.weighting = Weighting(
            cfg.weighting,
            cfg.graph,
            cfg.fusion,
            self.guided,
            self.use_net,
            # the map's unit is not the network's (sensor depth): the ratio is measured
            running_scale=mode is Mode.RGBD,
        )
        self.graph = SegmentedGraph(cfg.graph, self.n_win)
        self.landmarks = LandmarkAdmission(cfg.landmarks, self.weighting, self.depth_priors, self.pose_of)
        self.keyframes: list[int] = []
        self.last_pose = np.eye(4)
        self.metric_unit = mode is not Mode.RGBD  # sensor depth: the map is metric from the start
        logger.info("%s: mode %s%s", self.name, mode.value, ", network poses" if self.use_net else "")

    def _decide_mode(self) -> None:
        """The start-up domain check's decision (its pairs compared as the held frames came in), then
        the held frames in order."""
        assert self._check is not None
        held, self._held = self._held, []
        self.domain = self._check.result()
        self._check = None
        # the depth network decides the map (depth-aided or ORB-only), the pose network its factors beside
        # a depth-aided or metric map; beside an ORB-only map they made kitti_mini worse even where they
        # passed (docs/experiments.md), but its steps still fuse into the final trajectory's detail
        pose_ok = bool(self.domain["pose_in_domain"])
        if self.sensor_depth:
            self._build(Mode.RGBD, pose_ok=pose_ok)
        elif self.domain["depth_in_domain"]:
            self._build(Mode.FULL, pose_ok)
        else:
            self._build(Mode.GEOMETRY_FIRST, False, detail=pose_ok)
        for frame in held:
            self._step(frame)
        # the held frames are through: remember only the current frame from here on
        self.features.trim(1)
        if self.net_inputs is not None:
            self.net_inputs.trim(1)

    # ------------------------------------------------------------------ streaming
    def accept(self, prepared: Prepared) -> None:
        """What was computed ahead for the next frame (:class:`lvo.pipeline.prefetch.Prefetch`), into
        the stages' caches; that frame is pushed next."""
        image = prepared.frame.image
        self.prepared_ahead += 1
        self.features.put(prepared.features)
        if self.net_inputs is not None and prepared.net_input is not None:
            self.net_inputs.put(image, prepared.net_input)
        if prepared.window is not None:
            self._windows_ahead[int(prepared.frame.index)] = prepared.window

    def push(self, frame: Frame) -> PoseEstimate:
        """Process the next frame; its pose (a guess while the start-up check holds the first frames)."""
        t = len(self.times)
        if frame.index != t:  # the stages index frames by their position in the stream
            frame = dataclasses.replace(frame, index=t)
        if self._t0 is None:
            self._t0 = time.perf_counter()
        self.times.append(float(frame.timestamp))
        if self.mode is None:
            self._held.append(frame)
            if self._check is None:
                assert self.predictor is not None
                sensor = (lambda f: f.depth) if self.sensor_depth else None
                self._check = DomainCheck(
                    self.predictor,
                    self.config.frontend,
                    self.config.domain,
                    depth_of=sensor,
                    features=self.features,
                    net_inputs=self.net_inputs,
                    # its windows are the run's, but not where online adaptation changes the weights first
                    windows=self._windows_ahead if self.adapter is None else None,
                )
            self._check.add(frame)  # the check goes on while the frames are held, not in a burst after
            if not self._check.decided:  # at most _check_frames frames
                return PoseEstimate(t, frame.timestamp, np.eye(4), False, "held")
            self._decide_mode()
            assert self._last_estimate is not None
            estimate = self._last_estimate
        else:
            estimate = self._step(frame)
        if self.report_updates:
            estimate.updated = self._updates(t)
        return estimate

    def _step(self, frame: Frame) -> PoseEstimate:
        t = frame.index
        if self.adapter is not None:
            self.adapter.observe(frame)
            self.adapter.step_budget(steps=self.adapt_steps_per_frame)
        if isinstance(self.depth_fn, SensorDepth):
            self.depth_fn.add(frame)
        adj = self.windows.push(t, frame.image) if self.windows is not None else None
        motion = self.weighting.scaled(adj[-1]) if adj is not None and self.weighting.scale_ready() else None
        front = self.tracking.step(t, frame, motion, self.pose_of)
        if self.pair_rotations is not None and (ff := self.features.cached(t)) is not None:
            self.pair_rotations.observe(t, ff)  # the frame as the front end detected it
        if front is not None and front.init_depths is not None and self.metric_unit:
            self.weighting.set_unit(front.init_depths, self.config.tracking.nominal_depth)
        if front is None and not self.tracking.initialized and self.config.tracking.recover_frames > 0:
            # before the first map: the graph waits for the poses the map will recover (the frame without
            # its images: a waiting frame is never a keyframe, and a long start would fill the memory)
            light = dataclasses.replace(frame, image=NO_IMAGE, gray=NO_GRAY, depth=None)
            self._pending.append((light, adj, motion))
            if len(self._pending) > self.config.tracking.recover_frames:
                self._graph_step(*self._pending.pop(0), None)
            self._last_estimate = PoseEstimate(t, frame.timestamp, self.last_pose, False, "pending")
            return self._last_estimate
        self._flush_pending()
        self._graph_step(frame, adj, motion, front)
        kept = self.graph.maybe_close(t)
        if kept is not None:
            self.landmarks.keep_first_seen_at(kept)
        kind = "lost" if front is None else front.kind.value
        self._last_estimate = PoseEstimate(t, frame.timestamp, self.last_pose, front is not None, kind)
        return self._last_estimate

    def _flush_pending(self) -> None:
        """The graph steps of the frames before the first map, in order (their recovered poses now
        in the front end's ``tracked``)."""
        pending, self._pending = self._pending, []
        tracked = self.tracking.tracked
        first = min((f.index for f, _, _ in pending if f.index in tracked), default=None)
        if first is not None:
            # the frames before the first localized one: its motion extrapolated backwards (flagged as
            # unestimated), so the graph stays connected and no frame sits at the origin
            step = se3.relative(tracked[first], tracked[first + 1]) if first + 1 in tracked else np.eye(4)
            back = se3.invert(step)
            T = tracked[first]
            for i in range(first - 1, pending[0][0].index - 1, -1):
                T = T @ back
                self._fill[i] = T
        for frame, adj, motion in pending:
            self._graph_step(frame, adj, motion, None)

    def _updates(self, t: int) -> dict[int, np.ndarray]:
        """Earlier frames of the live segment whose estimate moved since last reported."""
        out = {}
        for i, T in self.graph.current.committed_poses().items():
            prev = self._reported.get(i)
            if i < t and (prev is None or not np.array_equal(prev, T)):
                out[i] = T
            self._reported[i] = T
        return out

    # ------------------------------------------------------------------ the graph
    def pose_of(self, t: int) -> np.ndarray:
        """The current estimate of frame ``t``: the graph's, else the front end's, else the last pose."""
        T = self.graph.pose_of(t)
        return T if T is not None else self.tracking.tracked.get(t, self.last_pose)

    def _graph_step(
        self, frame: Frame, adj: np.ndarray | None, motion: np.ndarray | None, front: FrontendResult | None
    ) -> None:
        t = frame.index
        g = self.graph.current
        w, fu = self.weighting, self.config.fusion
        tracked = self.tracking.tracked
        # node t with its initial guess
        if t in tracked:
            guess = tracked[t]
        elif t in self._fill:
            guess = self._fill[t]
        elif motion is not None and g.has_node(t - 1) and self.guided:
            guess = g.pose(t - 1) @ motion
        else:
            guess = self.last_pose
        if not g.add_node(t, guess, prior=(t == 0)):
            g.add_node(t, self.last_pose, prior=(t == 0))
        init = front is not None and front.kind is FrameKind.INIT
        T_geo = se3.relative(tracked[t - 1], tracked[t]) if t in tracked and (t - 1) in tracked and not init else None
        # how well the network agrees with the geometry, and the scale between them
        if adj is not None and T_geo is not None:
            w.observe_pair(adj[-1], T_geo, t)
        if T_geo is not None and (t - 2) in tracked:
            w.observe_velocity(se3.relative(tracked[t - 2], tracked[t - 1]), T_geo)
        # the network window: adjacent and composed between factors (under network_rotations: pairs their
        # translations, and the rotation of the pair that no later window holds, fused over its windows)
        net_factors = self.use_net and w.scale_ready()
        pairs = fu.network_rotations == "pairs"
        if net_factors and (adj is not None or pairs):
            gc = self.config.graph
            sig, mult = w.network_sigmas(gc.rot_sigma, gc.trans_sigma)
            if adj is not None:
                if pairs:  # the windows carry translations; each pair's rotation goes in once, below
                    sig = np.concatenate([np.full(3, FREE_ROT_SIGMA), sig[3:]])
                g.add_window(
                    list(range(t - self.n_win + 1, t + 1)),
                    adj,
                    sigmas=sig,
                    sigma_scale=mult,
                    translation_scale=w.net_scale(),
                )
                self._net_frames.update(range(t - self.n_win + 1, t + 1))
            if pairs:  # the pair no later window holds (also when this frame's window failed)
                self._network_rotation(t - self.n_win + 1, mult)
        # geometry between consecutive tracked frames
        if T_geo is not None:
            g.add_between(t - 1, t, T_geo, sigmas=self._geometry_sigmas(), source="geometry")
        elif t > 0 and g.has_node(t - 1) and not init:
            # no geometry between t-1 and t: bridge them with constant velocity, weighted by how well it
            # predicted PnP so far; beside network factors (weighted by the same measure) only once measured
            sig, measured = w.bridge_sigmas(fu.bridge_rot_sigma, fu.bridge_trans_sigma)
            if measured or not net_factors:
                g.add_between(t - 1, t, self._bridge(t), sigmas=sig, source="bridge")
        if front is not None and init:
            # the initialization's relative pose: with the first prior it fixes the map's gauge and scale
            if g.calibration is None:
                g.set_calibration(front.intrinsics.K)
            ref = front.ref_index
            if ref is not None and g.has_node(ref) and ref != t:
                g.add_between(
                    ref,
                    t,
                    front.T_ref_cur,
                    sigmas=w.sigmas(fu.geometry_rot_sigma, fu.geometry_trans_sigma),
                    source="geometry",
                )
        if front is not None and self.tracking.recoveries:
            self._add_recovered(t, init, T_geo is not None)
        if front is not None and front.is_keyframe:
            self.keyframes.append(t)
            depth_map = sanitize_depth(self.depth_fn(frame.image)) if self.depth_priors and self.depth_fn else None
            self.landmarks.add_keyframe(g, t, front, depth_map)
            if init:
                for prev in front.new_landmarks.other_views():
                    if g.has_node(prev) and prev not in self.keyframes:
                        self.keyframes.append(prev)
            if self.metric is not None and self.metric_depth is not None:
                d = depth_map if depth_map is not None else sanitize_depth(self.metric_depth(frame.image))
                if d is not None:
                    self.metric.observe(t, d, frame.intrinsics, front)
        # one iSAM2 step per frame: iSAM2 takes one Gauss-Newton step per update, so fewer updates
        # also means less convergence
        g.update()
        if not g.is_committed(t):
            self.last_pose = guess
            return
        self.last_pose = g.pose(t)
        if front is not None and front.is_keyframe:
            # local mapping: the tracker continues from the optimized pose and landmarks
            self.tracking.tracker.set_pose(self.last_pose)
            if fu.keyframe_pose_from_graph:
                tracked[t] = self.last_pose
            if fu.feedback_landmarks:
                ids, pts = g.landmark_estimates(front.landmark_ids)
                if len(ids):
                    self.tracking.tracker.update_landmarks(ids, pts)

    def _network_rotation(self, i: int, mult: float) -> None:
        """Pair (i, i+1)'s rotation as the windows predicted it (:meth:`PoseWindows.take_pair`): one
        between factor, its rotation sigma ``sqrt(floor^2 + (gain x spread)^2)`` times the network's
        disagreement multiplier, the floor the network's measured rotation noise (the configured
        ``graph.rot_sigma`` before it is measured, and for a pair one window predicted), its
        translation left free (the windows' factors carry it)."""
        assert self.windows is not None
        fused = self.windows.take_pair(i)
        g = self.graph.current
        if fused is None or not (g.has_node(i) and g.has_node(i + 1)):
            return
        T, spread, _ = fused
        w, gc = self.weighting, self.config.graph
        floor = w.network_rotation_noise()
        if floor is None or not np.isfinite(spread):  # not measured yet, or one window's prediction
            rot = np.full(3, gc.rot_sigma)
        else:
            rot = np.sqrt(floor**2 + (self.config.fusion.network_spread_gain * spread) ** 2)
        trans = np.full(3, FREE_TRANS_SIGMA * gc.trans_sigma * w.unit)
        g.add_between(i, i + 1, w.scaled(T), sigmas=np.concatenate([rot, trans]), sigma_scale=mult, source="network")

    def _flush_network_rotations(self) -> None:
        """At the end: the last pairs' rotations, from the windows that came (fewer than n-1), into
        the live segment (one iSAM2 step).  Where a graph segment closes, the n-2 pairs before its last
        frame get theirs in the next segment, where both nodes are fixed: those pairs go without (taking
        them into the closing segment, tried, bent seed 0 of the 4,541-frame run by 8.8 deg at a frame)."""
        if self.windows is None or self.config.fusion.network_rotations != "pairs" or not self.use_net:
            return
        if not self.weighting.scale_ready():
            return
        pending = self.windows.pending_pairs()
        if not pending:
            return
        _, mult = self.weighting.network_sigmas(self.config.graph.rot_sigma, self.config.graph.trans_sigma)
        for i in pending:
            self._network_rotation(i, mult)
        self.graph.current.update()

    def _geometry_sigmas(self) -> np.ndarray:
        """The sigmas of a PnP relative pose: beside the networks the PnP translation carries the map's
        drifting scale and is loosened by their measured agreement (a sensor-depth map does not drift)."""
        w, fu = self.weighting, self.config.fusion
        loose = self.use_net and self.mode is not Mode.RGBD
        trans = (
            w.fused_geometry_trans_sigma(fu.geometry_trans_sigma, fu.geometry_trans_sigma_fused)
            if loose
            else fu.geometry_trans_sigma
        )
        return w.geometry_sigmas(fu.geometry_rot_sigma, trans)

    def _add_recovered(self, t: int, init: bool, geometry_added: bool) -> None:
        """Frame ``t`` localized frames lost before it (a re-initialization, or tracking resumed): their
        PnP poses, chained with the frame before them and ``t``, as relative poses into the graph (their
        nodes hold the constant-velocity bridge of the time they were lost).  The pairs this step
        already measured are left out: the re-initialization's own, or PnP's ``t-1 -> t``."""
        g, tracked = self.graph.current, self.tracking.tracked
        for before, cur, done in self.tracking.recoveries:
            chain = sorted({*done, before, cur})
            skip = {(before, cur)} if init else ({(t - 1, t)} if geometry_added else set())
            for a, b in zip(chain, chain[1:]):
                if (a, b) not in skip and g.has_node(a) and g.has_node(b):
                    g.add_between(
                        a, b, se3.relative(tracked[a], tracked[b]), sigmas=self._geometry_sigmas(), source="geometry"
                    )
        self.tracking.recoveries.clear()

    def _bridge(self, t: int) -> np.ndarray:
        """The motion that bridges ``t-1`` and ``t``: from the backward extrapolation before the first
        localized frame, else constant velocity."""
        if t - 1 in self._fill:
            T_t = self._fill.get(t, self.tracking.tracked.get(t))
            if T_t is not None:
                return se3.relative(self._fill[t - 1], T_t)
        return self._velocity(t)

    def _velocity(self, t: int) -> np.ndarray:
        g = self.graph.current
        if g.has_node(t - 2) and g.has_node(t - 1):
            return se3.relative(g.pose(t - 2), g.pose(t - 1))
        return np.eye(4)

    # ------------------------------------------------------------------ the end
    def finish(
        self, ground_truth: Trajectory | None = None, evaluation: str = "frames", max_diff: float = 0.02
    ) -> RunResult:
        """Close the run: the optimized and raw trajectories (one pose per pushed frame, the first the
        identity) and the run statistics.  ``ground_truth`` is attached: with ``evaluation="frames"``
        one pose per frame (cut to the frames pushed), with ``"timestamps"`` as it is (associated by
        time within ``max_diff`` seconds when evaluated)."""
        n = len(self.times)
        if n < 2:
            raise InputError(f"a sequence needs at least 2 frames, {n} were given", self.name)
        if self.mode is None:
            self._decide_mode()
        self._flush_pending()
        self._flush_network_rotations()
        t_end_online = time.perf_counter()
        final = self.graph.final_poses(batch_lm=self.config.batch_lm)
        times = np.asarray(self.times, dtype=np.float64)
        known = np.array(sorted(final), dtype=np.int64)
        if len(known) == 0:
            est = np.tile(np.eye(4), (n, 1, 1))
        else:
            est = se3.interpolate(times[known], np.array([final[i] for i in known]), times)
        half = self.config.fusion.network_detail_frames
        if self.net_detail and half > 0 and self.windows is not None and self.windows.raw_adj:
            adj = self.windows.raw_adj
            steps = np.array([adj.get(i, np.eye(4)) for i in range(n - 1)])
            est, w = network_detail(est, steps, half, valid=[i in adj for i in range(n - 1)])
            self._detail_weights = {
                "halves": w["halves"],
                "graph": np.round(w["graph"], 4).tolist(),
                "network": np.round(w["network"], 4).tolist(),
            }
        if self.pair_rotations is not None and self.pair_rotations.enabled:
            M, self._rotation_gain = rotation_gain(est, self.pair_rotations.rotations, self.pair_rotations.gap)
            est = apply_rotation_gain(est, M)
        elif self.pair_rotations is not None:
            self._rotation_gain = {
                "pairs": 0,
                "gap": self.pair_rotations.gap,
                "applied": False,
                "axes": [],
                "skipped": "a map without depth seeding: its rotations are the two-view geometry's own",
            }
        est = se3.invert(est[0]) @ est  # first pose is the identity (KITTI convention)
        verdict, why = self._verdict(n)
        if verdict == "static":  # the images say the camera stood still, whatever the network chained
            logger.warning("%s: %s; the optimized trajectory is the camera at rest", self.name, why)
            est = np.tile(np.eye(4), (n, 1, 1))
        raw_poses = self.windows.raw_chain(n) if self.windows is not None else None
        if self.metric is not None:  # map (and network) units -> metres
            est = self.metric.apply(est, "map")
            if raw_poses is not None:
                raw_poses = self.metric.apply(raw_poses, "depth")
        assert self._t0 is not None
        seconds = time.perf_counter() - self._t0
        seconds_online = t_end_online - self._t0
        sources = self.sources(n)
        optimized = Trajectory(est, times, name=f"{self.name}_optimized")
        raw = None if raw_poses is None else Trajectory(raw_poses, times, name=f"{self.name}_raw")
        gt = ground_truth
        if gt is not None and evaluation == "frames" and len(gt) != n:
            gt = Trajectory(gt.poses[:n], gt.timestamps[:n] if gt.timestamps is not None else times, name=gt.name)
        return RunResult(
            self.name,
            raw,
            optimized,
            gt,
            self._stats(n, len(known), seconds, seconds_online, sources),
            evaluation,
            max_diff,
            sources,
        )

    def _verdict(self, n: int) -> tuple[str, str]:
        """Whether the run means anything: "ok", "static" (the camera did not move), "no_geometry" (no
        initialization) or "few_estimated" (the front end estimated under :data:`MIN_ESTIMATED` of the frames)."""
        tr = self.tracking
        if not tr.init_frames:
            if tr.init_attempts and tr.init_no_motion >= 0.9 * tr.init_attempts:
                return "static", (
                    f"the camera did not move: {tr.init_no_motion} of {tr.init_attempts} "
                    "initialization attempts found no motion"
                )
            return "no_geometry", f"the geometry never started: no initialization in {n} frames"
        if tr.tracked and len(tr.static_frames) >= 0.9 * len(tr.tracked):
            return "static", f"the camera did not move: {len(tr.static_frames)} of {len(tr.tracked)} frames static"
        if len(tr.tracked) < MIN_ESTIMATED * n:
            return "few_estimated", (
                f"the front end estimated {len(tr.tracked)} of {n} frames (under "
                f"{MIN_ESTIMATED:.0%}); the rest are interpolated or guessed"
            )
        return "ok", ""

    def sources(self, n: int) -> list[str]:
        """Where each of the first ``n`` frames' pose came from (:attr:`RunResult.sources`)."""
        tr = self.tracking
        init = {int(i) for i in tr.init_indices}
        recovered = set(tr.recovered)
        out = []
        for t in range(n):
            if t in init:
                out.append("init")
            elif t in recovered:
                out.append("recovered")
            elif t in tr.tracked:
                out.append("tracked")
            elif t in self._net_frames:
                out.append("network")
            else:
                out.append("unestimated")
        return out

    def _stats(self, n: int, n_known: int, seconds: float, seconds_online: float, sources: list[str]) -> dict:
        assert self.mode is not None
        gs = self.graph.stats()
        tr = self.tracking
        verdict, why = self._verdict(n)
        # no measurement reached them (neither the front end nor a network factor): bridged or interpolated
        unestimated = [t for t, src in enumerate(sources) if src == "unestimated"]
        return {
            "verdict": verdict,
            "verdict_reason": why,
            "mode": self.mode.value,
            "frames": n,
            "seconds": seconds,
            "fps": n / seconds if seconds > 0 else None,
            "fps_online": n / seconds_online if seconds_online > 0 else None,
            "frames_prepared_ahead": self.prepared_ahead,
            "prefetch_balance": self.prefetch_balance,
            "keyframes": len(set(self.keyframes)),
            "keyframes_list": sorted(set(self.keyframes)),
            "frames_lost": len(tr.lost),
            "lost_frames": tr.lost[:200],
            "frames_interpolated": int(n - n_known),
            "frames_unestimated": len(unestimated),
            "unestimated_frames": unestimated[:200],
            "frames_recovered": len(tr.recovered),
            "frames_tracked": len(tr.tracked),
            "landmarks_followed": tr.followed / tr.observations if tr.observations else 0.0,
            "frames_static": len(tr.static_frames),
            "init_frames": tr.init_frames,
            "initializations": len(tr.init_frames),
            "network_failures": self.windows.failures if self.windows is not None else 0,
            "network_scale": self.weighting.net_scale(),
            "network_scale_measured": self.weighting.measured_scale(),
            "network_sigma_multiplier": self.weighting.net_multiplier() if self.predictor is not None else None,
            "bridge_sigma_multiplier": self.weighting.bridge_multiplier(),
            "network_rotation_multiplier": (
                self.weighting.net_rotation_multiplier() if self.predictor is not None else None
            ),
            **self.weighting.noise_stats(),
            "domain_check": self.domain,
            "depth_calls": self.depth_fn.calls if self.depth_fn is not None else 0,
            "landmarks": gs["landmarks"],
            "rejected_factors": gs["rejected_total"],
            "graph_segments": gs["segments"],
            "failed_updates": gs["failed_updates"],
            "graph_qr_switches": gs["qr_switches"],
            "network_poses": self.use_net,
            "network_detail_frames": self.config.fusion.network_detail_frames if self.net_detail else 0,
            "network_detail_weights": self._detail_weights,
            "rotation_gain": self._rotation_gain,
            "depth_source": "sensor" if self.sensor_depth else ("network" if self.predictor is not None else None),
            **(self.metric.stats() if self.metric is not None else {}),
            **(
                {"adapt_online_steps": self.adapter.adaptation.steps, "adapt_online_seconds": self.adapter.seconds}
                if self.adapter is not None
                else {}
            ),
            "peak_mb": peak_memory_mb(),
        }


#: below this fraction of frames estimated by the front end a run is not reported as a result
MIN_ESTIMATED = 0.5


def run_sequence(
    seq: Sequence,
    predictor: Predictor | None,
    config: RunConfig | None = None,
    max_frames: int | None = None,
    progress: bool = True,
    depth_source: str = "network",
    camera_height: float | None = None,
    adapter: Any = None,
    prefetch: bool | None = None,
) -> RunResult:
    """Run the pipeline over a sequence (``len``, ``[i] -> Frame``, ``name``, ``times``,
    ``ground_truth``).  ``predictor`` None: the geometry-only pipeline (ORB initialization,
    PnP, reprojection factors; no network factors, no depth priors).  ``depth_source``,
    ``camera_height`` and ``adapter``: see :class:`Pipeline`.  ``prefetch``: prepare the next frame on a
    second core (:mod:`lvo.pipeline.prefetch`; the trajectories are the same either way); None: the
    config's ``prefetch``."""
    n = len(seq) if max_frames is None else min(len(seq), int(max_frames))
    if n < 2:
        raise InputError("a sequence needs at least 2 frames", seq.dir)
    if predictor is not None and n < predictor.n_frames:
        raise InputError(f"the pose network needs {predictor.n_frames} frames, the sequence has {n}", seq.dir)
    if camera_height is not None and predictor is None and depth_source != "sensor":
        raise InputError("--camera-height needs depth: a network or --depth-source sensor", seq.dir)
    pipe = Pipeline(
        predictor, config, name=str(seq.name), depth_source=depth_source, camera_height=camera_height, adapter=adapter
    )
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc=f"lvo-run {seq.name}", unit="frame", dynamic_ncols=True)
    # the next frame's reading, detection and network passes on a second core (not with online adaptation,
    # whose weights change between frames)
    ahead = pipe.config.prefetch if prefetch is None else prefetch
    frames: Generator[Any, None, None] = (
        Prefetch(seq, n, pipe, ahead=pipe.config.prefetch_frames).frames()
        if ahead and adapter is None
        else (seq[t] for t in range(n))
    )
    with contextlib.closing(frames):
        for t, frame in enumerate(frames):
            pipe.push(frame)
            if bar is not None:
                bar.update(1)
                if t % 10 == 0 and pipe.mode is not None:
                    bar.set_postfix(kf=len(set(pipe.keyframes)), lost=len(pipe.tracking.lost))
    if bar is not None:
        bar.close()
    return pipe.finish(*evaluation_reference(seq))


# --------------------------------------------------------------------------- inputs
def open_sequence(
    root: str | Path,
    name: str,
    config: RunConfig | None = None,
    *,
    stride: int = 1,
    start: int = 0,
    end: int | None = None,
    depth: bool = False,
) -> Sequence:
    """A KITTI-layout sequence at its native resolution (the front end picks its own size), every
    image header checked; its depth maps only with ``depth`` (``--depth-source sensor``);
    frames ``start, start + stride, ...`` before ``end``."""
    from ..data.source import FrameSelection

    if Path(name).name != name or name in ("", ".", ".."):
        raise InputError("a sequence is a folder name under ROOT/sequences, not a path", f"--sequence {name}")
    camera = None if config is None else config.camera
    seq = KittiOdometrySequence(root, name, camera=camera, load_depth=depth, check_readable=True)
    if depth and not seq.has_depth:
        raise InputError("--depth-source sensor needs a depth/ folder", seq.dir)
    if (stride, start, end) != (1, 0, None):
        return FrameSelection(seq, stride, start, end)
    return seq


def load_predictor(checkpoint: str | Path | None = None, threads: int = 1) -> Predictor:
    """The networks (the shipped demo model when ``checkpoint`` is None).

    One intra-op thread by default: the networks see one small image (or window) at a time, where
    a second thread gains little, and OpenMP threads spin badly when another process shares the
    cores (see docs/experiments.md)."""
    from ..nets.inference import NetworkPredictor

    return NetworkPredictor.from_checkpoint(checkpoint, threads=threads)


DEMO_SEQUENCE = 9
DEMO_FRAMES = 200


def render_demo_sequence(out: Path, frames: int = DEMO_FRAMES, progress: bool = True) -> tuple[Path, list[str]]:
    """Render synthetic sequence 09 (held out from the demo model's training) for ``lvo-run --demo``."""
    from ..data.synthetic import sequence_name, write_synthetic_dataset

    write_synthetic_dataset(
        out,
        [DEMO_SEQUENCE],
        frames=frames,
        height=128,
        width=416,
        texture="normal",
        lighting="normal",
        seed=0,
        progress=progress,
    )
    return out, [sequence_name(DEMO_SEQUENCE)]
