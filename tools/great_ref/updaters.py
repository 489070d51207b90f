"""Iterative update blocks of GREAT-Stereo (official: models/great_stereo/updaters.py).

Order per iteration (n_gru_layers 3, all three models): gru16(pool2x(net08)),
gru08(pool2x(net04), interp(net16)), gru04(motion, interp(net08)), then the head.
pool2x = avg_pool 3 / stride 2 / pad 1 counting padding; interp = bilinear, align_corners=True.
- GREAT-IGEV (BasicMultiUpdateBlock): ConvGRUs with context biases; returns mask_feat_4 unscaled.
- GREAT-RAFT (BasicRAFTMultiUpdateBlock): same GRUs, RAFT motion encoder over the 2-channel
  flow, FlowHead (2 channels), convex-upsampling mask 0.25 * mask(net04) (144 = 9 * 4 * 4).
- GREAT-Selective (BasicSelectiveMultiUpdateBlock): SelectiveGRUs (1x1 and 3x3 ConvGRUs
  without context biases, mixed by the spatial attention); the context enters as a GRU input;
  returns 0.25 * mask_feat_4.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def pool2x(x: torch.Tensor) -> torch.Tensor:
    return F.avg_pool2d(x, 3, stride=2, padding=1)


def interp(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, like.shape[2:], mode="bilinear", align_corners=True)


class DispHead(nn.Module):
    def __init__(self, in_channels: int = 128, channels: int = 256, out_channels: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, out_channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        [B, 128, H, W] -> [B, 1, H, W]
        """
        return self.conv2(F.relu(self.conv1(x)))


class ConvGRU(nn.Module):
    """h' = (1 - z) h + z q with context biases cz, cr, cq added inside the gates."""

    def __init__(self, channels: int, in_channels: int, kernel_size: int = 3):
        super().__init__()
        p = kernel_size // 2
        self.convz = nn.Conv2d(channels + in_channels, channels, kernel_size, padding=p)
        self.convr = nn.Conv2d(channels + in_channels, channels, kernel_size, padding=p)
        self.convq = nn.Conv2d(channels + in_channels, channels, kernel_size, padding=p)

    def forward(self, h, cz, cr, cq, *inputs):
        """# Shapes
        h, cz, cr, cq [B, C, H, W], inputs [B, Ci, H, W]... (sum Ci = in_channels) -> [B, C, H, W]
        """
        x = torch.cat(inputs, dim=1)
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self.convz(hx) + cz)
        r = torch.sigmoid(self.convr(hx) + cr)
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)) + cq)
        return (1 - z) * h + z * q


