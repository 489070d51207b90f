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

from .feature_extractors import AdaptiveGlobalRefiner, BasicEncoder, MultiBasicEncoder
from .positions import PositionalEmbeddingCosine2D
from .raft_stereo import coords_grid, raft_iterations, upsample_flow  # noqa: F401  (re-exported)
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

        # GREAT's update block computes the upsampling mask in every iteration (only the last is used)
        return raft_iterations(self.update_block, ml, mr, net, inp, iters, self.cfg.cv_levels, self.cfg.cv_radius,
                               2 ** self.cfg.n_downsample, mask_every_iteration=True, taps=taps)
