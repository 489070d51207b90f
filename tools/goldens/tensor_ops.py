"""Golden outputs for every op of crates/great-tensor, computed by torch on CPU.

Inputs are drawn in float32 from fixed seeds and stored as float32 (`<case>.x`, ...).
Each result is computed by torch in float64 from exactly those float32 values, so the
stored `<case>.out` (float64) is the truth a float32 port is measured against, not another
float32 rounding of it. Integer parameters a case needs (kernel, stride, output size,
shifts, axes) are stored beside it as int64 (`<case>.p`), so the Rust test
(crates/great-tensor/tests/golden_ops.rs) reads them instead of repeating them; that test
also fails if any tensor in the file is left unused, so a case cannot silently go unchecked.

Run from the repository root:  /opt/torchenv/bin/python tools/goldens/tensor_ops.py
Writes testdata/ops/tensor_ops.safetensors (kept under 1 MB).
"""
from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import save_file

OUT = Path(__file__).resolve().parents[2] / "testdata" / "ops" / "tensor_ops.safetensors"

tensors: dict[str, torch.Tensor] = {}
gen = torch.Generator().manual_seed(20240611)


def rand(*shape: int, scale: float = 1.0, offset: float = 0.0) -> torch.Tensor:
    """Uniform in [offset - scale, offset + scale), float32, from the fixed generator."""
    u = torch.rand(*shape, generator=gen, dtype=torch.float32) * 2 - 1
    return (u * scale + offset).to(torch.float32)


def put(name: str, t: torch.Tensor) -> torch.Tensor:
    assert name not in tensors, name
    tensors[name] = t.detach().contiguous().clone()
    return t


def inp(name: str, t: torch.Tensor) -> torch.Tensor:
    """Stores a float32 input and returns its float64 copy for the reference computation."""
    assert t.dtype == torch.float32
    put(name, t)
    return t.to(torch.float64)


def out(name: str, t: torch.Tensor) -> None:
    assert t.dtype == torch.float64, (name, t.dtype)
    put(name, t)


def params(name: str, *values: int) -> None:
    put(name, torch.tensor(list(values), dtype=torch.int64))


# ---------------------------------------------------------------- element-wise
def elementwise() -> None:
    x = rand(2, 3, 5, 7, scale=8.0)
    # Exact edge values: both zeros, the ReLU6 knee, saturating sigmoid/tanh arguments.
    flat = x.view(-1)
    flat[:8] = torch.tensor([0.0, -0.0, 6.0, -6.0, 30.0, -30.0, 90.0, -90.0])
    x64 = inp("act.x", x)
    out("relu.out", torch.relu(x64))
    out("relu6.out", F.relu6(x64))
    out("leaky_relu.out", F.leaky_relu(x64, 0.01))
    out("silu.out", F.silu(x64))
    out("sigmoid.out", torch.sigmoid(x64))
    out("tanh.out", torch.tanh(x64))

    # Broadcasting arithmetic: equal shapes, per-channel [1,C,1,1], trailing [C,1,W],
    # a rank-1 scalar, and a broadcast of both sides ([N,1,H,1] with [1,C,1,W]).
    pairs = {
        "same": ((2, 3, 4, 5), (2, 3, 4, 5)),
        "chan": ((2, 3, 4, 5), (1, 3, 1, 1)),
        "trail": ((2, 3, 4, 5), (3, 1, 5)),
        "scalar": ((2, 3, 4, 5), (1,)),
        "both": ((2, 1, 4, 1), (1, 3, 1, 5)),
    }
    for tag, (sa, sb) in pairs.items():
        a = inp(f"binary.{tag}.a", rand(*sa, scale=3.0))
        b_raw = rand(*sb, scale=3.0)
        # Keep divisors away from zero so the quotient is well conditioned.
        b_raw = torch.where(b_raw >= 0, b_raw + 0.5, b_raw - 0.5)
        b = inp(f"binary.{tag}.b", b_raw)
        out(f"binary.{tag}.add", a + b)
        out(f"binary.{tag}.sub", a - b)
        out(f"binary.{tag}.mul", a * b)
        out(f"binary.{tag}.div", a / b)


