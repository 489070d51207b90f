"""great_ref: our own PyTorch description of GREAT-IGEV (ICCV 2025), keyed exactly like the
official state dict (`module.` prefix stripped), computing the official test-mode function.

Layout mirrors the official files (models/great_stereo/*.py): one class per official module,
attribute names equal to the official ones, so `model.load_state_dict(sd, strict=True)` works on
an official or synth-v1 state dict. See docs/reference.md for the quirks reproduced.

Entry points: `build_model`, `load_synth`, `run_pair`, `capture_intermediates`.
"""
from .great_igev import Config, GREATStereo, InputPadder
from .run import build_model, capture_intermediates, load_image, load_synth, run_pair

__all__ = ["Config", "GREATStereo", "InputPadder", "build_model", "load_synth", "run_pair",
           "capture_intermediates", "load_image"]
