"""Times our torch reference (tools/great_ref) on a 384x1248 pair, 32 iterations (`make bench`;
the RAFT-Stereo baselines: their own default, 32 or 7 for raft_stereo_realtime).

  /opt/torchenv/bin/python tools/bench_torch.py [--model great_igev|great_raft|great_selective|
                                                         raft_stereo|raft_stereo_realtime|raft_stereo_rvc]
                                                [--left L --right R] [--iters N] [--threads 2]
                                                [--warmup 1] [--runs 2] [--seed 0]

float32, torch.set_num_threads(threads), no grad (inference mode), synth-v1 weights. The pair
defaults to testdata/bench/{left,right}.png: the official testdata/official/e2e pair resized
to 1248x384 with PIL bicubic (made here if missing; committed when < 2 MB, else written to a temp
dir whose path is printed). Prints each run, then a machine-readable last line:

  torch_ref seconds=<median of runs> min_seconds=<fastest run> peak_rss_mib=<getrusage maxrss> iters=32 threads=2 size=384x1248

On a shared machine the runs vary a lot (other processes on the same cores); min_seconds is the
least disturbed figure.

Note: the reference README says the authors' own code takes about 35 s and 4.3 GB on this
machine for the same job (2 threads, 32 iterations, 384x1248).
"""
from __future__ import annotations

import argparse
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
from great_ref import build_model, load_image, load_synth, run_pair  # noqa: E402
from great_ref.raft_stereo import DEFAULT_ITERS  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
BENCH = REPO / "testdata" / "bench"
W, H = 1248, 384


def bench_pair() -> tuple[Path, Path]:
    paths = (BENCH / "left.png", BENCH / "right.png")
    if all(p.exists() for p in paths):
        return paths
    src = REPO / "testdata" / "official" / "e2e"
    imgs = [Image.open(src / f"{s}.png").convert("RGB").resize((W, H), Image.BICUBIC) for s in ("left", "right")]
    tmp = Path(tempfile.mkdtemp(prefix="great-bench-"))
    tpaths = (tmp / "left.png", tmp / "right.png")
    for im, p in zip(imgs, tpaths):
        im.save(p)
    if sum(p.stat().st_size for p in tpaths) < 2 * 2**20:
        BENCH.mkdir(parents=True, exist_ok=True)
        for im, p in zip(imgs, paths):
            im.save(p)
        return paths
    print(f"bench pair written to {tmp} (too large to commit)")
    return tpaths


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--left", type=Path)
    ap.add_argument("--right", type=Path)
    ap.add_argument("--iters", type=int, default=None, help="default 32 (raft_stereo_realtime: 7)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--model", default="great_igev",
                    help="great_igev, great_raft, great_selective or a RAFT-Stereo baseline (raft_stereo, ...)")
    a = ap.parse_args()
    if a.iters is None:
        a.iters = DEFAULT_ITERS.get(a.model, 32)
    torch.set_num_threads(a.threads)
    if a.left is None or a.right is None:
        a.left, a.right = bench_pair()
    left, right = load_image(a.left), load_image(a.right)
    h, w = left.shape[-2:]
    model = load_synth(build_model(a.model, dtype=torch.float32), seed=a.seed)
    times = []
    for i in range(a.warmup + a.runs):
        t0 = time.perf_counter()
        with torch.inference_mode():
            _, disp = run_pair(model, left, right, iters=a.iters)
        dt = time.perf_counter() - t0
        kind = "warm-up" if i < a.warmup else "run"
        print(f"{kind} {i + 1}: {dt:.2f} s (disp mean {disp.mean().item():.3f})", flush=True)
        if i >= a.warmup:
            times.append(dt)
    rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    print("note: the authors' code takes about 35 s and 4.3 GB here (reference README)")
    print(f"torch_ref seconds={statistics.median(times):.2f} min_seconds={min(times):.2f} peak_rss_mib={rss_mib:.0f} "
          f"iters={a.iters} threads={a.threads} size={h}x{w} model={a.model}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