# ---------------------------------------------------------------- layout
def layout() -> None:
    x = inp("permute.a.x", rand(2, 3, 4, 5))
    params("permute.a.p", 0, 2, 3, 1)  # NCHW -> NHWC
    out("permute.a.out", x.permute(0, 2, 3, 1))
    x = inp("permute.b.x", rand(2, 3, 4, 5, 3))
    params("permute.b.p", 4, 1, 0, 3, 2)
    out("permute.b.out", x.permute(4, 1, 0, 3, 2))

    # cat of three tensors of different sizes along each axis (p = axis).
    for axis in range(4):
        parts = []
        for i, n in enumerate((1, 3, 2)):
            shape = [2, 3, 4, 5]
            shape[axis] = n
            parts.append(inp(f"cat.ax{axis}.x{i}", rand(*shape)))
        params(f"cat.ax{axis}.p", axis)
        out(f"cat.ax{axis}.out", torch.cat(parts, dim=axis))

    x = inp("narrow.x", rand(2, 7, 5, 6))
    for tag, (axis, start, length) in {"c": (1, 2, 4), "w": (3, 5, 1), "n": (0, 1, 1)}.items():
        params(f"narrow.{tag}.p", axis, start, length)
        out(f"narrow.{tag}.out", x.narrow(axis, start, length))

    x = inp("split.x", rand(2, 6, 3, 5))
    params("split.sizes", 1, 3, 2)  # along axis 1
    for i, t in enumerate(torch.split(x, [1, 3, 2], dim=1)):
        out(f"split.out{i}", t)
    for i, t in enumerate(torch.chunk(x, 3, dim=1)):  # chunk into 3 along axis 1
        out(f"chunk.out{i}", t)

    # roll: negative shifts, a shift larger than the axis, a shift of exactly the size, and
    # the Swin shifted-window pattern on [B, H, W, C] (dims 1, 2, minus half a window).
    x = inp("roll.x", rand(2, 3, 5, 7))
    cases = {
        "neg": ((-2, 3), (2, 3)),
        "big": ((-12, 9), (3, 2)),
        "full": ((5,), (2,)),
        "chan": ((-1,), (1,)),
    }
    for tag, (shifts, dims) in cases.items():
        params(f"roll.{tag}.shifts", *shifts)
        params(f"roll.{tag}.dims", *dims)
        out(f"roll.{tag}.out", torch.roll(x, shifts, dims))
    x = inp("roll.swin.x", rand(1, 6, 8, 4))
    params("roll.swin.shifts", -3, -4)
    params("roll.swin.dims", 1, 2)
    out("roll.swin.out", torch.roll(x, (-3, -4), (1, 2)))

    # Padding as InputPadder does (asymmetric) on odd sizes; p = left, right, top, bottom.
    x = inp("pad.x", rand(1, 3, 5, 7))
    for tag, p in {"a": (1, 2, 0, 3), "b": (0, 0, 4, 4), "c": (3, 0, 1, 0)}.items():
        params(f"pad.{tag}.p", *p)
        out(f"pad.{tag}.replicate", F.pad(x, list(p), mode="replicate"))
        out(f"pad.{tag}.zeros", F.pad(x, list(p), mode="constant", value=0.0))
    params("crop.p", 1, 2, 3, 4)  # top, left, h, w
    out("crop.out", x[:, :, 1:4, 2:6])


# ---------------------------------------------------------------- reductions
def reductions() -> None:
    # Peaked logits (scale 6) so softmax is far from uniform; p = axis.
    x = inp("softmax.x", rand(3, 4, 5, 6, scale=6.0))
    for axis in range(4):
        params(f"softmax.ax{axis}.p", axis)
        out(f"softmax.ax{axis}.out", torch.softmax(x, dim=axis))
        s = torch.softmax(x, dim=axis) + 1e-6
        out(f"sink_softmax.ax{axis}.out", s / s.sum(dim=axis, keepdim=True))
    # Volume-attention shape: softmax over D = 48 disparities of [1, D, H, W]; large logits
    # make most probabilities tiny, where the +1e-6 sink term dominates.
    x = inp("sink_softmax.vol.x", rand(1, 48, 3, 5, scale=20.0))
    s = torch.softmax(x, dim=1) + 1e-6
    out("sink_softmax.vol.out", s / s.sum(dim=1, keepdim=True))

    # Row attention at 1/4 of a 1248-wide input: softmax over 312 keys.
    x = inp("softmax.row312.x", rand(2, 312, scale=6.0))
    out("softmax.row312.out", torch.softmax(x, dim=-1))
    s = torch.softmax(x, dim=-1) + 1e-6
    out("sink_softmax.row312.out", s / s.sum(dim=-1, keepdim=True))

    x = inp("reduce.x", rand(2, 5, 4, 7, scale=2.0, offset=0.5))
    for axis in range(4):
        params(f"reduce.ax{axis}.p", axis)
        out(f"mean.ax{axis}.out", x.mean(dim=axis, keepdim=True))
        out(f"sum.ax{axis}.out", x.sum(dim=axis, keepdim=True))
        out(f"max.ax{axis}.out", x.amax(dim=axis, keepdim=True))
    # A long axis (a 1/16-resolution plane of a 384x1248 input, 24 x 78 = 1872 values, with
    # a mean far from zero): f32 accumulation error grows with the length.
    x = inp("reduce.long.x", rand(2, 3, 1872, offset=3.0))
    out("mean.long.out", x.mean(dim=2, keepdim=True))
    out("sum.long.out", x.sum(dim=2, keepdim=True))


