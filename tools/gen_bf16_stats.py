"""torch's own bfloat16 error on the official end-to-end cases, the t of the bf16 rule in
crates/great-model/tests/bf16.rs (`--precision bf16`).

  /opt/torchenv/bin/python tools/gen_bf16_stats.py [--out testdata/official/bf16_error_stats.json]

For every case of testdata/official/{e2e,baselines}/error_stats.json (the authors' 128x256 pair,
synth-v1 seed 0, the listed iteration counts), runs tools/great_ref in float32 under
torch.autocast("cpu", dtype=torch.bfloat16) (torch's CPU mixed precision: convolutions, linear
layers and matmuls on bf16 operands, the autocast op lists deciding the rest) and writes its
error against the committed float64 disparity (disp_it{n}_f64, the authors' float64 run) in the
format of error_stats.json (disp_meanabs / disp_p99abs / disp_maxabs), with the float32 error of
the same file beside it for reference. Nothing else is written.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from great_ref import build_model, load_image, load_synth, run_pair_multi  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
OFFICIAL = REPO / "testdata" / "official"
THREADS = 2


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=OFFICIAL / "bf16_error_stats.json")
    args = ap.parse_args()
    torch.set_num_threads(THREADS)
    out = {}
    for folder in ("e2e", "baselines"):
        stats = json.loads((OFFICIAL / folder / "error_stats.json").read_text())
        left = load_image(OFFICIAL / folder / "left.png")
        right = load_image(OFFICIAL / folder / "right.png")
        groups: dict[str, list[int]] = {}
        for case in stats:
            model, it = case.rsplit("_it", 1)
            groups.setdefault(model, []).append(int(it))
        for model, iters in groups.items():
            golden = load_file(str(OFFICIAL / folder / f"{model}.safetensors"))
            net = load_synth(build_model(model, max_disp=192, dtype=torch.float32), seed=0)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                runs = run_pair_multi(net, left, right, iters)
            for n in iters:
                disp = runs[n][1][0, 0].float().numpy().astype(np.float64)
                truth = golden[f"disp_it{n}_f64"].astype(np.float64)
                e = np.abs(disp - truth).ravel()
                key = f"{model}_it{n}"
                out[key] = {
                    "disp_meanabs": float(e.mean()),
                    "disp_p99abs": float(np.percentile(e, 99)),
                    "disp_maxabs": float(e.max()),
                    "f32_disp_meanabs": stats[key]["disp_meanabs"],
                    "f32_disp_maxabs": stats[key]["disp_maxabs"],
                }
                print(f"{key}: torch bf16 mean {e.mean():.3e} p99 {np.percentile(e, 99):.3e} max {e.max():.3e}"
                      f" (f32 mean {stats[key]['disp_meanabs']:.3e})", flush=True)
    out["_meta"] = {"generator": "tools/gen_bf16_stats.py (tools/great_ref under torch.autocast cpu bfloat16)",
                    "torch": torch.__version__, "threads": str(THREADS)}
    args.out.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
