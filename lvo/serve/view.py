"""The live view: a page that shows every session of the server as it runs.

``GET /`` serves :data:`PAGE_HTML`, which loads :data:`VIEW_JS` and :data:`VIEW_CSS` (no inline
script, so the page runs under a strict Content-Security-Policy).  The script polls
``/api/sessions`` twice a second and draws, per session:

* the trajectory from above (the x-z plane of the camera-0 world: x right, z forward) as an SVG
  polyline in metres, growing as poses come in and moving where the graph moves earlier frames;
  the final optimized trajectory once the session has finished;
* the current frame (``/api/sessions/<id>/frame.jpg``) with its ORB keypoints drawn by
  :func:`render_frame` on the downscaled frame, only when a viewer asks for it;
* the run's figures: mode, frames, frames/s, latency, keyframes, frames lost, dropped and refused
  frames, and the client's report figures (ATE, t_err/r_err) once it has sent them.

``/?session=ID`` shows that session alone.
"""

from __future__ import annotations

import logging

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["PAGE_HTML", "VIEW_JS", "VIEW_CSS", "render_frame", "TRACK_COLOUR", "FEATURE_COLOUR"]

TRACK_COLOUR = "#d62728"  # the trajectory's stroke (a test looks for it in a screenshot)
FEATURE_COLOUR = (0, 255, 0)  # keypoints, RGB
VIEW_WIDTH = 480  # the frame is downscaled to at most this width


