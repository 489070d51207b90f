"""Block-level goldens of the GREAT-RAFT and GREAT-Selective blocks that GREAT-IGEV does not have.

Writes testdata/blocks/blocks_raft.safetensors and testdata/blocks/blocks_selective.safetensors
(blocks.safetensors, GREAT-IGEV's, is tools/goldens/blocks.py's and is not touched), in the format
of blocks.py:

- every block is taken from a float64 great_ref model (great_raft / great_selective) with
  synth-v1 weights of seed 0, so its parameters are the synth-v1 values of its FULL official key
  prefix (`prefix` in the case metadata; "" for blocks without parameters); the Rust test builds
  the same layer from `Weights::synth(<MODEL>_KEYS, 0).pp(prefix)`;
- inputs are drawn in float32 with one fixed-seed generator per case, the block runs in float64
  on exactly those values, inputs and outputs are stored as float32: `<case>.in.<name>`,
  `<case>.out` or `<case>.out.<i>`, integer parameters `<case>.p` (int64, in the order of the
  sorted parameter names);
- metadata entry `cases`: JSON {case: {block, prefix, params, inputs, outputs, stats}} with sorted
  keys; `stats.f32_err` = torch float32's own error on the case, `stats.sink_effect` (attention
  blocks) = how far the float64 output moves with every sink competition off, both in units of
  the output's max |value| (`stats.scale`).

Inputs are built so that small details show: the RAFT lookup reads coordinates with fractional,
integer, negative and beyond-the-row x; the cross-attention context is aligned with the layer's
own queries (peaked softmax, so the +1e-6 sink moves the output far above f32 rounding); the
SelectiveGRU attention spans (0, 1) so both branches count; per-pixel scales span decades where a
LayerNorm / InstanceNorm is involved. Reruns are byte-identical.

    /opt/torchenv/bin/python tools/goldens/blocks_raft_selective.py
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
from great_ref.cost_volumes import CostVolumeSampler  # noqa: E402
from great_ref.great_raft import upsample_flow  # noqa: E402

OUT_DIR = REPO / "testdata" / "blocks"
MAX_BYTES = 2 * 1024 * 1024

torch.set_num_threads(2)


# ------------------------------------------------------------------ input helpers (as in blocks.py)

def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def randn(g, *shape, scale=1.0) -> torch.Tensor:
    """float32 normal values, returned as float64 (exactly the stored float32 values)."""
    return (torch.randn(*shape, generator=g, dtype=torch.float32) * scale).double()


def rand(g, *shape, lo=0.0, hi=1.0) -> torch.Tensor:
    return (lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=torch.float32)).double()


def pixel_scales(g, b, h, w, lo=-3.5, hi=0.5) -> torch.Tensor:
    """[B, 1, H, W] per-pixel scales 10^U(lo, hi)."""
    u = torch.rand(b, 1, h, w, generator=g, dtype=torch.float32)
    return (10.0 ** (lo + (hi - lo) * u)).double()


def f32(t: torch.Tensor) -> torch.Tensor:
    return t.float().double()


def ln_apply(norm, x_last):
    return F.layer_norm(x_last, norm.normalized_shape, norm.weight, norm.bias, norm.eps)


def aligned_context(gain: torch.Tensor, u: torch.Tensor, g, noise=0.15) -> torch.Tensor:
    """Context vectors whose LayerNorm is close to the centred direction of gain * u: a peaked
    softmax for the query that produced u."""
    d = gain * u
    d = d - d.mean(-1, keepdim=True)
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    return d + noise * torch.randn(d.shape, generator=g, dtype=torch.float32).double() / d.shape[-1] ** 0.5


def peaked_qkv_context(m, x, g):
    """Context for an AttentionLayer whose key at every pixel is aligned with that pixel's query."""
    xl = x.permute(0, 2, 3, 1)
    q = F.linear(ln_apply(m.norm, xl), m.to_q.weight[:, :, 0, 0], m.to_q.bias)
    c = q.shape[-1]
    u = q @ m.to_kv.weight[:c, :, 0, 0]
    s = pixel_scales(g, x.shape[0], x.shape[2], x.shape[3]).permute(0, 2, 3, 1)
    return (aligned_context(m.norm_context.weight, u, g) * s).permute(0, 3, 1, 2)


