"""Helpers: build / load the reference, run a stereo pair like the official evaluator, and
capture named intermediates in the naming of the official golden INDEX.txt."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from .great_igev import Config, GREATStereo, InputPadder

TOOLS = Path(__file__).resolve().parent.parent
REPO = TOOLS.parent
if str(TOOLS) not in sys.path:
    sys.path.insert(0, str(TOOLS))

import synth_v1  # noqa: E402  (tools/synth_v1.py)


def default_keys_path() -> Path:
    for p in (REPO / "testdata" / "keys" / "great_igev.txt",
              REPO.parent / "shared" / "reference" / "keys" / "great_igev.txt"):
        if p.exists():
            return p
    raise FileNotFoundError("great_igev.txt key list not found (testdata/keys or ../shared/reference/keys)")


def strip_module(sd: dict) -> dict:
    return {(k[len("module."):] if k.startswith("module.") else k): v for k, v in sd.items()}


def build_model(max_disp: int = 192, dtype: torch.dtype = torch.float32) -> GREATStereo:
    m = GREATStereo(Config(max_disp=max_disp)).eval()
    return m.to(dtype)


def load_synth(model: GREATStereo, seed: int = 0, keys=None) -> GREATStereo:
    """Fill `model` with synth-v1 weights (strict: every official key, nothing else)."""
    sd = synth_v1.synth_state_dict(keys or default_keys_path(), seed=seed)
    dtype = next(model.parameters()).dtype
    model.load_state_dict(strip_module(sd), strict=True)  # f32 values, cast into the model dtype
    return model.to(dtype)


def load_image(path) -> torch.Tensor:
    """uint8 RGB file -> float [1, 3, H, W] holding 0..255 (the evaluator's loader)."""
    from PIL import Image

    a = np.array(Image.open(path).convert("RGB")).astype(np.uint8)
    return torch.from_numpy(a).permute(2, 0, 1)[None].float()


@torch.inference_mode()
def run_pair(model: GREATStereo, left: torch.Tensor, right: torch.Tensor, iters: int = 32, taps=None):
    """Pads like InputPadder (sintel, /32, replicate), runs test mode, crops the disparity back.

    Returns (init_disp [B,1,Hp/4,Wp/4] uncropped, disp [B,1,H,W] cropped)."""
    dtype = next(model.parameters()).dtype
    left, right = left.to(dtype), right.to(dtype)
    padder = InputPadder(left.shape, divis_by=32)
    lp, rp = padder.pad(left, right)
    init, up = model(lp, rp, iters=iters, taps=taps)
    return init, padder.unpad(up)


# ---------------------------------------------------------------- named intermediates

_ABBREV = [
    ("eav.agg.", "excitive_attention_volume.eav_agg."),
    ("eav.gcr.enc", "excitive_attention_volume.global_context_refiner.feature_encoder_"),
    ("eav.context_left", "excitive_attention_volume.global_context_refiner"),
    ("eav.", "excitive_attention_volume."),
    ("gru_iter0.update_block", "update_block"),
    ("gru_iter0.motion_features", "update_block.encoder"),
    ("stem_2x.", "stem_2."),
    ("stem_4x.", "stem_4."),
]


def _resolve(name: str, modules: dict):
    """official intermediate name -> (module path, call index, tuple index path)."""
    full = name
    for a, b in _ABBREV:
        if full.startswith(a):
            full = b + full[len(a):]
            break
    parts = full.split(".")
    for cut in range(len(parts), 0, -1):
        path = ".".join(parts[:cut])
        if path in modules:
            rest = parts[cut:]
            call = 0
            if rest and rest[0] in ("left", "right"):
                call = 0 if rest[0] == "left" else 1
                rest = rest[1:]
            if rest and rest[0] == "out":
                rest = rest[1:]
            if rest and rest[0] in ("left", "right"):
                call = 0 if rest[0] == "left" else 1
                rest = rest[1:]
            return path, call, [int(r) for r in rest]
    return None


def _snap(x):
    if isinstance(x, torch.Tensor):
        return x.detach().clone()
    if isinstance(x, (list, tuple)):
        return [_snap(t) for t in x]
    return x


def capture_intermediates(model: GREATStereo, left, right, names, iters: int = 1) -> dict:
    """Runs one pair and returns {name: tensor} for every official intermediate name."""
    modules = dict(model.named_modules())
    plan = {}
    for n in names:
        if n.startswith("cv.") or n in ("gru_iter0.coords", "gru_iter0.disp_in", "gru_iter0.disp_out_lowres",
                                        "gru_iter0.disp_up", "gru_iter0.geo_feat"):
            continue
        r = _resolve(n, modules)
        if r is None:
            raise KeyError(f"cannot map intermediate {n!r} to a module")
        plan[n] = r
    calls: dict[str, list] = {p: [] for p, _, _ in plan.values()}
    handles = [modules[p].register_forward_hook(lambda m, i, o, p=p: calls[p].append(_snap(o))) for p in calls]
    taps: dict = {}
    try:
        run_pair(model, left, right, iters=iters, taps=taps)
    finally:
        for h in handles:
            h.remove()
    out = {}
    for n in names:
        if n in plan:
            p, call, idx = plan[n]
            v = calls[p][call]
            for i in idx:
                v = v[i]
        elif n.startswith("cv."):
            base, lvl = n.rsplit(".", 1)
            v = taps[base][int(lvl)]
        else:
            v = taps[n]
        out[n] = v
    return out
