"""`make bench` (second part): great-infer's peak memory against the image size, for every
network of the registry, under both memory plans (`--memory-plan whole` and `lean`), next to
its own estimate.

Sizes: KITTI 384x1248 (0.48 MP), ETH3D two-view 490x940 (0.46 MP), Middlebury-H 994x1482
(1.47 MP) and Middlebury-F 1988x2964 (5.89 MP): the bench pair (testdata/bench) resized with PIL
bicubic. Each run is one child process with `--timings` (synth weights, 2 threads by default):
peak RSS is ru_maxrss of the child, the estimate is the one great-infer prints. One GRU
iteration unless --iters is given: the loop does not raise the peak (its tensors are freed
every iteration; checked at 384x1248 against 32 iterations), and 32 iterations at 5.9 MP take
minutes per network. Whole-map runs above --whole-limit (default: 90% of the memory available)
by great-infer's own estimate are skipped, since they would not fit.

The networks with a geometry volume also run at --max-disp 768 at the two middle sizes
(the disparity term of the estimate). --fit prints, per network and plan, the least-squares
fit (relative error) of `fixed + a * P + b * P * D` (P padded pixels, D max_disp) to the
measured peaks: the coefficients of crates/great-model/src/memory.rs (the lean plan's from
its points at 1.4 MP and above: great-infer's lean estimate is the lesser of the two lines).

Ends with a markdown table for docs/performance.md, headed by the machine line.
--quick (two small sizes, two networks) is a smoke test of the script.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parent.parent
MODELS = "great-igev,great-raft,great-selective,raft-stereo,raft-stereo-realtime,raft-stereo-rvc,igev-stereo,selective-igev"
SIZES = ((384, 1248), (490, 940), (994, 1482), (1988, 2964))
PLANS = ("whole", "lean")
VOLUME_NETWORKS = {"great-igev", "great-selective", "igev-stereo", "selective-igev"}
WIDE_DISP = 768
# The lean plan's line is fitted at Middlebury-H size and above.
LEAN_FIT_MIN_PIXELS = 1_400_000


def padded(h: int, w: int) -> int:
    return ((h + 31) // 32 * 32) * ((w + 31) // 32 * 32)


def fit(rows):
    """Least squares of fixed + a P + b P D on relative error; b = 0 without a D spread."""
    import numpy as np

    pts = [(padded(h, w), d, peak) for (h, w, d, peak) in rows]
    spread = len({d for _, d, _ in pts}) > 1 and len(pts) > 2
    a = np.array([[1 / y, p / y] + ([p * d / y] if spread else []) for p, d, y in pts])
    c, *_ = np.linalg.lstsq(a, np.ones(len(pts)), rcond=None)
    fixed, per_px = c[0], c[1]
    per_pd = c[2] if spread else 0.0
    worst = max(abs((fixed + per_px * p + per_pd * p * d) / y - 1) for p, d, y in pts)
    return fixed, per_px, per_pd, worst


def machine() -> str:
    name = "unknown CPU"
    flags: set[str] = set()
    family = model = "?"
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        key, _, value = line.partition(":")
        key, value = key.strip(), value.strip()
        if key == "model name" and name == "unknown CPU":
            name = value
        elif key == "cpu family" and family == "?":
            family = value
        elif key == "model" and model == "?":
            model = value
        elif key == "flags" and not flags:
            flags = set(value.split())
    name = f"{name} family {family} model {model}"
    isa = "avx512f" if "avx512f" in flags else ("avx2+fma" if {"avx2", "fma"} <= flags else "baseline")
    return f"{name} ({isa}, {os.cpu_count()} cores visible)"


def available_mib() -> float:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) / 1024.0
    return float("inf")


def resized(src_dir: Path, tmp: Path, h: int, w: int) -> tuple[Path, Path]:
    out = []
    for side in ("left", "right"):
        dst = tmp / f"{side}_{h}x{w}.png"
        if not dst.exists():
            Image.open(src_dir / f"{side}.png").convert("RGB").resize((w, h), Image.BICUBIC).save(dst)
        out.append(dst)
    return out[0], out[1]


def run(cmd: list[str], env: dict[str, str]) -> tuple[float, float, str, bool]:
    """Wall seconds, peak RSS (MiB), output and success of one child."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    out = p.stdout.read().decode(errors="replace")
    _, status, ru = os.wait4(p.pid, 0)
    return time.perf_counter() - t0, ru.ru_maxrss / 1024.0, out, os.waitstatus_to_exitcode(status) == 0


def estimate_of(out: str) -> float | None:
    m = re.search(r"peak memory\s+[\d.]+ MiB \(estimated ([\d.]+) MiB\)", out)
    return float(m.group(1)) if m else None


