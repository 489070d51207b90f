"""IGEV-Stereo (official: gangweiX/IGEV, IGEV-Stereo/core/igev_stereo.py, test mode), the
baseline GREAT-IGEV is built on.

The trunk (`feature`, `stem_2`, `stem_4`), the context network, the update block and the
upsampler are GREAT-IGEV's (same modules, same keys). In place of GREAT's excitive attention
volume IGEV builds its geometry encoding volume (`IGEVGeometry`, the modules `conv`, `desc`,
`corr_stem`, `corr_feature_att`, `cost_agg`, `classifier` at the model root):
- match features: desc(conv(features[0])), conv a BasicConvIN 96 -> 96 3x3, desc a 1x1 conv;
- group-wise correlation volume, 8 groups of 12 channels, max_disp / 4 disparities:
  vol[g, d, y, x] = mean over the group's channels of left[c, y, x] * right[c, y, x - d] for
  x >= d, 0 for x < d;
- corr_stem (BasicConv 3-D 8 -> 8), corr_feature_att (FeatureAtt with the 1/4 features, 96);
- cost_agg: hourglass(8) whose every stage is scaled by FeatureAtt of the left features of its
  resolution (sigmoid of a two-layer 1x1 projection, broadcast over disparity);
- init_disp: disparity regression of a plain softmax over disparity of classifier(volume).
The lookup is the same Combined_Geo_Encoding_Volume (CombinedVolumeSampler), on the match
features and the 8-channel geometry encoding volume.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from .basic_modules import BasicConv, BasicConvIN, Conv2x, Conv2xIN, context_upsample, disparity_regression
from .cost_volumes import CombinedVolumeSampler
from .feature_extractors import Mobilenetv2Encoder, MultiBasicEncoder
from .updaters import BasicMultiUpdateBlock


@dataclass
class IGEVConfig:
    """The evaluate_stereo.py / demo_imgs.py defaults (mixed precision off)."""
    max_disp: int = 192
    n_downsample: int = 2
    n_gru_layers: int = 3
    channels: tuple = (128, 128, 128)
    cv_radius: int = 4
    cv_levels: int = 2


def build_gwc_volume(left: torch.Tensor, right: torch.Tensor, num_disp: int, groups: int) -> torch.Tensor:
    """Group-wise correlation: per group, the channel mean of left * right shifted by d.

    # Shapes
    left, right [B, C, H, W] -> [B, G, D, H, W]; [:, g, d, :, x] = 0 for x < d
    """
    b, c, h, w = left.shape
    vol = left.new_zeros(b, groups, num_disp, h, w)
    for d in range(min(num_disp, w)):
        prod = left[..., d:] * right[..., : w - d]
        vol[:, :, d, :, d:] = prod.view(b, groups, c // groups, h, w - d).mean(dim=2)
    return vol


class FeatureAtt(nn.Module):
    """Excites a cost volume with image features: cv * sigmoid(1x1(BasicConv 1x1(feat)))."""

    def __init__(self, cv_chan: int, feat_chan: int):
        super().__init__()
        self.feat_att = nn.Sequential(BasicConv(feat_chan, feat_chan // 2, kernel_size=1, stride=1, padding=0),
                                      nn.Conv2d(feat_chan // 2, cv_chan, 1))

    def forward(self, cv: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        """# Shapes
        cv [B, C, D, H, W], feat [B, F, H, W] -> [B, C, D, H, W]
        """
        return torch.sigmoid(self.feat_att(feat)).unsqueeze(2) * cv


def _c3(i: int, o: int, k: int, s: int, p: int) -> BasicConv:
    return BasicConv(i, o, is_3d=True, kernel_size=k, stride=s, padding=p)


def _up3(i: int, o: int, bn: bool = True, relu: bool = True) -> BasicConv:
    return BasicConv(i, o, deconv=True, is_3d=True, bn=bn, relu=relu, kernel_size=4, stride=2, padding=1)


class Hourglass(nn.Module):
    """IGEV's `hourglass(c)`: three stride-2 stages (2c, 4c, 6c), two deconvolutions with concat
    skips and 1x1 + 3x3 + 3x3 aggregation, a final deconvolution to 8 channels (no BN, no ReLU);
    FeatureAtt after every stage with the left features at 1/8, 1/16, 1/32, 1/16, 1/8."""

    def __init__(self, c: int):
        super().__init__()
        self.conv1 = nn.Sequential(_c3(c, 2 * c, 3, 2, 1), _c3(2 * c, 2 * c, 3, 1, 1))
        self.conv2 = nn.Sequential(_c3(2 * c, 4 * c, 3, 2, 1), _c3(4 * c, 4 * c, 3, 1, 1))
        self.conv3 = nn.Sequential(_c3(4 * c, 6 * c, 3, 2, 1), _c3(6 * c, 6 * c, 3, 1, 1))
        self.conv3_up = _up3(6 * c, 4 * c)
        self.conv2_up = _up3(4 * c, 2 * c)
        self.conv1_up = _up3(2 * c, 8, bn=False, relu=False)
        self.agg_0 = nn.Sequential(_c3(8 * c, 4 * c, 1, 1, 0), _c3(4 * c, 4 * c, 3, 1, 1), _c3(4 * c, 4 * c, 3, 1, 1))
        self.agg_1 = nn.Sequential(_c3(4 * c, 2 * c, 1, 1, 0), _c3(2 * c, 2 * c, 3, 1, 1), _c3(2 * c, 2 * c, 3, 1, 1))
        self.feature_att_8 = FeatureAtt(2 * c, 64)
        self.feature_att_16 = FeatureAtt(4 * c, 192)
        self.feature_att_32 = FeatureAtt(6 * c, 160)
        self.feature_att_up_16 = FeatureAtt(4 * c, 192)
        self.feature_att_up_8 = FeatureAtt(2 * c, 64)

    def forward(self, x: torch.Tensor, feats: list[torch.Tensor]) -> torch.Tensor:
        """# Shapes
        x [B, c, D, h, w], feats [[B,96,h,w], [B,64,h/2,w/2], [B,192,h/4,w/4], [B,160,h/8,w/8]]
        -> [B, 8, D, h, w]
        """
        conv1 = self.feature_att_8(self.conv1(x), feats[1])
        conv2 = self.feature_att_16(self.conv2(conv1), feats[2])
        conv3 = self.feature_att_32(self.conv3(conv2), feats[3])
        conv2 = self.agg_0(torch.cat((self.conv3_up(conv3), conv2), dim=1))
        conv2 = self.feature_att_up_16(conv2, feats[2])
        conv1 = self.agg_1(torch.cat((self.conv2_up(conv2), conv1), dim=1))
        conv1 = self.feature_att_up_8(conv1, feats[1])
        return self.conv1_up(conv1)


def _in_stem(i: int, o: int) -> nn.Sequential:
    return nn.Sequential(BasicConvIN(i, o, kernel_size=3, stride=2, padding=1),
                         nn.Conv2d(o, o, 3, 1, 1, bias=False), nn.InstanceNorm2d(o), nn.ReLU())


class IGEVFamily(nn.Module):
    """What the four IGEV-family networks (IGEV-Stereo, Selective-IGEV, GREAT-IGEV,
    GREAT-Selective) share, at the model root as upstream: the trunk (`feature`, `stem_2`,
    `stem_4`), the training-only spx heads, the test-time upsampler, and the GRU loop over the
    combined lookup. Subclasses add the cost volume, cnet and the update. `self.cfg` needs
    max_disp, cv_levels, cv_radius."""

    def _build_family(self) -> None:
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

    def upsample_disp(self, disp: torch.Tensor, mask_feat_4: torch.Tensor, stem_2x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        disp [B,1,h,w], mask_feat_4 [B,32,h,w], stem_2x [B,32,2h,2w] -> [B,1,4h,4w]
        """
        weights = F.softmax(self.spx_gru(self.spx_2_gru(mask_feat_4, stem_2x)), dim=1)
        return context_upsample(disp * 4, weights).unsqueeze(1)

    def trunk(self, left: torch.Tensor, right: torch.Tensor):
        """Normalised images -> (features_left, features_right, stem_2x), features[0] with the
        stem_4 channels.

        # Shapes
        left, right [B, 3, H, W] -> 2 x [[B,96,H/4,W/4], [B,64,..], [B,192,..], [B,160,..]], [B,32,H/2,W/2]
        """
        fl = self.feature(left)
        fr = self.feature(right)
        stem_2x = self.stem_2(left)
        stem_4x = self.stem_4(stem_2x)
        stem_4y = self.stem_4(self.stem_2(right))
        fl = [torch.cat((fl[0], stem_4x), 1)] + fl[1:]
        fr = [torch.cat((fr[0], stem_4y), 1)] + fr[1:]
        return fl, fr, stem_2x

    def iterate(self, match_left, match_right, volume, init_disp, stem_2x, iters: int, step, taps: dict | None):
        """The GRU loop: `step(disp, geo_feat) -> (mask_feat_4, delta)`; only the last iteration
        is upsampled (test mode). Returns (init_disp, disp_up). `taps`, if given, receives the
        lookup pyramids, gru_iter0.coords and gru_iter{k}.{disp_in,geo_feat,disp_out_lowres}
        of every iteration k, gru_iter{iters-1}.disp_up, and for each n in taps["upsample_at"]
        (if set) the outputs a run with iters = n would give, as taps[f"snapshot_it{n}"]."""
        sampler = CombinedVolumeSampler(match_left, match_right, volume,
                                        num_levels=self.cfg.cv_levels, radius=self.cfg.cv_radius)
        b, _, h, w = match_left.shape
        coords = torch.arange(w, dtype=match_left.dtype, device=match_left.device).view(1, 1, w, 1).repeat(b, h, 1, 1)
        if taps is not None:
            taps["cv.global_volume_pyramid"] = list(sampler.global_volume_pyramid)
            taps["cv.local_volume_pyramid"] = list(sampler.local_volume_pyramid)
            taps["gru_iter0.coords"] = coords
        disp = init_disp
        for it in range(iters):
            geo_feat = sampler(disp, coords)
            if taps is not None:
                taps[f"gru_iter{it}.disp_in"] = disp
                taps[f"gru_iter{it}.geo_feat"] = geo_feat
            mask_feat_4, delta = step(disp, geo_feat)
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


