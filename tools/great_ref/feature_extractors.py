"""Feature networks of GREAT-Stereo (official: models/great_stereo/feature_extractors.py; the
MobileNetV2 trunk is timm's mobilenetv2_100, features_only, blocks 0..5).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .basic_modules import BasicConv, BasicConvIN, Conv2xIN
from .positions import PositionalEmbeddingCosine2D
from .transformers import (FeedForwardLayer, OutlookAttentionLayer, VolumeTransformerBlock,
                           WindowAttentionLayer, sink_softmax)


# ---------------------------------------------------------------- MobileNetV2 (timm layout)

class DepthwiseSeparableConv(nn.Module):
    """timm DS block: conv_dw 3x3 -> bn1 -> ReLU6 -> conv_pw 1x1 -> bn2 (no act);
    skip only if stride 1 and in == out (never in mobilenetv2_100: 32 -> 16)."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1):
        super().__init__()
        self.has_skip = stride == 1 and in_ch == out_ch
        self.conv_dw = nn.Conv2d(in_ch, in_ch, 3, stride, 1, groups=in_ch, bias=False)
        self.bn1 = nn.BatchNorm2d(in_ch)
        self.conv_pw = nn.Conv2d(in_ch, out_ch, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        [B, Cin, H, W] -> [B, Cout, H/stride, W/stride]
        """
        y = F.relu6(self.bn1(self.conv_dw(x)))
        y = self.bn2(self.conv_pw(y))
        return x + y if self.has_skip else y


class InvertedResidual(nn.Module):
    """timm IR block: conv_pw 1x1 expand -> bn1 -> ReLU6 -> conv_dw 3x3 (stride) -> bn2 -> ReLU6
    -> conv_pwl 1x1 -> bn3; residual when stride 1 and in == out."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, expand: int = 6):
        super().__init__()
        mid = in_ch * expand
        self.has_skip = stride == 1 and in_ch == out_ch
        self.conv_pw = nn.Conv2d(in_ch, mid, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(mid)
        self.conv_dw = nn.Conv2d(mid, mid, 3, stride, 1, groups=mid, bias=False)
        self.bn2 = nn.BatchNorm2d(mid)
        self.conv_pwl = nn.Conv2d(mid, out_ch, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_ch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        [B, Cin, H, W] -> [B, Cout, H/stride, W/stride]
        """
        y = F.relu6(self.bn1(self.conv_pw(x)))
        y = F.relu6(self.bn2(self.conv_dw(y)))
        y = self.bn3(self.conv_pwl(y))
        return x + y if self.has_skip else y


def _ir_stage(in_ch: int, out_ch: int, repeats: int, stride: int) -> nn.Sequential:
    return nn.Sequential(*[InvertedResidual(in_ch if i == 0 else out_ch, out_ch, stride if i == 0 else 1)
                           for i in range(repeats)])


class Mobilenetv2Encoder(nn.Module):
    """MobileNetV2 trunk to 1/32, then an IN decoder back to 1/4.

    Trunk (timm stage = official blockN): stem 3x3 s2 (32) | block0 = DS 16 | block1 = IR 24 x2 s2
    | block2 = IR 32 x3 s2 | block3 = (IR 64 x4 s2, IR 96 x3 s1) | block4 = IR 160 x3 s2.
    """

    def __init__(self):
        super().__init__()
        self.conv_stem = nn.Conv2d(3, 32, 3, 2, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(32)
        self.block0 = nn.Sequential(nn.Sequential(DepthwiseSeparableConv(32, 16)))
        self.block1 = nn.Sequential(_ir_stage(16, 24, 2, 2))
        self.block2 = nn.Sequential(_ir_stage(24, 32, 3, 2))
        self.block3 = nn.Sequential(_ir_stage(32, 64, 4, 2), _ir_stage(64, 96, 3, 1))
        self.block4 = nn.Sequential(_ir_stage(96, 160, 3, 2))
        ch = [16, 24, 32, 96, 160]
        self.deconv32_16 = Conv2xIN(ch[4], ch[3], deconv=True, concat=True)
        self.deconv16_8 = Conv2xIN(ch[3] * 2, ch[2], deconv=True, concat=True)
        self.deconv8_4 = Conv2xIN(ch[2] * 2, ch[1], deconv=True, concat=True)
        self.conv4 = BasicConvIN(ch[1] * 2, ch[1] * 2, kernel_size=3, stride=1, padding=1)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """# Shapes
        [B, 3, H, W] -> [[B, 48, H/4, W/4], [B, 64, H/8, W/8], [B, 192, H/16, W/16], [B, 160, H/32, W/32]]
        """
        x2 = self.block0(F.relu6(self.bn1(self.conv_stem(x))))
        x4 = self.block1(x2)
        x8 = self.block2(x4)
        x16 = self.block3(x8)
        x32 = self.block4(x16)
        x16 = self.deconv32_16(x32, x16)
        x8 = self.deconv16_8(x16, x8)
        x4 = self.conv4(self.deconv8_4(x8, x4))
        return [x4, x8, x16, x32]


# ---------------------------------------------------------------- AdaptiveGlobalRefiner

class AdaptiveGlobalRefiner(nn.Module):
    """Channel attention, then a spatial mask choosing between 3x3 and 5x5 IN branches,
    added to the input and fused."""

    def __init__(self, channels: int):
        super().__init__()
        c = channels
        self.pre_channel_agg = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.InstanceNorm2d(c), nn.ReLU())
        self.sam_conv = nn.Conv2d(2, 1, 7, padding=3, bias=False)
        self.cam_conv = nn.Sequential(nn.Conv2d(c, c // 4, 1, bias=False), nn.ReLU(),
                                      nn.Conv2d(c // 4, c, 1, bias=False))
        self.small_reception_conv = BasicConvIN(c, c, kernel_size=3, padding=1, stride=1)
        self.large_repcetion_conv = BasicConvIN(c, c, kernel_size=5, padding=2, stride=1)  # (sic)
        self.final_fusion = nn.Sequential(BasicConvIN(c, c, kernel_size=3, padding=1, stride=1),
                                          nn.Conv2d(c, c, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        [B, C, H, W] -> [B, C, H, W]
        """
        f = self.pre_channel_agg(x)
        cam = self.cam_conv(f.mean(dim=(2, 3), keepdim=True)) + self.cam_conv(f.amax(dim=(2, 3), keepdim=True))
        f = torch.sigmoid(cam) * f
        sam = torch.cat([f.mean(dim=1, keepdim=True), f.amax(dim=1, keepdim=True)], dim=1)
        m = torch.sigmoid(self.sam_conv(sam))
        refined = self.small_reception_conv(f) * m + self.large_repcetion_conv(f) * (1 - m)
        return self.final_fusion(x + refined)


# ---------------------------------------------------------------- context network

class ResidualBlock(nn.Module):
    """RAFT residual block. norm_fn "batch" (context networks) or "instance" (GREAT-RAFT's fnet:
    InstanceNorm2d without affine, eps 1e-5, so no keys). `downsample.1` is the same module as
    `norm3` (registered twice, as upstream)."""

    def __init__(self, in_ch: int, ch: int, norm_fn: str = "batch", stride: int = 1):
        super().__init__()
        assert norm_fn in ("batch", "instance"), norm_fn
        norm = nn.BatchNorm2d if norm_fn == "batch" else nn.InstanceNorm2d
        self.conv1 = nn.Conv2d(in_ch, ch, 3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(ch, ch, 3, padding=1)
        self.norm1 = norm(ch)
        self.norm2 = norm(ch)
        if stride == 1 and in_ch == ch:
            self.downsample = None
        else:
            self.norm3 = norm(ch)
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, ch, 1, stride=stride), self.norm3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        [B, Cin, H, W] -> [B, C, H/stride, W/stride]
        """
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return F.relu(x + y)


class BasicEncoder(nn.Module):
    """GREAT-RAFT's matching feature network `fnet` (RAFT-Stereo BasicEncoder, non-pyramid
    mode): 7x7 conv (stride 1 with n_downsample 2, so full resolution) -> norm1 -> ReLU ->
    layer1 (64, s1) -> layer2 (96, s2) -> layer3 (128, s2) -> 1x1 conv2 to `out_channels`.
    A list/tuple input is concatenated on the batch axis and the output split back (the left and
    right images go through as one batch; InstanceNorm is per sample, so this is only batching)."""

    def __init__(self, out_channels: int = 96, norm_fn: str = "instance", downsample: int = 2):
        super().__init__()
        assert norm_fn == "instance", "GREAT-RAFT builds its fnet with instance norm"
        self.norm1 = nn.InstanceNorm2d(64)
        self.conv1 = nn.Conv2d(3, 64, 7, stride=1 + (downsample > 2), padding=3)
        self.layer1 = self._layer(64, 64, 1, norm_fn)
        self.layer2 = self._layer(64, 96, 1 + (downsample > 1), norm_fn)
        self.layer3 = self._layer(96, 128, 1 + (downsample > 0), norm_fn)
        self.conv2 = nn.Conv2d(128, out_channels, 1)

    @staticmethod
    def _layer(in_ch: int, ch: int, stride: int, norm_fn: str) -> nn.Sequential:
        return nn.Sequential(ResidualBlock(in_ch, ch, norm_fn, stride=stride), ResidualBlock(ch, ch, norm_fn, stride=1))

    def forward(self, x):
        """# Shapes
        [B, 3, H, W] -> [B, C, H/4, W/4]; a list [l, r] -> tuple (l', r') of that shape
        """
        is_list = isinstance(x, (list, tuple))
        if is_list:
            n = x[0].shape[0]
            x = torch.cat(list(x), dim=0)
        x = F.relu(self.norm1(self.conv1(x)))
        x = self.conv2(self.layer3(self.layer2(self.layer1(x))))
        return tuple(x.split(n, dim=0)) if is_list else x


# ---------------------------------------------------------------- GREAT-Selective context attention

class SpatialAttentionExtractor(nn.Module):
    """Selective-Stereo's spatial attention `sam`: sigmoid(7x7 conv([mean_c x, max_c x]))."""

    def __init__(self, kernel_size: int = 7):
        super().__init__()
        self.samconv = nn.Conv2d(2, 1, kernel_size, padding=kernel_size // 2, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        [B, C, H, W] -> [B, 1, H, W]
        """
        s = torch.cat([x.mean(dim=1, keepdim=True), x.amax(dim=1, keepdim=True)], dim=1)
        return torch.sigmoid(self.samconv(s))


class ChannelAttentionEnhancement(nn.Module):
    """Selective-Stereo's channel attention `cam`: sigmoid(fc(avgpool x) + fc(maxpool x)), with
    fc = 1x1 (C -> C/16, no bias), ReLU, 1x1 (C/16 -> C, no bias). The official constructor takes
    a `ratio` argument and ignores it (always C // 16)."""

    def __init__(self, in_channels: int, ratio: int = 16):
        super().__init__()
        c = in_channels
        self.fc = nn.Sequential(nn.Conv2d(c, c // 16, 1, bias=False), nn.ReLU(), nn.Conv2d(c // 16, c, 1, bias=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        [B, C, H, W] -> [B, C, 1, 1]
        """
        return torch.sigmoid(self.fc(x.mean(dim=(2, 3), keepdim=True)) + self.fc(x.amax(dim=(2, 3), keepdim=True)))


class MultiBasicEncoder(nn.Module):
    """Context network: 7x7 + layer1 at full resolution (n_downsample 2), layer2 /2, layer3 /4,
    layer4 /8, layer5 /16; two heads (hidden, context) at each of the three levels.

    GREAT-Stereo names the heads outputs04/08/16 (after their resolution with n_downsample 2);
    RAFT-Stereo names the same heads outputs08/16/32 (`head_names`). `norm_fn` is "batch" or
    "instance" (RAFT-Stereo's iraftstereo_rvc; its heads end with the plain conv, as the key list
    shows: `outputs32.N.weight`). `dual_inp` (RAFT-Stereo's shared backbone): the input is
    cat(left, right) on the batch axis; the heads read the left half, and the layer3 output of
    both is returned last. `num_layers` heads are computed (RAFT-Stereo's n_gru_layers)."""

    GREAT_HEADS = ("outputs04", "outputs08", "outputs16")
    RAFT_STEREO_HEADS = ("outputs08", "outputs16", "outputs32")

    def __init__(self, out_channels: list[list[int]], norm_fn: str = "batch", downsample: int = 2,
                 head_names: tuple = GREAT_HEADS):
        super().__init__()
        self.norm_fn, self.head_names = norm_fn, head_names
        self.norm1 = nn.BatchNorm2d(64) if norm_fn == "batch" else nn.InstanceNorm2d(64)
        self.conv1 = nn.Conv2d(3, 64, 7, stride=1 + (downsample > 2), padding=3)
        self.layer1 = self._layer(64, 64, 1, norm_fn)
        self.layer2 = self._layer(64, 96, 1 + (downsample > 1), norm_fn)
        self.layer3 = self._layer(96, 128, 1 + (downsample > 0), norm_fn)
        self.layer4 = self._layer(128, 128, 2, norm_fn)
        self.layer5 = self._layer(128, 128, 2, norm_fn)
        h0, h1, h2 = head_names
        setattr(self, h0, nn.ModuleList([nn.Sequential(ResidualBlock(128, 128, norm_fn),
                                                       nn.Conv2d(128, c[2], 3, padding=1)) for c in out_channels]))
        setattr(self, h1, nn.ModuleList([nn.Sequential(ResidualBlock(128, 128, norm_fn),
                                                       nn.Conv2d(128, c[1], 3, padding=1)) for c in out_channels]))
        setattr(self, h2, nn.ModuleList([nn.Conv2d(128, c[0], 3, padding=1) for c in out_channels]))

    @staticmethod
    def _layer(in_ch: int, ch: int, stride: int, norm_fn: str = "batch") -> nn.Sequential:
        return nn.Sequential(ResidualBlock(in_ch, ch, norm_fn, stride=stride), ResidualBlock(ch, ch, norm_fn, stride=1))

    def forward(self, x: torch.Tensor, dual_inp: bool = False, num_layers: int = 3):
        """# Shapes
        [B, 3, H, W] -> ([2 x [B, 128, H/4, W/4]], [2 x [B, 128, H/8, W/8]], [2 x [B, 128, H/16, W/16]])
        (n_downsample 2; each level half as large with n_downsample 3), the first `num_layers`
        levels; with dual_inp [2B, 3, H, W] -> the levels of the first B, then layer3's [2B, 128, ., .]
        """
        x = F.relu(self.norm1(self.conv1(x)))
        x = self.layer3(self.layer2(self.layer1(x)))
        both = x
        if dual_inp:
            x = x[:x.shape[0] // 2]
        heads = [getattr(self, n) for n in self.head_names]
        out = [[head(x) for head in heads[0]]]
        if num_layers >= 2:
            x = self.layer4(x)
            out.append([head(x) for head in heads[1]])
        if num_layers >= 3:
            x = self.layer5(x)
            out.append([head(x) for head in heads[2]])
        return (*out, both) if dual_inp else tuple(out)


# ---------------------------------------------------------------- global attention context encoders

class GlobalAttentionFeatureEncoder(nn.Module):
    """1x1 channel reduction, then outlook self-attention + FFN, position embedding, window
    self-attention + FFN, shifted window self-attention + FFN (all residual)."""

    def __init__(self, in_channels: int, cv_channels: int, num_splits: int, kernel_size: int,
                 stride: int, padding: int, outlook_sink: bool = True):
        super().__init__()
        c = cv_channels
        self.num_splits = num_splits
        self.channels_agg = nn.Sequential(BasicConv(in_channels, in_channels // 2, kernel_size=1, stride=1, padding=0),
                                          nn.Conv2d(in_channels // 2, c, 1))
        self.feature_pos = PositionalEmbeddingCosine2D(c // 2, normalize=True)
        self.outlook_self_attn = OutlookAttentionLayer(c, c, c, kernel_size, padding, stride, num_heads=1,
                                                       sink_competition=outlook_sink)
        self.outlook_self_ffn = FeedForwardLayer(c, c, receptive_aug="conv")
        self.win_self_attn = WindowAttentionLayer(c, c, c, num_heads=1)
        self.win_self_ffn = FeedForwardLayer(c, c, receptive_aug="conv")
        self.swin_self_attn = WindowAttentionLayer(c, c, c, num_heads=1)
        self.swin_self_ffn = FeedForwardLayer(c, c, receptive_aug="conv")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        [B, Cin, h, w] -> [B, cv_channels, h, w]
        """
        x = self.channels_agg(x)
        x = x + self.outlook_self_attn(x)
        x = x + self.outlook_self_ffn(x)
        x = x + self.feature_pos(x)
        x = x + self.win_self_attn(x, x, self.num_splits, with_shift=False)
        x = x + self.win_self_ffn(x)
        x = x + self.swin_self_attn(x, x, self.num_splits, with_shift=True)
        x = x + self.swin_self_ffn(x)
        return x


class GlobalAttentionFeatureRefiner(nn.Module):
    """One encoder per scale: K = 8, 4, 2, 1 windows (always H/32 x W/32 pixels each)."""

    def __init__(self, cv_channels: int = 8):
        super().__init__()
        g = cv_channels
        self.feature_encoder_4 = GlobalAttentionFeatureEncoder(96, g, num_splits=8, kernel_size=7, stride=1, padding=3)
        self.feature_encoder_8 = GlobalAttentionFeatureEncoder(64, g * 2, num_splits=4, kernel_size=5, stride=1, padding=2)
        self.feature_encoder_16 = GlobalAttentionFeatureEncoder(192, g * 4, num_splits=2, kernel_size=3, stride=1, padding=1)
        self.feature_encoder_32 = GlobalAttentionFeatureEncoder(160, g * 6, num_splits=1, kernel_size=3, stride=1, padding=1)

    def forward(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        """# Shapes
        [[B,96,H/4,W/4], [B,64,H/8,..], [B,192,H/16,..], [B,160,H/32,..]]
        -> [[B,8,H/4,W/4], [B,16,H/8,..], [B,32,H/16,..], [B,48,H/32,..]]
        """
        return [self.feature_encoder_4(feats[0]), self.feature_encoder_8(feats[1]),
                self.feature_encoder_16(feats[2]), self.feature_encoder_32(feats[3])]


# ---------------------------------------------------------------- excitive attention hourglass

def _c3(i, o, k=3, s=1, p=1, **kw):
    return BasicConv(i, o, is_3d=True, kernel_size=k, stride=s, padding=p, **kw)


class ExcitiveAttentionHourglassEncoder(nn.Module):
    """3-D hourglass over the [B, 8, D, H/4, W/4] volume with a VolumeTransformerBlock after
    every stage; the output volume and its excitation by the 1/4 context give the probability."""

    def __init__(self, c: int = 8):
        super().__init__()
        self.conv0 = _c3(c, c)
        self.conv1 = nn.Sequential(_c3(c, 2 * c, s=2), _c3(2 * c, 2 * c))
        self.conv2 = nn.Sequential(_c3(2 * c, 4 * c, s=2), _c3(4 * c, 4 * c))
        self.conv3 = nn.Sequential(_c3(4 * c, 6 * c, s=2), _c3(6 * c, 6 * c))
        self.conv3_up = _c3(6 * c, 4 * c, k=4, s=2, p=1, deconv=True)
        self.conv2_up = _c3(4 * c, 2 * c, k=4, s=2, p=1, deconv=True)
        self.conv1_up = _c3(2 * c, 8, k=4, s=2, p=1, deconv=True, bn=False, relu=False)
        self.agg_0 = nn.Sequential(_c3(8 * c, 4 * c, k=1, p=0), _c3(4 * c, 4 * c), _c3(4 * c, 4 * c))
        self.agg_1 = nn.Sequential(_c3(4 * c, 2 * c, k=1, p=0), _c3(2 * c, 2 * c), _c3(2 * c, 2 * c))
        self.feature_attn_4 = VolumeTransformerBlock(c, 1)
        self.feature_attn_8 = VolumeTransformerBlock(2 * c, 1)
        self.feature_attn_16 = VolumeTransformerBlock(4 * c, 1)
        self.feature_attn_32 = VolumeTransformerBlock(6 * c, 1)
        self.feature_attn_up_16 = VolumeTransformerBlock(4 * c, 1)
        self.feature_attn_up_8 = VolumeTransformerBlock(2 * c, 1)

    def forward(self, volume: torch.Tensor, ctx: list[torch.Tensor]):
        """# Shapes
        volume [B, 8, D, h, w], ctx [[B,8,h,w], [B,16,..], [B,32,..], [B,48,..]]
        -> (ea_volume [B, 8, D, h, w], prob [B, D, h, w])
        """
        c0 = self.feature_attn_4(self.conv0(volume), ctx[0])
        c1 = self.feature_attn_8(self.conv1(c0), ctx[1])
        c2 = self.feature_attn_16(self.conv2(c1), ctx[2])
        c3 = self.feature_attn_32(self.conv3(c2), ctx[3])
        c2 = self.agg_0(torch.cat((self.conv3_up(c3), c2), dim=1))
        c2 = self.feature_attn_up_16(c2, ctx[2])
        c1 = self.agg_1(torch.cat((self.conv2_up(c2), c1), dim=1))
        c1 = self.feature_attn_up_8(c1, ctx[1])
        out = self.conv1_up(c1)
        # excitation: per pixel and disparity, <volume, context_1/4> / sqrt(8), softmax over D
        logits = (out * ctx[0].unsqueeze(2)).sum(dim=1) * (8 ** -0.5)  # [B, D, h, w]
        prob = sink_softmax(logits, dim=1)
        return out, prob
