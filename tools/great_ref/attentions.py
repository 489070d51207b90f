"""Swin-style window helpers (official: models/great_stereo/attentions.py, as in GMFlow/UniMatch).

Only the 2-D form is used by GREAT-IGEV. Windows are numbered row-major over the K x K grid,
and within a window positions are row-major.
"""
from __future__ import annotations

import torch


def split_windows(x: torch.Tensor, k: int) -> torch.Tensor:
    """# Shapes
    [B, H, W, C] -> [B*K*K, H/K, W/K, C] (window index = (b*K + i)*K + j)
    """
    b, h, w, c = x.shape
    assert h % k == 0 and w % k == 0, f"{h}x{w} not divisible into {k}x{k} windows"
    x = x.reshape(b, k, h // k, k, w // k, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(b * k * k, h // k, w // k, c)


def merge_windows(x: torch.Tensor, k: int) -> torch.Tensor:
    """Inverse of split_windows.

    # Shapes
    [B*K*K, h, w, C] -> [B, K*h, K*w, C]
    """
    n, h, w, c = x.shape
    b = n // (k * k)
    x = x.reshape(b, k, k, h, w, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(b, k * h, k * w, c)


def shifted_window_mask(h: int, w: int, wh: int, ww: int, sh: int, sw: int) -> torch.Tensor:
    """Additive attention mask (0 / -100) for the shifted pass: pixels of the rolled map carry a
    region label; two pixels in one window may attend only if their labels agree.

    Region labels follow Python slice semantics exactly as the official code writes them:
    rows [0:-wh], [-wh:-sh], [-sh:] times columns likewise, labelled 0..8 in that order, later
    assignments overwriting earlier ones (matters only in the degenerate sh == 0 / sw == 0 case,
    where `[-0:]` is the whole axis).

    # Shapes
    -> [(H/wh)*(W/ww), wh*ww, wh*ww] (float32)
    """
    label = torch.zeros(h, w, dtype=torch.float32)
    n = 0
    for rs in (slice(0, -wh), slice(-wh, -sh), slice(-sh, None)):
        for cs in (slice(0, -ww), slice(-ww, -sw), slice(-sw, None)):
            label[rs, cs] = n
            n += 1
    k = w // ww
    win = split_windows(label.view(1, h, w, 1), k).reshape(-1, wh * ww)
    diff = win[:, None, :] - win[:, :, None]
    return torch.where(diff != 0, torch.tensor(-100.0), torch.tensor(0.0))