class GeometryVolume:
    """IGEV-Stereo's cost volume, the geometry encoding volume (modules at the model root, as
    upstream), for IGEV-Stereo and Selective-IGEV; GREAT's networks put their excitive attention
    volume in its place (great_igev.ExcitiveVolume)."""

    def _build_volume(self, cfg) -> None:
        self.conv = BasicConvIN(96, 96, kernel_size=3, padding=1, stride=1)
        self.desc = nn.Conv2d(96, 96, kernel_size=1, padding=0, stride=1)
        self.corr_stem = _c3(8, 8, 3, 1, 1)
        self.corr_feature_att = FeatureAtt(8, 96)
        self.cost_agg = Hourglass(8)
        self.classifier = nn.Conv3d(8, 1, 3, 1, 1, bias=False)

    def volume(self, fl: list[torch.Tensor], fr: list[torch.Tensor], taps: dict | None):
        """# Shapes
        fl, fr [[B,96,h,w], [B,64,..], [B,192,..], [B,160,..]] -> (match_left [B,96,h,w],
        match_right [B,96,h,w], geo_encoding_volume [B,8,D,h,w], init_disp [B,1,h,w]), D = max_disp / 4
        """
        match_left = self.desc(self.conv(fl[0]))
        match_right = self.desc(self.conv(fr[0]))
        d = self.cfg.max_disp // 4
        gwc = build_gwc_volume(match_left, match_right, d, 8)
        if taps is not None:
            taps["gwc_volume"] = gwc
        gwc = self.corr_feature_att(self.corr_stem(gwc), fl[0])
        geo = self.cost_agg(gwc, fl)
        prob = F.softmax(self.classifier(geo).squeeze(1), dim=1)
        if taps is not None:
            taps["prob"] = prob
        return match_left, match_right, geo, disparity_regression(prob, d)


