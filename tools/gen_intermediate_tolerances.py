"""Per-intermediate error of torch float32 against the float64 truth, the `t` of the
intermediate tests (crates/great-model/tests/*intermediates*.rs).

For the official 64x128 case (truth: testdata/official/intermediates, the authors' float64
run) and our 27x61 case (truth: testdata/igev/crop27x61_intermediates_f32.safetensors, our
float64 reference stored as float32), runs tools/great_ref in float32 (2 threads) and
writes, per intermediate, the max |torch_f32 - truth| and max |truth| to
testdata/igev/intermediates_torch_f32_error.json. A float32 port is then held to a small
multiple of what float32 itself costs at that point of the network, rather than to one
blanket bound that would be too loose early and too tight after the lookup.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file

TOOLS = Path(__file__).resolve().parent
REPO = TOOLS.parent
sys.path.insert(0, str(TOOLS))

from great_ref.run import build_model, capture_intermediates, load_image, load_synth  # noqa: E402

CASES = {
    "official_64x128": (
        REPO / "testdata/official/intermediates",
        "great_igev_intermediates_f64.safetensors",
        "INDEX.txt",
        "left.png",
        "right.png",
    ),
    "crop27x61": (
        REPO / "testdata/igev",
        "crop27x61_intermediates_f32.safetensors",
        "crop27x61_INDEX.txt",
        "crop27x61_left.png",
        "crop27x61_right.png",
    ),
}


def names_of(index: Path) -> list[tuple[str, str | None]]:
    out = []
    for ln in index.read_text().splitlines():
        if not ln.strip() or ln.startswith("#"):
            continue
        parts = ln.split("\t")
        same = parts[2][len("same-as "):] if len(parts) > 2 else None
        out.append((parts[0], same))
    return out


def main() -> None:
    torch.set_num_threads(2)
    model = load_synth(build_model(dtype=torch.float32), seed=0)
    result = {}
    for case, (d, truth_file, index, lf, rf) in CASES.items():
        truth = load_file(str(d / truth_file))
        names = names_of(d / index)
        got = capture_intermediates(model, load_image(d / lf), load_image(d / rf), [n for n, _ in names], iters=1)
        rows = {}
        for n, same in names:
            t = truth[same or n].astype(np.float64).reshape(-1)
            g = got[n].double().numpy().reshape(-1)
            rows[n] = {"max": float(np.abs(g - t).max()), "scale": float(np.abs(t).max())}
        result[case] = rows
    out = REPO / "testdata/igev/intermediates_torch_f32_error.json"
    out.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
