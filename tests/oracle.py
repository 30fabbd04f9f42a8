"""A stand-in for the networks built from the synthetic world's ground truth (tests only).

Depth is the true depth times ``depth_scale``; poses are the true relative poses with their
translation times ``depth_scale * bias`` and seeded noise.  Frames are recognised by content.
Like a network, it is a function of its input: a pair's noise is drawn from ``(seed, i, j)``, so
the order and the thread of the calls do not matter (run_sequence prepares frames ahead).
"""
import numpy as np
from lvo.geometry import se3

class OraclePredictor:
    """Noisy ground truth with the NetworkPredictor interface."""
    def __init__(self, seq, n_frames=3, depth_scale=0.5, rot_noise=0.002, trans_noise=0.03, seed=0, bias=1.0):
        self.seq, self.n_frames, self.s = seq, n_frames, depth_scale
        self.rn, self.tn = rot_noise, trans_noise
        self.seed = seed
        self.bias = bias
        self.height, self.width = 128, 416
        self._index = {}
        self.corrupt = False
    def _find(self, img):
        key = img.tobytes()[:4096] + img.tobytes()[-4096:]
        if key not in self._index:
            for i in range(len(self.seq)):
                f = self.seq[i]
                self._index[f.image.tobytes()[:4096] + f.image.tobytes()[-4096:]] = i
        return self._index.get(key)  # None: an image the world never rendered (a corrupted frame)
    def predict_depth(self, images):
        out = []
        for im in images:
            i = self._find(im)
            if i is None:
                out.append(np.full(im.shape[:2], 10.0 * self.s))
                continue
            d = self.seq.depth(i).astype(np.float64)
            d = np.where(d > 0, d, 80.0)
            out.append(d * self.s)
        return np.array(out)
    def predict_poses(self, window):
        if self.corrupt:
            return self._corrupt(window)
        ids = [self._find(im) for im in window]
        gt = self.seq.ground_truth.poses
        out = []
        for a, b in zip(ids, ids[1:]):
            if a is None or b is None:
                out.append(np.eye(4))
                continue
            T = se3.relative(gt[a], gt[b])
            T[:3, 3] *= self.s * self.bias
            rng = np.random.default_rng([self.seed, a, b])
            noise = se3.vec_to_mat(np.concatenate([rng.normal(0, self.tn, 3), rng.normal(0, self.rn, 3)]))
            out.append(T @ noise)
        return np.array(out)
    def prepare_images(self, images):
        return images

    def predict_poses_prepared(self, window):
        return self.predict_poses(np.stack(window))

    def predict_poses_batch(self, windows):
        return np.array([self.predict_poses(w) for w in windows])

    def _corrupt(self, window):
        """Out of domain: confident but wrong motion (random rotations, random translations)."""
        n = len(window) - 1
        ids = [self._find(im) for im in window]
        rng = np.random.default_rng([self.seed, 1_000_003] + [1_000_003 if i is None else i for i in ids])
        v = np.concatenate([rng.normal(0, 0.5, (n, 3)), rng.normal(0, 0.05, (n, 3))], 1)
        return se3.vec_to_mat(v)