def estimate_only(binary: Path, model: str, left: Path, right: Path, plan: str, max_disp: int, env) -> float | None:
    """great-infer's estimate without running: a 1 MiB budget makes it refuse with the number."""
    cmd = [str(binary), "--model", model, "--weights", "synth:0", "--iters", "1", "--max-disp", str(max_disp),
           "--memory-plan", plan, "--max-memory", "1M", str(left), str(right), "-o", os.devnull]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT).stderr
    m = re.search(r"needs about (\d+) MiB", out)
    return float(m.group(1)) if m else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--binary", type=Path, default=ROOT / "target/release/great-infer")
    ap.add_argument("--models", default=MODELS)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=1)
    ap.add_argument("--max-disp", type=int, default=192)
    ap.add_argument("--whole-limit", type=float, default=None, help="MiB; default 90%% of MemAvailable")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--sizes", help="HxW,HxW,...: these sizes instead of the four above")
    ap.add_argument("--wide-sizes", type=int, default=2, help="how many of the middle sizes also run at max_disp 768")
    ap.add_argument("--fit", action="store_true", help="print the estimate's coefficients fitted to the peaks")
    ap.add_argument("--plans", default=",".join(PLANS), help="which memory plans to run (whole,lean)")
    a = ap.parse_args()
    sizes = SIZES[:2] if not a.quick else ((128, 256), (256, 512))
    models = a.models.split(",") if not a.quick else ["igev-stereo", "raft-stereo"]
    limit = a.whole_limit or 0.9 * available_mib()
    env = dict(os.environ, RAYON_NUM_THREADS=str(a.threads))
    if not a.quick:
        sizes = SIZES
    if a.sizes:
        sizes = tuple(tuple(int(v) for v in s.split("x")) for s in a.sizes.split(","))
    plans = [p for p in a.plans.split(",") if p in PLANS]
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for model in models:
            cases = [(h, w, a.max_disp) for h, w in sizes]
            if model in VOLUME_NETWORKS and not a.quick:
                cases += [(h, w, WIDE_DISP) for h, w in sizes[1:1 + a.wide_sizes] if w >= WIDE_DISP]
            for h, w, max_disp in cases:
                left, right = resized(ROOT / "testdata/bench", tmp, h, w)
                for plan in plans:
                    est = estimate_only(a.binary, model, left, right, plan, max_disp, env)
                    if plan == "whole" and est is not None and est > limit:
                        rows.append((model, h, w, max_disp, plan, None, None, est, "skipped: estimate above the memory"))
                        print(f"{model} {h}x{w} D{max_disp} {plan}: skipped (estimate {est:.0f} MiB)", flush=True)
                        continue
                    cmd = [str(a.binary), "--model", model, "--weights", "synth:0", "--iters", str(a.iters),
                           "--max-disp", str(max_disp), "--threads", str(a.threads), "--memory-plan", plan,
                           "--max-memory", "unlimited", "--timings", str(left), str(right), "-o", str(tmp / "d.pfm")]
                    wall, peak, out, ok = run(cmd, env)
                    # great-infer's own reading (VmHWM) of the same peak, where it printed one.
                    m = re.search(r"peak memory\s+([\d.]+) MiB", out)
                    if m:
                        peak = max(peak, float(m.group(1)))
                    est = estimate_of(out) or est
                    note = "" if ok else "failed: " + out.strip().splitlines()[-1]
                    rows.append((model, h, w, max_disp, plan, wall, peak, est, note))
                    print(f"{model} {h}x{w} D{max_disp} {plan}: {wall:.1f} s, peak {peak:.0f} MiB, estimate {est} MiB {note}",
                          flush=True)
    print()
    print(f"Machine: {machine()}; {a.threads} threads, {a.iters} iteration(s), synth weights")
    print()
    print("| network | size | MP | max_disp | plan | wall s | peak MiB | estimate MiB | estimate / peak |")
    print("|---|---|---|---|---|---|---|---|---|")
    for model, h, w, max_disp, plan, wall, peak, est, note in rows:
        mp = h * w / 1e6
        if peak is None:
            print(f"| {model} | {w}x{h} | {mp:.2f} | {max_disp} | {plan} | - | - | {est or 0:.0f} | {note} |")
            continue
        ratio = f"{est / peak:.2f}" if est else "-"
        shown = f"{est:.0f}" if est else "-"
        print(f"| {model} | {w}x{h} | {mp:.2f} | {max_disp} | {plan} | {wall:.1f} | {peak:.0f} | {shown} | {ratio} {note} |")
    if a.fit:
        print()
        print("| network | plan | fixed MB | a (B / px) | b (B / px / disparity) | worst |error| |")
        print("|---|---|---|---|---|---|")
        for model in models:
            for plan in plans:
                pts = [(h, w, d, peak * 1024 * 1024) for (m, h, w, d, p, _, peak, _, note) in rows
                       if m == model and p == plan and peak is not None and not note]
                if plan == "lean":
                    # The lean line is for the sizes the lean plan is for (its bands are
                    # capped by bytes); below them great-infer takes the lesser of the two.
                    pts = [pt for pt in pts if padded(pt[0], pt[1]) >= LEAN_FIT_MIN_PIXELS]
                if len(pts) < 2:
                    continue
                f, px, pd, worst = fit(pts)
                print(f"| {model} | {plan} | {f / 1e6:.0f} | {px:.1f} | {pd:.3f} | {100 * worst:.1f}% |")


if __name__ == "__main__":
    sys.exit(main())
