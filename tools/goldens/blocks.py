"""Block-level goldens: each GREAT-IGEV block run on its own by our torch reference.

Writes testdata/blocks/blocks.safetensors, read by crates/great-model/tests/blocks.rs.

Every block is taken from a float64 GREAT-IGEV built by tools/great_ref with synth-v1 weights
(seed 0), so its parameters are the synth-v1 values of its FULL official key prefix (recorded
per case); the Rust test builds the same layer from `Weights::synth(IGEV_KEYS, 0).pp(prefix)`.
Inputs are drawn in float32 from a fixed-seed generator (one seed per case), the block runs in
float64 on exactly those values, and inputs and outputs are stored as float32.

Inputs are chosen so that details moving a whole network by ~1e-7 are visible here:
- attention contexts are built from the block's own weights so that every query has one
  strongly aligned key (peaked softmax); then the +1e-6 sink changes the small probabilities by
  percents and the output by far more than f32 rounding (the script prints both);
- per-pixel input scales span 4 decades, so pixels with variance near the LayerNorm eps exist;
- sizes are non-square and odd where the block allows it (the concat volume has D > W).

Stored per case `<case>`: inputs `<case>.in.<name>`, outputs `<case>.out` (or `.out.<i>`),
integer parameters `<case>.p` (int64, sorted by name), and in the safetensors metadata entry
`cases` a JSON object {<case>: {block, prefix, params, inputs, outputs, stats}}. `stats`
holds, in units of the output's max |value|: `f32_err` (torch float32 vs float64 on the same
inputs) and, for blocks with sink competition, `sink_effect` (float64 output with every sink
turned off vs on). The outlook cases are checkerboards (see case_outlook) rather than peaked.

    /opt/torchenv/bin/python tools/goldens/blocks.py
"""
from __future__ import annotations

import contextlib
import copy
import json
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

TOOLS = Path(__file__).resolve().parent.parent
REPO = TOOLS.parent
sys.path.insert(0, str(TOOLS))

from great_ref import build_model, load_synth  # noqa: E402
from great_ref import feature_extractors as fe_mod  # noqa: E402
from great_ref import transformers as tr_mod  # noqa: E402
from great_ref.cost_volumes import build_concat_volume  # noqa: E402

OUT = REPO / "testdata" / "blocks" / "blocks.safetensors"
MAX_BYTES = 2 * 1024 * 1024

torch.set_num_threads(2)
MODEL = load_synth(build_model(max_disp=192, dtype=torch.float64), seed=0).eval()
MODULES = dict(MODEL.named_modules())

tensors: dict[str, torch.Tensor] = {}
metadata: dict[str, str] = {}


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def randn(g, *shape, scale=1.0) -> torch.Tensor:
    """float32 normal values, returned as float64 (exactly the stored float32 values)."""
    return (torch.randn(*shape, generator=g, dtype=torch.float32) * scale).double()


def pixel_scales(g, b, h, w, lo=-3.5, hi=0.5) -> torch.Tensor:
    """[B, 1, H, W] per-pixel scales 10^U(lo, hi): some pixels have variance ~1e-7 (where a
    LayerNorm eps of 1e-6 vs 1e-5 matters), others ~10."""
    u = torch.rand(b, 1, h, w, generator=g, dtype=torch.float32)
    return (10.0 ** (lo + (hi - lo) * u)).double()


def f32(t: torch.Tensor) -> torch.Tensor:
    """Round to the stored float32 values (kept as float64 for computing)."""
    return t.float().double()


def ln_apply(norm, x_last):
    return F.layer_norm(x_last, norm.normalized_shape, norm.weight, norm.bias, norm.eps)


def aligned_context(gain: torch.Tensor, u: torch.Tensor, g, noise=0.15) -> torch.Tensor:
    """Context vectors (last axis = channels) whose LayerNorm is close to +-the centred
    direction of `gain * u`, so that <u, gain * LN(ctx) + beta> is as large as LayerNorm
    allows: a peaked softmax for the query that produced `u`."""
    d = gain * u
    d = d - d.mean(-1, keepdim=True)
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    return d + noise * torch.randn(d.shape, generator=g, dtype=torch.float32).double() / d.shape[-1] ** 0.5


