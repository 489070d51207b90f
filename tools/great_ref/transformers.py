"""Attention layers of GREAT-Stereo (official: models/great_stereo/transformers.py).

Quirks kept:
- LayerNorm eps is 1e-6 in every attention layer (`norm`, `norm_context`) and torch's default
  1e-5 in FeedForwardLayer and in VolumeTransformerBlock's feed-forward.
- "Sink competition": softmax, then + 1e-6, then divide by the sum again (cross-, window-,
  volume- and, as GlobalAttentionFeatureEncoder builds it, outlook attention).
- Outlook attention reads its logits by reshaping the NCHW output of `to_attn` straight to
  [B, H*W, heads, k*k, k*k] (no permute), and folds overlapping windows by plain summation.
- Volume attention has a single key per pixel and normalises over the disparity (query) axis.
- Shifted window attention rolls by half a window and adds the -100 mask, even with one window.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .attentions import merge_windows, shifted_window_mask, split_windows

ATTN_EPS = 1e-6


def sink_softmax(logits: torch.Tensor, dim: int, eps: float = ATTN_EPS) -> torch.Tensor:
    p = F.softmax(logits, dim=dim) + eps
    return p / p.sum(dim=dim, keepdim=True)


def ln_channels(norm: nn.LayerNorm, x: torch.Tensor) -> torch.Tensor:
    """LayerNorm over the channel axis of an NCHW tensor."""
    return norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class FeedForwardLayer(nn.Module):
    """LN(1e-5) -> 1x1 (x2) -> SiLU -> [+ SiLU(1x1(cat(dw3, dw5, dw7)))] -> 1x1."""

    def __init__(self, in_channels: int, out_channels: int, expansion: int = 2,
                 receptive_aug: str | None = "conv"):
        super().__init__()
        hid = expansion * in_channels
        self.receptive_aug = receptive_aug
        self.norm = nn.LayerNorm(in_channels)
        self.in_conv = nn.Conv2d(in_channels, hid, 1)
        self.act = nn.SiLU()
        if receptive_aug == "conv":
            self.dw_conv_3 = nn.Conv2d(hid, hid, 3, padding=1, groups=hid)
            self.dw_conv_5 = nn.Conv2d(hid, hid, 5, padding=2, groups=hid)
            self.dw_conv_7 = nn.Conv2d(hid, hid, 7, padding=3, groups=hid)
            self.pointwise_conv = nn.Sequential(nn.Conv2d(3 * hid, hid, 1), nn.SiLU())
        elif receptive_aug is not None:
            raise ValueError(f"receptive_aug {receptive_aug!r} not supported here")
        self.out_conv = nn.Conv2d(hid, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        [B, C, H, W] -> [B, Cout, H, W]
        """
        x = self.act(self.in_conv(ln_channels(self.norm, x)))
        if self.receptive_aug == "conv":
            multi = torch.cat([self.dw_conv_3(x), self.dw_conv_5(x), self.dw_conv_7(x)], dim=1)
            x = x + self.pointwise_conv(multi)
        return self.out_conv(x)


