"""Helpers: build / load the reference (GREAT-IGEV, GREAT-RAFT, GREAT-Selective), run a stereo
pair like the official evaluator, and capture named intermediates in the naming of the official
golden INDEX.txt (GREAT-IGEV) or its extension to the other two models (RAFT_NAMES,
SELECTIVE_NAMES)."""
from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from . import great_raft, great_selective, igev_stereo, raft_stereo, selective_igev
from .great_igev import Config, GREATStereo, InputPadder

TOOLS = Path(__file__).resolve().parent.parent
REPO = TOOLS.parent
if str(TOOLS) not in sys.path:
    sys.path.insert(0, str(TOOLS))

import synth_v1  # noqa: E402  (tools/synth_v1.py)


MODELS = ("great_igev", "great_raft", "great_selective", "igev_stereo", "selective_igev")
# The RAFT-Stereo baselines (princeton-vl/RAFT-Stereo), keyed like their official checkpoints.
BASELINES = tuple(raft_stereo.PRESETS)


def default_keys_path(name: str = "great_igev") -> Path:
    for p in (REPO / "testdata" / "keys" / f"{name}.txt",
              REPO.parent / "shared" / "reference" / "keys" / f"{name}.txt"):
        if p.exists():
            return p
    raise FileNotFoundError(f"{name}.txt key list not found (testdata/keys or ../shared/reference/keys)")


def strip_module(sd: dict) -> dict:
    return {(k[len("module."):] if k.startswith("module.") else k): v for k, v in sd.items()}


def build_model(name: str = "great_igev", max_disp: int = 192, dtype: torch.dtype = torch.float32) -> nn.Module:
    """The reference of model `name` (one of MODELS or BASELINES; "-" and "_stereo" spellings
    accepted for the GREAT networks) with the official evaluator's hyper-parameters, in eval mode
    and `dtype`. max_disp is a flag of the IGEV family (GREAT-IGEV, GREAT-Selective and the
    baselines IGEV-Stereo, Selective-IGEV; GREAT-RAFT and RAFT-Stereo ignore it, as upstream)."""
    key = name.lower().replace("-", "_")
    if key in BASELINES:
        return raft_stereo.build(key).eval().to(dtype)
    if key != "igev_stereo":  # "great_igev_stereo" -> "great_igev"; the baseline keeps its name
        key = key.removesuffix("_stereo")
    if key == "igev_stereo":
        m = igev_stereo.IGEVStereo(igev_stereo.IGEVConfig(max_disp=max_disp))
    elif key == "selective_igev":
        m = selective_igev.SelectiveIGEV(igev_stereo.IGEVConfig(max_disp=max_disp))
    elif key == "great_igev":
        m = GREATStereo(Config(max_disp=max_disp))
    elif key == "great_raft":
        m = great_raft.GREATStereo(great_raft.RAFTConfig(max_disp=max_disp))
    elif key == "great_selective":
        m = great_selective.GREATStereo(great_selective.SelectiveConfig(max_disp=max_disp))
    else:
        raise ValueError(f"unknown model {name!r} (expected one of {MODELS + BASELINES})")
    return m.eval().to(dtype)


def model_name(model: nn.Module) -> str:
    return getattr(model, "NAME", "great_igev")


def load_synth(model: nn.Module, seed: int = 0, keys=None) -> nn.Module:
    """Fill `model` with synth-v1 weights of its own key list (strict: every official key,
    nothing else)."""
    sd = synth_v1.synth_state_dict(keys or default_keys_path(model_name(model)), seed=seed)
    dtype = next(model.parameters()).dtype
    model.load_state_dict(strip_module(sd), strict=True)  # f32 values, cast into the model dtype
    return model.to(dtype)


def load_image(path) -> torch.Tensor:
    """uint8 RGB file -> float [1, 3, H, W] holding 0..255 (the evaluator's loader)."""
    from PIL import Image

    a = np.array(Image.open(path).convert("RGB")).astype(np.uint8)
    return torch.from_numpy(a).permute(2, 0, 1)[None].float()


