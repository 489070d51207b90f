"""Fits the polynomial coefficients of great-kernels' vmath (exp and tanh on slices).

    python tools/numerics/fit_vmath.py      (needs numpy only)

exp(r) on |r| <= ln2/2 as 1 + r + r^2 q(r), q of degree 4; tanh(x) on |x| <= 0.625 as
x + x^3 p(x^2), p of degree 4. Both are fitted for relative error with Lawson's iteration
(weighted least squares that converges to the minimax fit) on a dense grid, in float64,
then printed rounded to float32, as crates/great-kernels/src/vmath.rs holds them. The
printed maximum relative errors are those of the float64 polynomials (~3e-9 and ~4e-9,
far below float32's 6e-8 half-ulp): the error of the float32 evaluation dominates, and
vmath's tests measure that one against float64 in ulps.
"""
import numpy as np


def lawson(f, powers, xs, weight, iters=30):
    a = np.stack([xs**k for k in powers], 1)
    y = f(xs)
    u = np.full_like(xs, 1.0 / len(xs))
    for _ in range(iters):
        sw = np.sqrt(u) * weight
        c, *_ = np.linalg.lstsq(a * sw[:, None], y * sw, rcond=None)
        err = np.abs((a @ c - y) * weight)
        u = u * err
        u /= u.sum()
    return c, float(np.max(np.abs((a @ c - y) * weight)))


def main():
    half = np.log(2.0) / 2
    r = np.linspace(-half, half, 20001)
    r = r[r != 0]
    c, e = lawson(lambda r: (np.expm1(r) - r) / r**2, range(5), r, r**2 / np.exp(r))
    print("EXP_Q", [float(np.float32(v)) for v in c], f"max rel err {e:.3g}")
    x = np.linspace(1e-4, 0.625, 20001)
    c, e = lawson(lambda x: (np.tanh(x) - x) / x**3, range(0, 10, 2), x, x**3 / np.tanh(x))
    print("TANH_P", [float(np.float32(v)) for v in c], f"max rel err {e:.3g}")


if __name__ == "__main__":
    main()
