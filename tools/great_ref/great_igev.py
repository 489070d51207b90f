"""GREAT-IGEV top level (official: models/great_stereo/great_igev_stereo.py, test mode) and
the evaluator's input handling (utils/utils.py InputPadder, sintel mode, multiple of 32).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .cost_volumes import ExcitiveAttentionVolume
from .igev_stereo import IGEVStereo, _in_stem  # noqa: F401  (_in_stem: imported from here by older code)


@dataclass
class Config:
    """Official evaluator hyper-parameters for GREAT-IGEV."""
    max_disp: int = 192
    n_downsample: int = 2
    n_gru_layers: int = 3
    channels: tuple = (128, 128, 128)
    cv_radius: int = 4
    cv_levels: int = 2


class ExcitiveVolume:
    """GREAT's cost volume in place of IGEV's geometry encoding volume: the excitive attention
    volume (Spatial and Matching Attention, context attention, concat volume, Volume Attention
    hourglass), for GREAT-IGEV and GREAT-Selective."""

    def _build_volume(self, cfg) -> None:
        self.excitive_attention_volume = ExcitiveAttentionVolume(96, cfg.max_disp, 8)

    def volume(self, fl, fr, taps):
        """# Shapes
        as igev_stereo.GeometryVolume.volume (the volume is the excitive attention volume)
        """
        return self.excitive_attention_volume(fl, fr)


class GREATStereo(ExcitiveVolume, IGEVStereo):
    """GREAT-IGEV: IGEV-Stereo with the excitive attention volume (same forward, other volume).
    forward() takes uint8-valued float images already padded to a multiple of 32."""

    NAME = "great_igev"

    def __init__(self, cfg: Config | None = None):
        super().__init__(cfg or Config())


class InputPadder:
    """Evaluator padding: to a multiple of `divis_by`, split pad//2 before, rest after, replicate."""

    def __init__(self, dims, divis_by: int = 32):
        self.ht, self.wd = dims[-2:]
        ph = (((self.ht // divis_by) + 1) * divis_by - self.ht) % divis_by
        pw = (((self.wd // divis_by) + 1) * divis_by - self.wd) % divis_by
        self.pad_value = [pw // 2, pw - pw // 2, ph // 2, ph - ph // 2]  # left, right, top, bottom

    def pad(self, *xs: torch.Tensor):
        return [F.pad(x, self.pad_value, mode="replicate") for x in xs]

    def unpad(self, x: torch.Tensor) -> torch.Tensor:
        l, r, t, bt = self.pad_value
        ht, wd = x.shape[-2:]
        return x[..., t:ht - bt, l:wd - r]