@torch.inference_mode()
def run_pair(model: nn.Module, left: torch.Tensor, right: torch.Tensor, iters: int = 32, taps=None):
    """Pads like InputPadder (sintel, /32, replicate), runs test mode, crops the disparity back.

    Returns (init [B,1,Hp/4,Wp/4] uncropped, disp [B,1,H,W] cropped). `init` is init_disp for
    GREAT-IGEV / GREAT-Selective and, for GREAT-RAFT, the official test mode's first output
    coords1 - coords0 (x channel) after the last iteration: minus the low-resolution disparity."""
    dtype = next(model.parameters()).dtype
    left, right = left.to(dtype), right.to(dtype)
    padder = InputPadder(left.shape, divis_by=32)
    lp, rp = padder.pad(left, right)
    init, up = model(lp, rp, iters=iters, taps=taps)
    return init, padder.unpad(up)


@torch.inference_mode()
def run_pair_multi(model: nn.Module, left: torch.Tensor, right: torch.Tensor, iters_list) -> dict:
    """{n: run_pair(model, left, right, iters=n)} for every n in iters_list, from one run of
    max(iters_list) iterations (the shorter runs are snapshots of the same loop: identical
    operations in the same order, so bit-identical to separate runs)."""
    dtype = next(model.parameters()).dtype
    left, right = left.to(dtype), right.to(dtype)
    padder = InputPadder(left.shape, divis_by=32)
    lp, rp = padder.pad(left, right)
    n_max = max(iters_list)
    taps: dict = {"upsample_at": tuple(n for n in iters_list if n != n_max)}
    init, up = model(lp, rp, iters=n_max, taps=taps)
    out = {n_max: (init, padder.unpad(up))}
    for n in taps["upsample_at"]:
        i, u = taps[f"snapshot_it{n}"]
        out[n] = (i, padder.unpad(u))
    return out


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


def capture_intermediates(model: nn.Module, left, right, names, iters: int = 1) -> dict:
    """Runs one pair and returns {name: tensor} for every official intermediate name (GREAT-IGEV),
    or every name of RAFT_NAMES / SELECTIVE_NAMES (the other two models; see capture_generic)."""
    if model_name(model) != "great_igev":
        return capture_generic(model, left, right, names, iters)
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


# ---------------------------------------------------------------- GREAT-RAFT / GREAT-Selective

# Names follow the official INDEX.txt conventions: (abbreviated) module path, then .left / .right
# for the call on the left / right image, then .N for the N-th element of a tuple / list output.
# Extensions: `gru_iter{k}.` + a module path is that module's call in GRU iteration k (so
# `gru_iter1.update_block.gru04` is gru04's output in the second iteration); `sam.N` / `cam.N`
# are the calls on context level N (1/4, 1/8, 1/16); `inp.N` is the context after the channel
# attention; `cv.<pyramid>.N` are the lookup pyramids; `gru_iter{k}.disp_up` / `.flow_*` are
# taps of the GRU loop (see the models' forward()).
_CALL_INDEXED = ("sam", "cam")


def raft_names(iters: int = 2) -> list[str]:
    n = [f"cnet.{i}.{j}" for i in range(3) for j in range(2)]
    n += [f"context_zqr_convs.{i}" for i in range(3)]
    n += ["fnet.0", "fnet.1", "global_spatial_refiner.left", "global_spatial_refiner.right",
          "matching_pos.left", "matching_pos.right"]
    n += [f"global_matching_refiner.refinement_{i}.{j}" for i in range(1, 5) for j in range(2)]
    n += [f"cv.cost_volume_pyramid.{i}" for i in range(4)]  # level 4 is built and never read
    for k in range(iters):
        g = f"gru_iter{k}"
        n += [f"{g}.coords1", f"{g}.flow_in", f"{g}.geo_feat", f"{g}.motion_features",
              f"{g}.update_block.0.0", f"{g}.update_block.0.1", f"{g}.update_block.0.2",
              f"{g}.update_block.1", f"{g}.update_block.2", f"{g}.flow_out_lowres"]
    return n + [f"gru_iter{iters - 1}.disp_up"]


