"""lvo-serve and lvo-stream: the streamed trajectory equals the offline one, sessions are isolated,
limits, tokens and faults are handled without taking the server down, SIGTERM stops cleanly, and
the live view shows the sessions (headless Chromium).

Every server here listens on 127.0.0.1 on a port it picks itself; every wait is bounded.
"""
from __future__ import annotations

import asyncio
import base64
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from lvo.data.source import open_input
from lvo.data.trajectory import read_kitti, read_tum
from lvo.serve import protocol as P

REPO = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
TOKEN = "s3cret-token-for-tests-0123456789"


# --------------------------------------------------------------------------- helpers
class Server:
    """``lvo-serve`` in a child process on a free localhost port."""

    def __init__(self, tmp: Path, *args: str, token: str | None = None):
        self.log = tmp / f"server-{time.monotonic_ns()}.log"
        cmd = [sys.executable, "-m", "lvo.cli.serve", "--port", "0", *args]
        if token is not None:
            tf = tmp / "token.txt"
            tf.write_text(token + "\n")
            tf.chmod(0o600)
            cmd += ["--token-file", str(tf)]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=open(self.log, "w"), text=True, env=ENV,
                                     cwd=tmp)
        line: list[str] = []
        reader = threading.Thread(target=lambda: line.append(self.proc.stdout.readline()), daemon=True)
        reader.start()
        reader.join(120)
        m = re.search(r"http://127\.0\.0\.1:(\d+)/", line[0] if line else "")
        if not m:
            self.proc.kill()
            raise AssertionError(f"lvo-serve did not start: {line} {self.log.read_text()}")
        self.port = int(m.group(1))
        self.url = f"ws://127.0.0.1:{self.port}"
        self.http = f"http://127.0.0.1:{self.port}"
        self.token = token

    def get(self, path: str, auth: str | None = "bearer", timeout: float = 10):
        req = urllib.request.Request(self.http + path)
        if self.token and auth == "bearer":
            req.add_header("Authorization", f"Bearer {self.token}")
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.headers, r.read()

    def sessions(self) -> list[dict]:
        return json.loads(self.get("/api/sessions")[2])["sessions"]

    def session(self, sid: str) -> dict:
        return next(s for s in self.sessions() if s["id"] == sid)

    def health(self) -> dict:
        return json.loads(self.get("/api/health")[2])

    def wait_for(self, predicate, timeout: float = 60, what: str = "condition"):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            v = predicate()
            if v:
                return v
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {what}")

    def stop(self, timeout: float = 60) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
                raise AssertionError("lvo-serve did not stop on SIGTERM") from None
        return self.proc.returncode


def run(coro, timeout: float = 180):
    """Run a coroutine to completion, bounded in time."""
    return asyncio.run(asyncio.wait_for(coro, timeout))


def stream_cli(server: Server, *args: str, timeout: float = 180, **popen) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "lvo.cli.stream", "--server", server.url, "--no-progress", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=timeout, **popen)


def offline(seq, predictor):
    from lvo.pipeline import run_sequence

    return run_sequence(seq, predictor, progress=False)


async def ws_connect(server: Server, token: str | None = None):
    import aiohttp

    http = aiohttp.ClientSession()
    headers = {"Authorization": f"Bearer {token or server.token}"} if (token or server.token) else {}
    ws = await http.ws_connect(server.url + P.SESSION_PATH, headers=headers, max_msg_size=1 << 28)
    return http, ws


async def reply(ws, timeout: float = 30) -> dict:
    import aiohttp

    msg = await ws.receive(timeout=timeout)
    assert msg.type == aiohttp.WSMsgType.TEXT, (msg.type, ws.close_code)
    return P.loads(msg.data)


def open_message(frame, name: str = "raw") -> str:
    return P.dumps({"type": "open", "protocol": P.PROTOCOL, "name": name,
                    "camera": P.camera_to_wire(frame.intrinsics)})


def frame_message(frame, index: int | None = None, timestamp: float | None = None) -> bytes:
    data = P.encode_image(P.frame_pixels(frame))
    return P.pack_frame(frame.index if index is None else index,
                        frame.timestamp if timestamp is None else timestamp, data)


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def predictor():
    from lvo.pipeline import load_predictor

    return load_predictor()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """The demo model, no token, small limits for the oversize tests."""
    s = Server(tmp_path_factory.mktemp("serve"), "--max-sessions", "6", "--queue", "4",
               "--max-frame-bytes", str(2 << 20), "--max-message-bytes", str(4 << 20))
    yield s
    assert s.stop() == 0


