"""Where the torch reference spends its time: wall seconds per top-level module of
tools/great_ref (and per child of the update block and of the excitive attention volume),
measured with forward hooks during one float32 run, so great-infer's `--timings` stages can be
put next to torch's.

    /opt/torchenv/bin/python tools/torch_stages.py [--model great_igev] [--iters 32] [--threads 2]

Pair: testdata/bench/{left,right}.png (384x1248). Hooks add a few microseconds per call; with
32 iterations that is far below the run-to-run noise. Modules that run inside another one are
listed under both (update_block and update_block.gru04, ...).
"""
from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from great_ref import build_model, load_image, load_synth, run_pair  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
EXPANDED = ("update_block", "excitive_attention_volume")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="great_igev", help="great_igev, great_raft or great_selective")
    ap.add_argument("--iters", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    model = load_synth(build_model(a.model, dtype=torch.float32), seed=0)
    spent: collections.Counter[str] = collections.Counter()
    calls: collections.Counter[str] = collections.Counter()
    started: dict[str, float] = {}

    def hook(name: str, module: torch.nn.Module) -> None:
        def pre(_m, _i):
            started[name] = time.perf_counter()

        def post(_m, _i, _o):
            spent[name] += time.perf_counter() - started[name]
            calls[name] += 1

        module.register_forward_pre_hook(pre)
        module.register_forward_hook(post)

    for name, child in model.named_children():
        hook(name, child)
        if name in EXPANDED:
            for sub, grand in child.named_children():
                hook(f"{name}.{sub}", grand)
    left = load_image(REPO / "testdata/bench/left.png")
    right = load_image(REPO / "testdata/bench/right.png")
    t0 = time.perf_counter()
    with torch.inference_mode():
        run_pair(model, left, right, iters=a.iters)
    total = time.perf_counter() - t0
    print(f"{a.model}: {total:.2f} s, {a.iters} iterations, {a.threads} threads, {left.shape[-2]}x{left.shape[-1]}")
    for name, s in sorted(spent.items(), key=lambda kv: -kv[1]):
        print(f"  {name:52s} {s:7.2f} s  x{calls[name]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