# ---------------------------------------------------------------- norms
def norms() -> None:
    x = inp("batch_norm.x", rand(2, 5, 7, 9, scale=2.0, offset=0.3))
    mean = inp("batch_norm.mean", rand(5, scale=0.3))
    var = rand(5, scale=0.5, offset=1.0)
    var[2] = 3e-5  # a channel where eps (1e-5) matters, so a wrong eps is caught
    var = inp("batch_norm.var", var)
    w = inp("batch_norm.weight", rand(5, scale=0.2, offset=1.0))
    b = inp("batch_norm.bias", rand(5, scale=0.1))
    out("batch_norm.out", F.batch_norm(x, mean, var, w, b, training=False, eps=1e-5))

    # InstanceNorm (no affine, eps 1e-5) on 4-D and on a 5-D cost volume; the "offset"
    # case has a large mean relative to its spread, which breaks a one-pass f32 variance.
    for tag, shape, off in (("4d", (2, 3, 9, 11), 0.0), ("5d", (1, 2, 3, 5, 7), 0.0),
                            ("offset", (1, 2, 16, 24), 40.0),
                            ("big", (1, 1, 48, 156), 5.0), ("small_var", (1, 2, 6, 9), 0.01)):
        # small_var: variance ~5e-6, below eps, so the eps of 1e-5 shapes the result.
        scale = 0.004 if tag == "small_var" else 1.5
        x = inp(f"instance_norm.{tag}.x", rand(*shape, scale=scale, offset=off))
        out(f"instance_norm.{tag}.out", F.instance_norm(x, eps=1e-5))

    # LayerNorm over the channel axis of NCHW (GREAT's to_3d / to_4d pattern) with eps 1e-6,
    # and over the last axis (feed-forward layers) with eps 1e-5; p = axis, eps * 1e6.
    x = inp("layer_norm.chan.x", rand(2, 8, 5, 7, scale=2.0, offset=0.5))
    w = inp("layer_norm.chan.weight", rand(8, scale=0.3, offset=1.0))
    b = inp("layer_norm.chan.bias", rand(8, scale=0.2))
    params("layer_norm.chan.p", 1, 1)
    y = F.layer_norm(x.permute(0, 2, 3, 1), (8,), w, b, eps=1e-6).permute(0, 3, 1, 2)
    out("layer_norm.chan.out", y)
    x = inp("layer_norm.last.x", rand(2, 6, 48, scale=2.0, offset=-0.5))
    w = inp("layer_norm.last.weight", rand(48, scale=0.3, offset=1.0))
    b = inp("layer_norm.last.bias", rand(48, scale=0.2))
    params("layer_norm.last.p", 2, 10)
    out("layer_norm.last.out", F.layer_norm(x, (48,), w, b, eps=1e-5))
    # 128 channels, as in the attention layers.
    x = inp("layer_norm.c128.x", rand(1, 128, 3, 5, scale=2.0, offset=1.0))
    w = inp("layer_norm.c128.weight", rand(128, scale=0.3, offset=1.0))
    b = inp("layer_norm.c128.bias", rand(128, scale=0.2))
    params("layer_norm.c128.p", 1, 1)
    y = F.layer_norm(x.permute(0, 2, 3, 1), (128,), w, b, eps=1e-6).permute(0, 3, 1, 2)
    out("layer_norm.c128.out", y)
    # Variance ~1e-6, comparable to eps: 1e-5 and 1e-6 give clearly different results, so a
    # swapped eps fails. Channel axis with eps 1e-6, last axis with eps 1e-5.
    x = inp("layer_norm.tiny_chan.x", rand(1, 16, 3, 4, scale=2e-3, offset=1e-3))
    w = inp("layer_norm.tiny_chan.weight", rand(16, scale=0.3, offset=1.0))
    b = inp("layer_norm.tiny_chan.bias", rand(16, scale=0.2))
    params("layer_norm.tiny_chan.p", 1, 1)
    y = F.layer_norm(x.permute(0, 2, 3, 1), (16,), w, b, eps=1e-6).permute(0, 3, 1, 2)
    out("layer_norm.tiny_chan.out", y)
    x = inp("layer_norm.tiny_last.x", rand(2, 3, 32, scale=2e-3, offset=-1e-3))
    w = inp("layer_norm.tiny_last.weight", rand(32, scale=0.3, offset=1.0))
    b = inp("layer_norm.tiny_last.bias", rand(32, scale=0.2))
    params("layer_norm.tiny_last.p", 2, 10)
    out("layer_norm.tiny_last.out", F.layer_norm(x, (32,), w, b, eps=1e-5))


