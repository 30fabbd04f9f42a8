"""Run-time inference: depth and window poses from a checkpoint, numpy in, numpy out (the
prepared-frame path excepted).

:class:`NetworkPredictor` wraps the depth and pose networks of a checkpoint (a training
checkpoint or a model checkpoint, see :mod:`lvo.nets.checkpoint`).  Inputs are RGB float32 images
in [0, 1] of any size; they are resized (area interpolation when shrinking, bilinear otherwise)
to the network's input resolution ``(height, width)``.  Nothing else is scaled: depth is up to
one unknown scale per model, which the network's translations share (they are trained jointly
through the photometric loss).

* ``predict_depth(images (B, H, W, 3)) -> (B, H, W)`` depth in the network's units, resized
  back (bilinear) to the input size.
* ``predict_poses(window (n, H, W, 3)) -> (n-1, 4, 4)`` float64 adjacent poses ``T_i->i+1``
  (frame i+1 expressed in frame i, lvo's convention), and ``predict_poses_batch``.
* ``prepare_images(images (N, H, W, 3)) -> tensor (N, 3, height, width)`` and
  ``predict_poses_prepared(n such frames) -> (n-1, 4, 4)``: the same poses from frames resized
  once each, for a run that slides the window one frame at a time.

The shipped demo model (``lvo/models/demo.pt``, trained on the synthetic world by
``tools/make_demo_model.py``) is the default checkpoint.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import InputError
from ..geometry import se3_torch
from . import checkpoint as ckpt_mod


def demo_checkpoint_path() -> Path:
    """Path of the shipped demo model, ``lvo/models/demo.pt``."""
    return Path(__file__).resolve().parent.parent / "models" / "demo.pt"


def _resize_batch(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(N, C, H, W) -> (N, C, h, w): area when shrinking both ways, bilinear otherwise."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    if size[0] <= x.shape[-2] and size[1] <= x.shape[-1]:
        return F.interpolate(x, size=size, mode="area")
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


class NetworkPredictor:
    """Depth and pose networks ready for inference (see the module docstring).

    Attributes: ``height, width`` (network input size), ``n_frames`` (pose window length),
    ``target`` (the training target index), ``architecture`` (dict), ``device``.

    ``threads``: torch intra-op threads for the process.  None on CPU means 1: these nets are
    small, and spinning OpenMP threads slow down badly on a shared machine (docs/experiments.md).
    0 leaves torch's setting alone.
    """

    def __init__(
        self,
        depth_net: torch.nn.Module,
        pose_net: torch.nn.Module,
        height: int,
        width: int,
        architecture: dict,
        device: str | torch.device = "cpu",
        threads: int | None = None,
    ):
        self.device = torch.device(device)
        self.depth_net = depth_net.to(self.device).eval()
        self.pose_net = pose_net.to(self.device).eval()
        self.height, self.width = int(height), int(width)
        self.architecture = dict(architecture)
        self.n_frames = int(architecture["n_frames"])
        self.target = 0 if architecture["target"] == "first" else self.n_frames // 2
        if threads is None and self.device.type == "cpu":
            threads = 1
        if threads is not None and threads > 0:
            torch.set_num_threads(int(threads))

    @classmethod
    def from_checkpoint(
        cls, path: str | Path | None = None, device: str = "cpu", threads: int | None = None
    ) -> NetworkPredictor:
        """Load a checkpoint (None: the shipped demo model).  Bad file -> InputError naming it
        (and the key); the sizes it holds are bounded before any network is allocated."""
        path = demo_checkpoint_path() if path is None else Path(path)
        ckpt = ckpt_mod.load(path)
        arch, (h, w) = ckpt_mod.checkpoint_architecture(ckpt, path)  # bounded sizes
        ckpt_mod.check_weights(ckpt, arch, path)  # before allocating: shapes fit the architecture
        try:
            depth, pose = ckpt_mod.build_networks(arch)
        except (ValueError, TypeError, KeyError) as exc:
            raise InputError(f"checkpoint architecture is not buildable: {exc}", path) from None
        ckpt_mod.load_weights(depth, ckpt.get("depth"), path, "depth")
        ckpt_mod.load_weights(pose, ckpt.get("pose"), path, "pose")
        return cls(depth, pose, h, w, arch, device, threads)

    # -------------------------------------------------------------------------------- helpers
    def _to_tensor(self, images: np.ndarray, what: str) -> torch.Tensor:
        arr = np.asarray(images, dtype=np.float32)
        if arr.ndim != 4 or arr.shape[-1] != 3:
            raise ValueError(f"{what} must be (N, H, W, 3) RGB, got shape {arr.shape}")
        x = torch.from_numpy(np.ascontiguousarray(arr)).to(self.device).permute(0, 3, 1, 2)
        return _resize_batch(x, (self.height, self.width))

    # -------------------------------------------------------------------------------- depth
    def predict_depth(self, images: np.ndarray) -> np.ndarray:
        """images (B, H, W, 3) float32 RGB in [0, 1] -> depth (B, H, W) float32 at the input size."""
        H, W = np.shape(images)[1:3]
        with torch.inference_mode():
            x = self._to_tensor(images, "images")
            disp = self.depth_net(x)[0]
            depth = 1.0 / disp
            if (H, W) != (self.height, self.width):
                depth = F.interpolate(depth, size=(H, W), mode="bilinear", align_corners=False)
            return depth[:, 0].float().cpu().numpy()

    # -------------------------------------------------------------------------------- poses
    def predict_poses_batch(self, windows: np.ndarray) -> np.ndarray:
        """windows (B, n, H, W, 3) -> adjacent poses T_i->i+1 (B, n-1, 4, 4) float64."""
        arr = np.asarray(windows, dtype=np.float32)
        if arr.ndim != 5 or arr.shape[1] != self.n_frames:
            raise ValueError(f"windows must be (B, {self.n_frames}, H, W, 3), got shape {arr.shape}")
        B, n = arr.shape[:2]
        with torch.inference_mode():
            x = self._to_tensor(arr.reshape(B * n, *arr.shape[2:]), "windows")
            x = x.reshape(B, n, 3, self.height, self.width)
            adjacent, _ = self.pose_net(x)
            T = se3_torch.vec_to_mat(adjacent.double())
            return T.cpu().numpy()

    def prepare_images(self, images: np.ndarray) -> torch.Tensor:
        """images (N, H, W, 3) -> the networks' input tensor (N, 3, height, width), for
        :meth:`predict_poses_prepared`: a run resizes each frame once, not once per window."""
        with torch.inference_mode():
            return self._to_tensor(images, "images")

    def predict_poses_prepared(self, window) -> np.ndarray:
        """window: n tensors (3, height, width) from :meth:`prepare_images` (or one (n, 3,
        height, width) tensor) -> adjacent poses (n-1, 4, 4) float64."""
        x = torch.stack(list(window)) if not isinstance(window, torch.Tensor) else window
        if tuple(x.shape) != (self.n_frames, 3, self.height, self.width):
            raise ValueError(
                f"window must be ({self.n_frames}, 3, {self.height}, {self.width}), got shape {tuple(x.shape)}"
            )
        with torch.inference_mode():
            adjacent, _ = self.pose_net(x[None])
            return se3_torch.vec_to_mat(adjacent.double())[0].cpu().numpy()

    def predict_poses(self, window: np.ndarray) -> np.ndarray:
        """window (n, H, W, 3) -> adjacent poses T_i->i+1 (n-1, 4, 4) float64."""
        return self.predict_poses_batch(np.asarray(window)[None])[0]

    def predict_direct_batch(self, windows: np.ndarray) -> np.ndarray | None:
        """Direct non-adjacent estimates T_0->k, k = 2..n-1, (B, n-2, 4, 4), or None without a direct head."""
        if self.pose_net.direct_head is None:
            return None
        arr = np.asarray(windows, dtype=np.float32)
        B, n = arr.shape[:2]
        with torch.inference_mode():
            x = self._to_tensor(arr.reshape(B * n, *arr.shape[2:]), "windows").reshape(B, n, 3, self.height, self.width)
            _, direct = self.pose_net(x)
            return se3_torch.vec_to_mat(direct.double()).cpu().numpy()