def as_list(o):
    if isinstance(o, (list, tuple)):
        out = []
        for t in o:
            out += as_list(t)
        return out
    return [o]


# ------------------------------------------------------------------ writer

class Golden:
    """Collects the cases of one model into one safetensors file."""

    def __init__(self, model_name: str, out: Path):
        self.model_name, self.out = model_name, out
        self.model = load_synth(build_model(model_name, dtype=torch.float64), seed=0).eval()
        self.modules = dict(self.model.named_modules())
        self.tensors: dict[str, torch.Tensor] = {}
        self.metadata: dict[str, dict] = {}

    @contextlib.contextmanager
    def sink_off(self):
        saved = []
        for m in self.model.modules():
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

    def add(self, name, block, prefix, inputs: dict, call, params: dict | None = None, sink=False):
        """call(module_or_None, **inputs) -> output(s); the module is the float64 model's
        `prefix` module, or its float32 copy for the f32 stats (None for parameter-free blocks)."""
        params = params or {}
        inputs = {k: f32(v) for k, v in inputs.items()}
        mod64 = self.modules[prefix] if prefix else None
        with torch.no_grad():
            outs = as_list(call(mod64, **inputs))
            scale = max(float(o.abs().max()) for o in outs)
            mod32 = copy.deepcopy(mod64).float() if prefix else None
            outs32 = as_list(call(mod32, **{k: v.float() for k, v in inputs.items()}))
            stats = {"f32_err": max(float((a.double() - b).abs().max()) for a, b in zip(outs32, outs)) / scale}
            if sink:
                with self.sink_off():
                    plain = as_list(call(mod64, **inputs))
                stats["sink_effect"] = max(float((a - b).abs().max()) for a, b in zip(plain, outs)) / scale
        stats["scale"] = scale
        for k, v in inputs.items():
            self.tensors[f"{name}.in.{k}"] = v.float().contiguous()
        if len(outs) == 1:
            self.tensors[f"{name}.out"] = outs[0].float().contiguous()
            out_names = [f"{name}.out"]
        else:
            out_names = []
            for i, o in enumerate(outs):
                self.tensors[f"{name}.out.{i}"] = o.float().contiguous()
                out_names.append(f"{name}.out.{i}")
        if params:
            self.tensors[f"{name}.p"] = torch.tensor([params[k] for k in sorted(params)], dtype=torch.int64)
        self.metadata[name] = {"block": block, "prefix": prefix, "params": params,
                               "inputs": {k: list(v.shape) for k, v in inputs.items()},
                               "outputs": out_names, "stats": stats}
        extra = f"  sink effect {stats['sink_effect']:.2e}" if sink else ""
        print(f"{self.model_name:16s} {name:24s} {block:38s} f32 err {stats['f32_err']:.2e}{extra}  (scale {scale:.3g})")

    def save(self):
        from safetensors.torch import save_file

        self.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.out.with_suffix(".tmp")
        # one metadata entry, as blocks.py (safetensors writes several in hash order, so reruns
        # would differ); the model and weights are implied by the file name (synth-v1 seed 0 of
        # testdata/keys/<model>.txt)
        save_file(dict(sorted(self.tensors.items())), str(tmp),
                  metadata={"cases": json.dumps(self.metadata, sort_keys=True)})
        size = tmp.stat().st_size
        assert size < MAX_BYTES, f"{self.out} would be {size} bytes (limit {MAX_BYTES})"
        tmp.replace(self.out)
        print(f"wrote {self.out.relative_to(REPO)}: {len(self.metadata)} cases, {len(self.tensors)} tensors, "
              f"{size / 1e6:.2f} MB")


