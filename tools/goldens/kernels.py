#!/usr/bin/env python3
"""Torch goldens for crates/great-kernels: writes testdata/ops/kernels.safetensors.

Inputs are drawn in float32 with fixed seeds; each op then runs in float64 on those exact
values, so every golden output is the float64 truth of float32 inputs (the Rust test
compares its f32 result against it with the tolerances of great_tensor::testing).

Every case stores its tensors as "<case>.<name>" (x, w, b, q, k, v, mask, xs, out) and
its integer parameters as "<case>.params" (int64), so the test reads the same values the
script used. Run: /opt/torchenv/bin/python tools/goldens/kernels.py
"""
import os

import torch
import torch.nn.functional as F
from safetensors.torch import save_file

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
OUT = os.path.join(ROOT, "testdata", "ops", "kernels.safetensors")

T = {}
_seed = [1000]


def rand(*shape):
    """Uniform [-1, 1) in float32 from a fresh fixed seed per tensor."""
    _seed[0] += 1
    g = torch.Generator().manual_seed(_seed[0])
    return torch.rand(*shape, generator=g, dtype=torch.float32) * 2 - 1


def put(case, **tensors):
    for name, t in tensors.items():
        if t is None:
            continue
        if name == "params":
            T[f"{case}.params"] = torch.tensor(t, dtype=torch.int64)
        elif name == "out":
            T[f"{case}.out"] = t.to(torch.float64).contiguous()
        else:
            T[f"{case}.{name}"] = t.to(torch.float32).contiguous().clone()


def d(t):
    return None if t is None else t.double()


