"""great_ref: our own PyTorch description of the three GREAT-Stereo networks (ICCV 2025):
GREAT-IGEV, GREAT-RAFT and GREAT-Selective, and of the baselines IGEV-Stereo and Selective-IGEV, keyed exactly like the official state dicts (`module.`
prefix stripped), computing the official test-mode functions.

Layout mirrors the official files (models/great_stereo/*.py): one class per official module,
attribute names equal to the official ones, so `model.load_state_dict(sd, strict=True)` works on
an official or synth-v1 state dict. See docs/reference.md for the quirks reproduced.

Entry points: `build_model(name, ...)`, `load_synth`, `run_pair`, `capture_intermediates`.
"""
from .great_igev import Config, GREATStereo, InputPadder
from .run import (BASELINES, MODELS, build_model, capture_intermediates, igev_stereo_names, load_image, load_synth,
                  model_name, raft_names, run_pair, run_pair_multi, selective_igev_names, selective_names)

__all__ = ["BASELINES", "Config", "GREATStereo", "InputPadder", "MODELS", "build_model", "load_synth", "run_pair",
           "run_pair_multi", "capture_intermediates", "igev_stereo_names", "selective_igev_names", "load_image",
           "model_name", "raft_names", "selective_names"]