def render_frame(gray: np.ndarray, width: int = VIEW_WIDTH, n_features: int = 300, quality: int = 80) -> bytes:
    """A JPEG of ``gray`` (H, W uint8) downscaled to at most ``width`` pixels wide, with the ORB
    keypoints of the downscaled image drawn as small circles in :data:`FEATURE_COLOUR`."""
    import cv2

    g: np.ndarray = np.asarray(gray, dtype=np.uint8)
    h, w = g.shape[:2]
    if w > width:
        g = cv2.resize(g, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    orb = cv2.ORB.create(nfeatures=int(n_features))
    keypoints = orb.detect(g, None)
    img = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
    colour = tuple(int(c) for c in FEATURE_COLOUR[::-1])  # BGR
    for kp in keypoints:
        cv2.circle(img, (int(round(kp.pt[0])), int(round(kp.pt[1]))), 3, colour, 1, cv2.LINE_AA)
    # 4:4:4 chroma: the thin coloured circles keep their colour
    ok, buf = cv2.imencode(
        ".jpg",
        img,
        [
            cv2.IMWRITE_JPEG_QUALITY,
            int(quality),
            cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
            cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444,
        ],
    )
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


PAGE_HTML = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>lvo live view</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<link rel="stylesheet" href="view.css">
<script src="view.js" defer></script>
</head>
<body>
<header>
  <h1>lvo live view</h1>
  <span id="server-status" class="status">connecting</span>
  <span id="session-count" data-count="0">0 sessions</span>
</header>
<main id="sessions"><p id="no-sessions">No session yet: stream to this server with
<code>lvo-stream --input PATH --server ws://HOST:PORT</code>.</p></main>
</body>
</html>
"""

VIEW_CSS = (
    """
body { font-family: system-ui, sans-serif; margin: 0; background: #f4f4f4; color: #222; }
header { display: flex; gap: 1.5em; align-items: baseline; padding: 0.6em 1em; background: #1f2933; color: #fff; }
header h1 { font-size: 1.2em; margin: 0; }
.status { font-size: 0.9em; padding: 0.1em 0.5em; border-radius: 3px; background: #888; }
.status.ok { background: #2e7d32; } .status.down { background: #c62828; }
main { display: flex; flex-direction: column; gap: 1em; padding: 1em; }
section.session { background: #fff; border-radius: 6px; padding: 0.8em 1em; box-shadow: 0 1px 3px #0002; }
section.session h2 { font-size: 1.05em; margin: 0 0 0.5em 0; }
.state { font-size: 0.8em; padding: 0.1em 0.5em; border-radius: 3px; margin-left: 0.5em; background: #1565c0;
         color: #fff; }
.state.finished { background: #2e7d32; } .state.disconnected, .state.failed, .state.closed { background: #757575; }
.panels { display: grid; grid-template-columns: 322px minmax(0, 1fr); gap: 1em; align-items: start; }
.right { display: flex; flex-wrap: wrap; gap: 1em; align-items: flex-start; }
svg.top-view { width: 320px; height: 320px; background: #fafafa; border: 1px solid #ddd; }
svg.top-view polyline.track { fill: none; stroke: """
    + TRACK_COLOUR
    + """; stroke-width: 2.5;
  vector-effect: non-scaling-stroke; stroke-linejoin: round; }
svg.top-view circle.current { fill: #1f77b4; }
svg.top-view line.axis { stroke: #bbb; stroke-width: 1; vector-effect: non-scaling-stroke; }
figure { margin: 0; } figcaption { font-size: 0.8em; color: #555; }
img.frame { max-width: 480px; border: 1px solid #ddd; background: #000; display: block; }
table.figures { border-collapse: collapse; font-size: 0.9em; }
table.figures td, table.figures th { padding: 0.15em 0.6em; border-bottom: 1px solid #eee; text-align: left; }
table.figures td.value { text-align: right; font-variant-numeric: tabular-nums; }
"""
)

VIEW_JS = r"""
"use strict";
const POLL_MS = 500;
const cards = new Map();
const SVG_NS = "http://www.w3.org/2000/svg";

function fmt(v, digits) {
  if (v === null || v === undefined) return "-";
  if (typeof v === "number") return Number.isInteger(v) ? String(v) : v.toFixed(digits === undefined ? 2 : digits);
  return String(v);
}

function el(tag, attrs, text) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

function makeCard(s) {
  const sec = el("section", {"class": "session", "id": "session-" + s.id, "data-session": s.id});
  const h2 = el("h2");
  h2.append(el("span", {"class": "name"}, s.name), el("span", {"class": "state"}, s.state));
  const panels = el("div", {"class": "panels"});
  const svg = document.createElementNS(SVG_NS, "svg");
  svg.setAttribute("class", "top-view");
  svg.setAttribute("preserveAspectRatio", "xMidYMid meet");
  svg.setAttribute("viewBox", "-1 -1 2 2");
  const ax = document.createElementNS(SVG_NS, "line"); ax.setAttribute("class", "axis x-axis");
  const az = document.createElementNS(SVG_NS, "line"); az.setAttribute("class", "axis z-axis");
  const track = document.createElementNS(SVG_NS, "polyline"); track.setAttribute("class", "track");
  const cur = document.createElementNS(SVG_NS, "circle"); cur.setAttribute("class", "current");
  svg.append(ax, az, track, cur);
  const tv = el("figure", {"class": "top-view-figure"});
  tv.append(svg, el("figcaption", {"class": "scale"}, "top view (x right, z up)"));
  const fr = el("figure", {"class": "frame-figure"});
  const img = el("img", {"class": "frame", "alt": "current frame of " + s.name});
  fr.append(img, el("figcaption", {"class": "frame-caption"}, "current frame, ORB keypoints"));
  const table = el("table", {"class": "figures"});
  const right = el("div", {"class": "right"});
  right.append(fr, table);
  panels.append(tv, right);
  sec.append(h2, panels);
  return {sec, h2, svg, ax, az, track, cur, img, table, frameShown: -1};
}

function drawTrack(c, s) {
  const pts = s.track || [];
  c.track.setAttribute("data-points", String(pts.length));
  if (pts.length === 0) return;
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (const [x, z] of pts) {
    x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, -z); y1 = Math.max(y1, -z);
  }
  const span = Math.max(x1 - x0, y1 - y0, 1.0);
  const pad = 0.08 * span, cx = (x0 + x1) / 2, cy = (y0 + y1) / 2, half = span / 2 + pad;
  c.svg.setAttribute("viewBox", [cx - half, cy - half, 2 * half, 2 * half].map(v => v.toFixed(4)).join(" "));
  c.track.setAttribute("points", pts.map(([x, z]) => x + "," + (-z)).join(" "));
  const [lx, lz] = pts[pts.length - 1];
  c.cur.setAttribute("cx", lx); c.cur.setAttribute("cy", -lz); c.cur.setAttribute("r", (0.02 * span).toFixed(4));
  for (const [line, a] of [[c.ax, [cx - half, 0, cx + half, 0]], [c.az, [0, cy - half, 0, cy + half]]]) {
    line.setAttribute("x1", a[0]); line.setAttribute("y1", a[1]);
    line.setAttribute("x2", a[2]); line.setAttribute("y2", a[3]);
  }
  c.svg.parentNode.querySelector("figcaption").textContent =
    "top view (x right, z up), " + fmt(span, 1) + " m across";
}

function figureRows(s) {
  const lat = s.latency_ms || {};
  const k = s.kinds || {};
  const fin = s.stats;   // the run's final statistics, once it has finished
  const rows = [
    ["state", s.state], ["mode", s.mode], ["frames received", s.frames_received],
    ["frames processed", s.frames_processed], ["frames/s", s.fps], ["server latency median [ms]", lat.median],
    ["server latency p95 [ms]", lat.p95],
    ["keyframes", fin ? fin.keyframes : (k.keyframe || 0) + (k.init || 0)],
    ["frames lost", fin ? fin.frames_lost : k.lost], ["frames dropped", s.dropped], ["frames refused", s.refused],
  ];
  if (fin) rows.push(["initializations", fin.initializations], ["frames interpolated", fin.frames_interpolated],
    ["frames unestimated", fin.frames_unestimated]);
  for (const [name, f] of Object.entries(s.figures || {})) {
    if (f && f.ate && f.ate.rmse !== null && f.ate.rmse !== undefined) rows.push(["ATE rmse [m] " + name, f.ate.rmse]);
    if (f && f.kitti && f.kitti.t_err_percent !== null && f.kitti.t_err_percent !== undefined) {
      rows.push(["t_err [%] " + name, f.kitti.t_err_percent]);
    }
  }
  return rows;
}

function drawFigures(c, s) {
  const body = document.createElement("tbody");
  for (const [k, v] of figureRows(s)) {
    const tr = el("tr", {"data-key": k});
    tr.append(el("th", {}, k), el("td", {"class": "value"}, fmt(v, 3)));
    body.append(tr);
  }
  c.table.replaceChildren(body);
}

function update(s) {
  let c = cards.get(s.id);
  if (!c) {
    c = makeCard(s);
    cards.set(s.id, c);
    document.getElementById("sessions").prepend(c.sec);
  }
  c.sec.setAttribute("data-state", s.state);
  c.sec.setAttribute("data-frames", String(s.frames_processed));
  const st = c.h2.querySelector(".state");
  st.textContent = s.state; st.className = "state " + s.state;
  drawTrack(c, s);
  drawFigures(c, s);
  if (s.frame_index !== null && s.frame_index !== c.frameShown) {
    c.frameShown = s.frame_index;
    const url = "api/sessions/" + encodeURIComponent(s.id) + "/frame.jpg?f=" + s.frame_index;
    c.img.onload = () => { c.img.setAttribute("data-loaded", String(s.frame_index)); };
    c.img.setAttribute("src", url);
    c.img.setAttribute("data-frame", String(s.frame_index));
  }
}

async function poll() {
  const status = document.getElementById("server-status");
  try {
    const r = await fetch("api/sessions", {cache: "no-store"});
    if (!r.ok) throw new Error("HTTP " + r.status);
    const data = await r.json();
    status.textContent = "connected"; status.className = "status ok";
    const n = data.sessions.length;
    const count = document.getElementById("session-count");
    count.textContent = n + (n === 1 ? " session" : " sessions"); count.setAttribute("data-count", String(n));
    const none = document.getElementById("no-sessions");
    if (none && n > 0) none.remove();
    // newest first from the server; a new card goes on top, so the oldest is placed first
    const only = new URLSearchParams(window.location.search).get("session");
    for (const s of data.sessions.slice().reverse()) if (only === null || s.id === only) update(s);
  } catch (e) {
    status.textContent = "server unreachable"; status.className = "status down";
  }
  setTimeout(poll, POLL_MS);
}

poll();
"""
