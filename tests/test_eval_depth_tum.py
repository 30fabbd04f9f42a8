"""lvo-eval depth --protocol tum against the real TUM Kinect depth (5000 per metre, cap 10 m, whole image)."""
import json

import cv2
import numpy as np

from lvo.cli.eval import main


def test_tum_depth_protocol_matches_an_independent_computation(tum_mini, tmp_path):
    gt_dir, pred_dir = tmp_path / "gt", tmp_path / "pred"
    gt_dir.mkdir()
    pred_dir.mkdir()
    files = sorted((tum_mini / "depth").glob("*.png"))[:3]
    rng = np.random.default_rng(0)
    want = []
    for f in files:
        raw = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        (gt_dir / f.name).write_bytes(f.read_bytes())
        g_full = raw.astype(np.float64) / 5000.0
        pred = (g_full * 3.0 * rng.uniform(0.8, 1.2, g_full.shape)).astype(np.float32) + 0.5  # off scale, noisy
        np.save(pred_dir / f"{f.stem}.npy", pred)
        m = (g_full > 1e-3) & (g_full < 10.0)
        g, p = g_full[m], pred[m].astype(np.float64)
        p = np.clip(p * np.median(g) / np.median(p), 1e-3, 10.0)
        want.append(np.mean(np.abs(g - p) / g))
    out = tmp_path / "depth.json"
    assert main(["depth", "--pred", str(pred_dir), "--gt", str(gt_dir), "--protocol", "tum", "--json", str(out),
                 "--no-progress"]) == 0
    res = json.loads(out.read_text())
    assert res["protocol"] == "tum" and res["max_depth"] == 10.0 and res["crop"] is False and res["count"] == 3
    assert np.isclose(res["abs_rel"], np.mean(want), rtol=1e-6)