def mod(call_on_module):
    """call(module, **kw) for a block whose module is its prefix."""
    return lambda m, **kw: call_on_module(m, **kw)


# ------------------------------------------------------------------ GREAT-RAFT

def raft_cases(G: Golden):
    # (1) all-pairs correlation pyramid and its lookup at absolute x coordinates
    g = gen(201)
    c, h, w = 96, 3, 40
    left = randn(g, 1, c, h, w)
    right = randn(g, 1, c, h, w)
    cols = torch.arange(w, dtype=torch.float64).view(1, 1, 1, w)
    off = rand(g, 1, 1, h, w, lo=-14.0, hi=14.0)
    off[..., ::5] = torch.round(off[..., ::5])  # some integer coordinates (exact taps)
    x = f32(cols + off)  # fractional, negative and beyond W - 1 (zero padding)
    y = torch.arange(h, dtype=torch.float64).view(1, 1, h, 1).expand(1, 1, h, w)
    coords1 = torch.cat([x, y], dim=1)

    def lookup(_m, left, right, coords1):
        s = CostVolumeSampler(left, right, num_levels=4, radius=4)
        return [s(coords1)] + s.cost_volume_pyramid[:4]

    G.add("corr_lookup", "CostVolumeSampler (RAFT corr pyramid + lookup)", "",
          {"left": left, "right": right, "coords1": coords1}, lookup,
          params={"num_levels": 4, "radius": 4})

    # (2) the instance-norm BasicEncoder on a pair (one batch), and one of its residual blocks
    g = gen(202)
    l_img = rand(g, 1, 3, 20, 36, lo=-1.0, hi=1.0)
    r_img = rand(g, 1, 3, 20, 36, lo=-1.0, hi=1.0)
    G.add("fnet", "BasicEncoder (instance norm)", "fnet", {"left": l_img, "right": r_img},
          mod(lambda m, left, right: m([left, right])))
    g = gen(203)
    xin = randn(g, 1, 64, 9, 14) * pixel_scales(g, 1, 9, 14, -1.0, 0.5)
    G.add("residual_instance_down", "ResidualBlock (instance, stride 2)", "fnet.layer2.0", {"x": xin},
          mod(lambda m, x: m(x)), params={"cin": 64, "c": 96, "stride": 2})

    # (3) GREAT-RAFT's own matching refiners (top-level prefixes, not under excitive_attention_volume)
    g = gen(204)
    xr = randn(g, 1, 96, 7, 11) * pixel_scales(g, 1, 7, 11, -1.0, 0.5)
    G.add("global_spatial_refiner", "AdaptiveGlobalRefiner", "global_spatial_refiner", {"x": xr},
          mod(lambda m, x: m(x)))
    g = gen(205)
    x1 = randn(g, 1, 96, 4, 23) * pixel_scales(g, 1, 4, 23)
    x2 = peaked_qkv_context(G.modules["global_matching_refiner.refinement_1"].cross_attn, f32(x1), g)
    G.add("matching_block", "TransformerBlock", "global_matching_refiner.refinement_1", {"x1": x1, "x2": x2},
          mod(lambda m, x1, x2: torch.cat(m(x1, x2), 0)), sink=True)
    g = gen(206)
    x1 = randn(g, 1, 96, 3, 17) * pixel_scales(g, 1, 3, 17)
    x2 = peaked_qkv_context(G.modules["global_matching_refiner.refinement_1"].cross_attn, f32(x1), g)
    G.add("matching_refiner", "TransformerFeatureRefiner (4 blocks)", "global_matching_refiner",
          {"x1": x1, "x2": x2}, mod(lambda m, x1, x2: torch.cat(m(x1, x2), 0)), sink=True)

    # (4) update block pieces and the whole block (h, w at 1/4; 1/8 and 1/16 follow pool2x sizes)
    h4, w4 = 6, 10
    sizes = [(h4, w4), (3, 5), (2, 3)]
    g = gen(207)
    flow = torch.cat([randn(g, 1, 1, h4, w4, scale=4.0) - 2.0, torch.zeros(1, 1, h4, w4, dtype=torch.float64)], 1)
    cv = randn(g, 1, 36, h4, w4, scale=3.0)
    G.add("motion_encoder", "RAFTMotionEncoder", "update_block.encoder", {"flow": flow, "cv": cv},
          mod(lambda m, flow, cv: m(flow, cv)))
    g = gen(208)
    ins = {"h": torch.tanh(randn(g, 1, 128, 2, 3, scale=2.0))}
    for k in ("cz", "cr", "cq", "x0"):
        ins[k] = randn(g, 1, 128, 2, 3)
    G.add("conv_gru16", "ConvGRU (one input)", "update_block.gru16", ins,
          mod(lambda m, h, cz, cr, cq, x0: m(h, cz, cr, cq, x0)))
    g = gen(209)
    ins = {}
    for i, (hh, ww) in enumerate(sizes):
        ins[f"net{i}"] = torch.tanh(randn(g, 1, 128, hh, ww, scale=2.0))
    for i, (hh, ww) in enumerate(sizes):
        for k in ("cz", "cr", "cq"):
            ins[f"{k}{i}"] = randn(g, 1, 128, hh, ww)
    ins["cv"] = randn(g, 1, 36, h4, w4, scale=3.0)
    ins["flow"] = torch.cat([randn(g, 1, 1, h4, w4, scale=4.0) - 2.0, torch.zeros(1, 1, h4, w4, dtype=torch.float64)], 1)

    def update(m, net0, net1, net2, cz0, cr0, cq0, cz1, cr1, cq1, cz2, cr2, cq2, cv, flow):
        net, mask, delta = m([net0, net1, net2], [[cz0, cr0, cq0], [cz1, cr1, cq1], [cz2, cr2, cq2]], cv, flow)
        return list(net) + [mask, delta]

    G.add("update_block", "BasicRAFTMultiUpdateBlock", "update_block", ins, update)

    # (5) convex upsampling of the 2-channel flow with a (0.25-scaled) mask
    g = gen(210)
    flow = randn(g, 1, 2, 5, 7, scale=3.0)
    mask = randn(g, 1, 144, 5, 7, scale=2.0)
    G.add("upsample_flow", "convex upsampling (RAFT, factor 4)", "", {"flow": flow, "mask": mask},
          lambda _m, flow, mask: upsample_flow(flow, mask, 4), params={"factor": 4})


