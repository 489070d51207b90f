#!/usr/bin/env python3
"""torch (CPU, 2 threads) at the shapes of crates/great-kernels/examples/bench_kernels.rs.

Prints the same table (name, shape, best ms, GFLOP/s) so the two can be read side by
side. Run: /opt/torchenv/bin/python tools/bench_kernels_torch.py [--quick]
"""
import sys
import time

import torch
import torch.nn.functional as F

torch.set_num_threads(2)
torch.manual_seed(0)
QUICK = "--quick" in sys.argv
Q = 4 if QUICK else 1
H4, W4 = 96 // Q, 312 // Q


def best(reps, warm, f):
    if warm:
        f()
    out = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        f()
        out = min(out, time.perf_counter() - t)
    return out


def row(name, shape, secs, flops):
    print(f"{name:<28} {shape:<36} {secs * 1e3:>10.1f} {flops / secs / 1e9:>10.1f}")


def r(*s):
    return torch.rand(*s) * 2 - 1


@torch.inference_mode()
def main():
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads "
          f"({'quick: sizes / 4' if QUICK else 'GREAT-IGEV at 384x1248'})")
    print(f"{'name':<28} {'shape':<36} {'best ms':>10} {'GFLOP/s':>10}")
    n = 2048 // Q
    a, b = r(n, n), r(n, n)
    row("sgemm_peak", f"{n}x{n}x{n}", best(3, True, lambda: a @ b), 2.0 * n ** 3)

    def conv2d(name, c, o, h, w, k, s, reps):
        x, wt, bias = r(1, c, h, w), r(o, c, k, k), torch.full((o,), 0.1)
        oh, ow = (h + 2 * (k // 2) - k) // s + 1, (w + 2 * (k // 2) - k) // s + 1
        t = best(reps, True, lambda: F.conv2d(x, wt, bias, stride=s, padding=k // 2))
        row(name, f"{c}->{o} {k}x{k} s{s} @ {h}x{w}", t, 2.0 * o * c * k * k * oh * ow)

    def conv3d(name, c, o, d, h, w, s, reps, warm):
        x, wt = r(1, c, d, h, w), r(o, c, 3, 3, 3)
        out = lambda m: (m + 2 - 3) // s + 1
        t = best(reps, warm, lambda: F.conv3d(x, wt, None, stride=s, padding=1))
        row(name, f"{c}->{o} 3x3x3 s{s} @ {d}x{h}x{w}", t,
            2.0 * o * c * 27 * out(d) * out(h) * out(w))

    conv2d("conv2d_3x3_128_gru", 128, 128, H4, W4, 3, 1, 3)
    conv2d("conv2d_3x3_384_128_gru", 384, 128, H4, W4, 3, 1, 2)
    conv2d("conv2d_7x7_3_64_stem", 3, 64, 384 // Q, 1248 // Q, 7, 1, 2)
    conv3d("conv3d_3x3x3_8_8", 8, 8, 48 // Q, H4, W4, 1, 2, True)
    conv3d("conv3d_3x3x3_8_16_s2", 8, 16, 48 // Q, H4, W4, 2, 2, True)
    conv3d("conv3d_3x3x3_96_48", 96, 48, 48 // Q, H4, W4, 1, 1, False)

    x, wt = r(1, 16, 24 // Q, 48 // Q, 156 // Q), r(16, 8, 4, 4, 4)
    t = best(2, True, lambda: F.conv_transpose3d(x, wt, None, stride=2, padding=1))
    row("deconv3d_k4s2_16_8", f"16->8 k4 s2 @ {24 // Q}x{48 // Q}x{156 // Q}", t,
        2.0 * 16 * 8 * 64 * x.numel() / 16)

    bq, l, dd = 192 // Q, W4, 128
    q, k, v = r(bq, l, dd), r(bq, l, dd), r(bq, l, dd)

    def attn():
        p = torch.softmax(q @ k.transpose(1, 2) * 0.088, dim=-1)
        p = p + 1e-6
        p = p / p.sum(-1, keepdim=True)
        return p @ v

    row("attention_row_sink", f"{bq}x{l}x{l} d{dd}", best(3, True, attn), 4.0 * bq * l * l * dd)


main()