@pytest.fixture(scope="module")
def geo_server(tmp_path_factory):
    """Geometry only, a token, drop-oldest with a short queue."""
    s = Server(tmp_path_factory.mktemp("serve-geo"), "--geometry-only", "--backpressure", "drop-oldest",
               "--queue", "2", token=TOKEN)
    yield s
    assert s.stop() == 0


@pytest.fixture(scope="module")
def synth_09(synth_root):
    return synth_root / "sequences" / "09"


# --------------------------------------------------------------------------- the protocol, no server
def test_frame_message_round_trip():
    msg = P.unpack_frame(P.pack_frame(7, 0.30000000000000004, b"\x89PNGdata"))
    assert (msg.index, msg.timestamp, msg.data) == (7, 0.30000000000000004, b"\x89PNGdata")
    for bad in (b"", b"LVOF", b"XXXX\x00\x00\x00\x02{}", b"LVOF\x00\x00\x00\x10{}",
                b"LVOF\x00\x00\x00\x02[]", b'LVOF\x00\x00\x00\x0e{"index": -1}'):
        with pytest.raises(P.ProtocolError) as e:
            P.unpack_frame(bad)
        assert e.value.code == P.E_MALFORMED and not e.value.fatal


def test_poses_travel_bit_exact():
    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, :4] = rng.normal(size=(3, 4)) * 10 ** rng.uniform(-8, 3, size=(3, 4))
    back = P.pose_from_wire(P.loads(P.dumps({"type": "x", "T": P.pose_to_wire(T)}))["T"])
    assert np.array_equal(back, T)
    assert P.dumps({"type": "x", "v": float("nan"), "a": np.float32(1.5)}) == '{"type":"x","v":null,"a":1.5}'


def test_camera_refusals():
    good = {"fx": 700.0, "fy": 700.0, "cx": 600.0, "cy": 180.0, "width": 1226, "height": 370}
    assert P.camera_from_wire(good, 8192).width == 1226
    for key, value in (("fx", -1.0), ("fy", float("inf")), ("cx", 5000.0), ("width", 12.5), ("height", 100000),
                       ("fx", "700"), ("width", True)):
        with pytest.raises(P.ProtocolError) as e:
            P.camera_from_wire({**good, key: value}, 8192)
        assert e.value.code == P.E_BAD_CAMERA and e.value.fatal


@pytest.mark.parametrize("layout", ["gray", "colour"])
def test_png_frames_arrive_identical(synth_09, layout):
    """What the server rebuilds from a PNG is the source's very frame (gray and colour sources)."""
    from lvo.data.frames import decoded_to_rgb, make_frame

    seq = open_input(synth_09, camera_name="0" if layout == "gray" else "2")
    f = seq[3]
    px = P.frame_pixels(f)
    assert px.ndim == (2 if layout == "gray" else 3)
    img = cv2.imdecode(np.frombuffer(P.encode_image(px), np.uint8), cv2.IMREAD_UNCHANGED)
    g = make_frame(3, f.timestamp, decoded_to_rgb(img), f.intrinsics, None)
    assert np.array_equal(g.image, f.image) and np.array_equal(g.gray, f.gray)


def test_shared_and_batched_predictor_match_direct_calls(predictor, synth_09):
    """Four threads at once through the lock and through the batcher get what direct calls give."""
    from concurrent.futures import ThreadPoolExecutor

    from lvo.serve.inference import BatchingPredictor, SharedPredictor

    seq = open_input(synth_09)
    imgs = [seq[i].image for i in range(8)]
    prepared = [predictor.prepare_images(im[None])[0] for im in imgs]
    windows = [prepared[k:k + predictor.n_frames] for k in range(4)]
    depth_ref = [predictor.predict_depth(imgs[k][None]) for k in range(4)]
    pose_ref = [predictor.predict_poses_prepared(w) for w in windows]
    for shared, exact in ((SharedPredictor(predictor), True), (BatchingPredictor(predictor, wait_s=0.05), False)):
        with ThreadPoolExecutor(4) as pool:
            depth = list(pool.map(lambda k, sp=shared: sp.predict_depth(imgs[k][None]), range(4)))
            poses = list(pool.map(lambda k, sp=shared: sp.predict_poses_prepared(windows[k]), range(4)))
        for k in range(4):
            if exact:
                assert np.array_equal(depth[k], depth_ref[k]) and np.array_equal(poses[k], pose_ref[k])
            else:   # a batched kernel may sum in another order
                assert depth[k].shape == depth_ref[k].shape
                assert np.allclose(depth[k], depth_ref[k], rtol=1e-4, atol=1e-5)
                assert np.allclose(poses[k], pose_ref[k], rtol=1e-4, atol=1e-6)
        stats = shared.stats()
        if not exact:
            assert stats["batches"] < 8 and stats["mean_batch"] > 1   # some calls did share a batch
        shared.close()