@contextlib.contextmanager
def sink_off():
    """Turns every sink competition of the reference into a plain softmax."""
    saved = []
    for m in MODEL.modules():
        if hasattr(m, "sink_competition"):
            saved.append((m, m.sink_competition))
            m.sink_competition = False
    plain = lambda logits, dim, eps=0.0: F.softmax(logits, dim=dim)  # noqa: E731
    old = (tr_mod.sink_softmax, fe_mod.sink_softmax)
    tr_mod.sink_softmax = fe_mod.sink_softmax = plain
    try:
        yield
    finally:
        tr_mod.sink_softmax, fe_mod.sink_softmax = old
        for m, s in saved:
            m.sink_competition = s


def as_list(o):
    return list(o) if isinstance(o, (list, tuple)) else [o]


def scale_of(outs) -> float:
    return max(float(o.abs().max()) for o in outs)


def rel_diff(a, b, scale) -> float:
    return max(float((x - y).abs().max()) for x, y in zip(a, b)) / scale


def add_case(name, block, prefix, inputs: dict, fn, params: dict | None = None, sink=False):
    """Runs fn(**inputs) in float64 (and float32 for the stats) and stores everything."""
    params = params or {}
    inputs = {k: f32(v) for k, v in inputs.items()}
    with torch.no_grad():
        outs = as_list(fn(**inputs))
        stats = {}
        scale = scale_of(outs)
        # torch float32 on the same float32 inputs and weights: the noise floor of this block.
        mod32 = copy.deepcopy(MODULES[prefix]).float()
        outs32 = as_list(fn(_module=mod32, **{k: v.float() for k, v in inputs.items()}))
        stats["f32_err"] = rel_diff([o.double() for o in outs32], outs, scale)
        if sink:
            with sink_off():
                outs_plain = as_list(fn(**inputs))
            stats["sink_effect"] = rel_diff(outs_plain, outs, scale)
    stats["scale"] = scale
    for k, v in inputs.items():
        tensors[f"{name}.in.{k}"] = v.float().contiguous()
    if len(outs) == 1:
        tensors[f"{name}.out"] = outs[0].float().contiguous()
        out_names = [f"{name}.out"]
    else:
        out_names = []
        for i, o in enumerate(outs):
            tensors[f"{name}.out.{i}"] = o.float().contiguous()
            out_names.append(f"{name}.out.{i}")
    if params:
        # in the order of the sorted parameter names (as JSON readers list them)
        tensors[f"{name}.p"] = torch.tensor([params[k] for k in sorted(params)], dtype=torch.int64)
    metadata[name] = {
        "block": block, "prefix": prefix, "params": params,
        "inputs": {k: list(v.shape) for k, v in inputs.items()},
        "outputs": out_names, "stats": stats,
    }
    extra = f"  sink effect {stats['sink_effect']:.2e}" if sink else ""
    print(f"{name:28s} {block:34s} f32 err {stats['f32_err']:.2e}{extra}  (scale {scale:.3g})")


def module_fn(prefix, call):
    """fn(**inputs) running `call(module, **inputs)` on the float64 module, or on `_module`."""
    def fn(_module=None, **kw):
        return call(_module if _module is not None else MODULES[prefix], **kw)
    return fn


# ------------------------------------------------------------------ attention layers

EAV = "excitive_attention_volume"
GMR = f"{EAV}.global_matching_refiner"
GCR = f"{EAV}.global_context_refiner"


def peaked_qkv_context(m, x, g):
    """For a q/kv layer (AttentionLayer, WindowAttentionLayer): a context whose key at every
    pixel is aligned with that pixel's own query (x and ctx differ, so norm / norm_context
    and to_q / to_kv mix-ups are visible)."""
    xl = x.permute(0, 2, 3, 1)
    q = F.linear(ln_apply(m.norm, xl), m.to_q.weight[:, :, 0, 0], m.to_q.bias)
    c = q.shape[-1]
    wk = m.to_kv.weight[:c, :, 0, 0]
    u = q @ wk  # logit direction in the normalised-context space
    s = pixel_scales(g, x.shape[0], x.shape[2], x.shape[3]).permute(0, 2, 3, 1)
    return (aligned_context(m.norm_context.weight, u, g) * s).permute(0, 3, 1, 2)