def selective_names(iters: int = 2) -> list[str]:
    """Everything up to the GRU loop is GREAT-IGEV's (same modules, same key names, so under
    synth-v1 the same weights; same outputs as capture_intermediates of great_igev): only its
    outputs are listed (cnet, the excitive attention volume's 4 outputs, the lookup pyramids)."""
    n = [f"cnet.{i}.{j}" for i in range(3) for j in range(2)]
    n += [f"eav.out.{i}" for i in range(4)]
    n += [f"cv.global_volume_pyramid.{i}" for i in range(2)] + [f"cv.local_volume_pyramid.{i}" for i in range(2)]
    n += [f"cam.{i}" for i in range(3)] + [f"inp.{i}" for i in range(3)] + [f"sam.{i}" for i in range(3)]
    n += ["gru_iter0.coords"]
    for k in range(iters):
        g = f"gru_iter{k}"
        n += [f"{g}.disp_in", f"{g}.geo_feat", f"{g}.motion_features"]
        for lvl in ("gru16", "gru08", "gru04"):  # the mixed outputs are update_block.0.*
            n += [f"{g}.update_block.{lvl}.small_gru", f"{g}.update_block.{lvl}.large_gru"]
        n += [f"{g}.update_block.0.0", f"{g}.update_block.0.1", f"{g}.update_block.0.2",
              f"{g}.update_block.1", f"{g}.update_block.2", f"{g}.disp_out_lowres"]
    return n + [f"gru_iter{iters - 1}.disp_up"]


def _igev_front_names() -> list[str]:
    """IGEV-Stereo / Selective-IGEV up to the GRU loop, kept small (the goldens stay under
    1.5 MB a network): the match features, the group-wise correlation volume and the init
    probability (trunk, context network and GRUs are GREAT-IGEV's / GREAT-Selective's modules,
    covered by their intermediates); `gwc_volume` and `prob` are taps (see IGEVFront.front)."""
    return ["desc.left", "desc.right", "gwc_volume", "prob"]


def _igev_loop_names(iters: int) -> list[str]:
    n = []
    for k in range(iters):
        g = f"gru_iter{k}"
        n += [f"{g}.disp_in", f"{g}.geo_feat", f"{g}.motion_features"]
        n += [f"{g}.update_block.0.0", f"{g}.update_block.0.1", f"{g}.update_block.0.2",
              f"{g}.update_block.1", f"{g}.update_block.2", f"{g}.disp_out_lowres"]
    return n + [f"gru_iter{iters - 1}.disp_up"]


def igev_stereo_names(iters: int = 2) -> list[str]:
    """IGEV-Stereo's named intermediates (capture_generic)."""
    return _igev_front_names() + _igev_loop_names(iters)


def selective_igev_names(iters: int = 2) -> list[str]:
    """Selective-IGEV's named intermediates (capture_generic)."""
    n = _igev_front_names() + [f"cam.{i}" for i in range(3)] + [f"inp.{i}" for i in range(3)]
    return n + [f"sam.{i}" for i in range(3)] + _igev_loop_names(iters)


def _resolve_generic(name: str, modules: dict):
    """name -> (module path, call index, tuple index path), or None for a tap."""
    call = 0
    m = re.match(r"gru_iter(\d+)\.(.*)$", name)
    full = name
    if m:
        call, full = int(m.group(1)), m.group(2)
        if full == "motion_features":
            full = "update_block.encoder"
    else:
        for a, b in _ABBREV:
            if full.startswith(a):
                full = b + full[len(a):]
                break
    parts = full.split(".")
    for cut in range(len(parts), 0, -1):
        path = ".".join(parts[:cut])
        if path in modules and path != "":
            rest = parts[cut:]
            if path in _CALL_INDEXED:
                call, rest = int(rest[0]), rest[1:]
            if rest and rest[0] in ("left", "right"):
                call, rest = (0 if rest[0] == "left" else 1), rest[1:]
            if rest and rest[0] == "out":
                rest = rest[1:]
            if rest and rest[0] in ("left", "right"):
                call, rest = (0 if rest[0] == "left" else 1), rest[1:]
            try:
                return path, call, [int(r) for r in rest]
            except ValueError:
                return None
    return None


def capture_generic(model: nn.Module, left, right, names, iters: int = 2) -> dict:
    """{name: tensor} for GREAT-RAFT / GREAT-Selective names (raft_names / selective_names)."""
    modules = dict(model.named_modules())
    plan = {}
    for n in names:
        if n.startswith(("cv.", "inp.")) or n in ("gwc_volume", "prob") or re.match(r"gru_iter\d+\.(coords1?|flow_in|flow_out_lowres|geo_feat|"
                                                      r"disp_in|disp_out_lowres|disp_up)$", n):
            continue
        r = _resolve_generic(n, modules)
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
        elif n in taps:
            v = taps[n]
        else:
            base, lvl = n.rsplit(".", 1)
            v = taps[base][int(lvl)]
        out[n] = v
    return out
