"""Convolution building blocks of GREAT-Stereo (official: models/great_stereo/basic_modules.py).

Quirk kept: every BasicConv / BasicConvIN activation is LeakyReLU with slope 0.01 (torch's
default), and InstanceNorm has no affine parameters (eps 1e-5). A BasicConv built with
bn=False still owns a BatchNorm (its keys exist in checkpoints) but never applies it.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

LEAKY_SLOPE = 0.01


def disparity_regression(prob: torch.Tensor, num_disp: int) -> torch.Tensor:
    """Expected disparity index under `prob`.

    # Shapes
    prob [B, D, H, W] -> [B, 1, H, W]
    """
    d = torch.arange(num_disp, dtype=prob.dtype, device=prob.device).view(1, num_disp, 1, 1)
    return (prob * d).sum(dim=1, keepdim=True)


def context_upsample(disp_low: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """4x upsampling: each full-res pixel is a convex combination (weights over 9) of the 3x3
    neighbourhood (zero padded) of its 1/4-res parent pixel.

    # Shapes
    disp_low [B, 1, h, w], weights [B, 9, 4h, 4w] -> [B, 4h, 4w]
    """
    b, _, h, w = disp_low.shape
    patches = F.unfold(disp_low, kernel_size=3, padding=1).view(b, 9, h, w)
    # nearest 4x: every 4x4 block of the output reads its parent pixel
    patches = patches.repeat_interleave(4, dim=2).repeat_interleave(4, dim=3)
    return (patches * weights).sum(dim=1)


def _conv(in_ch: int, out_ch: int, deconv: bool, is_3d: bool, **kw) -> nn.Module:
    if is_3d:
        cls = nn.ConvTranspose3d if deconv else nn.Conv3d
    else:
        cls = nn.ConvTranspose2d if deconv else nn.Conv2d
    return cls(in_ch, out_ch, bias=False, **kw)


class BasicConv(nn.Module):
    """conv (no bias) -> BatchNorm (if bn) -> LeakyReLU(0.01) (if relu)."""

    def __init__(self, in_ch: int, out_ch: int, deconv: bool = False, is_3d: bool = False,
                 bn: bool = True, relu: bool = True, **kw):
        super().__init__()
        self.use_bn = bn
        self.relu = relu
        self.conv = _conv(in_ch, out_ch, deconv, is_3d, **kw)
        self.bn = nn.BatchNorm3d(out_ch) if is_3d else nn.BatchNorm2d(out_ch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        [B, Cin, (D,) H, W] -> [B, Cout, (D',) H', W']
        """
        y = self.conv(x)
        if self.use_bn:
            y = self.bn(y)
        if self.relu:
            y = F.leaky_relu(y, LEAKY_SLOPE)
        return y


class BasicConvIN(nn.Module):
    """conv (no bias) -> InstanceNorm (no affine, if IN) -> LeakyReLU(0.01) (if relu)."""

    def __init__(self, in_ch: int, out_ch: int, deconv: bool = False, is_3d: bool = False,
                 IN: bool = True, relu: bool = True, **kw):
        super().__init__()
        self.use_in = IN
        self.relu = relu
        self.conv = _conv(in_ch, out_ch, deconv, is_3d, **kw)
        self.IN = nn.InstanceNorm3d(out_ch) if is_3d else nn.InstanceNorm2d(out_ch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        [B, Cin, (D,) H, W] -> [B, Cout, (D',) H', W']
        """
        y = self.conv(x)
        if self.use_in:
            y = self.IN(y)
        if self.relu:
            y = F.leaky_relu(y, LEAKY_SLOPE)
        return y


class _Conv2xBase(nn.Module):
    """Upsample (or downsample) `x` with conv1, resize to `rem` (nearest) if needed, concat
    (or add) `rem`, then conv2. 2-D only here (the 3-D variants are unused by GREAT-IGEV)."""

    block = BasicConv

    def __init__(self, in_ch: int, out_ch: int, deconv: bool = False, concat: bool = True,
                 keep_concat: bool = True, norm: bool = True, relu: bool = True):
        super().__init__()
        self.concat = concat
        k = 4 if deconv else 3
        self.conv1 = self._make(in_ch, out_ch, deconv, True, True, kernel_size=k, stride=2, padding=1)
        if concat:
            mul = 2 if keep_concat else 1
            self.conv2 = self._make(out_ch * 2, out_ch * mul, False, norm, relu,
                                    kernel_size=3, stride=1, padding=1)
        else:
            self.conv2 = self._make(out_ch, out_ch, False, norm, relu, kernel_size=3, stride=1, padding=1)

    def _make(self, i, o, deconv, norm, relu, **kw):
        raise NotImplementedError

    def forward(self, x: torch.Tensor, rem: torch.Tensor) -> torch.Tensor:
        """# Shapes
        x [B, Cin, h, w], rem [B, Cout, H, W] -> [B, Cout * (2 if concat and keep_concat else 1), H, W]
        """
        y = self.conv1(x)
        if y.shape != rem.shape:
            y = F.interpolate(y, size=rem.shape[-2:], mode="nearest")
        y = torch.cat((y, rem), dim=1) if self.concat else y + rem
        return self.conv2(y)


class Conv2x(_Conv2xBase):
    """Conv2x with BasicConv (BatchNorm) blocks."""

    def __init__(self, in_ch, out_ch, deconv=False, concat=True, keep_concat=True, bn=True, relu=True):
        super().__init__(in_ch, out_ch, deconv, concat, keep_concat, bn, relu)

    def _make(self, i, o, deconv, norm, relu, **kw):
        return BasicConv(i, o, deconv=deconv, bn=norm, relu=relu, **kw)


class Conv2xIN(_Conv2xBase):
    """Conv2x with BasicConvIN (InstanceNorm) blocks."""

    def __init__(self, in_ch, out_ch, deconv=False, concat=True, keep_concat=True, IN=True, relu=True):
        super().__init__(in_ch, out_ch, deconv, concat, keep_concat, IN, relu)

    def _make(self, i, o, deconv, norm, relu, **kw):
        return BasicConvIN(i, o, deconv=deconv, IN=norm, relu=relu, **kw)