def test_session_prepared_frames_are_the_pipelines_own(predictor, synth_09):
    """A frame prepared on the session's second thread enters the pipeline's caches under its stream
    position: the pipeline detects nothing and builds no network input itself, a bad frame is refused
    in its turn, and the poses are those of frames decoded and pushed on the session thread alone."""
    from lvo.serve.session import Limits, Session

    src = open_input(synth_09)
    msgs = [P.FrameMessage(i, src[i].timestamp, P.encode_image(P.frame_pixels(src[i]))) for i in range(20)]

    async def send(msg):
        return None

    ahead, alone = (Session(name, "09", src[0].intrinsics, predictor, None, Limits(), "block", send)
                    for name in ("ahead", "alone"))
    try:
        for k, m in enumerate(msgs):
            if k == 10:  # a frame that does not decode, prepared like any other: refused when its turn comes
                bad = P.FrameMessage(99, m.timestamp - 0.001, b"not an image")
                with pytest.raises(P.ProtocolError, match="PNG or JPEG"):
                    ahead._decode_and_push(bad, ahead._prep.submit(ahead._prepare, bad))
            ahead._decode_and_push(m, ahead._prep.submit(ahead._prepare, m))
            alone._decode_and_push(m)
        assert ahead.pipe.prepared_ahead == len(msgs) and alone.pipe.prepared_ahead == 0
        assert ahead.pipe.features.misses == 0 and ahead.pipe.net_inputs.calls == 0
        assert alone.pipe.features.misses > 0 and alone.pipe.net_inputs.calls > 0
        assert ahead.indices == alone.indices == list(range(len(msgs)))
        got, ref = ahead.pipe.finish(None), alone.pipe.finish(None)
        np.testing.assert_array_equal(got.optimized.poses, ref.optimized.poses)
        np.testing.assert_array_equal(got.raw.poses, ref.raw.poses)
    finally:
        ahead.close()
        alone.close()


def test_drop_oldest_queue_keeps_the_newest():
    from lvo.serve.session import FrameQueue

    async def go():
        q = FrameQueue(2)
        dropped = []
        for i in range(5):
            ok, d = await q.put_frame(i, "drop-oldest")
            assert ok
            dropped += d
        await q.put_finish()
        got = [await q.get() for _ in range(3)]
        ok, _ = await q.put_frame(99, "drop-oldest")   # after finish: not queued
        return dropped, got[:2], ok

    dropped, kept, ok = run(go(), 10)
    assert dropped == [0, 1, 2] and kept == [3, 4] and not ok


def test_bind_and_token_rules(tmp_path):
    from lvo.errors import InputError
    from lvo.serve.client import session_url
    from lvo.serve.server import check_bind, read_token

    check_bind("127.0.0.1", None)
    check_bind("localhost", None)
    check_bind("::1", None)
    for host in ("0.0.0.0", "192.0.2.10", "example.org"):
        with pytest.raises(InputError, match="token"):
            check_bind(host, None)
        check_bind(host, TOKEN)
    (tmp_path / "short").write_text("abc\n")
    with pytest.raises(InputError, match="at least"):
        read_token(tmp_path / "short")
    with pytest.raises(InputError, match="not found"):
        read_token(tmp_path / "missing")
    assert session_url("127.0.0.1:9") == "ws://127.0.0.1:9/session"
    assert session_url("http://127.0.0.1:9/") == "ws://127.0.0.1:9/session"
    with pytest.raises(InputError):
        session_url("ftp://127.0.0.1:9")


def test_serve_refuses_beyond_localhost_without_token(tmp_path):
    r = subprocess.run([sys.executable, "-m", "lvo.cli.serve", "--host", "0.0.0.0", "--port", "0", "--geometry-only"],
                       capture_output=True, text=True, env=ENV, timeout=60)
    assert r.returncode == 2 and "--token-file" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "lvo.cli.serve", "--token", TOKEN], capture_output=True, text=True,
                       env=ENV, timeout=60)
    assert r.returncode == 2 and "unrecognized arguments" in r.stderr   # no token on the command line


def test_stream_without_server_is_a_clean_error(synth_09, tmp_path):
    import socket

    with socket.socket() as s:   # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = subprocess.run([sys.executable, "-m", "lvo.cli.stream", "--input", str(synth_09), "--server",
                        f"ws://127.0.0.1:{port}", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, env=ENV, timeout=60)
    assert r.returncode == 2 and "cannot reach the server" in r.stderr and "Traceback" not in r.stderr


