"""GREAT-Selective top level (official: models/great_stereo/great_selective_stereo.py, test mode).

Selective-IGEV (selective_igev.py) with GREAT-IGEV's excitive attention volume in place of the
geometry encoding volume: GREAT-IGEV's features, excitive attention volume and combined lookup
(cv_levels 2), with Selective-Stereo's update: the context features go through channel
attention (cam), a spatial attention map (sam) per GRU level mixes a 1x1 and a 3x3 ConvGRU
(SelectiveGRU); no context_zqr_convs (the context is a GRU input, not a gate bias); the
upsampling mask features are scaled by 0.25. Returns (init_disp [B,1,H/4,W/4], disp_up
[B,1,H,W]) like GREAT-IGEV.
"""
from __future__ import annotations

from dataclasses import dataclass

from .great_igev import ExcitiveVolume
from .selective_igev import SelectiveIGEV


@dataclass
class SelectiveConfig:
    """Official evaluator hyper-parameters for GREAT-Selective (great_selective_evaluator.sh)."""
    max_disp: int = 192
    n_downsample: int = 2
    n_gru_layers: int = 3
    channels: tuple = (128, 128, 128)
    cv_radius: int = 4
    cv_levels: int = 2


class GREATStereo(ExcitiveVolume, SelectiveIGEV):
    """GREAT-Selective: Selective-IGEV with the excitive attention volume. forward() takes
    uint8-valued float images already padded to a multiple of 32."""

    NAME = "great_selective"

    def __init__(self, cfg: SelectiveConfig | None = None):
        super().__init__(cfg or SelectiveConfig())