class IGEVStereo(GeometryVolume, IGEVFamily):
    """IGEV-Stereo. forward() takes uint8-valued float images already padded to a multiple of 32."""

    NAME = "igev_stereo"

    def __init__(self, cfg: IGEVConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or IGEVConfig()
        ch = list(cfg.channels)
        self.cnet = MultiBasicEncoder([ch, ch], norm_fn="batch", downsample=cfg.n_downsample)
        self.update_block = BasicMultiUpdateBlock(ch, cfg.n_gru_layers, cfg.cv_levels, cfg.cv_radius)
        self.context_zqr_convs = nn.ModuleList([nn.Conv2d(ch[i], ch[i] * 3, 3, padding=1)
                                                for i in range(cfg.n_gru_layers)])
        self._build_family()
        self._build_volume(cfg)

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int = 32, taps: dict | None = None):
        """Test mode: (init_disp [B,1,H/4,W/4], disp_up [B,1,H,W]); only the last iteration is
        upsampled; `taps`, if given, receives the non-module intermediates (IGEVFamily.iterate).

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
        inp = [list(conv(torch.relu(x[1])).split(conv.out_channels // 3, dim=1))
               for x, conv in zip(cnet, self.context_zqr_convs)]

        def step(disp, geo_feat):
            nonlocal net
            net, mask_feat_4, delta = self.update_block(net, inp, geo_feat, disp)
            return mask_feat_4, delta

        return self.iterate(ml, mr, vol, init_disp, stem_2x, iters, step, taps)
