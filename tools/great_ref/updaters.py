"""Iterative update block of GREAT-IGEV (official: models/great_stereo/updaters.py).

Order per iteration (n_gru_layers 3): gru16(pool2x(net08)), gru08(pool2x(net04), interp(net16)),
gru04(motion, interp(net08)), then disp head. pool2x = avg_pool 3 / stride 2 / pad 1 counting
padding; interp = bilinear, align_corners=True. IGEV returns mask_feat_4 unscaled.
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