def conv2d(case, n, c, h, w, o, kh, kw, s=(1, 1), p=(0, 0), dil=1, g=1, bias=True):
    x, wt = rand(n, c, h, w), rand(o, c // g, kh, kw)
    b = rand(o) if bias else None
    out = F.conv2d(d(x), d(wt), d(b), stride=s, padding=p, dilation=dil, groups=g)
    put(f"conv2d.{case}", x=x, w=wt, b=b, out=out, params=[s[0], s[1], p[0], p[1], dil, g])


def conv3d(case, n, c, dd, h, w, o, k, s=1, p=(0, 0, 0), bias=True):
    x, wt = rand(n, c, dd, h, w), rand(o, c, *k)
    b = rand(o) if bias else None
    out = F.conv3d(d(x), d(wt), d(b), stride=s, padding=p)
    put(f"conv3d.{case}", x=x, w=wt, b=b, out=out, params=[s, s, s, *p])


# conv2d
conv2d("3x3_s1_p1", 2, 5, 9, 10, 7, 3, 3, p=(1, 1))
conv2d("3x3_s2_p1_odd", 1, 6, 11, 13, 8, 3, 3, s=(2, 2), p=(1, 1))
conv2d("7x7_s1_p3_3to8", 1, 3, 14, 15, 8, 7, 7, p=(3, 3))
conv2d("7x7_s2_p3_3to8", 1, 3, 15, 14, 8, 7, 7, s=(2, 2), p=(3, 3))
conv2d("1x1", 2, 12, 7, 9, 10, 1, 1)
conv2d("1x1_nobias", 1, 16, 6, 5, 8, 1, 1, bias=False)
conv2d("1x5_p02", 1, 6, 8, 13, 5, 1, 5, p=(0, 2))
conv2d("5x1_p20", 1, 6, 13, 8, 5, 5, 1, p=(2, 0))
conv2d("groups4", 1, 12, 9, 8, 16, 3, 3, p=(1, 1), g=4)
conv2d("depthwise3", 1, 16, 10, 11, 16, 3, 3, p=(1, 1), g=16)
conv2d("depthwise3_s2", 1, 16, 11, 10, 16, 3, 3, s=(2, 2), p=(1, 1), g=16, bias=False)
conv2d("depthwise5", 1, 24, 12, 13, 24, 5, 5, p=(2, 2), g=24)
conv2d("depthwise7", 1, 20, 14, 15, 20, 7, 7, p=(3, 3), g=20)
conv2d("dilation2", 1, 5, 12, 11, 6, 3, 3, p=(2, 2), dil=2)
conv2d("3x3_nobias", 1, 4, 8, 9, 5, 3, 3, p=(1, 1), bias=False)

# conv3d
conv3d("3x3x3_s1_p1", 1, 5, 6, 7, 8, 6, (3, 3, 3), p=(1, 1, 1))
conv3d("3x3x3_s2_p1_odd", 2, 4, 7, 9, 11, 8, (3, 3, 3), s=2, p=(1, 1, 1))
conv3d("1x3x3_p011", 1, 6, 5, 8, 9, 4, (1, 3, 3), p=(0, 1, 1))
conv3d("1x5x5_p022", 1, 4, 3, 9, 10, 5, (1, 5, 5), p=(0, 2, 2))
conv3d("1x1x1", 1, 9, 4, 5, 6, 7, (1, 1, 1))
conv3d("3x3x3_nobias", 1, 3, 5, 6, 7, 4, (3, 3, 3), p=(1, 1, 1), bias=False)

# transposed convs, k4 s2 p1 as the model uses them
x, wt, b = rand(2, 10, 5, 7), rand(10, 6, 4, 4), rand(6)
put("conv_transpose2d.k4_s2_p1", x=x, w=wt, b=b, params=[2, 2, 1, 1],
    out=F.conv_transpose2d(d(x), d(wt), d(b), stride=2, padding=1))
x, wt = rand(1, 8, 6, 5), rand(8, 3, 4, 4)
put("conv_transpose2d.k4_s2_p1_nobias", x=x, w=wt, params=[2, 2, 1, 1],
    out=F.conv_transpose2d(d(x), d(wt), None, stride=2, padding=1))
x, wt, b = rand(1, 8, 3, 4, 5), rand(8, 5, 4, 4, 4), rand(5)
put("conv_transpose3d.k4_s2_p1", x=x, w=wt, b=b, params=[2, 2, 2, 1, 1, 1],
    out=F.conv_transpose3d(d(x), d(wt), d(b), stride=2, padding=1))
x, wt = rand(2, 4, 3, 3, 4), rand(4, 6, 4, 4, 4)
put("conv_transpose3d.k4_s2_p1_nobias", x=x, w=wt, params=[2, 2, 2, 1, 1, 1],
    out=F.conv_transpose3d(d(x), d(wt), None, stride=2, padding=1))

# linear, matmul
x, wt, b = rand(2, 5, 24), rand(17, 24), rand(17)
put("linear.bias", x=x, w=wt, b=b, out=F.linear(d(x), d(wt), d(b)))
x, wt = rand(7, 9), rand(4, 9)
put("linear.nobias", x=x, w=wt, out=F.linear(d(x), d(wt)))
a, bm = rand(3, 6, 10), rand(3, 10, 7)
put("matmul.plain", a=a, bm=bm, out=d(a) @ d(bm), params=[0])
a, bm = rand(3, 6, 10), rand(3, 7, 10)
put("matmul.trans_b", a=a, bm=bm, out=d(a) @ d(bm).transpose(1, 2), params=[1])
a, bm = rand(1, 6, 10), rand(4, 7, 10)
put("matmul.trans_b_broadcast", a=a, bm=bm, out=d(a) @ d(bm).transpose(1, 2), params=[1])


# attention: softmax over keys; sink = softmax, + eps, renormalise
def attn(q, k, v, scale, mask=None, sink=None):
    s = d(q) @ d(k).transpose(1, 2) * scale
    if mask is not None:
        nm = mask.shape[0]
        s = s.view(-1, nm, *s.shape[1:]) + d(mask).unsqueeze(0)
        s = s.view(-1, *s.shape[2:])
    p = torch.softmax(s, dim=-1)
    if sink is not None:
        p = p + sink
        p = p / p.sum(-1, keepdim=True)
    return p @ d(v)


q, k, v = rand(4, 9, 8), rand(4, 11, 8), rand(4, 11, 6)
put("attention.plain", q=q, k=k, v=v, out=attn(q, k, v, 8 ** -0.5), params=[0, 0])
put("attention.sink", q=q, k=k, v=v, out=attn(q, k, v, 8 ** -0.5, sink=1e-6), params=[0, 1])
# Swin-style window attention: batch = images x windows (window fastest), mask per window.
q, k, v = rand(4, 16, 8) * 3, rand(4, 16, 8) * 3, rand(4, 16, 8)
mask = torch.zeros(2, 16, 16)
mask[1, :8, 8:] = -100.0
mask[1, 8:, :8] = -100.0
put("attention.mask", q=q, k=k, v=v, mask=mask, out=attn(q, k, v, 8 ** -0.5, mask=mask),
    params=[1, 0])
put("attention.mask_sink", q=q, k=k, v=v, mask=mask,
    out=attn(q, k, v, 8 ** -0.5, mask=mask, sink=1e-6), params=[1, 1])

# grid_sample_1d against F.grid_sample on the [N, C, 1, W] form with a normalised grid
n, c, w = 2, 5, 13
inp = rand(n, c, w)
special = torch.tensor([-1.0, -0.5, 0.0, 0.25, 6.0, 11.75, 12.0, 12.5, 13.0, -3.0, 20.0, -0.999])
xs = torch.cat([special.expand(n, -1), rand(n, 20) * 9 + 6], dim=1)  # random in [-3, 15)
grid = torch.zeros(n, 1, xs.shape[1], 2, dtype=torch.float64)
grid[..., 0] = 2 * d(xs).unsqueeze(1) / (w - 1) - 1
out = F.grid_sample(d(inp).unsqueeze(2), grid, mode="bilinear", padding_mode="zeros",
                    align_corners=True)
put("grid_sample_1d.edges", input=inp, xs=xs, out=out.squeeze(2))

os.makedirs(os.path.dirname(OUT), exist_ok=True)
save_file(T, OUT)
assert os.path.getsize(OUT) < 2 << 20, "kernel goldens must stay under 2 MB"
print(f"wrote {OUT}: {len(T)} tensors, {os.path.getsize(OUT)} bytes")
