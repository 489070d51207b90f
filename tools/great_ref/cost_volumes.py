"""Cost volumes of GREAT-IGEV (official: models/great_stereo/cost_volumes.py, utils/utils.py).

Quirks kept:
- build_concat_volume fills the left half with the left features at every disparity (columns
  x < d are NOT zeroed); only the right half is shifted by d and zero filled.
- CombinedVolumeSampler: the local all-pairs volume is a plain dot product (no 1/sqrt(C));
  lookup features per pixel are [global L0: C x 9 taps, channel-major | local L0: 9 |
  global L1: C x 9 | local L1: 9] = 162 for C = 8, two levels; global taps at d + dx,
  local taps at x - d + dx, both divided by 2^level; pyramids by avg_pool [1, 2]; sampling is
  linear along the last axis with align_corners=True and zero padding (grid_sample).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .basic_modules import BasicConv, disparity_regression
from .feature_extractors import (AdaptiveGlobalRefiner, ExcitiveAttentionHourglassEncoder,
                                 GlobalAttentionFeatureRefiner)
from .positions import PositionalEmbeddingCosine2D
from .transformers import TransformerFeatureRefiner


def build_concat_volume(left: torch.Tensor, right: torch.Tensor, num_disp: int) -> torch.Tensor:
    """# Shapes
    left, right [B, C, H, W] -> [B, 2C, D, H, W]; [:, :C, d] = left, [:, C:, d, :, x] = right[..., x - d] (0 if x < d)
    """
    b, c, h, w = left.shape
    vol = left.new_zeros(b, 2 * c, num_disp, h, w)
    vol[:, :c] = left.unsqueeze(2)
    for d in range(min(num_disp, w)):  # d >= W: the right half stays all zero
        vol[:, c:, d, :, d:] = right[:, :, :, : w - d]
    return vol


def _c3(i, o, k, p):
    return BasicConv(i, o, is_3d=True, kernel_size=k, stride=1, padding=p)


class ExcitiveAttentionVolume(nn.Module):
    """Matching features (refiner + position + 4 cross-attention blocks), context features
    (global attention encoders), the concat volume with its stems, and the hourglass."""

    def __init__(self, channels: int = 96, max_disp: int = 192, num_groups: int = 8):
        super().__init__()
        c, g = channels, num_groups
        self.max_disp = max_disp
        self.global_spatial_refiner = AdaptiveGlobalRefiner(c)
        self.matching_pos = PositionalEmbeddingCosine2D(c // 2, normalize=True)
        self.global_matching_refiner = TransformerFeatureRefiner(c, 1, 4, receptive_aug="conv")
        self.global_context_refiner = GlobalAttentionFeatureRefiner(g)
        self.cc_stem = nn.Sequential(_c3(2 * c, c, (1, 3, 3), (0, 1, 1)), _c3(c, c // 2, 3, 1), _c3(c // 2, g, 3, 1))
        self.feat_stem = nn.Sequential(BasicConv(g, g, kernel_size=3, stride=1, padding=1),
                                       nn.Conv2d(g, g, 1, bias=False))
        self.fuse_stem = _c3(g, g, (1, 5, 5), (0, 2, 2))
        self.eav_agg = ExcitiveAttentionHourglassEncoder(g)

    def forward(self, feat_left: list[torch.Tensor], feat_right: list[torch.Tensor]):
        """# Shapes
        feat_* [[B,96,h,w], [B,64,h/2,w/2], [B,192,h/4,w/4], [B,160,h/8,w/8]] (h = H/4)
        -> (match_left [B,96,h,w], match_right [B,96,h,w], ea_volume [B,8,D,h,w], init_disp [B,1,h,w])
        """
        ml = self.global_spatial_refiner(feat_left[0])
        mr = self.global_spatial_refiner(feat_right[0])
        ml = ml + self.matching_pos(ml)
        mr = mr + self.matching_pos(mr)
        ml, mr = self.global_matching_refiner(ml, mr)
        ctx = self.global_context_refiner(feat_left)
        d = self.max_disp // 4
        cc = self.cc_stem(build_concat_volume(ml, mr, d))
        cfc = self.fuse_stem(self.feat_stem(ctx[0]).unsqueeze(2) * cc)
        ea_volume, prob = self.eav_agg(cfc, ctx)
        return ml, mr, ea_volume, disparity_regression(prob, d)


def sample_1d(vol: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Linear interpolation along the last axis at pixel positions x (zero outside), through
    grid_sample with align_corners=True and the official pixel -> [-1, 1] normalisation.

    # Shapes
    vol [N, C, 1, L], x [N, 1, T, 1] -> [N, C, 1, T]
    """
    length = vol.shape[-1]
    gx = 2 * x / (length - 1) - 1
    grid = torch.cat([gx, torch.zeros_like(gx)], dim=-1)
    return F.grid_sample(vol, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


class CombinedVolumeSampler:
    """Lookup of the excitive-attention (global) volume and the local all-pairs correlation."""

    def __init__(self, left: torch.Tensor, right: torch.Tensor, global_volume: torch.Tensor,
                 num_levels: int = 2, radius: int = 4):
        self.num_levels, self.radius = num_levels, radius
        b, c, d, h, w = global_volume.shape
        # local: corr[b, y, x1, x2] = sum_c left[b, c, y, x1] * right[b, c, y, x2] (no scaling)
        corr = torch.matmul(left.permute(0, 2, 3, 1), right.permute(0, 2, 1, 3))  # [B, H, W1, W2]
        g = global_volume.permute(0, 3, 4, 1, 2).reshape(b * h * w, c, 1, d)
        loc = corr.reshape(b * h * w, 1, 1, right.shape[-1])
        self.global_volume_pyramid = [g]
        self.local_volume_pyramid = [loc]
        for _ in range(num_levels - 1):
            g = F.avg_pool2d(g, [1, 2], stride=[1, 2])
            loc = F.avg_pool2d(loc, [1, 2], stride=[1, 2])
            self.global_volume_pyramid.append(g)
            self.local_volume_pyramid.append(loc)

    def __call__(self, disp: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """# Shapes
        disp [B, 1, H, W], coords [B, H, W, 1] (x index) -> [B, L * (C + 1) * (2r + 1), H, W]
        """
        b, _, h, w = disp.shape
        r = self.radius
        dx = torch.arange(-r, r + 1, dtype=disp.dtype, device=disp.device).view(1, 1, 2 * r + 1, 1)
        dp = disp.reshape(b * h * w, 1, 1, 1)
        xs = coords.reshape(b * h * w, 1, 1, 1).to(disp.dtype)
        parts = []
        for i in range(self.num_levels):
            s = 2 ** i
            glob = sample_1d(self.global_volume_pyramid[i], dx + dp / s)
            loc = sample_1d(self.local_volume_pyramid[i], xs / s - dp / s + dx)
            parts += [glob.reshape(b, h, w, -1), loc.reshape(b, h, w, -1)]
        return torch.cat(parts, dim=-1).permute(0, 3, 1, 2).contiguous()


# The official RAFT volume divides by torch.sqrt(torch.tensor(C).float()). The authors' float64
# goldens match (bit for bit at 128x256, 4 iterations) only with sqrt(C) in the run's own precision
# (None: a Python float, so float64 in a float64 run); the float32 scalar (torch.float32 here)
# misses them by 2.5e-8 relative. A float32 run divides by float32(sqrt(C)) either way.
RAFT_SQRT_DTYPE: torch.dtype | None = None


class CostVolumeSampler:
    """GREAT-RAFT's lookup (RAFT-Stereo CorrBlock1D; official: cost_volumes.py CostVolumeSampler,
    called CostVolume in some commits).

    corr[b, y, x1, x2] = <left[:, y, x1], right[:, y, x2]> / sqrt(C); pyramid of num_levels + 1
    levels by avg_pool [1, 2] (the last one is built and never read); lookup at the ABSOLUTE
    x coordinate coords1.x (not x - d): level i taps at coords1.x / 2^i + dx, dx = -r..r, linear
    along x with align_corners=True and zero padding. Features per pixel: [level 0: 2r+1 taps,
    level 1: 2r+1, ...] = num_levels * (2r + 1) (36 for 4 levels, radius 4).
    """

    def __init__(self, left: torch.Tensor, right: torch.Tensor, num_levels: int = 4, radius: int = 4):
        self.num_levels, self.radius = num_levels, radius
        b, c, h, w1 = left.shape
        w2 = right.shape[-1]
        corr = torch.matmul(left.permute(0, 2, 3, 1), right.permute(0, 2, 1, 3))  # [B, H, W1, W2]
        if RAFT_SQRT_DTYPE is None:
            corr = corr / (c ** 0.5)
        else:
            corr = corr / torch.sqrt(torch.tensor(float(c), dtype=RAFT_SQRT_DTYPE)).item()
        v = corr.reshape(b * h * w1, 1, 1, w2)
        self.cost_volume_pyramid = [v]
        for _ in range(num_levels):
            v = F.avg_pool2d(v, [1, 2], stride=[1, 2])
            self.cost_volume_pyramid.append(v)

    def __call__(self, coords1: torch.Tensor) -> torch.Tensor:
        """# Shapes
        coords1 [B, 2, H, W] (absolute x, y pixel coordinates; only x is read) -> [B, L * (2r + 1), H, W]
        """
        b, _, h, w = coords1.shape
        r = self.radius
        dx = torch.arange(-r, r + 1, dtype=coords1.dtype, device=coords1.device).view(1, 1, 2 * r + 1, 1)
        x = coords1[:, 0].reshape(b * h * w, 1, 1, 1)
        parts = [sample_1d(self.cost_volume_pyramid[i], dx + x / 2 ** i).reshape(b, h, w, -1)
                 for i in range(self.num_levels)]
        return torch.cat(parts, dim=-1).permute(0, 3, 1, 2).contiguous()
