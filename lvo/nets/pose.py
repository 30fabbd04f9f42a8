"""Multi-view pose network: a window of n frames in, the n-1 adjacent relative poses out.

Architecture (SfMLearner's pose trunk, width multiplier ``w`` on every channel count): the window
is stacked on channels in temporal order (3n channels, frame 0 first), then 7 stride-2 convs
with ReLU, channels ``16, 32, 64, 128, 256, 256, 256``, kernels ``7, 5, 3, 3, 3, 3, 3``; a 1x1
conv head with **no activation**, averaged over space and multiplied by 0.01 (small initial
motions).

Output, in lvo's pose-vector layout ``[tx ty tz rx ry rz]`` (translation, then axis-angle; see
:func:`lvo.geometry.se3_torch.vec_to_mat`):

* ``adjacent`` (B, n-1, 6): ``T_i->i+1`` for i = 0..n-2 (frame i+1 expressed in frame i).
* ``direct`` (B, n-2, 6) or None: optional direct non-adjacent estimates ``T_0->k`` for
  k = 2..n-1 (a second 1x1 head on the same trunk), compared with the composed poses by the
  window-consistency check.

The window order is always temporal; which frame is the photometric target (first or centre) is
a matter for the loss, not the network.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .depth import init_weights, scaled_channels

POSE_CHANNELS = (16, 32, 64, 128, 256, 256, 256)
POSE_KERNELS = (7, 5, 3, 3, 3, 3, 3)
POSE_SCALE = 0.01


class PoseNet(nn.Module):
    """Pose network on a window of ``n_frames`` frames; see the module docstring."""

    def __init__(self, n_frames: int = 3, width: float = 1.0, direct: bool = False):
        super().__init__()
        if n_frames < 2:
            raise ValueError(f"a pose window needs at least 2 frames, got {n_frames}")
        self.n_frames = int(n_frames)
        self.width = float(width)
        self.direct = bool(direct)
        chans = scaled_channels(POSE_CHANNELS, width)
        layers: list[nn.Module] = []
        cin = 3 * self.n_frames
        for c, k in zip(chans, POSE_KERNELS):
            layers += [nn.Conv2d(cin, c, k, stride=2, padding=(k - 1) // 2), nn.ReLU(inplace=True)]
            cin = c
        self.trunk = nn.Sequential(*layers)
        self.head = nn.Conv2d(cin, 6 * (self.n_frames - 1), 1)
        self.direct_head = nn.Conv2d(cin, 6 * (self.n_frames - 2), 1) if (self.direct and self.n_frames > 2) else None
        init_weights(self)

    def forward(self, window: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """window (B, n, 3, H, W) in [0, 1] -> (adjacent (B, n-1, 6), direct (B, n-2, 6) | None)."""
        B, n = window.shape[:2]
        if n != self.n_frames:
            raise ValueError(f"pose net built for {self.n_frames} frames, got a window of {n}")
        x = window.reshape(B, n * 3, *window.shape[-2:]) * 2.0 - 1.0
        feat = self.trunk(x)
        adjacent = POSE_SCALE * self.head(feat).mean((2, 3)).reshape(B, n - 1, 6)
        direct = None
        if self.direct_head is not None:
            direct = POSE_SCALE * self.direct_head(feat).mean((2, 3)).reshape(B, n - 2, 6)
        return adjacent, direct