def case_row_attention():
    prefix = f"{GMR}.refinement_1.cross_attn"
    g = gen(101)
    b, c, h, w = 2, 96, 3, 29
    x = randn(g, b, c, h, w) * pixel_scales(g, b, h, w)
    ctx = peaked_qkv_context(MODULES[prefix], f32(x), g)
    add_case("attention_row", "AttentionLayer", prefix, {"x": x, "ctx": ctx},
             module_fn(prefix, lambda m, x, ctx: m(x, ctx)), sink=True)


def case_feedforward():
    prefix = f"{GMR}.refinement_1.feedforward"
    g = gen(102)
    b, c, h, w = 1, 96, 9, 13
    x = randn(g, b, c, h, w) * pixel_scales(g, b, h, w, -3.5, 1.0)
    add_case("feedforward", "FeedForwardLayer", prefix, {"x": x},
             module_fn(prefix, lambda m, x: m(x)))


def case_transformer_block():
    prefix = f"{GMR}.refinement_2"
    g = gen(103)
    b, c, h, w = 1, 96, 4, 23
    x1 = randn(g, b, c, h, w) * pixel_scales(g, b, h, w)
    x2 = peaked_qkv_context(MODULES[prefix].cross_attn, f32(x1), g)
    # the Rust block takes cat([left, right], batch) and returns the same layout
    add_case("transformer_block", "TransformerBlock", prefix, {"x1": x1, "x2": x2},
             module_fn(prefix, lambda m, x1, x2: torch.cat(m(x1, x2), 0)), sink=True)


def case_outlook(name, enc, c, k, pad, h, w, seed):
    prefix = f"{GCR}.{enc}.outlook_self_attn"
    g = gen(seed)
    # A checkerboard of one random feature vector plus noise: the folded sum of the window
    # outputs largely cancels, the sink's contrast term sum_j (1 - n p_j) v_j does not, so
    # the sink moves the output by ~100x f32 rounding (logits of a C=8 outlook layer stay
    # within about +-1 whatever the input, so a peaked softmax cannot be forced here).
    yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    checker = ((-1.0) ** (yy + xx)).double()
    x = (randn(g, 1, c, 1, 1) * checker + randn(g, 1, c, h, w, scale=0.3)) * pixel_scales(g, 1, h, w, -3.0, 0.5)
    add_case(name, f"OutlookAttentionLayer k{k}", prefix, {"x": x},
             module_fn(prefix, lambda m, x: m(x)), params={"k": k, "pad": pad}, sink=True)


def case_window(name, prefix, c, h, w, splits, shift, seed):
    g = gen(seed)
    x = randn(g, 1, c, h, w) * pixel_scales(g, 1, h, w)
    ctx = peaked_qkv_context(MODULES[prefix], f32(x), g)
    add_case(name, "WindowAttentionLayer" + (" shifted" if shift else ""), prefix,
             {"x": x, "ctx": ctx},
             module_fn(prefix, lambda m, x, ctx: m(x, ctx, splits, shift)),
             params={"splits": splits, "shift": int(shift)}, sink=True)


def peaked_volume(m, feats, d, g):
    """A volume whose queries at one random disparity per pixel align with the pixel's key
    (and anti-align at another): a peaked softmax over the disparity axis."""
    b, c, h, w = feats.shape
    k = F.linear(ln_apply(m.norm_context, feats.permute(0, 2, 3, 1)),
                 m.to_kv.weight[:c], m.to_kv.bias[:c])  # [B, H, W, C]
    u = k @ m.to_q.weight  # direction in the normalised-volume space
    vol = torch.randn(b, h, w, d, c, generator=g, dtype=torch.float32).double()
    s = pixel_scales(g, b, h, w).permute(0, 2, 3, 1)[..., None]  # [B, H, W, 1, 1]
    hit = torch.randint(0, d, (b, h, w), generator=g)
    miss = (hit + 1 + torch.randint(0, d - 1, (b, h, w), generator=g)) % d
    a = aligned_context(m.norm.weight, u, g) * c ** 0.5
    vol.scatter_(3, hit[..., None, None].expand(b, h, w, 1, c), a[..., None, :])
    vol.scatter_(3, miss[..., None, None].expand(b, h, w, 1, c), -a[..., None, :])
    return (vol * s).permute(0, 4, 3, 1, 2)  # [B, C, D, H, W]


