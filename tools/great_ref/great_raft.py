"""GREAT-RAFT top level (official: models/great_stereo/great_raft_stereo.py, test mode).

RAFT-Stereo with GREAT's matching refinement: an instance-norm BasicEncoder (fnet) gives 96-channel
1/4-resolution features of both images, refined by the AdaptiveGlobalRefiner, the sine position
embedding and four row cross-attention blocks; a RAFT all-pairs correlation pyramid (4 levels
used, 1/sqrt(C)) is looked up at the absolute x coordinate coords1.x; three ConvGRU levels with
context biases update the 2-channel flow (its y component forced to 0); the last flow is
upsampled by RAFT's convex combination. Returns (flow_x at 1/4, -flow_up_x), as the official
test mode returns (coords1 - coords0, -flow_up[:, :1]).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from .cost_volumes import CostVolumeSampler
from .feature_extractors import AdaptiveGlobalRefiner, BasicEncoder, MultiBasicEncoder
from .positions import PositionalEmbeddingCosine2D
from .transformers import TransformerFeatureRefiner
from .updaters import BasicRAFTMultiUpdateBlock


@dataclass
class RAFTConfig:
    """Official evaluator hyper-parameters for GREAT-RAFT (great_raft_evaluator.sh)."""
    max_disp: int = 192  # parsed by the evaluator, unused by GREAT-RAFT
    n_downsample: int = 2
    n_gru_layers: int = 3
    channels: tuple = (128, 128, 128)
    cv_radius: int = 4
    cv_levels: int = 4


def coords_grid(b: int, h: int, w: int, dtype, device) -> torch.Tensor:
    """[B, 2, H, W] with channel 0 = x (column index), channel 1 = y (row index)."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=dtype, device=device),
                            torch.arange(w, dtype=dtype, device=device), indexing="ij")
    return torch.stack([xs, ys], dim=0)[None].repeat(b, 1, 1, 1)


def upsample_flow(flow: torch.Tensor, mask: torch.Tensor, factor: int = 4) -> torch.Tensor:
    """RAFT convex upsampling: full-resolution pixel (f*y + i, f*x + j) is the softmax(over 9)-
    weighted sum of the 3x3 (zero padded) neighbourhood of factor * flow at (y, x); mask channel
    k * f * f + i * f + j holds the logit of tap k (row-major 3x3) for sub-pixel (i, j).

    # Shapes
    flow [B, D, h, w], mask [B, 9 * f * f, h, w] -> [B, D, f*h, f*w]
    """
    b, d, h, w = flow.shape
    m = torch.softmax(mask.view(b, 1, 9, factor, factor, h, w), dim=2)
    taps = F.unfold(factor * flow, [3, 3], padding=1).view(b, d, 9, 1, 1, h, w)
    up = (m * taps).sum(dim=2)  # [B, D, f, f, h, w]
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, d, factor * h, factor * w)


class GREATStereo(nn.Module):
    """GREAT-RAFT. forward() takes uint8-valued float images already padded to a multiple of 32."""

    NAME = "great_raft"

    def __init__(self, cfg: RAFTConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or RAFTConfig()
        ch = list(cfg.channels)
        self.cnet = MultiBasicEncoder([ch, ch], norm_fn="batch", downsample=cfg.n_downsample)
        self.update_block = BasicRAFTMultiUpdateBlock(ch, cfg.n_gru_layers, cfg.cv_levels, cfg.cv_radius,
                                                      cfg.n_downsample)
        self.context_zqr_convs = nn.ModuleList([nn.Conv2d(ch[i], ch[i] * 3, 3, padding=1)
                                                for i in range(cfg.n_gru_layers)])
        self.fnet = BasicEncoder(out_channels=96, norm_fn="instance", downsample=cfg.n_downsample)
        self.global_spatial_refiner = AdaptiveGlobalRefiner(96)
        self.matching_pos = PositionalEmbeddingCosine2D(96 // 2, normalize=True)
        self.global_matching_refiner = TransformerFeatureRefiner(96, 1, 4, receptive_aug="conv")

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int = 32, taps: dict | None = None):
        """Test mode: (flow_x [B,1,H/4,W/4] = coords1.x - coords0.x after the last iteration (minus
        the low-resolution disparity), disp_up [B,1,H,W] = -flow_up.x). `taps`, if given,
        receives the non-module intermediates of every iteration (gru_iter{k}.*), and for each n
        in taps["upsample_at"] (if set) the outputs a run with iters = n would give, as
        taps[f"snapshot_it{n}"].

        # Shapes
        left, right [B, 3, H, W] (0..255, H and W multiples of 32)
        """
        assert iters >= 1
        left = 2 * (left / 255.0) - 1.0
        right = 2 * (right / 255.0) - 1.0
        cnet = self.cnet(left)
        fl, fr = self.fnet([left, right])
        ml = self.global_spatial_refiner(fl)
        mr = self.global_spatial_refiner(fr)
        ml = ml + self.matching_pos(ml)
        mr = mr + self.matching_pos(mr)
        ml, mr = self.global_matching_refiner(ml, mr)
        net = [torch.tanh(x[0]) for x in cnet]
        inp = [list(conv(torch.relu(x[1])).split(conv.out_channels // 3, dim=1))
               for x, conv in zip(cnet, self.context_zqr_convs)]

        corr = CostVolumeSampler(ml, mr, num_levels=self.cfg.cv_levels, radius=self.cfg.cv_radius)
        b, _, h, w = net[0].shape
        coords0 = coords_grid(b, h, w, ml.dtype, ml.device)
        coords1 = coords0.clone()
        if taps is not None:
            taps["cv.cost_volume_pyramid"] = list(corr.cost_volume_pyramid)
        for it in range(iters):
            cv = corr(coords1)
            flow = coords1 - coords0
            net, mask, delta = self.update_block(net, inp, cv, flow)
            delta = torch.cat([delta[:, :1], torch.zeros_like(delta[:, 1:])], dim=1)  # delta_flow[:, 1] = 0
            if taps is not None:
                taps[f"gru_iter{it}.coords1"] = coords1
                taps[f"gru_iter{it}.geo_feat"] = cv
                taps[f"gru_iter{it}.flow_in"] = flow
            coords1 = coords1 + delta
            if taps is not None:
                taps[f"gru_iter{it}.flow_out_lowres"] = coords1 - coords0
            if taps is not None and it + 1 < iters and it + 1 in taps.get("upsample_at", ()):
                # what a test-mode run with iters = it + 1 returns (same operations, same order)
                up = upsample_flow(coords1 - coords0, mask, 2 ** self.cfg.n_downsample)
                taps[f"snapshot_it{it + 1}"] = ((coords1 - coords0)[:, :1], -up[:, :1])
        flow_up = upsample_flow(coords1 - coords0, mask, 2 ** self.cfg.n_downsample)
        disp_up = -flow_up[:, :1]
        if taps is not None:
            taps[f"gru_iter{iters - 1}.disp_up"] = disp_up
        return (coords1 - coords0)[:, :1], disp_up