# ---------------------------------------------------------------- pooling
def pooling() -> None:
    # p = kh, kw, sh, sw, ph, pw, count_include_pad
    cases = {
        "pool2x_odd": ((1, 3, 9, 11), (3, 3, 2, 2, 1, 1, 1)),
        "pool2x_even": ((1, 2, 8, 10), (3, 3, 2, 2, 1, 1, 1)),
        "pool4x_odd": ((1, 2, 13, 17), (5, 5, 4, 4, 1, 1, 1)),
        "pool4x_even": ((2, 2, 16, 20), (5, 5, 4, 4, 1, 1, 1)),
        "row_odd": ((1, 2, 5, 9), (1, 2, 1, 2, 0, 0, 1)),
        "row_even": ((1, 3, 4, 8), (1, 2, 1, 2, 0, 0, 1)),
        "exclude_pad": ((1, 2, 9, 11), (3, 3, 2, 2, 1, 1, 0)),
        "k1": ((1, 2, 5, 6), (1, 1, 1, 1, 0, 0, 1)),
    }
    for tag, (shape, p) in cases.items():
        x = inp(f"avg_pool.{tag}.x", rand(*shape))
        params(f"avg_pool.{tag}.p", *p)
        kh, kw, sh, sw, ph, pw, cip = p
        y = F.avg_pool2d(x, (kh, kw), stride=(sh, sw), padding=(ph, pw),
                         count_include_pad=bool(cip))
        out(f"avg_pool.{tag}.out", y)
    # Small planes, and a 48 x 156 one (1/8 of 384x1248) with a mean far from zero.
    for tag, shape, off in (("small", (2, 4, 5, 7), 0.2), ("big", (1, 2, 48, 156), 2.0)):
        x = inp(f"adaptive.{tag}.x", rand(*shape, offset=off))
        out(f"adaptive.{tag}.avg", F.adaptive_avg_pool2d(x, 1))
        out(f"adaptive.{tag}.max", F.adaptive_max_pool2d(x, 1))


# ---------------------------------------------------------------- resize
def resize() -> None:
    # p = output h, w. Upsampling by integer and non-integer ratios, shrinking, a size 1.
    for tag, shape, size in (("up2", (1, 2, 5, 7), (10, 14)), ("up_frac", (1, 2, 7, 14), (11, 20)),
                             ("down", (1, 3, 9, 12), (4, 5)), ("to1", (1, 1, 3, 4), (1, 6))):
        x = inp(f"nearest.{tag}.x", rand(*shape))
        params(f"nearest.{tag}.p", *size)
        out(f"nearest.{tag}.out", F.interpolate(x, size=size, mode="nearest"))
    for tag, shape, size in (("up4", (1, 2, 4, 8), (16, 32)), ("up_frac", (1, 2, 5, 7), (11, 17)),
                             ("gru", (1, 3, 6, 10), (12, 20)), ("down", (2, 2, 9, 12), (4, 5)),
                             ("to1", (1, 2, 3, 4), (1, 6)), ("from1", (1, 2, 1, 3), (4, 7)),
                             # interp(net16) -> net08 at 384x1248: 24x78 -> 48x156, where
                             # source coordinates reach 77 and f32 rounding of them shows.
                             ("gru_full", (1, 1, 24, 78), (48, 156))):
        x = inp(f"bilinear.{tag}.x", rand(*shape))
        params(f"bilinear.{tag}.p", *size)
        out(f"bilinear.{tag}.out",
            F.interpolate(x, size=size, mode="bilinear", align_corners=True))


