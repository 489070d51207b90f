"""GREAT-Selective top level (official: models/great_stereo/great_selective_stereo.py, test mode).

GREAT-IGEV's features, excitive attention volume and combined lookup (cv_levels 2), with
Selective-Stereo's update: the context features go through channel attention (cam), a spatial
attention map (sam) per GRU level mixes a 1x1 and a 3x3 ConvGRU (SelectiveGRU); no
context_zqr_convs (the context is a GRU input, not a gate bias); the upsampling mask features are
scaled by 0.25. Returns (init_disp [B,1,H/4,W/4], disp_up [B,1,H,W]) like GREAT-IGEV.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from .basic_modules import BasicConvIN, Conv2x, Conv2xIN, context_upsample
from .cost_volumes import CombinedVolumeSampler, ExcitiveAttentionVolume
from .feature_extractors import (ChannelAttentionEnhancement, Mobilenetv2Encoder, MultiBasicEncoder,
                                 SpatialAttentionExtractor)
from .great_igev import _in_stem
from .updaters import BasicSelectiveMultiUpdateBlock


@dataclass
class SelectiveConfig:
    """Official evaluator hyper-parameters for GREAT-Selective (great_selective_evaluator.sh)."""
    max_disp: int = 192
    n_downsample: int = 2
    n_gru_layers: int = 3
    channels: tuple = (128, 128, 128)
    cv_radius: int = 4
    cv_levels: int = 2


class GREATStereo(nn.Module):
    """GREAT-Selective. forward() takes uint8-valued float images already padded to a multiple of 32."""

    NAME = "great_selective"

    def __init__(self, cfg: SelectiveConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or SelectiveConfig()
        ch = list(cfg.channels)
        self.cnet = MultiBasicEncoder([ch, ch], norm_fn="batch", downsample=cfg.n_downsample)
        self.update_block = BasicSelectiveMultiUpdateBlock(ch, cfg.n_gru_layers, cfg.cv_levels, cfg.cv_radius)
        self.sam = SpatialAttentionExtractor()
        self.cam = ChannelAttentionEnhancement(128)
        self.feature = Mobilenetv2Encoder()
        self.stem_2 = _in_stem(3, 32)
        self.stem_4 = _in_stem(32, 48)
        # training-only heads (full-resolution init disparity); loaded, never run in test mode
        self.spx = nn.Sequential(nn.ConvTranspose2d(64, 9, kernel_size=4, stride=2, padding=1))
        self.spx_2 = Conv2xIN(24, 32, True)
        self.spx_4 = nn.Sequential(BasicConvIN(96, 24, kernel_size=3, stride=1, padding=1),
                                   nn.Conv2d(24, 24, 3, 1, 1, bias=False), nn.InstanceNorm2d(24), nn.ReLU())
        # test-time upsampler
        self.spx_2_gru = Conv2x(32, 32, True)
        self.spx_gru = nn.Sequential(nn.ConvTranspose2d(64, 9, kernel_size=4, stride=2, padding=1))
        self.excitive_attention_volume = ExcitiveAttentionVolume(96, cfg.max_disp, 8)

    def upsample_disp(self, disp: torch.Tensor, mask_feat_4: torch.Tensor, stem_2x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        disp [B,1,h,w], mask_feat_4 [B,32,h,w], stem_2x [B,32,2h,2w] -> [B,1,4h,4w]
        """
        weights = F.softmax(self.spx_gru(self.spx_2_gru(mask_feat_4, stem_2x)), dim=1)
        return context_upsample(disp * 4, weights).unsqueeze(1)

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int = 32, taps: dict | None = None):
        """Test mode: (init_disp [B,1,H/4,W/4], disp_up [B,1,H,W]); only the last iteration is
        upsampled. `taps`, if given, receives the non-module intermediates (gru_iter{k}.* for
        every iteration k), and for each n in taps["upsample_at"] (if set) the outputs a run with
        iters = n would give, as taps[f"snapshot_it{n}"].

        # Shapes
        left, right [B, 3, H, W] (0..255, H and W multiples of 32)
        """
        assert iters >= 1
        left = 2 * (left / 255.0) - 1.0
        right = 2 * (right / 255.0) - 1.0
        fl = self.feature(left)
        fr = self.feature(right)
        stem_2x = self.stem_2(left)
        stem_4x = self.stem_4(stem_2x)
        stem_2y = self.stem_2(right)
        stem_4y = self.stem_4(stem_2y)
        fl = [torch.cat((fl[0], stem_4x), 1)] + fl[1:]
        fr = [torch.cat((fr[0], stem_4y), 1)] + fr[1:]
        match_left, match_right, ea_volume, init_disp = self.excitive_attention_volume(fl, fr)

        cnet = self.cnet(left)
        net = [torch.tanh(x[0]) for x in cnet]
        inp = [torch.relu(x[1]) for x in cnet]
        inp = [self.cam(x) * x for x in inp]
        attn = [self.sam(x) for x in inp]

        sampler = CombinedVolumeSampler(match_left, match_right, ea_volume,
                                        num_levels=self.cfg.cv_levels, radius=self.cfg.cv_radius)
        b, _, h, w = match_left.shape
        coords = torch.arange(w, dtype=match_left.dtype, device=left.device).view(1, 1, w, 1).repeat(b, h, 1, 1)
        if taps is not None:
            taps["cv.global_volume_pyramid"] = list(sampler.global_volume_pyramid)
            taps["cv.local_volume_pyramid"] = list(sampler.local_volume_pyramid)
            taps["gru_iter0.coords"] = coords
            for i, x in enumerate(inp):
                taps[f"inp.{i}"] = x
        disp = init_disp
        for it in range(iters):
            geo = sampler(disp, coords)
            if taps is not None:
                taps[f"gru_iter{it}.disp_in"] = disp
                taps[f"gru_iter{it}.geo_feat"] = geo
            net, mask_feat_4, delta = self.update_block(net, inp, geo, disp, attn)
            disp = disp + delta
            if taps is not None:
                taps[f"gru_iter{it}.disp_out_lowres"] = disp
            if taps is not None and it + 1 < iters and it + 1 in taps.get("upsample_at", ()):
                # what a test-mode run with iters = it + 1 returns (same operations, same order)
                taps[f"snapshot_it{it + 1}"] = (init_disp, self.upsample_disp(disp, mask_feat_4, stem_2x))
        disp_up = self.upsample_disp(disp, mask_feat_4, stem_2x)
        if taps is not None:
            taps[f"gru_iter{iters - 1}.disp_up"] = disp_up
        return init_disp, disp_up
