"""Sine position embedding (official: models/great_stereo/positions.py, the GMFlow/DETR form).

Quirk kept: the official module builds the embedding in float32 whatever the feature dtype
(`cumsum(dtype=torch.float32)`, `arange(dtype=torch.float32)`); the sum with the features then
promotes. `POS_DTYPE` controls that (None = use the feature dtype).
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn

POS_DTYPE: torch.dtype | None = torch.float32


class PositionalEmbeddingCosine2D(nn.Module):
    """cat(pos_y, pos_x): each half interleaves sin (even) / cos (odd) of
    (2*pi * index / (last index + 1e-6)) / 10000^(2*floor(i/2)/F), index counting from 1."""

    def __init__(self, num_pos_feats: int = 128, temperature: float = 10000.0,
                 normalize: bool = False, scale: float | None = None):
        super().__init__()
        self.num_pos_feats = num_pos_feats
        self.temperature = temperature
        self.normalize = normalize
        self.scale = 2 * math.pi if scale is None else scale

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        """# Shapes
        feats [B, C, H, W] (only B, H, W used) -> [B, 2 * num_pos_feats, H, W]
        """
        b, _, h, w = feats.shape
        dt = POS_DTYPE or feats.dtype
        dev = feats.device
        y = torch.arange(1, h + 1, dtype=dt, device=dev).view(1, h, 1).expand(b, h, w)
        x = torch.arange(1, w + 1, dtype=dt, device=dev).view(1, 1, w).expand(b, h, w)
        if self.normalize:
            eps = 1e-6
            y = y / (y[:, -1:, :] + eps) * self.scale
            x = x / (x[:, :, -1:] + eps) * self.scale
        i = torch.arange(self.num_pos_feats, dtype=dt, device=dev)
        freq = self.temperature ** (2 * torch.div(i, 2, rounding_mode="floor") / self.num_pos_feats)

        def encode(t: torch.Tensor) -> torch.Tensor:
            a = t[..., None] / freq  # [B, H, W, F]
            out = torch.empty_like(a)
            out[..., 0::2] = a[..., 0::2].sin()
            out[..., 1::2] = a[..., 1::2].cos()
            return out

        return torch.cat((encode(y), encode(x)), dim=-1).permute(0, 3, 1, 2)
