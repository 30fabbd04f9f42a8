"""DispNet-style single-view depth network (SfMLearner's DispNet, the paper's depth net).

Architecture (width multiplier ``w`` scales every channel count, rounded, at least 1):

* Encoder, 7 stages; stage i is a stride-2 conv then a stride-1 conv, both ``k_i x k_i`` with
  ReLU, channels ``32, 64, 128, 256, 512, 512, 512`` and kernels ``7, 5, 3, 3, 3, 3, 3``.
* Decoder, 7 stages from the coarsest up: a 3x3 stride-2 transposed conv ("upconv", ReLU),
  cropped to the matching encoder map, concatenated with that encoder map (the skip) and, at the
  four finest stages, with the upsampled disparity of the coarser scale, then a 3x3 conv
  ("iconv", ReLU).  Upconv channels ``512, 512, 256, 128, 64, 32, 16``.
* Disparity heads at 4 scales (1, 1/2, 1/4, 1/8 of the input): a 3x3 conv to one channel and a
  scaled sigmoid, ``disp = 1/max_depth + (1/min_depth - 1/max_depth) * sigmoid(x)``, so depth
  ``1/disp`` always lies in ``[min_depth, max_depth]`` (default [0.1, 100]).

Weights are Xavier-initialised (:func:`init_weights`).  At ``w = 1.0`` this is 31,596,900
parameters (the SfMLearner DispNet count); ``w = 0.25`` is the slim CPU network.  Input: images
(B, 3, H, W) RGB in [0, 1] (normalised inside the net to [-1, 1]); any H, W (the decoder crops to
the encoder's sizes).  Output: a list of 4 disparity maps, finest first, ``disp[s]`` of shape
(B, 1, ceil(H/2^s), ceil(W/2^s)).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

ENCODER_CHANNELS = (32, 64, 128, 256, 512, 512, 512)
ENCODER_KERNELS = (7, 5, 3, 3, 3, 3, 3)
DECODER_CHANNELS = (512, 512, 256, 128, 64, 32, 16)
NUM_SCALES = 4


def scaled_channels(base: tuple[int, ...], width: float) -> list[int]:
    """Channel counts multiplied by ``width`` (rounded, at least 1)."""
    return [max(1, int(round(c * width))) for c in base]


def _conv(cin: int, cout: int, k: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride=stride, padding=(k - 1) // 2), nn.ReLU(inplace=True))


def _upconv(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.ConvTranspose2d(cin, cout, 3, stride=2, padding=1, output_padding=1), nn.ReLU(inplace=True))


def init_weights(module: nn.Module) -> None:
    """Xavier-uniform weights and zero biases for every (transposed) convolution.

    PyTorch's default initialisation shrinks the activations layer by layer through this deep,
    normalisation-free ReLU stack: the initial disparity map is then almost constant and the depth
    network barely learns (docs/experiments.md), so it stays a flat plane while the pose network
    absorbs the loss.
    """
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def _crop_to(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    return x[..., : ref.shape[-2], : ref.shape[-1]]


class DispNet(nn.Module):
    """DispNet depth network; see the module docstring for the layout and shapes."""

    def __init__(self, width: float = 1.0, min_depth: float = 0.1, max_depth: float = 100.0):
        super().__init__()
        if not (0 < min_depth < max_depth):
            raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
        self.width = float(width)
        self.min_depth = float(min_depth)
        self.max_depth = float(max_depth)
        enc = scaled_channels(ENCODER_CHANNELS, width)
        dec = scaled_channels(DECODER_CHANNELS, width)
        self.encoder = nn.ModuleList()
        cin = 3
        for c, k in zip(enc, ENCODER_KERNELS):
            self.encoder.append(nn.Sequential(_conv(cin, c, k, 2), _conv(c, c, k, 1)))
            cin = c
        # Decoder stage j (j = 0 coarsest .. 6 finest) upsamples to encoder level 5 - j
        # (level -1 = the input resolution, which has no skip features).
        self.upconvs = nn.ModuleList()
        self.iconvs = nn.ModuleList()
        self.heads = nn.ModuleDict()
        cin = enc[-1]
        for j, c in enumerate(dec):
            level = 5 - j
            skip = enc[level] if level >= 0 else 0
            with_disp = j >= 4  # stages 4, 5, 6 receive the upsampled coarser disparity
            self.upconvs.append(_upconv(cin, c))
            self.iconvs.append(_conv(c + skip + (1 if with_disp else 0), c, 3))
            if j >= 3:  # stages 3..6 predict disparity at scales 3..0
                self.heads[str(6 - j)] = nn.Conv2d(c, 1, 3, padding=1)
            cin = c
        self._disp_min = 1.0 / self.max_depth
        self._disp_range = 1.0 / self.min_depth - 1.0 / self.max_depth
        init_weights(self)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        """image (B, 3, H, W) in [0, 1] -> [disp_0, disp_1, disp_2, disp_3], finest first."""
        x = image * 2.0 - 1.0
        feats = []
        for stage in self.encoder:
            x = stage(x)
            feats.append(x)
        disps: dict[int, torch.Tensor] = {}
        x = feats[-1]
        prev_disp = None
        for j in range(7):
            level = 5 - j
            x = self.upconvs[j](x)
            ref = feats[level] if level >= 0 else image
            x = _crop_to(x, ref)
            parts = [x]
            if level >= 0:
                parts.append(feats[level])
            if prev_disp is not None:
                up = F.interpolate(prev_disp, size=ref.shape[-2:], mode="bilinear", align_corners=False)
                parts.append(up)
            x = self.iconvs[j](torch.cat(parts, 1) if len(parts) > 1 else x)
            if j >= 3:
                scale = 6 - j
                disp = self._disp_min + self._disp_range * torch.sigmoid(self.heads[str(scale)](x))
                disps[scale] = disp
                prev_disp = disp
        return [disps[s] for s in range(NUM_SCALES)]


def disp_to_depth(disp: torch.Tensor) -> torch.Tensor:
    """Depth = 1 / disparity (same shape)."""
    return 1.0 / disp


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