# --------------------------------------------------------------------------- streaming against offline
@pytest.mark.slow
def test_stream_kitti_mini_equals_lvo_run(server, kitti_mini, tmp_path):
    """lvo-stream of kitti_mini seq1 through lvo-serve: the trajectories of lvo-run on the same
    frames, bit for bit, and the same report figures."""
    from lvo.cli.run import main as lvo_run

    seq_dir = kitti_mini / "sequences" / "seq1"
    out = tmp_path / "stream"
    r = stream_cli(server, "--input", str(seq_dir), "--rate", "max", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "0 dropped" in r.stdout
    assert lvo_run(["--root", str(kitti_mini), "--sequence", "seq1", "--out", str(tmp_path / "offline"),
                    "--no-progress"]) == 0
    seq = open_input(seq_dir)
    for kind in ("optimized", "raw"):
        got = read_kitti(out / f"seq1_{kind}.txt")
        ref = read_kitti(tmp_path / "offline" / f"seq1_{kind}.txt")
        assert got.poses.shape == (51, 4, 4)
        assert np.array_equal(got.poses, ref.poses), kind
        tum = read_tum(out / f"seq1_{kind}.tum")
        assert np.array_equal(tum.timestamps, seq.times)
        assert np.array_equal(tum.poses, read_tum(tmp_path / "offline" / f"seq1_{kind}.tum").poses)
    mine = json.loads((out / "report.json").read_text())
    theirs = json.loads((tmp_path / "offline" / "report.json").read_text())
    assert mine["estimates"] == theirs["estimates"]
    run_mine, run_theirs = mine["run"]["seq1"], theirs["run"]["seq1"]
    assert run_mine["frames_dropped"] == 0 and run_mine["mode"] == run_theirs["mode"]
    # every frame was decoded and detected on the session's second thread (on arrival, or while the
    # frame before it ran), and that changed nothing above
    assert run_mine["frames_prepared_ahead"] == 51
    assert run_mine["stream_fps"] > 0 and run_mine["latency_p95_ms"] >= run_mine["latency_median_ms"]
    for name in ("seq1_top_view.png", "seq1_error_over_distance.png", "report.md"):
        assert (out / name).is_file()


@pytest.mark.slow
def test_four_concurrent_clients(server, predictor, synth_09, synth_root):
    """Four sessions at once, each its own pipeline: every one equals its own offline run."""
    from lvo.serve.client import StreamOptions, stream_async

    specs = [(synth_09, {}), (synth_root / "sequences" / "10", {}), (synth_09, {"start": 10, "end": 60}),
             (synth_root / "sequences" / "10", {"stride": 2})]
    sources = [open_input(p, **kw) for p, kw in specs]

    async def go():
        return await asyncio.gather(*(stream_async(s, StreamOptions(server=server.url, rate="max", name=f"c{k}"))
                                      for k, s in enumerate(sources)))

    results = run(go(), 300)
    assert len({r.session for r in results}) == 4
    for src, res in zip(sources, results):
        ref = offline(src, predictor)
        assert res.run.stats["mode"] == ref.stats["mode"] == "full"
        assert np.array_equal(res.run.optimized.poses, ref.optimized.poses)
        assert np.array_equal(res.run.raw.poses, ref.raw.poses)
        # while streaming, every frame got a pose, and the held first frames came back as updates
        assert sorted(res.poses) == list(range(len(src)))
        assert sum(k == "held" for k in res.kinds.values()) > 0
    assert server.health()["sessions"] == 0


def test_disconnect_mid_run_frees_the_session(server, predictor, synth_09, tmp_path):
    """A client killed mid-stream frees its session; a session beside it finishes, correct."""
    from lvo.serve.client import StreamOptions, stream_async

    victim = subprocess.Popen([sys.executable, "-m", "lvo.cli.stream", "--server", server.url, "--no-progress",
                               "--input", str(synth_09), "--rate", "source", "--name", "victim",
                               "--out", str(tmp_path / "victim")], env=ENV, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        sid = server.wait_for(lambda: next((s["id"] for s in server.sessions() if s["name"] == "victim"
                                            and s["frames_processed"] >= 5 and s["state"] == "open"), None),
                              90, "the victim session")
        src = open_input(synth_09, end=40)

        async def other():
            task = asyncio.ensure_future(stream_async(src, StreamOptions(server=server.url, rate="max", name="other")))
            await asyncio.sleep(0.5)
            victim.kill()   # no goodbye: the connection just drops
            return await task

        res = run(other(), 180)
    finally:
        if victim.poll() is None:
            victim.kill()
        victim.wait(30)
    gone = server.wait_for(lambda: (s := server.session(sid))["state"] == "disconnected" and s, 30,
                           "the victim's session to be freed")
    assert gone["frames_processed"] < 80
    assert server.wait_for(lambda: server.health()["sessions"] == 0 or None, 30, "no open session")
    assert np.array_equal(res.run.optimized.poses, offline(src, predictor).optimized.poses)


def test_malformed_messages_are_refused(server, synth_09):
    seq = open_input(synth_09)
    frames = [seq[i] for i in range(20)]

    async def go():
        http, ws = await ws_connect(server)
        seen = {}
        async with http:
            await ws.send_bytes(frame_message(frames[0]))               # a frame before open
            seen["before_open"] = await reply(ws)
            await ws.send_str("{not json")
            seen["not_json"] = await reply(ws)
            await ws.send_str('{"type": "dance"}')
            seen["unknown"] = await reply(ws)
            await ws.send_str(open_message(frames[0]))
            seen["ready"] = await reply(ws)
            await ws.send_str(open_message(frames[0]))
            seen["open_again"] = await reply(ws)
            await ws.send_bytes(b"\x00\x01garbage")
            seen["garbage"] = await reply(ws)
            await ws.send_bytes(P.pack_frame(0, -2.0, b"\x89PNG\r\n\x1a\n not really"))
            seen["bad_png"] = await reply(ws)
            small = cv2.imencode(".png", np.zeros((10, 10), np.uint8))[1].tobytes()
            await ws.send_bytes(P.pack_frame(1, -1.0, small))
            seen["wrong_size"] = await reply(ws)
            for f in frames:
                await ws.send_bytes(frame_message(f, index=f.index + 2))
            await ws.send_bytes(frame_message(frames[5], index=10))     # index goes back
            await ws.send_str(P.dumps({"type": "finish"}))
            poses, errors = [], []
            while True:
                m = await reply(ws, 60)
                if m["type"] == "result":
                    seen["result"] = m
                    break
                (poses if m["type"] == "pose" else errors).append(m)
            seen["late_errors"], seen["poses"] = errors, poses
            await ws.close()
        return seen

    seen = run(go(), 120)
    assert seen["before_open"]["code"] == P.E_NOT_OPEN and not seen["before_open"]["fatal"]
    assert seen["not_json"]["code"] == P.E_MALFORMED
    assert seen["unknown"]["code"] == P.E_UNKNOWN_TYPE
    assert seen["ready"]["type"] == "ready"
    assert seen["open_again"]["code"] == P.E_ALREADY_OPEN
    assert seen["garbage"]["code"] == P.E_MALFORMED
    assert seen["bad_png"]["code"] == P.E_BAD_FRAME and seen["bad_png"]["index"] == 0
    assert seen["wrong_size"]["code"] == P.E_BAD_FRAME and "10x10" in seen["wrong_size"]["message"]
    assert [e["code"] for e in seen["late_errors"]] == [P.E_BAD_FRAME] and seen["late_errors"][0]["index"] == 10
    assert seen["result"]["frames"] == list(range(2, 22)) and len(seen["poses"]) == 20
    assert seen["result"]["refused"] >= 3
    # a bad camera ends that session, nothing else
    bad = {"type": "open", "protocol": P.PROTOCOL, "name": "bad",
           "camera": {"fx": -5, "fy": 1, "cx": 1, "cy": 1, "width": 416, "height": 128}}

    async def bad_open():
        http, ws = await ws_connect(server)
        async with http:
            await ws.send_str(P.dumps(bad))
            m = await reply(ws)
            msg = await ws.receive(timeout=10)
            return m, msg.type, ws.close_code

    m, kind, code = run(bad_open(), 30)
    assert m["code"] == P.E_BAD_CAMERA and m["fatal"] and code == P.CLOSE_POLICY
    assert server.health()["ok"]


def test_oversized_frame_and_message(server, synth_09):
    """A frame over --max-frame-bytes is refused with an error and the session goes on; a message
    over --max-message-bytes closes that session (1009); the server takes the next session."""
    seq = open_input(synth_09)
    frames = [seq[i] for i in range(20)]

    async def go():
        http, ws = await ws_connect(server)
        async with http:
            await ws.send_str(open_message(frames[0], "oversize"))
            assert (await reply(ws))["type"] == "ready"
            await ws.send_bytes(P.pack_frame(0, 0.0, b"\x89PNG" + bytes(3 << 20)))   # 3 MiB > 2 MiB
            too_large = await reply(ws)
            for f in frames:
                await ws.send_bytes(frame_message(f, index=f.index + 1))
            answers = [await reply(ws, 60) for _ in frames]
            try:
                await ws.send_bytes(bytes(5 << 20))                                   # 5 MiB > 4 MiB
            except ConnectionError:
                pass   # the server may close before the whole message is written
            msg = await ws.receive(timeout=30)
            while msg.type.name == "TEXT":
                msg = await ws.receive(timeout=30)
            return too_large, answers, ws.close_code

    too_large, answers, code = run(go(), 120)
    assert too_large["code"] == P.E_FRAME_TOO_LARGE and not too_large["fatal"] and too_large["index"] == 0
    assert [a["type"] for a in answers] == ["pose"] * 20
    # 1009, or 1006 where the server's close met the rest of the 5 MiB still in flight (TCP reset)
    assert code in (P.CLOSE_TOO_BIG, 1006)
    assert server.wait_for(lambda: server.health()["sessions"] == 0 or None, 30, "the session to close")
    state = server.wait_for(lambda: next((s["state"] for s in server.sessions() if s["name"] == "oversize"), None),
                            10, "the session's state")
    assert state == "disconnected"
    assert "byte limit: closed (1009)" in server.log.read_text()


# --------------------------------------------------------------------------- tokens and backpressure
def test_token_required(geo_server, synth_09, tmp_path):
    import aiohttp

    from lvo.errors import InputError
    from lvo.serve.client import StreamOptions, stream

    async def handshake(token):
        async with aiohttp.ClientSession() as http:
            headers = {} if token is None else {"Authorization": f"Bearer {token}"}
            try:
                async with http.ws_connect(geo_server.url + P.SESSION_PATH, headers=headers):
                    return 101
            except aiohttp.WSServerHandshakeError as exc:
                return exc.status

    assert run(handshake(None), 30) == 401
    assert run(handshake("wrong-token-wrong-token-wrong"), 30) == 401
    src = open_input(synth_09, end=30)
    with pytest.raises(InputError, match="token"):
        stream(src, StreamOptions(server=geo_server.url, token="not-the-token-at-all-xx", rate="max"))
    # the live view needs it too: a browser gets a Basic prompt, with the token as password it gets in
    with pytest.raises(urllib.error.HTTPError) as e:
        geo_server.get("/", auth=None)
    assert e.value.code == 401 and e.value.headers["WWW-Authenticate"].startswith("Basic")
    req = urllib.request.Request(geo_server.http + "/api/health")
    req.add_header("Authorization", "Basic " + base64.b64encode(f"robot:{TOKEN}".encode()).decode())
    with urllib.request.urlopen(req, timeout=10) as r:
        assert json.loads(r.read())["ok"]
    # the right token (from a file, as lvo-stream takes it)
    tf = tmp_path / "token"
    tf.write_text(TOKEN)
    r = stream_cli(geo_server, "--input", str(synth_09), "--end", "30", "--rate", "max", "--token-file", str(tf),
                   "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    dropped = json.loads((tmp_path / "out" / "report.json").read_text())["run"]["09"]["frames_dropped"]
    assert len(read_kitti(tmp_path / "out" / "09_optimized.txt")) == 30 - dropped
    r = stream_cli(geo_server, "--input", str(synth_09), "--end", "30", "--out", str(tmp_path / "o2"))
    assert r.returncode == 2 and "token" in r.stderr and "Traceback" not in r.stderr


def test_a_run_that_fails_ends_its_session_only(geo_server, synth_09):
    """One frame cannot make a run: finish gets a fatal error and the session closes; the server goes on."""
    src = open_input(synth_09)

    async def go():
        http, ws = await ws_connect(geo_server)
        async with http:
            await ws.send_str(open_message(src[0], "one-frame"))
            assert (await reply(ws))["type"] == "ready"
            await ws.send_bytes(frame_message(src[0]))
            assert (await reply(ws))["type"] == "pose"
            await ws.send_str(P.dumps({"type": "finish"}))
            err = await reply(ws)
            msg = await ws.receive(timeout=10)
            return err, msg.type.name, ws.close_code

    err, kind, code = run(go(), 60)
    assert err["code"] == P.E_RUN_FAILED and err["fatal"] and "at least 2 frames" in err["message"]
    assert kind == "CLOSE" and code == P.CLOSE_POLICY
    assert geo_server.session(next(s["id"] for s in geo_server.sessions() if s["name"] == "one-frame"))["state"] \
        == "failed"
    assert geo_server.health()["ok"]


def test_sessions_are_bounded(geo_server):
    """With --max-sessions 4 (the default) a fifth connection is refused (503) until one closes."""
    import aiohttp

    async def go():
        async with aiohttp.ClientSession() as http:
            headers = {"Authorization": f"Bearer {TOKEN}"}
            url = geo_server.url + P.SESSION_PATH
            open_ws = [await http.ws_connect(url, headers=headers) for _ in range(4)]
            with pytest.raises(aiohttp.WSServerHandshakeError) as e:
                await http.ws_connect(url, headers=headers)
            full = e.value.status
            await open_ws.pop().close()
            for _ in range(50):   # the server frees the slot once it has seen the close
                try:
                    ws = await http.ws_connect(url, headers=headers)
                    break
                except aiohttp.WSServerHandshakeError:
                    await asyncio.sleep(0.1)
            else:
                raise AssertionError("the slot was not freed")
            for w in [*open_ws, ws]:
                await w.close()
            return full

    assert run(go(), 60) == 503
    assert geo_server.wait_for(lambda: geo_server.health()["connections"] == 0 or None, 20, "no connection")


def test_drop_oldest_reports_drops_and_runs_the_rest(geo_server, synth_09, tmp_path):
    """Frames sent faster than the server runs them: the oldest waiting ones are dropped and said
    so; the trajectory is the pipeline's over exactly the frames kept."""
    from lvo.pipeline import Pipeline
    from lvo.serve.client import StreamOptions, stream

    src = open_input(synth_09)
    res = stream(src, StreamOptions(server=geo_server.url, token=TOKEN, rate="source", speed=50.0))
    kept = [int(i) for i in (res.run.optimized.frame_ids if res.run.optimized.frame_ids is not None
                             else range(len(res.run.optimized)))]
    assert res.dropped, "50x the source rate should overrun a queue of 2"
    assert sorted(set(kept) | set(res.dropped)) == list(range(len(src)))
    assert not set(kept) & set(res.dropped)
    assert res.run.stats["frames_dropped"] == len(res.dropped)
    assert res.run.stats["frames_prepared_ahead"] > 0   # prepared while waiting, some of them then dropped
    pipe = Pipeline(None, name="09")
    for i in kept:
        pipe.push(src[i])
    ref = pipe.finish(None)
    assert np.array_equal(res.run.optimized.poses, ref.optimized.poses)


def test_report_with_frames_missing(geo_server, synth_09, tmp_path):
    """A run that lacks frames (dropped or refused) is written with frame indices and evaluated
    against the ground truth frame by frame."""
    from lvo.outputs import write_outputs
    from lvo.serve.client import StreamResult, result_to_run

    src = open_input(synth_09, end=48)
    sent = [i for i in range(len(src)) if i % 4 != 3]

    async def go():
        http, ws = await ws_connect(geo_server)
        async with http:
            await ws.send_str(open_message(src[0], "gaps"))
            assert (await reply(ws))["type"] == "ready"
            for i in sent:   # one at a time: this server drops frames that wait behind two others
                await ws.send_bytes(frame_message(src[i]))
                assert (await reply(ws, 60))["type"] == "pose"
            await ws.send_str(P.dumps({"type": "finish"}))
            m = await reply(ws, 60)
            await ws.close()
            return m

    msg = run(go(), 120)
    assert msg["frames"] == sent
    run_ = result_to_run(msg, src, StreamResult(None, msg["session"], len(sent), {}, {}, {}, [], [], 1.0))
    write_outputs(tmp_path, [run_], {})
    traj = read_kitti(tmp_path / "09_optimized.txt")
    assert list(traj.frame_ids) == sent
    assert np.array_equal(traj.poses, run_.optimized.poses)
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["estimates"]["09"]["09_optimized"]["ate"]["pairs"] == len(sent)


# --------------------------------------------------------------------------- SIGTERM
@pytest.mark.slow
def test_sigterm_with_open_sessions(tmp_path, synth_09):
    """SIGTERM while two clients stream: both get a result for the frames sent so far, the server
    exits 0 and stops listening."""
    srv = Server(tmp_path, "--geometry-only", "--shutdown-grace", "30")
    clients = [subprocess.Popen([sys.executable, "-m", "lvo.cli.stream", "--server", srv.url, "--no-progress",
                                 "--input", str(synth_09), "--rate", "source", "--name", f"term{k}",
                                 "--out", str(tmp_path / f"out{k}")], env=ENV, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True) for k in range(2)]
    try:
        srv.wait_for(lambda: len([s for s in srv.sessions() if s["frames_processed"] >= 20]) == 2 or None, 90,
                     "two sessions under way")
        assert srv.stop(60) == 0
        outs = [c.communicate(timeout=60) for c in clients]
    finally:
        for c in clients:
            if c.poll() is None:
                c.kill()
                c.wait(10)
    for k, (out, err) in enumerate(outs):
        assert clients[k].returncode == 0, err
        assert "the server stopped during the stream" in out
        n = len(read_kitti(tmp_path / f"out{k}" / "09_optimized.txt"))
        assert 20 <= n < 80
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(srv.http + "/api/health", timeout=5)


# --------------------------------------------------------------------------- the live view
class _Dom(HTMLParser):
    """Per session section of the dumped DOM: its attributes, polyline points, img, figures table."""

    def __init__(self):
        super().__init__()
        self.sections: dict[str, dict] = {}
        self._cur: dict | None = None
        self._text: list[str] | None = None
        self._key = ""

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "section" and "data-session" in a:
            self._cur = {"attrs": a, "figures": {}}
            self.sections[a["data-session"]] = self._cur
        elif self._cur is not None:
            if tag == "polyline":
                self._cur["points"] = a.get("points", "")
            elif tag == "img":
                self._cur["img"] = a
            elif tag in ("th", "td"):
                self._text = []

    def handle_endtag(self, tag):
        if self._cur is None or self._text is None:
            return
        if tag == "th":
            self._key, self._text = "".join(self._text).strip(), None
        elif tag == "td":
            self._cur["figures"][self._key], self._text = "".join(self._text).strip(), None

    def handle_data(self, data):
        if self._text is not None:
            self._text.append(data)


@pytest.fixture(scope="session")
def chromium() -> str:
    """The browser, or a skip (a failure with LVO_REQUIRE_BROWSER=1) before any server starts."""
    exe = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if exe is None:
        if os.environ.get("LVO_REQUIRE_BROWSER") == "1":
            pytest.fail("LVO_REQUIRE_BROWSER=1 but no chromium on PATH (apt-get install chromium)")
        pytest.skip("headless Chromium is not installed (Debian: apt-get install chromium)")
    return exe


def _browser(exe: str, *args: str, timeout: float = 90) -> subprocess.CompletedProcess:
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
           "--hide-scrollbars", "--virtual-time-budget=4000", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_live_view_in_headless_chromium(chromium, server, synth_09, tmp_path):
    exe = chromium
    from lvo.serve.client import StreamOptions, stream
    from lvo.serve.view import FEATURE_COLOUR, TRACK_COLOUR

    src = open_input(synth_09)
    figures = {"09_optimized": {"ate": {"rmse": 0.123456}}}
    res = stream(src, StreamOptions(server=server.url, rate="max", name="view-09"), report=lambda run: figures)
    sid = res.session
    server.wait_for(lambda: server.session(sid)["figures"] is not None or None, 10, "the figures")
    # the frame the page shows: the last one, downscaled, with keypoints
    status, headers, jpg = server.get(f"/api/sessions/{sid}/frame.jpg")
    img = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
    assert headers["Content-Type"] == "image/jpeg" and img.shape == (128, 416, 3)

    r = _browser(exe, "--dump-dom", server.http + "/")
    assert r.returncode == 0, r.stderr[-2000:]
    dom = _Dom()
    dom.feed(r.stdout)
    assert sid in dom.sections, r.stdout[:2000]
    sec = dom.sections[sid]
    assert sec["attrs"]["data-state"] == "finished" and sec["attrs"]["data-frames"] == "80"
    pts = np.array([[float(v) for v in p.split(",")] for p in sec["points"].split()])
    xz = res.run.optimized.poses[:, [0, 2], 3] * [1, -1]
    assert pts.shape == (80, 2) and np.allclose(pts, xz, atol=1e-4)
    assert sec["img"]["data-frame"] == "79" and f"api/sessions/{sid}/frame.jpg" in sec["img"]["src"]
    figs = {k.strip(): v.strip() for k, v in sec["figures"].items()}
    assert figs["frames processed"] == "80" and figs["frames dropped"] == "0"
    assert figs["mode"] == res.run.stats["mode"] and figs["state"] == "finished"
    assert figs["ATE rmse [m] 09_optimized"] == "0.123"
    assert float(figs["frames/s"]) > 0

    shot = tmp_path / "view.png"
    r = _browser(exe, f"--screenshot={shot}", "--window-size=1200,900", server.http + f"/?session={sid}")
    assert r.returncode == 0 and shot.is_file(), r.stderr[-2000:]
    png = cv2.cvtColor(cv2.imread(str(shot)), cv2.COLOR_BGR2RGB).astype(int)
    track_rgb = np.array([int(TRACK_COLOUR[i:i + 2], 16) for i in (1, 3, 5)])
    on_track = np.abs(png - track_rgb).sum(-1) < 40
    assert on_track.sum() > 200, "the trajectory is not drawn"
    # the drawn path has the trajectory's shape: the same aspect of its bounding box
    ys, xs = np.nonzero(on_track)
    width_px, height_px = xs.max() - xs.min(), ys.max() - ys.min()
    ext = np.ptp(xz, axis=0)
    stroke = 2.5   # px, the polyline's stroke (non-scaling)
    assert abs((width_px - stroke) / (height_px - stroke) - ext[0] / ext[1]) < 0.15 * max(1, ext[0] / ext[1])
    keypoint = (np.abs(png - np.array(FEATURE_COLOUR)).sum(-1) < 150) & (png[..., 1] > 160)
    assert keypoint.sum() > 100, "the frame with its keypoints is not shown"