def case_volume_attention():
    prefix = f"{EAV}.eav_agg.feature_attn_8.volume_attn"
    g = gen(108)
    b, c, d, h, w = 1, 16, 24, 3, 5
    feats = randn(g, b, c, h, w) * pixel_scales(g, b, h, w)
    vol = peaked_volume(MODULES[prefix], f32(feats), d, g)
    add_case("volume_attention", "VolumeAttentionLayer", prefix, {"volume": vol, "feats": feats},
             module_fn(prefix, lambda m, volume, feats: m(volume, feats)), sink=True)


def case_volume_block():
    prefix = f"{EAV}.eav_agg.feature_attn_4"
    g = gen(109)
    b, c, d, h, w = 1, 8, 20, 4, 7
    feats = randn(g, b, c, h, w) * pixel_scales(g, b, h, w)
    vol = peaked_volume(MODULES[prefix].volume_attn, f32(feats), d, g)
    add_case("volume_block", "VolumeTransformerBlock", prefix, {"volume": vol, "feats": feats},
             module_fn(prefix, lambda m, volume, feats: m(volume, feats)), sink=True)


# ------------------------------------------------------------------ refiners and encoders

def case_adaptive_global_refiner():
    prefix = f"{EAV}.global_spatial_refiner"
    g = gen(110)
    b, c, h, w = 1, 96, 7, 11
    x = randn(g, b, c, h, w) * pixel_scales(g, b, h, w, -1.0, 0.5)
    add_case("adaptive_global_refiner", "AdaptiveGlobalRefiner", prefix, {"x": x},
             module_fn(prefix, lambda m, x: m(x)))


def case_feature_encoder(name, enc, cin, h, w, seed, params):
    prefix = f"{GCR}.{enc}"
    g = gen(seed)
    x = randn(g, 1, cin, h, w) * pixel_scales(g, 1, h, w, -1.5, 0.5)
    add_case(name, "GlobalAttentionFeatureEncoder", prefix, {"x": x},
             module_fn(prefix, lambda m, x: m(x)), params=params, sink=True)


def case_hourglass():
    prefix = f"{EAV}.eav_agg"
    g = gen(113)
    d, h, w = 8, 8, 16
    vol = randn(g, 1, 8, d, h, w)
    ctx = {f"ctx{i}": randn(g, 1, ch, h >> i, w >> i) * pixel_scales(g, 1, h >> i, w >> i, -1.0, 0.5)
           for i, ch in enumerate([8, 16, 32, 48])}
    add_case("hourglass", "ExcitiveAttentionHourglassEncoder", prefix, {"volume": vol, **ctx},
             module_fn(prefix, lambda m, volume, ctx0, ctx1, ctx2, ctx3:
                       m(volume, [ctx0, ctx1, ctx2, ctx3])), sink=True)


# ------------------------------------------------------------------ convolution blocks

def case_residual(name, prefix, cin, h, w, seed, params):
    g = gen(seed)
    x = randn(g, 1, cin, h, w)
    add_case(name, "ResidualBlock", prefix, {"x": x}, module_fn(prefix, lambda m, x: m(x)),
             params=params)


def case_conv_gru():
    prefix = "update_block.gru08"
    g = gen(116)
    h, w = 5, 7
    ins = {"h": torch.tanh(randn(g, 1, 128, h, w, scale=2.0))}
    for k in ("cz", "cr", "cq", "x0", "x1"):
        ins[k] = randn(g, 1, 128, h, w)
    add_case("conv_gru", "ConvGRU", prefix, ins,
             module_fn(prefix, lambda m, h, cz, cr, cq, x0, x1: m(h, cz, cr, cq, x0, x1)))