def resize_antialiased() -> None:
    # `--scale`: shrinking by 1/2 (Middlebury F -> H), by 0.37 (a non-integer factor, odd
    # sizes), enlarging back (disparity to the input size), and a single row.
    for tag, shape, size in (("half", (1, 3, 12, 18), (6, 9)), ("frac", (1, 2, 13, 21), (5, 8)),
                             ("up", (1, 1, 6, 9), (13, 19)), ("row", (1, 1, 1, 10), (1, 4))):
        x = inp(f"resize_aa.{tag}.x", rand(*shape, scale=50.0))
        params(f"resize_aa.{tag}.p", *size)
        out(f"resize_aa.{tag}.out",
            F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True))


# ---------------------------------------------------------------- unfold / fold
def unfold_fold() -> None:
    # p = k, padding, stride. Outlook attention uses k x k windows with padding k // 2.
    for tag, shape, (k, pad) in (("k3", (1, 2, 6, 7), (3, 1)), ("k5", (2, 1, 5, 8), (5, 2)),
                                 ("k7", (1, 2, 7, 9), (7, 3)), ("k1", (1, 3, 4, 5), (1, 0))):
        x = inp(f"unfold.{tag}.x", rand(*shape))
        params(f"unfold.{tag}.p", k, pad, 1)
        out(f"unfold.{tag}.out", F.unfold(x, k, padding=pad, stride=1))
        n, c, h, w = shape
        cols = inp(f"fold.{tag}.x", rand(n, c * k * k, h * w))
        params(f"fold.{tag}.p", h, w, k, pad, 1)
        out(f"fold.{tag}.out", F.fold(cols, (h, w), k, padding=pad, stride=1))


# ---------------------------------------------------------------- position embedding
def position_embedding(channels: int, h: int, w: int, dtype: torch.dtype) -> torch.Tensor:
    """PositionalEmbeddingCosine2D(num_pos_feats=channels // 2, normalize=True), written
    from its definition: cumulative row/column index, normalised by the last one (+1e-6)
    and scaled by 2*pi, divided by 10000^(2*floor(i/2)/npf), sin on even and cos on odd
    features, y features first."""
    npf = channels // 2
    ys = torch.arange(1, h + 1, dtype=dtype)
    xs = torch.arange(1, w + 1, dtype=dtype)
    ys = ys / (h + 1e-6) * (2 * math.pi)
    xs = xs / (w + 1e-6) * (2 * math.pi)
    i = torch.arange(npf, dtype=dtype)
    dim_t = 10000 ** (2 * torch.div(i, 2, rounding_mode="floor") / npf)
    even = (torch.arange(npf) % 2 == 0)

    def feats(v: torch.Tensor) -> torch.Tensor:  # [n] -> [npf, n]
        a = v[None, :] / dim_t[:, None]
        return torch.where(even[:, None], a.sin(), a.cos())

    py = feats(ys)[:, :, None].expand(npf, h, w)
    px = feats(xs)[:, None, :].expand(npf, h, w)
    return torch.cat([py, px], dim=0)[None]


def positions() -> None:
    # The official module builds the embedding in float32 whatever the model dtype, so the
    # float32 result (`.f32`) is what the model adds; `.out` is the float64 truth.
    for tag, (c, h, w) in {"a": (8, 4, 8), "b": (16, 5, 7), "c": (128, 3, 1), "d": (32, 8, 24)}.items():
        params(f"position.{tag}.p", c, h, w)
        out(f"position.{tag}.out", position_embedding(c, h, w, torch.float64))
        put(f"position.{tag}.f32", position_embedding(c, h, w, torch.float32))


def main() -> None:
    torch.use_deterministic_algorithms(True)
    elementwise()
    layout()
    reductions()
    norms()
    pooling()
    resize()
    unfold_fold()
    positions()
    # Last, so that the cases above keep their generator state (and their bytes).
    resize_antialiased()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(OUT), metadata={"generator": "tools/goldens/tensor_ops.py"})
    size = OUT.stat().st_size
    assert size < 1_000_000, f"{OUT} is {size} bytes; keep goldens under 1 MB"
    print(f"wrote {OUT} ({len(tensors)} tensors, {size} bytes)")


if __name__ == "__main__":
    main()
