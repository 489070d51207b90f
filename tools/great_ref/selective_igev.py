"""Selective-IGEV (official: Windsrain/Selective-Stereo, Selective-IGEV/core/igev_stereo.py,
test mode): IGEV-Stereo's trunk, geometry encoding volume and lookup (igev_stereo) with
Selective-Stereo's update, as in GREAT-Selective: channel attention (cam) on the context,
a spatial attention map (sam) per GRU level mixing a 1x1 and a 3x3 ConvGRU, no
context_zqr_convs, mask features scaled by 0.25.
"""
from __future__ import annotations

import torch

from .feature_extractors import ChannelAttentionEnhancement, MultiBasicEncoder, SpatialAttentionExtractor
from .igev_stereo import GeometryVolume, IGEVConfig, IGEVFamily
from .updaters import BasicSelectiveMultiUpdateBlock


class SelectiveIGEV(GeometryVolume, IGEVFamily):
    """Selective-IGEV. forward() takes uint8-valued float images already padded to a multiple of 32."""

    NAME = "selective_igev"

    def __init__(self, cfg: IGEVConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or IGEVConfig()
        ch = list(cfg.channels)
        self.cnet = MultiBasicEncoder([ch, ch], norm_fn="batch", downsample=cfg.n_downsample)
        self.update_block = BasicSelectiveMultiUpdateBlock(ch, cfg.n_gru_layers, cfg.cv_levels, cfg.cv_radius)
        self.sam = SpatialAttentionExtractor()
        self.cam = ChannelAttentionEnhancement(128)
        self._build_family()
        self._build_volume(cfg)

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int = 32, taps: dict | None = None):
        """Test mode: (init_disp [B,1,H/4,W/4], disp_up [B,1,H,W]); only the last iteration is
        upsampled; `taps`, if given, receives inp.{0,1,2} (the context after cam) and the
        non-module intermediates of IGEVFamily.iterate.

        # Shapes
        left, right [B, 3, H, W] (0..255, H and W multiples of 32)
        """
        assert iters >= 1
        left = 2 * (left / 255.0) - 1.0
        right = 2 * (right / 255.0) - 1.0
        fl, fr, stem_2x = self.trunk(left, right)
        ml, mr, vol, init_disp = self.volume(fl, fr, taps)
        cnet = self.cnet(left)
        net = [torch.tanh(x[0]) for x in cnet]
        inp = [torch.relu(x[1]) for x in cnet]
        inp = [self.cam(x) * x for x in inp]
        attn = [self.sam(x) for x in inp]
        if taps is not None:
            for i, x in enumerate(inp):
                taps[f"inp.{i}"] = x

        def step(disp, geo_feat):
            nonlocal net
            net, mask_feat_4, delta = self.update_block(net, inp, geo_feat, disp, attn)
            return mask_feat_4, delta

        return self.iterate(ml, mr, vol, init_disp, stem_2x, iters, step, taps)
