"""RAFT-Stereo top level (official: princeton-vl/RAFT-Stereo core/raft_stereo.py, test mode), the
baseline GREAT-RAFT extends; three official settings (PRESETS):

- raft_stereo (raftstereo-{sceneflow,middlebury,eth3d}.pth): hidden 128x3, n_downsample 2, 3 GRU
  levels, corr_levels 4, corr_radius 4, BatchNorm context network, own feature network
  (BasicEncoder(256, instance)), "reg" correlation;
- raft_stereo_realtime (raftstereo-realtime.pth): shared backbone (the context network runs on
  cat(left, right); `conv2` makes the matching features from both images' layer3 output),
  n_downsample 3, 2 GRU levels, slow_fast_gru;
- raft_stereo_rvc (iraftstereo_rvc.pth): raft_stereo with an InstanceNorm context network.

Blocks are GREAT-RAFT's (tools/great_ref): the same encoders, ConvGRUs, motion encoder, lookup
and convex upsampling, with RAFT-Stereo's module names (cnet heads outputs08/16/32, GRUs
gru08/16/32), and the loop (raft_iterations) is GREAT-RAFT's as well. forward() follows the
official forward step by step (same operations, same order; the all-pairs volume by matmul where
upstream has einsum, the convex upsampling's 3x3 taps by F.unfold where upstream stacks nine
slices: the same values, timed alike); returns (coords1 - coords0)[:, :1] at 1/2^n_downsample
and -flow_up[:, :1], as GREAT-RAFT's.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from .cost_volumes import CostVolumeSampler
from .feature_extractors import BasicEncoder, MultiBasicEncoder, ResidualBlock
from .updaters import BasicRAFTMultiUpdateBlock


@dataclass(frozen=True)
class RAFTStereoConfig:
    """The official demo / evaluate defaults (mixed precision off)."""
    hidden_dims: tuple = (128, 128, 128)
    n_downsample: int = 2
    n_gru_layers: int = 3
    corr_levels: int = 4
    corr_radius: int = 4
    context_norm: str = "batch"
    shared_backbone: bool = False
    slow_fast_gru: bool = False


PRESETS = {
    "raft_stereo": RAFTStereoConfig(),
    "raft_stereo_realtime": RAFTStereoConfig(shared_backbone=True, n_downsample=3, n_gru_layers=2,
                                             slow_fast_gru=True),
    "raft_stereo_rvc": RAFTStereoConfig(context_norm="instance"),
}
# Iterations of the upstream scripts (README / evaluate_stereo.py --valid_iters).
DEFAULT_ITERS = {"raft_stereo": 32, "raft_stereo_realtime": 7, "raft_stereo_rvc": 32}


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


def raft_iterations(update_block: BasicRAFTMultiUpdateBlock, fmap1: torch.Tensor, fmap2: torch.Tensor, net: list,
                    inp: list, iters: int, corr_levels: int, corr_radius: int, factor: int, slow_fast: bool = False,
                    mask_every_iteration: bool = False, taps: dict | None = None):
    """The iterations of RAFT-Stereo's forward, which GREAT-RAFT runs too: the all-pairs
    correlation pyramid, coords0 / coords1, per iteration a lookup, the slow-fast GRU passes
    (slow_fast_gru), the update, delta_flow[:, 1] = 0; the convex upsampling of the last flow.
    The upsampling mask is computed where an output is upsampled (RAFT-Stereo's test mode) or in
    every iteration (`mask_every_iteration`, GREAT-RAFT's update block). `taps` as in the
    models' forward (gru_iter{k}.* and snapshot_it{n} for n in taps["upsample_at"]).

    # Shapes
    fmap1, fmap2 [B, C, h, w], net / inp per GRU level (finest first) ->
    (flow_x [B, 1, h, w], disp_up [B, 1, factor*h, factor*w])
    """
    corr = CostVolumeSampler(fmap1, fmap2, num_levels=corr_levels, radius=corr_radius)
    b, _, h, w = net[0].shape
    coords0 = coords_grid(b, h, w, fmap1.dtype, fmap1.device)
    coords1 = coords0.clone()
    levels = update_block.n_gru_layers
    if taps is not None:
        taps["cv.cost_volume_pyramid"] = list(corr.cost_volume_pyramid)
    for it in range(iters):
        cv = corr(coords1)
        flow = coords1 - coords0
        if slow_fast and levels == 3:  # the coarsest GRU alone
            net = update_block(net, inp, iter_coarse=True, iter_mid=False, iter_fine=False, update=False)
        if slow_fast and levels >= 2:  # coarsest (if 3 levels) and middle
            net = update_block(net, inp, iter_coarse=levels == 3, iter_mid=True, iter_fine=False, update=False)
        upsampled = mask_every_iteration or it == iters - 1 or (taps is not None and it + 1 in taps.get("upsample_at", ()))
        net, mask, delta = update_block(net, inp, cv, flow, iter_coarse=levels == 3, iter_mid=levels >= 2,
                                        compute_mask=upsampled)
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
            up = upsample_flow(coords1 - coords0, mask, factor)
            taps[f"snapshot_it{it + 1}"] = ((coords1 - coords0)[:, :1], -up[:, :1])
    flow_up = upsample_flow(coords1 - coords0, mask, factor)
    disp_up = -flow_up[:, :1]
    if taps is not None:
        taps[f"gru_iter{iters - 1}.disp_up"] = disp_up
    return (coords1 - coords0)[:, :1], disp_up


class RAFTStereo(nn.Module):
    """RAFT-Stereo. forward() takes uint8-valued float images already padded to a multiple of 32."""

    def __init__(self, name: str = "raft_stereo", cfg: RAFTStereoConfig | None = None):
        super().__init__()
        self.NAME = name
        self.cfg = cfg = cfg or PRESETS[name]
        hd = list(cfg.hidden_dims)
        self.cnet = MultiBasicEncoder([hd, hd], norm_fn=cfg.context_norm, downsample=cfg.n_downsample,
                                      head_names=MultiBasicEncoder.RAFT_STEREO_HEADS)
        self.update_block = BasicRAFTMultiUpdateBlock(hd, cfg.n_gru_layers, cfg.corr_levels, cfg.corr_radius,
                                                      cfg.n_downsample,
                                                      gru_names=BasicRAFTMultiUpdateBlock.RAFT_STEREO_GRUS)
        self.context_zqr_convs = nn.ModuleList([nn.Conv2d(hd[i], hd[i] * 3, 3, padding=1)
                                                for i in range(cfg.n_gru_layers)])
        if cfg.shared_backbone:
            self.conv2 = nn.Sequential(ResidualBlock(128, 128, "instance", stride=1), nn.Conv2d(128, 256, 3, padding=1))
        else:
            self.fnet = BasicEncoder(out_channels=256, norm_fn="instance", downsample=cfg.n_downsample)

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int = 32, taps: dict | None = None):
        """Test mode: (flow_x [B,1,H/f,W/f] = coords1.x - coords0.x after the last iteration,
        disp_up [B,1,H,W] = -flow_up.x), f = 2^n_downsample. `taps` as in GREAT-RAFT's forward
        (gru_iter{k}.* and snapshot_it{n} for n in taps["upsample_at"]).

        # Shapes
        left, right [B, 3, H, W] (0..255, H and W multiples of 32)
        """
        assert iters >= 1
        cfg = self.cfg
        left = 2 * (left / 255.0) - 1.0
        right = 2 * (right / 255.0) - 1.0
        if cfg.shared_backbone:
            *cnet_list, x = self.cnet(torch.cat((left, right), dim=0), dual_inp=True, num_layers=cfg.n_gru_layers)
            fmap1, fmap2 = self.conv2(x).split(x.shape[0] // 2, dim=0)
        else:
            cnet_list = self.cnet(left, num_layers=cfg.n_gru_layers)
            fmap1, fmap2 = self.fnet([left, right])
        net = [torch.tanh(x[0]) for x in cnet_list]
        inp = [list(conv(torch.relu(x[1])).split(conv.out_channels // 3, dim=1))
               for x, conv in zip(cnet_list, self.context_zqr_convs)]
        if taps is not None:
            taps["fmap1"], taps["fmap2"] = fmap1, fmap2
        return raft_iterations(self.update_block, fmap1, fmap2, net, inp, iters, cfg.corr_levels, cfg.corr_radius,
                               2 ** cfg.n_downsample, slow_fast=cfg.slow_fast_gru, taps=taps)


def build(name: str) -> RAFTStereo:
    return RAFTStereo(name, PRESETS[name])


__all__ = ["DEFAULT_ITERS", "PRESETS", "RAFTStereo", "RAFTStereoConfig", "build", "coords_grid", "raft_iterations",
           "upsample_flow"]
