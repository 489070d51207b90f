"""How much Winograd F(2x2, 3x3), F(4x4, 3x3) and F(6x6, 3x3) round, in float32, on a GRU-sized
layer: the question before a larger tile is built (docs/performance.md, issue 28 fourth round).

Each tile is computed as great-kernels computes F(2x2) and F(4x4): U = G g G^T in float64 rounded
once to float32, V = B^T d B and the channel sums M = sum_c U V in float32, Y = A^T M A in
float32, against the float64 direct convolution of the same float32 inputs. F(6x6) uses the
points 0, +-1, +-2, +-1/2 and infinity (the usual choice; B^T's coefficients up to 21/4).
Prints, per tile, the mean and max error over the output's largest value, averaged over seeds,
beside the float32 direct convolution's.

    python tools/numerics/winograd_tiles.py [--channels 384] [--outputs 32] [--seeds 3]

Needs numpy only; about a second.
"""
from __future__ import annotations

import argparse

import numpy as np

F2 = (
    np.array([[1, 1, 1, 0], [0, 1, -1, -1]], float),
    np.array([[1, 0, 0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0, 0, 1]]),
    np.array([[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]], float),
)
F4 = (
    np.array([[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0], [0, 1, -1, 8, -8, 1]], float),
    np.array([[1 / 4, 0, 0], [-1 / 6, -1 / 6, -1 / 6], [-1 / 6, 1 / 6, -1 / 6],
              [1 / 24, 1 / 12, 1 / 6], [1 / 24, -1 / 12, 1 / 6], [0, 0, 1]]),
    np.array([[4, 0, -5, 0, 1, 0], [0, -4, -4, 1, 1, 0], [0, 4, -4, -1, 1, 0],
              [0, -2, -1, 2, 1, 0], [0, 2, -1, -2, 1, 0], [0, 4, 0, -5, 0, 1]], float),
)
F6 = (
    np.array([[1, 1, 1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 1 / 2, -1 / 2, 0],
              [0, 1, 1, 4, 4, 1 / 4, 1 / 4, 0], [0, 1, -1, 8, -8, 1 / 8, -1 / 8, 0],
              [0, 1, 1, 16, 16, 1 / 16, 1 / 16, 0], [0, 1, -1, 32, -32, 1 / 32, -1 / 32, 1]]),
    np.array([[1, 0, 0], [-2 / 9, -2 / 9, -2 / 9], [-2 / 9, 2 / 9, -2 / 9],
              [1 / 90, 1 / 45, 2 / 45], [1 / 90, -1 / 45, 2 / 45],
              [32 / 45, 16 / 45, 8 / 45], [32 / 45, -16 / 45, 8 / 45], [0, 0, 1]]),
    np.array([[1, 0, -21 / 4, 0, 21 / 4, 0, -1, 0], [0, 1, 1, -17 / 4, -17 / 4, 1, 1, 0],
              [0, -1, 1, 17 / 4, -17 / 4, -1, 1, 0], [0, 1 / 2, 1 / 4, -5 / 2, -5 / 4, 2, 1, 0],
              [0, -1 / 2, 1 / 4, 5 / 2, -5 / 4, -2, 1, 0], [0, 2, 4, -5 / 2, -5, 1 / 2, 1, 0],
              [0, -2, 4, 5 / 2, -5, -1 / 2, 1, 0], [0, -1, 0, 21 / 4, 0, -21 / 4, 0, 1]]),
)
TILES = {"F(2x2)": F2, "F(4x4)": F4, "F(6x6)": F6}


def check_1d(at: np.ndarray, g: np.ndarray, bt: np.ndarray) -> float:
    """Largest error of the 1-D algorithm on random data in float64 (a wrong matrix shows)."""
    rng = np.random.default_rng(1)
    m = at.shape[0]
    k, d = rng.standard_normal(3), rng.standard_normal(m + 2)
    y = at @ ((g @ k) * (bt @ d))
    ref = np.array([d[i:i + 3] @ k for i in range(m)])
    return float(np.abs(y - ref).max())


def direct(w: np.ndarray, x: np.ndarray, dtype) -> np.ndarray:
    """3x3 correlation of x [C, H+2, W+2] (padded) with w [O, C, 3, 3], summed in `dtype`."""
    o, h, wd = w.shape[0], x.shape[1] - 2, x.shape[2] - 2
    out = np.zeros((o, h, wd), dtype)
    for dy in range(3):
        for dx in range(3):
            out += np.einsum("oc,chw->ohw", w[:, :, dy, dx].astype(dtype),
                             x[:, dy:dy + h, dx:dx + wd].astype(dtype)).astype(dtype)
    return out


def winograd_f32(tile, w: np.ndarray, x: np.ndarray) -> np.ndarray:
    at, g, bt = tile
    m, t = at.shape
    f = np.float32
    u = np.einsum("ij,ocjk,lk->ocil", g, w.astype(np.float64), g).astype(f)
    atf, btf = at.astype(f), bt.astype(f)
    o, h, wd = w.shape[0], x.shape[1] - 2, x.shape[2] - 2
    out = np.zeros((o, h, wd), f)
    xf = x.astype(f)
    for ty in range(h // m):
        for tx in range(wd // m):
            d = xf[:, ty * m:ty * m + t, tx * m:tx * m + t]
            v = np.einsum("ij,cjk,lk->cil", btf, d, btf).astype(f)
            prod = np.einsum("ocil,cil->oil", u, v).astype(f)
            out[:, ty * m:ty * m + m, tx * m:tx * m + m] = np.einsum("ij,ojk,lk->oil", atf, prod, atf)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--channels", type=int, default=384)
    ap.add_argument("--outputs", type=int, default=32)
    ap.add_argument("--seeds", type=int, default=3)
    a = ap.parse_args()
    side = 36  # a multiple of 2, 4 and 6
    rows = {name: [] for name in TILES}
    rows["direct f32"] = []
    for seed in range(a.seeds):
        rng = np.random.default_rng(seed)
        x = rng.standard_normal((a.channels, side + 2, side + 2)).astype(np.float32)
        x[:, 0, :] = x[:, -1, :] = x[:, :, 0] = x[:, :, -1] = 0  # the zero padding
        w = (rng.standard_normal((a.outputs, a.channels, 3, 3)) / np.sqrt(9 * a.channels)).astype(np.float32)
        truth = direct(w, x, np.float64)
        scale = np.abs(truth).max()
        err = lambda y: (np.abs(y - truth).mean() / scale, np.abs(y - truth).max() / scale)  # noqa: E731
        rows["direct f32"].append(err(direct(w, x, np.float32)))
        for name, tile in TILES.items():
            rows[name].append(err(winograd_f32(tile, w, x)))
    print(f"{a.channels} -> {a.outputs} 3x3 on {side}x{side}, {a.seeds} seeds; error / output scale")
    for name, r in rows.items():
        mean, mx = np.mean(r, axis=0)
        note = f"  (1-D check {check_1d(*TILES[name]):.0e})" if name in TILES else ""
        print(f"  {name:<11} mean {mean:.2e}  max {mx:.2e}{note}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
