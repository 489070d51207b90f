"""Run time of the wheel against the CLI on one pair: each run a fresh process (as a CLI
run is), CLI and wheel interleaved so a busy machine slows both alike; the CLI's time is its
`--timings` total (the inference, no load), the wheel's the `net(left, right)` call (the
inference plus the numpy conversions). Also checks that the two disparities have the same bits.

    python crates/great-py/bench/vs_cli.py --model great-igev --threads 2 --iters 32 --repeat 3
"""

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]

WHEEL = r"""
import sys, time, numpy as np, great_infer as gi
model, threads, iters, left, right, out = sys.argv[1:7]
net = gi.load("synth:0", model=model, threads=int(threads))
l, r = gi.read_image(left), gi.read_image(right)
t0 = time.perf_counter()
d = net(l, r, iters=int(iters))
print(f"call {time.perf_counter() - t0:.4f}")
gi.write_disparity(out, d)
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="great-igev")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=32)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cli", default=str(REPO / "target/release/great-infer"))
    ap.add_argument("--left", default=str(REPO / "testdata/bench/left.png"))
    ap.add_argument("--right", default=str(REPO / "testdata/bench/right.png"))
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    cli_t, py_t = [], []
    for i in range(a.repeat):
        p = subprocess.run(
            [a.cli, "--model", a.model, "--weights", "synth:0", "--threads", str(a.threads),
             "--iters", str(a.iters), "--timings", a.left, a.right, "-o", str(tmp / "cli.pfm")],
            capture_output=True, text=True, check=True)
        cli_t.append(float(re.search(r"^\s*total\s+([\d.]+) s", p.stderr, re.M).group(1)))
        p = subprocess.run(
            [sys.executable, "-c", WHEEL, a.model, str(a.threads), str(a.iters), a.left, a.right,
             str(tmp / "py.pfm")], capture_output=True, text=True, check=True)
        py_t.append(float(re.search(r"^call ([\d.]+)", p.stdout, re.M).group(1)))
        print(f"run {i + 1}: cli {cli_t[-1]:.3f} s  wheel {py_t[-1]:.3f} s", flush=True)
    same = (tmp / "cli.pfm").read_bytes() == (tmp / "py.pfm").read_bytes()
    c, w = statistics.median(cli_t), statistics.median(py_t)
    print(f"{a.model} {a.iters} iters, {a.threads} threads: median cli {c:.3f} s, wheel {w:.3f} s, "
          f"wheel/cli {w / c:.3f}; min cli {min(cli_t):.3f} s, wheel {min(py_t):.3f} s, "
          f"ratio {min(py_t) / min(cli_t):.3f}; same bits: {same}")


if __name__ == "__main__":
    main()
