"""Writes our own GREAT-IGEV goldens into testdata/igev/ with tools/great_ref (`make golden`).

  /opt/torchenv/bin/python tools/gen_model_goldens.py [--out testdata/igev] [--remake-images]

(a) End to end: for each small image pair (made once from testdata/official/e2e/{left,right}.png
    with PIL and committed as PNG; reused as committed afterwards), synth-v1 seeds and iteration
    counts listed in CASES, runs the reference in float64 and float32 (test mode, InputPadder
    sintel /32 replicate) and stores in <pair>.safetensors:
      disp_s{seed}_it{n}_{f64,f32}  final disparity cropped back to the input size [H, W]
      init_s{seed}_it{n}_{f64,f32}  init_disp at 1/4 of the PADDED size [1, 1, Hp/4, Wp/4]
    and in error_stats.json, keyed great_igev_<pair>_s{seed}_it{n}, the float32-vs-float64 error
    in the format of the official error_stats.json (the t of the acceptance rule).
(b) Intermediates: for INTERMEDIATES_PAIR (1 iteration, seed 0, float64), every tensor named in
    the official testdata/official/intermediates/INDEX.txt (same names, same meaning, at the
    padded size), stored as float32 in <pair>_intermediates_f32.safetensors, listed with shapes
    in <pair>_INDEX.txt. Tensors that are exact copies of another stored tensor are not stored
    twice: <pair>_INDEX.txt says `same-as <name>` for them.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.numpy import save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from great_ref import build_model, capture_intermediates, load_image, load_synth, run_pair  # noqa: E402
from great_ref.great_igev import InputPadder  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
OFFICIAL = REPO / "testdata" / "official"
THREADS = 2

# name -> how the pair is made from the official 128x256 e2e pair (PIL, box = (left, top, right, bottom))
PAIRS = {
    "crop64x128": ("crop", (64, 32, 192, 96)),      # no padding needed
    "resize50x90": ("resize", (90, 50)),            # bicubic; pads to 64x96 (7/7 rows, 3/3 cols)
    "crop47x101": ("crop", (77, 40, 178, 87)),      # pads to 64x128 (8/9 rows, 13/14 cols)
    "crop27x61": ("crop", (100, 50, 161, 77)),      # pads to 32x64 (2/3, 1/2): 1-pixel-high windows at 1/4, D > W/4
}
# (pair, seed, iterations[, max_disp]); max_disp defaults to the evaluator's 192. Other values
# are tagged _md<max_disp> in the tensor and error_stats names (384: D = 96; 768, used for
# Middlebury at full resolution: D = 192, far more disparities than columns at 1/4).
CASES = [
    ("crop64x128", 0, 1), ("crop64x128", 0, 4), ("crop64x128", 7, 4),
    ("resize50x90", 0, 4), ("resize50x90", 7, 1), ("resize50x90", 7, 4),
    ("crop47x101", 0, 1), ("crop47x101", 0, 4), ("crop47x101", 0, 32), ("crop47x101", 7, 4),
    ("crop27x61", 0, 1),
    ("crop64x128", 3, 4, 384), ("crop27x61", 5, 2, 768),
]
INTERMEDIATES_PAIR = "crop27x61"


def make_pair(out: Path, name: str, remake: bool) -> tuple[Path, Path]:
    paths = (out / f"{name}_left.png", out / f"{name}_right.png")
    if remake or not all(p.exists() for p in paths):
        kind, arg = PAIRS[name]
        for side, p in zip(("left", "right"), paths):
            im = Image.open(OFFICIAL / "e2e" / f"{side}.png").convert("RGB")
            im = im.crop(arg) if kind == "crop" else im.resize(arg, Image.BICUBIC)
            im.save(p)
    return paths


def stats(d32: np.ndarray, d64: np.ndarray, i32: np.ndarray, i64: np.ndarray) -> dict:
    e = np.abs(d32.astype(np.float64) - d64).ravel()
    return {
        "disp_meanabs": float(e.mean()),
        "disp_p99abs": float(np.percentile(e, 99)),
        "disp_maxabs": float(e.max()),
        "init_maxabs": float(np.abs(i32.astype(np.float64) - i64).max()),
        "disp_f64_mean": float(d64.mean()),
        "disp_f64_std": float(d64.std()),
        "disp_f64_min": float(d64.min()),
        "disp_f64_max": float(d64.max()),
    }


def gen_e2e(out: Path, remake: bool) -> None:
    models = {}
    tensors: dict[str, dict[str, np.ndarray]] = {}
    all_stats = {}
    for case in CASES:
        pair, seed, iters = case[:3]
        max_disp = case[3] if len(case) > 3 else 192
        md = "" if max_disp == 192 else f"_md{max_disp}"
        lp, rp = make_pair(out, pair, remake)
        left, right = load_image(lp), load_image(rp)
        res = {}
        for dtype, tag in ((torch.float64, "f64"), (torch.float32, "f32")):
            key = (seed, tag, max_disp)
            if key not in models:
                models[key] = load_synth(build_model(max_disp=max_disp, dtype=dtype), seed=seed)
            t0 = time.time()
            init, disp = run_pair(models[key], left, right, iters=iters)
            np_dtype = np.float64 if tag == "f64" else np.float32
            res[tag] = (disp[0, 0].numpy().astype(np_dtype), init.numpy().astype(np_dtype))
            print(f"  {pair} s{seed} it{iters} {tag}: {time.time() - t0:.1f}s", flush=True)
        t = tensors.setdefault(pair, {})
        for tag in ("f64", "f32"):
            t[f"disp_s{seed}_it{iters}{md}_{tag}"] = np.ascontiguousarray(res[tag][0])
            t[f"init_s{seed}_it{iters}{md}_{tag}"] = np.ascontiguousarray(res[tag][1])
        all_stats[f"great_igev_{pair}_s{seed}_it{iters}{md}"] = stats(res["f32"][0], res["f64"][0], res["f32"][1], res["f64"][1])
    for pair, t in tensors.items():
        h, w = next(v for k, v in t.items() if k.startswith("disp")).shape
        pad = InputPadder((h, w), 32).pad_value
        meta = {"pair": f"{pair}_left.png,{pair}_right.png", "size": f"{h}x{w}",
                "pad_left_right_top_bottom": ",".join(map(str, pad)),
                "weights": "synth-v1 (seed in key name), keys testdata/keys/great_igev.txt",
                "generator": "tools/gen_model_goldens.py (tools/great_ref)", "torch": torch.__version__,
                "threads": str(THREADS)}
        save_file(t, str(out / f"{pair}.safetensors"), metadata=meta)
    (out / "error_stats.json").write_text(json.dumps(all_stats, indent=1) + "\n")


def gen_intermediates(out: Path, remake: bool) -> None:
    pair = INTERMEDIATES_PAIR
    lp, rp = make_pair(out, pair, remake)
    names = [ln.split("\t")[0] for ln in (OFFICIAL / "intermediates" / "INDEX.txt").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    model = load_synth(build_model(dtype=torch.float64), seed=0)
    got = capture_intermediates(model, load_image(lp), load_image(rp), names, iters=1)
    stored: dict[str, np.ndarray] = {}
    lines = [
        f"# name<TAB>shape[<TAB>same-as NAME]. GREAT-IGEV intermediates of {pair}_{{left,right}}.png (padded to the",
        "# network size), synth-v1 seed 0, 1 iteration, computed in float64 by tools/great_ref, stored as float32.",
        "# Names and abbreviations as in testdata/official/intermediates/INDEX.txt. A same-as tensor equals NAME",
        "# exactly (element for element, same shape) and is stored only under NAME.",
    ]
    for n in names:
        a = got[n].double().numpy()
        dup = next((m for m, v in stored.items() if v.shape == a.shape and np.array_equal(v, a.astype(np.float32))), None)
        shape = "[" + ", ".join(map(str, a.shape)) + "]"
        if dup is None:
            stored[n] = np.ascontiguousarray(a.astype(np.float32))
            lines.append(f"{n}\t{shape}")
        else:
            lines.append(f"{n}\t{shape}\tsame-as {dup}")
    save_file(stored, str(out / f"{pair}_intermediates_f32.safetensors"),
              metadata={"pair": pair, "iters": "1", "seed": "0", "computed": "float64", "stored": "float32",
                        "generator": "tools/gen_model_goldens.py (tools/great_ref)", "torch": torch.__version__})
    (out / f"{pair}_INDEX.txt").write_text("\n".join(lines) + "\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=REPO / "testdata" / "igev")
    ap.add_argument("--remake-images", action="store_true", help="re-create the PNG pairs from the official pair")
    ap.add_argument("--skip-e2e", action="store_true")
    ap.add_argument("--skip-intermediates", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(THREADS)
    a.out.mkdir(parents=True, exist_ok=True)
    if not a.skip_intermediates:
        gen_intermediates(a.out, a.remake_images)
    if not a.skip_e2e:
        gen_e2e(a.out, a.remake_images)
    total = sum(p.stat().st_size for p in a.out.iterdir() if p.is_file())
    print(f"wrote {a.out} ({total / 2**20:.2f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