class FlowHead(nn.Module):
    """GREAT-RAFT's delta head: two channels (x, y); the y channel is zeroed by the caller."""

    def __init__(self, in_channels: int = 128, channels: int = 256, out_channels: int = 2):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, out_channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        [B, 128, H, W] -> [B, 2, H, W]
        """
        return self.conv2(F.relu(self.conv1(x)))


class SelectiveConvGRU(nn.Module):
    """ConvGRU without context biases (Selective-Stereo): h' = (1 - z) h + z q."""

    def __init__(self, channels: int, in_channels: int, kernel_size: int = 3):
        super().__init__()
        p = kernel_size // 2
        self.convz = nn.Conv2d(channels + in_channels, channels, kernel_size, padding=p)
        self.convr = nn.Conv2d(channels + in_channels, channels, kernel_size, padding=p)
        self.convq = nn.Conv2d(channels + in_channels, channels, kernel_size, padding=p)

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        h [B, C, H, W], x [B, Cin, H, W] -> [B, C, H, W]
        """
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self.convz(hx))
        r = torch.sigmoid(self.convr(hx))
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)))
        return (1 - z) * h + z * q


class SelectiveGRU(nn.Module):
    """h' = small_gru(h, x) * attn + large_gru(h, x) * (1 - attn), x = cat(inputs); small is
    1x1, large 3x3; attn [B, 1, H, W] is the context's spatial attention (sam)."""

    def __init__(self, channels: int, in_channels: int, small_kernel_size: int = 1, large_kernel_size: int = 3):
        super().__init__()
        self.small_gru = SelectiveConvGRU(channels, in_channels, small_kernel_size)
        self.large_gru = SelectiveConvGRU(channels, in_channels, large_kernel_size)

    def forward(self, attn: torch.Tensor, h: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
        """# Shapes
        attn [B, 1, H, W], h [B, C, H, W], inputs [B, Ci, H, W]... (sum Ci = in_channels) -> [B, C, H, W]
        """
        x = torch.cat(inputs, dim=1)
        return self.small_gru(h, x) * attn + self.large_gru(h, x) * (1 - attn)


class RAFTMotionEncoder(nn.Module):
    """GREAT-RAFT: lookup features (L * 9 = 36) and the 2-channel flow -> 126 channels, with the
    flow appended (128)."""

    def __init__(self, cv_levels: int = 4, cv_radius: int = 4):
        super().__init__()
        cv_ch = cv_levels * (2 * cv_radius + 1)
        self.convc1 = nn.Conv2d(cv_ch, 64, 1, padding=0)
        self.convc2 = nn.Conv2d(64, 64, 3, padding=1)
        self.convf1 = nn.Conv2d(2, 64, 7, padding=3)
        self.convf2 = nn.Conv2d(64, 64, 3, padding=1)
        self.conv = nn.Conv2d(128, 126, 3, padding=1)

    def forward(self, flow: torch.Tensor, cv: torch.Tensor) -> torch.Tensor:
        """# Shapes
        flow [B, 2, H, W], cv [B, 36, H, W] -> [B, 128, H, W]
        """
        c = F.relu(self.convc2(F.relu(self.convc1(cv))))
        f = F.relu(self.convf2(F.relu(self.convf1(flow))))
        return torch.cat([F.relu(self.conv(torch.cat([c, f], dim=1))), flow], dim=1)


class BasicMotionEncoder(nn.Module):
    """Lookup features (162) and disparity -> 127 channels, with the disparity appended."""

    def __init__(self, cv_levels: int = 2, cv_radius: int = 4):
        super().__init__()
        cv_ch = cv_levels * (2 * cv_radius + 1) * (8 + 1)
        self.convc1 = nn.Conv2d(cv_ch, 64, 1, padding=0)
        self.convc2 = nn.Conv2d(64, 64, 3, padding=1)
        self.convd1 = nn.Conv2d(1, 64, 7, padding=3)
        self.convd2 = nn.Conv2d(64, 64, 3, padding=1)
        self.conv = nn.Conv2d(128, 127, 3, padding=1)

    def forward(self, disp: torch.Tensor, cv: torch.Tensor) -> torch.Tensor:
        """# Shapes
        disp [B, 1, H, W], cv [B, 162, H, W] -> [B, 128, H, W]
        """
        c = F.relu(self.convc2(F.relu(self.convc1(cv))))
        d = F.relu(self.convd2(F.relu(self.convd1(disp))))
        return torch.cat([F.relu(self.conv(torch.cat([c, d], dim=1))), disp], dim=1)


class BasicMultiUpdateBlock(nn.Module):
    """Three-level ConvGRU update (channels = [c16?]: official indexes channels[0..2] = 128 each)."""

    def __init__(self, channels=(128, 128, 128), n_gru_layers: int = 3, cv_levels: int = 2, cv_radius: int = 4):
        super().__init__()
        assert n_gru_layers == 3, "the official evaluator uses three GRU levels"
        self.encoder = BasicMotionEncoder(cv_levels, cv_radius)
        self.gru04 = ConvGRU(channels[2], 128 + channels[1])
        self.gru08 = ConvGRU(channels[1], channels[0] + channels[2])
        self.gru16 = ConvGRU(channels[0], channels[1])
        self.disp_head = DispHead(channels[2], 256, 1)
        self.mask_feat_4 = nn.Sequential(nn.Conv2d(channels[2], 32, 3, padding=1), nn.ReLU(inplace=True))

    def forward(self, net: list[torch.Tensor], inp: list[list[torch.Tensor]], cv: torch.Tensor, disp: torch.Tensor):
        """# Shapes
        net [[B,128,h,w], [B,128,h/2,w/2], [B,128,h/4,w/4]], inp: 3 x (cz, cr, cq) of those shapes,
        cv [B,162,h,w], disp [B,1,h,w] -> (net, mask_feat_4 [B,32,h,w], delta_disp [B,1,h,w])
        """
        net = list(net)
        net[2] = self.gru16(net[2], *inp[2], pool2x(net[1]))
        net[1] = self.gru08(net[1], *inp[1], pool2x(net[0]), interp(net[2], net[1]))
        motion = self.encoder(disp, cv)
        net[0] = self.gru04(net[0], *inp[0], motion, interp(net[1], net[0]))
        return net, self.mask_feat_4(net[0]), self.disp_head(net[0])


class BasicRAFTMultiUpdateBlock(nn.Module):
    """GREAT-RAFT's update block, which is RAFT-Stereo's BasicMultiUpdateBlock: ConvGRUs with
    context biases (as IGEV), RAFTMotionEncoder, FlowHead, and the convex-upsampling mask scaled
    by 0.25.

    `gru_names` (finest first): GREAT-Stereo's gru04/08/16, RAFT-Stereo's gru08/16/32 (same
    modules; RAFT-Stereo names them after 1/8 resolution). All three GRUs exist whatever
    `n_gru_layers` (as upstream: a 2-level checkpoint holds an unused coarsest GRU); with 2
    levels the middle GRU reads pool2x(net[0]) alone and the coarsest is never run. The
    iter_* flags (RAFT-Stereo's iter08/16/32) run a subset of the GRUs, finest / middle /
    coarsest; `update=False` returns the hidden states alone (slow_fast_gru)."""

    GREAT_GRUS = ("gru04", "gru08", "gru16")
    RAFT_STEREO_GRUS = ("gru08", "gru16", "gru32")

    def __init__(self, channels=(128, 128, 128), n_gru_layers: int = 3, cv_levels: int = 4, cv_radius: int = 4,
                 n_downsample: int = 2, gru_names: tuple = GREAT_GRUS):
        super().__init__()
        assert n_gru_layers in (2, 3), "the official settings use two or three GRU levels"
        self.n_gru_layers, self.gru_names = n_gru_layers, gru_names
        factor = 2 ** n_downsample
        self.encoder = RAFTMotionEncoder(cv_levels, cv_radius)
        fine, mid, coarse = gru_names
        setattr(self, fine, ConvGRU(channels[2], 128 + channels[1]))
        setattr(self, mid, ConvGRU(channels[1], channels[0] * (n_gru_layers == 3) + channels[2]))
        setattr(self, coarse, ConvGRU(channels[0], channels[1]))
        self.flow_head = FlowHead(channels[2], 256, 2)
        self.mask = nn.Sequential(nn.Conv2d(channels[2], 256, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(256, factor * factor * 9, 1, padding=0))

    def forward(self, net: list[torch.Tensor], inp: list[list[torch.Tensor]], cv: torch.Tensor | None = None,
                flow: torch.Tensor | None = None, iter_fine: bool = True, iter_mid: bool = True,
                iter_coarse: bool | None = None, update: bool = True, compute_mask: bool = True):
        """`compute_mask=False` returns None for the mask (RAFT-Stereo's test mode computes it
        in the last iteration only).

        # Shapes
        net [[B,128,h,w], [B,128,h/2,w/2](, [B,128,h/4,w/4])], inp: per level (cz, cr, cq) of those
        shapes, cv [B,36,h,w], flow [B,2,h,w] -> (net, mask [B,9*f*f,h,w] (already * 0.25),
        delta_flow [B,2,h,w]); with update=False -> net
        """
        fine, mid, coarse = (getattr(self, n) for n in self.gru_names)
        if iter_coarse is None:
            iter_coarse = self.n_gru_layers == 3
        net = list(net)
        if iter_coarse:
            net[2] = coarse(net[2], *inp[2], pool2x(net[1]))
        if iter_mid:
            if self.n_gru_layers == 3:
                net[1] = mid(net[1], *inp[1], pool2x(net[0]), interp(net[2], net[1]))
            else:
                net[1] = mid(net[1], *inp[1], pool2x(net[0]))
        if iter_fine:
            motion = self.encoder(flow, cv)
            net[0] = fine(net[0], *inp[0], motion, interp(net[1], net[0]))
        if not update:
            return net
        delta = self.flow_head(net[0])
        return net, (0.25 * self.mask(net[0]) if compute_mask else None), delta


class SelectiveMotionEncoder(BasicMotionEncoder):
    """GREAT-Selective's motion encoder: for a model name without "raft" it is BasicMotionEncoder
    (convc1/convc2 over the 162 lookup features, convd1/convd2 over the disparity, 127 + disp)."""


class BasicSelectiveMultiUpdateBlock(nn.Module):
    """GREAT-Selective's update block (non-"raft" branch): SelectiveGRUs; the context features
    are a GRU input (no context_zqr_convs); gru04 reads cat(context04, motion) and interp(net08);
    the mask features are 0.25 * ReLU(conv(net04))."""

    def __init__(self, channels=(128, 128, 128), n_gru_layers: int = 3, cv_levels: int = 2, cv_radius: int = 4):
        super().__init__()
        assert n_gru_layers == 3, "the official evaluator uses three GRU levels"
        c = channels
        self.encoder = SelectiveMotionEncoder(cv_levels, cv_radius)
        self.gru16 = SelectiveGRU(c[0], c[0] + c[1])
        self.gru08 = SelectiveGRU(c[1], c[0] + c[1] + c[2])
        self.gru04 = SelectiveGRU(c[2], 128 + c[1] + c[2])
        self.disp_head = DispHead(c[2], 256)
        self.mask_feat_4 = nn.Sequential(nn.Conv2d(c[2], 32, 3, padding=1), nn.ReLU(inplace=True))

    def forward(self, net: list[torch.Tensor], inp: list[torch.Tensor], cv: torch.Tensor, disp: torch.Tensor,
                attn: list[torch.Tensor]):
        """# Shapes
        net, inp [[B,128,h,w], [B,128,h/2,w/2], [B,128,h/4,w/4]], attn [[B,1,h,w], ...] (same sizes),
        cv [B,162,h,w], disp [B,1,h,w] -> (net, mask_feat_4 [B,32,h,w] (already * 0.25), delta_disp [B,1,h,w])
        """
        net = list(net)
        net[2] = self.gru16(attn[2], net[2], inp[2], pool2x(net[1]))
        net[1] = self.gru08(attn[1], net[1], inp[1], pool2x(net[0]), interp(net[2], net[1]))
        motion = torch.cat([inp[0], self.encoder(disp, cv)], dim=1)
        net[0] = self.gru04(attn[0], net[0], motion, interp(net[1], net[0]))
        return net, 0.25 * self.mask_feat_4(net[0]), self.disp_head(net[0])