# ------------------------------------------------------------------ GREAT-Selective

def selective_cases(G: Golden):
    g = gen(301)
    x = torch.relu(randn(g, 1, 128, 7, 9) * pixel_scales(g, 1, 7, 9, -1.0, 0.7))
    G.add("cam", "ChannelAttentionEnhancement", "cam", {"x": x}, mod(lambda m, x: m(x)))
    g = gen(302)
    x = torch.relu(randn(g, 1, 128, 7, 9) * pixel_scales(g, 1, 7, 9, -1.0, 0.7))
    G.add("sam", "SpatialAttentionExtractor", "sam", {"x": x}, mod(lambda m, x: m(x)))

    g = gen(303)
    hh, ww = 5, 7
    ins = {"h": torch.tanh(randn(g, 1, 128, hh, ww, scale=2.0)), "x": randn(g, 1, 384, hh, ww)}
    G.add("selective_conv_gru_small", "SelectiveConvGRU (1x1)", "update_block.gru04.small_gru", ins,
          mod(lambda m, h, x: m(h, x)))
    g = gen(304)
    ins = {"h": torch.tanh(randn(g, 1, 128, hh, ww, scale=2.0)), "x": randn(g, 1, 384, hh, ww)}
    G.add("selective_conv_gru_large", "SelectiveConvGRU (3x3)", "update_block.gru04.large_gru", ins,
          mod(lambda m, h, x: m(h, x)))
    g = gen(305)
    ins = {"attn": torch.sigmoid(randn(g, 1, 1, hh, ww, scale=3.0)), "h": torch.tanh(randn(g, 1, 128, hh, ww, scale=2.0)),
           "x0": randn(g, 1, 128, hh, ww), "x1": randn(g, 1, 128, hh, ww), "x2": randn(g, 1, 128, hh, ww)}
    G.add("selective_gru08", "SelectiveGRU (three inputs)", "update_block.gru08", ins,
          mod(lambda m, attn, h, x0, x1, x2: m(attn, h, x0, x1, x2)))
    g = gen(306)
    ins = {"attn": torch.sigmoid(randn(g, 1, 1, 2, 3, scale=3.0)), "h": torch.tanh(randn(g, 1, 128, 2, 3, scale=2.0)),
           "x0": randn(g, 1, 128, 2, 3), "x1": randn(g, 1, 128, 2, 3)}
    G.add("selective_gru16", "SelectiveGRU (two inputs)", "update_block.gru16", ins,
          mod(lambda m, attn, h, x0, x1: m(attn, h, x0, x1)))
    g = gen(307)
    disp = randn(g, 1, 1, 6, 9, scale=8.0).abs()
    cv = randn(g, 1, 162, 6, 9)
    G.add("motion_encoder", "BasicMotionEncoder (SelectiveMotionEncoder)", "update_block.encoder",
          {"disp": disp, "cv": cv}, mod(lambda m, disp, cv: m(disp, cv)))

    h4, w4 = 6, 10
    sizes = [(h4, w4), (3, 5), (2, 3)]
    g = gen(308)
    ins = {}
    for i, (a, b) in enumerate(sizes):
        ins[f"net{i}"] = torch.tanh(randn(g, 1, 128, a, b, scale=2.0))
    for i, (a, b) in enumerate(sizes):
        ins[f"inp{i}"] = torch.relu(randn(g, 1, 128, a, b))
    for i, (a, b) in enumerate(sizes):
        ins[f"attn{i}"] = torch.sigmoid(randn(g, 1, 1, a, b, scale=3.0))
    ins["cv"] = randn(g, 1, 162, h4, w4)
    ins["disp"] = randn(g, 1, 1, h4, w4, scale=8.0).abs()

    def update(m, net0, net1, net2, inp0, inp1, inp2, attn0, attn1, attn2, cv, disp):
        net, mask, delta = m([net0, net1, net2], [inp0, inp1, inp2], cv, disp, [attn0, attn1, attn2])
        return list(net) + [mask, delta]

    G.add("update_block", "BasicSelectiveMultiUpdateBlock", "update_block", ins, update)

    # the context path of the top level: inp = cam(x) * x, attn = sam(inp), from relu(cnet context)
    g = gen(309)
    x = torch.relu(randn(g, 1, 128, 6, 10) * pixel_scales(g, 1, 6, 10, -1.0, 0.7))

    # prefix "" = the model root: the layers are cam.* and sam.*
    G.add("context_attention", "cam(x) * x, then sam (top level)", "", {"x": x},
          lambda _m, x: _context(G, x))


_F32_TOP: dict = {}


def _context(G: Golden, x):
    """inp = cam(x) * x; attn = sam(inp): float64 modules of the model, or float32 copies when
    called with float32 inputs (the f32 stats pass)."""
    if x.dtype == torch.float32:
        if not _F32_TOP:
            _F32_TOP["cam"] = copy.deepcopy(G.modules["cam"]).float()
            _F32_TOP["sam"] = copy.deepcopy(G.modules["sam"]).float()
        cam, sam = _F32_TOP["cam"], _F32_TOP["sam"]
    else:
        cam, sam = G.modules["cam"], G.modules["sam"]
    inp = cam(x) * x
    return [inp, sam(inp)]


def main():
    raft = Golden("great_raft", OUT_DIR / "blocks_raft.safetensors")
    raft_cases(raft)
    raft.save()
    sel = Golden("great_selective", OUT_DIR / "blocks_selective.safetensors")
    selective_cases(sel)
    sel.save()


if __name__ == "__main__":
    main()