def case_motion_encoder():
    prefix = "update_block.encoder"
    g = gen(117)
    h, w = 6, 9
    disp = randn(g, 1, 1, h, w, scale=8.0).abs()
    cv = randn(g, 1, 162, h, w)
    add_case("motion_encoder", "BasicMotionEncoder", prefix, {"disp": disp, "cv": cv},
             module_fn(prefix, lambda m, disp, cv: m(disp, cv)))


def case_conv2x(name, rh, rw, seed):
    prefix = "spx_2_gru"
    g = gen(seed)
    x = randn(g, 1, 32, 5, 7)
    rem = randn(g, 1, 32, rh, rw)
    add_case(name, "Conv2x (deconv, concat)", prefix, {"x": x, "rem": rem},
             module_fn(prefix, lambda m, x, rem: m(x, rem)))


def case_concat_stem():
    """cc_stem.0 on the full concat volume (official BasicConv 3-D, (1,3,3) kernel) with more
    disparities than columns; compared in Rust with the factorised concat_volume_conv."""
    prefix = f"{EAV}.cc_stem.0"
    g = gen(120)
    c, h, w, d = 96, 5, 8, 12
    left = randn(g, 1, c, h, w)
    right = randn(g, 1, c, h, w)
    add_case("concat_stem", "BasicConv 3-D on build_concat_volume", prefix,
             {"left": left, "right": right},
             module_fn(prefix, lambda m, left, right: m(build_concat_volume(left, right, d))),
             params={"d": d})


def main():
    case_row_attention()
    case_feedforward()
    case_transformer_block()
    case_outlook("outlook_k7", "feature_encoder_4", 8, 7, 3, 9, 13, 104)
    case_outlook("outlook_k5", "feature_encoder_8", 16, 5, 2, 6, 11, 105)
    case_window("window_s2", f"{GCR}.feature_encoder_4.win_self_attn", 8, 8, 12, 2, False, 106)
    case_window("window_s2_shift", f"{GCR}.feature_encoder_4.swin_self_attn", 8, 8, 12, 2, True, 107)
    case_window("window_s1", f"{GCR}.feature_encoder_32.win_self_attn", 48, 3, 5, 1, False, 121)
    case_window("window_s1_shift", f"{GCR}.feature_encoder_32.swin_self_attn", 48, 3, 5, 1, True, 122)
    case_volume_attention()
    case_volume_block()
    case_adaptive_global_refiner()
    case_feature_encoder("feature_encoder_4", "feature_encoder_4", 96, 16, 24, 111,
                         {"cin": 96, "cv": 8, "splits": 8, "k": 7, "pad": 3})
    case_feature_encoder("feature_encoder_8", "feature_encoder_8", 64, 8, 12, 112,
                         {"cin": 64, "cv": 16, "splits": 4, "k": 5, "pad": 2})
    case_hourglass()
    case_residual("residual_down", "cnet.layer2.0", 64, 9, 14, 114, {"cin": 64, "c": 96, "stride": 2})
    case_residual("residual_same", "cnet.layer1.1", 64, 7, 10, 115, {"cin": 64, "c": 64, "stride": 1})
    case_conv_gru()
    case_motion_encoder()
    case_conv2x("conv2x", 10, 14, 118)
    case_conv2x("conv2x_resize", 11, 15, 119)
    case_concat_stem()

    from safetensors.torch import save_file

    OUT.parent.mkdir(parents=True, exist_ok=True)
    tmp = OUT.with_suffix(".tmp")
    # one metadata entry (safetensors writes several in hash order, which would make reruns
    # differ); its JSON has sorted keys
    save_file(dict(sorted(tensors.items())), str(tmp), metadata={"cases": json.dumps(metadata, sort_keys=True)})
    size = tmp.stat().st_size
    assert size < MAX_BYTES, f"{OUT} would be {size} bytes (limit {MAX_BYTES})"
    tmp.replace(OUT)
    print(f"wrote {OUT.relative_to(REPO)}: {len(metadata)} cases, {len(tensors)} tensors, {size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