class _QKVBase(nn.Module):
    """Pre-norm q / kv projections shared by the row and window attention layers."""

    def __init__(self, in_channels: int, hidden_channels: int, out_channels: int,
                 num_heads: int = 1, eps: float = ATTN_EPS, sink_competition: bool = True):
        super().__init__()
        assert hidden_channels % num_heads == 0
        self.num_heads = num_heads
        self.scale = (hidden_channels // num_heads) ** -0.5
        self.sink_competition = sink_competition
        self.norm = nn.LayerNorm(in_channels, eps=eps)
        self.norm_context = nn.LayerNorm(in_channels, eps=eps)
        self.to_q = nn.Conv2d(in_channels, hidden_channels, 1)
        self.to_kv = nn.Conv2d(in_channels, hidden_channels * 2, 1)
        self.to_out = nn.Conv2d(hidden_channels, out_channels, 1)

    def _softmax(self, logits: torch.Tensor) -> torch.Tensor:
        return sink_softmax(logits, -1) if self.sink_competition else F.softmax(logits, -1)

    def _qkv(self, x1: torch.Tensor, x2: torch.Tensor):
        """Returns q, k, v as [B, heads, H, W, C/heads]."""
        q = self.to_q(ln_channels(self.norm, x1))
        k, v = self.to_kv(ln_channels(self.norm_context, x2)).chunk(2, dim=1)
        b, c, h, w = q.shape
        n = self.num_heads

        def heads(t):
            return t.reshape(b, n, c // n, h, w).permute(0, 1, 3, 4, 2)

        return heads(q), heads(k), heads(v)

    def _out(self, o: torch.Tensor) -> torch.Tensor:
        """[B, heads, H, W, C/heads] -> to_out -> [B, Cout, H, W]"""
        b, n, h, w, ch = o.shape
        return self.to_out(o.permute(0, 1, 4, 2, 3).reshape(b, n * ch, h, w))


class AttentionLayer(_QKVBase):
    """Matching attention along image rows: every pixel of x1 attends to the full row of x2."""

    def forward(self, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
        """# Shapes
        x1, x2 [B, C, H, W] -> [B, Cout, H, W]
        """
        q, k, v = self._qkv(x1, x2)  # [B, n, H, W, c]
        attn = self._softmax(torch.matmul(q, k.transpose(-1, -2)) * self.scale)  # [B, n, H, W, W]
        return self._out(torch.matmul(attn, v))


class WindowAttentionLayer(_QKVBase):
    """2-D (Swin) window attention: K x K windows of (H/K) x (W/K); with_shift rolls q, k, v by
    minus half a window, masks pairs from different regions with -100, and rolls back."""

    def forward(self, x1: torch.Tensor, x2: torch.Tensor, num_splits: int, with_shift: bool) -> torch.Tensor:
        """# Shapes
        x1, x2 [B, C, H, W] -> [B, Cout, H, W]
        """
        q, k, v = self._qkv(x1, x2)
        b, n, h, w, c = q.shape
        kk = num_splits
        wh, ww = h // kk, w // kk
        sh, sw = wh // 2, ww // 2
        q, k, v = (t.reshape(b * n, h, w, c) for t in (q, k, v))
        if with_shift:
            q, k, v = (torch.roll(t, shifts=(-sh, -sw), dims=(1, 2)) for t in (q, k, v))
        q, k, v = (split_windows(t, kk).reshape(b * n * kk * kk, wh * ww, c) for t in (q, k, v))
        logits = torch.matmul(q, k.transpose(-1, -2)) * self.scale
        if with_shift:
            mask = shifted_window_mask(h, w, wh, ww, sh, sw).to(logits)
            logits = logits + mask.repeat(b * n, 1, 1)
        o = torch.matmul(self._softmax(logits), v)
        o = merge_windows(o.reshape(b * n * kk * kk, wh, ww, c), kk)
        if with_shift:
            o = torch.roll(o, shifts=(sh, sw), dims=(1, 2))
        return self._out(o.reshape(b, n, h, w, c))


class VolumeAttentionLayer(nn.Module):
    """Per pixel, the D volume entries are queries and the context feature is the only key;
    the attention is normalised over the D queries (sink competition)."""

    def __init__(self, in_channels: int, hidden_channels: int, out_channels: int,
                 num_heads: int = 1, eps: float = ATTN_EPS):
        super().__init__()
        self.num_heads = num_heads
        self.scale = (hidden_channels // num_heads) ** -0.5
        self.norm = nn.LayerNorm(in_channels, eps=eps)
        self.norm_context = nn.LayerNorm(in_channels, eps=eps)
        self.to_q = nn.Linear(in_channels, hidden_channels)
        self.to_kv = nn.Linear(in_channels, hidden_channels * 2)
        self.to_out = nn.Linear(hidden_channels, out_channels)

    def forward(self, volume: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        """# Shapes
        volume [B, C, D, H, W], feats [B, C, H, W] -> [B, Cout, D, H, W]
        """
        b, c, d, h, w = volume.shape
        n = self.num_heads
        q = self.to_q(self.norm(volume.permute(0, 3, 4, 2, 1)))  # [B, H, W, D, hid]
        k, v = self.to_kv(self.norm_context(feats.permute(0, 2, 3, 1))).chunk(2, dim=-1)  # [B, H, W, hid]
        hid = q.shape[-1]
        q = q.reshape(b, h, w, d, n, hid // n)
        k = k.reshape(b, h, w, 1, n, hid // n)
        v = v.reshape(b, h, w, 1, n, hid // n)
        logits = (q * k).sum(-1) * self.scale  # [B, H, W, D, n]
        attn = sink_softmax(logits, dim=3)
        o = (attn[..., None] * v).reshape(b, h, w, d, hid)
        return self.to_out(o).permute(0, 4, 3, 1, 2)


class OutlookAttentionLayer(nn.Module):
    """VOLO-style outlook attention (stride 1 here), with the official scrambled logit layout."""

    def __init__(self, in_channels: int, hidden_channels: int, out_channels: int,
                 kernel_size: int = 3, padding: int = 1, stride: int = 1, num_heads: int = 1,
                 eps: float = ATTN_EPS, sink_competition: bool = True):
        super().__init__()
        assert stride == 1, "GREAT-IGEV only uses stride-1 outlook attention"
        self.kernel_size, self.padding, self.num_heads = kernel_size, padding, num_heads
        self.scale = (hidden_channels // num_heads) ** -0.5
        self.sink_competition = sink_competition
        self.norm = nn.LayerNorm(in_channels, eps=eps)
        self.to_v = nn.Conv2d(in_channels, hidden_channels, 1)
        self.to_attn = nn.Conv2d(in_channels, kernel_size ** 4 * num_heads, 1)
        self.to_out = nn.Conv2d(hidden_channels, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """# Shapes
        [B, C, H, W] -> [B, Cout, H, W]
        """
        b, c, h, w = x.shape
        k2, n, hw = self.kernel_size ** 2, self.num_heads, h * w
        x = ln_channels(self.norm, x)
        # values of each k x k window: [B, n, HW, k*k, C/n]
        v = F.unfold(self.to_v(x), self.kernel_size, padding=self.padding)
        v = v.reshape(b, n, c // n, k2, hw).permute(0, 1, 4, 3, 2)
        # QUIRK: the [B, k^4*n, H, W] map is reinterpreted in memory order as [B, HW, n, k2, k2]
        logits = self.to_attn(x).contiguous().reshape(b, hw, n, k2, k2).permute(0, 2, 1, 3, 4)
        logits = logits * self.scale
        attn = sink_softmax(logits, -1) if self.sink_competition else F.softmax(logits, -1)
        o = torch.matmul(attn, v)  # [B, n, HW, k2, C/n]
        o = o.permute(0, 1, 4, 3, 2).reshape(b, c * k2, hw)
        o = F.fold(o, output_size=(h, w), kernel_size=self.kernel_size, padding=self.padding)
        return self.to_out(o)


class TransformerBlock(nn.Module):
    """Bidirectional cross attention: batch cat(x1, x2) attends to cat(x2, x1), then FFN."""

    def __init__(self, channels: int, num_heads: int, receptive_aug: str | None = "conv"):
        super().__init__()
        self.cross_attn = AttentionLayer(channels, channels, channels, num_heads)
        self.feedforward = FeedForwardLayer(channels, channels, receptive_aug=receptive_aug)

    def forward(self, x1: torch.Tensor, x2: torch.Tensor):
        """# Shapes
        x1, x2 [B, C, H, W] -> ([B, C, H, W], [B, C, H, W])
        """
        a = torch.cat([x1, x2], dim=0)
        ctx = torch.cat([x2, x1], dim=0)
        a = a + self.cross_attn(a, ctx)
        a = a + self.feedforward(a)
        return tuple(a.chunk(2, dim=0))


class TransformerFeatureRefiner(nn.Module):
    """`depth` TransformerBlocks named refinement_1..depth."""

    def __init__(self, channels: int, num_heads: int, depth: int, receptive_aug: str | None = "conv"):
        super().__init__()
        self.depth = depth
        for i in range(depth):
            self.add_module(f"refinement_{i + 1}", TransformerBlock(channels, num_heads, receptive_aug))

    def forward(self, x1: torch.Tensor, x2: torch.Tensor):
        """# Shapes
        x1, x2 [B, C, H, W] -> ([B, C, H, W], [B, C, H, W])
        """
        for i in range(self.depth):
            x1, x2 = getattr(self, f"refinement_{i + 1}")(x1, x2)
        return x1, x2


class VolumeTransformerBlock(nn.Module):
    """volume += VolumeAttention(volume, feats); volume += MLP(LN 1e-5) over channels."""

    def __init__(self, cv_channels: int, num_heads: int = 1, expansion: int = 2):
        super().__init__()
        self.volume_attn = VolumeAttentionLayer(cv_channels, cv_channels, cv_channels, num_heads)
        self.feedforward = nn.Sequential(
            nn.LayerNorm(cv_channels),
            nn.Linear(cv_channels, expansion * cv_channels),
            nn.SiLU(),
            nn.Linear(expansion * cv_channels, cv_channels),
        )

    def forward(self, volume: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        """# Shapes
        volume [B, C, D, H, W], feats [B, C, H, W] -> [B, C, D, H, W]
        """
        volume = volume + self.volume_attn(volume, feats)
        mlp = self.feedforward(volume.permute(0, 2, 3, 4, 1)).permute(0, 4, 1, 2, 3)
        return volume + mlp
