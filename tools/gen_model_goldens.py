"""Writes our own end-to-end goldens and intermediates with tools/great_ref (`make golden`):
GREAT-IGEV into testdata/igev/, GREAT-RAFT into testdata/raft/, GREAT-Selective into
testdata/selective/, the RAFT-Stereo baselines into testdata/raft_stereo{,_realtime,_rvc}/
(end to end only), and the baselines IGEV-Stereo and Selective-IGEV into testdata/igev_stereo/
and testdata/selective_igev/ (CASES_BASELINES).

  /opt/torchenv/bin/python tools/gen_model_goldens.py [--model great_igev|great_raft|great_selective|raft_stereo|
                                                               raft_stereo_realtime|raft_stereo_rvc]
                                                     [--out DIR] [--remake-images]

(a) End to end: for each small image pair (made once from testdata/official/e2e/{left,right}.png
    with PIL and committed as PNG; reused as committed afterwards; the RAFT and Selective folders
    take byte copies of testdata/igev's PNGs), synth-v1 seeds and iteration counts listed in the
    model's CASES, runs the reference in float64 and float32 (test mode, InputPadder sintel /32
    replicate) and stores in <pair>.safetensors:
      disp_s{seed}_it{n}_{f64,f32}  final disparity cropped back to the input size [H, W]
      init_s{seed}_it{n}_{f64,f32}  at 1/4 of the PADDED size [1, 1, Hp/4, Wp/4]: init_disp
                                    (IGEV, Selective); for RAFT the official test mode's first
                                    output, the x flow coords1 - coords0 after the last
                                    iteration (minus the low-resolution disparity)
    and in error_stats.json, keyed <model>_<pair>_s{seed}_it{n}, the float32-vs-float64 error
    in the format of the official error_stats.json (the t of the acceptance rule). Iteration
    counts of one (pair, seed) come from one run (run_pair_multi: bit-identical to separate runs).
(b) Intermediates: for INTERMEDIATES_PAIR (seed 0, float64), every named intermediate, stored as
    float32 in <pair>_intermediates_f32.safetensors, listed with shapes in <pair>_INDEX.txt.
    GREAT-IGEV: the names of testdata/official/intermediates/INDEX.txt, 1 iteration. GREAT-RAFT /
    GREAT-Selective: great_ref.raft_names(2) / selective_names(2), 2 iterations (gru_iter0.* and
    gru_iter1.*; iteration 0 of RAFT sees a zero flow, iteration 1 a fractional one). Tensors
    that are exact copies of another stored tensor are not stored twice: <pair>_INDEX.txt says
    `same-as <name>` for them. For RAFT / Selective the script also runs the float32 reference and
    writes, per intermediate, torch-f32's max error and the tensor's max |value| to
    <pair>_intermediates_torch_f32_error.json (the format of gen_intermediate_tolerances.py).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.numpy import save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from great_ref import (build_model, capture_intermediates, igev_stereo_names, load_image, load_synth,  # noqa: E402
                       raft_names, run_pair_multi, selective_igev_names, selective_names)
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
    "crop37x133": ("crop", (60, 45, 193, 82)),      # pads to 64x160 (13/14, 13/14): RAFT-Stereo realtime's odd pyramid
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

# GREAT-RAFT and GREAT-Selective: seeds 0, 3, 7 (5 for max_disp 768), 1 / 2 / 4 / 32 iterations,
# every pair; max_disp is not read by GREAT-RAFT, so it has no _md cases.
CASES_RAFT = [
    ("crop64x128", 0, 4), ("crop64x128", 7, 1), ("crop64x128", 7, 2),
    ("resize50x90", 0, 2), ("resize50x90", 3, 4),
    ("crop47x101", 0, 1), ("crop47x101", 0, 4), ("crop47x101", 0, 32), ("crop47x101", 7, 2),
    ("crop27x61", 0, 1), ("crop27x61", 3, 4), ("crop27x61", 3, 32),
]
CASES_SELECTIVE = CASES_RAFT + [("crop27x61", 5, 2, 768)]

# The RAFT-Stereo baselines (tools/great_ref/raft_stereo.py): seeds 0, 3, 5, 7, 1 to 32
# iterations, end to end only (no intermediates: the twin equals the authors' float64 output
# exactly, and the Rust port passes its goldens). raft_stereo and raft_stereo_rvc read padded
# widths from 64 (1/4 pyramid widths 16, 8, 4, 2 at crop27x61; 24, 12, 6, 3 at resize50x90);
# the realtime model works at 1/8 and needs 128 (resize50x90 and crop27x61 are refused), so it
# gets crop37x133 (1/8 width 20: pyramid widths 20, 10, 5, 2).
CASES_RAFT_STEREO = [
    ("crop64x128", 0, 4), ("crop64x128", 7, 1), ("crop64x128", 7, 2),
    ("resize50x90", 0, 2), ("resize50x90", 3, 4),
    ("crop47x101", 0, 1), ("crop47x101", 0, 4), ("crop47x101", 0, 32), ("crop47x101", 7, 2),
    ("crop27x61", 0, 1), ("crop27x61", 3, 4),
]
CASES_RAFT_STEREO_REALTIME = [
    ("crop64x128", 0, 7), ("crop64x128", 7, 1), ("crop64x128", 7, 2),
    ("crop47x101", 0, 4), ("crop47x101", 3, 7), ("crop47x101", 3, 32),
    ("crop37x133", 0, 7), ("crop37x133", 5, 3),
]
CASES_RAFT_STEREO_RVC = [
    ("crop64x128", 0, 4), ("crop64x128", 7, 2),
    ("resize50x90", 0, 2),
    ("crop47x101", 0, 1), ("crop47x101", 0, 32),
    ("crop27x61", 3, 4),
]
# The baselines IGEV-Stereo and Selective-IGEV: seeds 0, 3, 5, 7, 1 / 2 / 4 / 32 iterations, every
# pair, and max_disp 96 (D = 24: three halvings to 3) and 256 (D = 64, more than the 1/4 width).
CASES_BASELINES = [
    ("crop64x128", 7, 4),
    ("resize50x90", 0, 2), ("resize50x90", 3, 4),
    ("crop47x101", 0, 1), ("crop47x101", 0, 4), ("crop47x101", 0, 32), ("crop47x101", 7, 2),
    ("crop27x61", 0, 1), ("crop27x61", 3, 4),
    ("crop64x128", 3, 4, 96), ("crop47x101", 5, 2, 256),
]

MODEL_SETUP = {
    # model: (default output folder, cases, intermediates iterations; None: no intermediates)
    "great_igev": ("igev", CASES, 1),
    "great_raft": ("raft", CASES_RAFT, 2),
    "great_selective": ("selective", CASES_SELECTIVE, 2),
    "raft_stereo": ("raft_stereo", CASES_RAFT_STEREO, None),
    "raft_stereo_realtime": ("raft_stereo_realtime", CASES_RAFT_STEREO_REALTIME, None),
    "raft_stereo_rvc": ("raft_stereo_rvc", CASES_RAFT_STEREO_RVC, None),
    "igev_stereo": ("igev_stereo", CASES_BASELINES, 1),
    "selective_igev": ("selective_igev", CASES_BASELINES, 1),
}


def make_pair(out: Path, name: str, remake: bool) -> tuple[Path, Path]:
    paths = (out / f"{name}_left.png", out / f"{name}_right.png")
    igev = REPO / "testdata" / "igev"
    if out.resolve() != igev.resolve() and not remake and not all(p.exists() for p in paths) \
            and all((igev / p.name).exists() for p in paths):
        for p in paths:  # the same inputs as the GREAT-IGEV goldens, byte for byte
            shutil.copyfile(igev / p.name, p)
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


def gen_e2e(out: Path, remake: bool, model_name: str = "great_igev") -> None:
    _, cases, _ = MODEL_SETUP[model_name]
    # group the iteration counts of one (pair, seed, max_disp): one run gives them all
    groups: dict[tuple, list[int]] = {}
    for case in cases:
        pair, seed, iters = case[:3]
        max_disp = case[3] if len(case) > 3 else 192
        groups.setdefault((pair, seed, max_disp), []).append(iters)
    tensors: dict[str, dict[str, np.ndarray]] = {}
    all_stats = {}
    for (pair, seed, max_disp), iter_list in groups.items():
        md = "" if max_disp == 192 else f"_md{max_disp}"
        lp, rp = make_pair(out, pair, remake)
        left, right = load_image(lp), load_image(rp)
        res = {}
        for dtype, tag in ((torch.float64, "f64"), (torch.float32, "f32")):
            model = load_synth(build_model(model_name, max_disp=max_disp, dtype=dtype), seed=seed)
            t0 = time.time()
            runs = run_pair_multi(model, left, right, iter_list)
            np_dtype = np.float64 if tag == "f64" else np.float32
            for n, (init, disp) in runs.items():
                res[(n, tag)] = (disp[0, 0].numpy().astype(np_dtype), init.numpy().astype(np_dtype))
            print(f"  {model_name} {pair} s{seed}{md} it{iter_list} {tag}: {time.time() - t0:.1f}s", flush=True)
        t = tensors.setdefault(pair, {})
        for n in iter_list:
            for tag in ("f64", "f32"):
                t[f"disp_s{seed}_it{n}{md}_{tag}"] = np.ascontiguousarray(res[(n, tag)][0])
                t[f"init_s{seed}_it{n}{md}_{tag}"] = np.ascontiguousarray(res[(n, tag)][1])
            all_stats[f"{model_name}_{pair}_s{seed}_it{n}{md}"] = stats(res[(n, "f32")][0], res[(n, "f64")][0],
                                                                        res[(n, "f32")][1], res[(n, "f64")][1])
    # error_stats in the order of CASES (as listed)
    order = []
    for case in cases:
        md = "" if (case[3] if len(case) > 3 else 192) == 192 else f"_md{case[3]}"
        order.append(f"{model_name}_{case[0]}_s{case[1]}_it{case[2]}{md}")
    all_stats = {k: all_stats[k] for k in order}
    for pair, t in tensors.items():
        h, w = next(v for k, v in t.items() if k.startswith("disp")).shape
        pad = InputPadder((h, w), 32).pad_value
        meta = {"pair": f"{pair}_left.png,{pair}_right.png", "size": f"{h}x{w}",
                "pad_left_right_top_bottom": ",".join(map(str, pad)),
                "weights": f"synth-v1 (seed in key name), keys testdata/keys/{model_name}.txt",
                "generator": "tools/gen_model_goldens.py (tools/great_ref)", "torch": torch.__version__,
                "threads": str(THREADS)}
        if model_name != "great_igev":
            meta["model"] = model_name
            meta["generator"] = f"tools/gen_model_goldens.py --model {model_name} (tools/great_ref)"
        save_file(dict(sorted(t.items())), str(out / f"{pair}.safetensors"), metadata=meta)
    (out / "error_stats.json").write_text(json.dumps(all_stats, indent=1) + "\n")


def intermediate_names(model_name: str) -> list[str]:
    if model_name == "great_raft":
        return raft_names(MODEL_SETUP[model_name][2])
    if model_name == "great_selective":
        return selective_names(MODEL_SETUP[model_name][2])
    if model_name == "igev_stereo":
        return igev_stereo_names(MODEL_SETUP[model_name][2])
    if model_name == "selective_igev":
        return selective_igev_names(MODEL_SETUP[model_name][2])
    return [ln.split("\t")[0] for ln in (OFFICIAL / "intermediates" / "INDEX.txt").read_text().splitlines()
            if ln.strip() and not ln.startswith("#")]


def gen_intermediates(out: Path, remake: bool, model_name: str = "great_igev") -> None:
    pair = INTERMEDIATES_PAIR
    iters = MODEL_SETUP[model_name][2]
    lp, rp = make_pair(out, pair, remake)
    names = intermediate_names(model_name)
    model = load_synth(build_model(model_name, dtype=torch.float64), seed=0)
    got = capture_intermediates(model, load_image(lp), load_image(rp), names, iters=iters)
    stored: dict[str, np.ndarray] = {}
    title = {"great_igev": "GREAT-IGEV", "great_raft": "GREAT-RAFT", "great_selective": "GREAT-Selective",
             "igev_stereo": "IGEV-Stereo", "selective_igev": "Selective-IGEV"}[model_name]
    it_text = "1 iteration" if iters == 1 else f"{iters} iterations"
    lines = [
        f"# name<TAB>shape[<TAB>same-as NAME]. {title} intermediates of {pair}_{{left,right}}.png (padded to the",
        f"# network size), synth-v1 seed 0, {it_text}, computed in float64 by tools/great_ref, stored as float32.",
    ]
    if model_name == "great_igev":
        lines += [
            "# Names and abbreviations as in testdata/official/intermediates/INDEX.txt. A same-as tensor equals NAME",
            "# exactly (element for element, same shape) and is stored only under NAME.",
        ]
    else:
        lines += [
            "# Names as in testdata/official/intermediates/INDEX.txt (module path; .left/.right = call on that image;",
            "# .N = N-th tuple element), plus: gru_iter{k}.<module> = that module's call in GRU iteration k; sam.N / cam.N",
            "# = the call on context level N; inp.N = context after cam; cv.* = lookup pyramids; gru_iter{k}.* taps of",
            "# the loop (see the README). A same-as tensor equals NAME exactly and is stored only under NAME.",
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
    meta = {"pair": pair, "iters": str(iters), "seed": "0", "computed": "float64", "stored": "float32",
            "generator": "tools/gen_model_goldens.py (tools/great_ref)", "torch": torch.__version__}
    if model_name != "great_igev":
        meta["model"] = model_name
        meta["generator"] = f"tools/gen_model_goldens.py --model {model_name} (tools/great_ref)"
    save_file(stored, str(out / f"{pair}_intermediates_f32.safetensors"), metadata=meta)
    (out / f"{pair}_INDEX.txt").write_text("\n".join(lines) + "\n")
    if model_name == "great_igev":
        return  # tools/gen_intermediate_tolerances.py writes GREAT-IGEV's torch-f32 errors
    model32 = load_synth(build_model(model_name, dtype=torch.float32), seed=0)
    got32 = capture_intermediates(model32, load_image(lp), load_image(rp), names, iters=iters)
    rows = {}
    for n in names:
        t = got[n].double().numpy().astype(np.float32).astype(np.float64).reshape(-1)  # the stored truth
        g = got32[n].double().numpy().reshape(-1)
        rows[n] = {"max": float(np.abs(g - t).max()), "scale": float(np.abs(t).max())}
    (out / f"{pair}_intermediates_torch_f32_error.json").write_text(
        json.dumps({pair: rows}, indent=1, sort_keys=True) + "\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="great_igev", choices=sorted(MODEL_SETUP))
    ap.add_argument("--out", type=Path, default=None, help="default testdata/<folder of MODEL_SETUP>")
    ap.add_argument("--remake-images", action="store_true", help="re-create the PNG pairs from the official pair")
    ap.add_argument("--skip-e2e", action="store_true")
    ap.add_argument("--skip-intermediates", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(THREADS)
    a.out = a.out or REPO / "testdata" / MODEL_SETUP[a.model][0]
    a.out.mkdir(parents=True, exist_ok=True)
    if not a.skip_intermediates and MODEL_SETUP[a.model][2] is not None:
        gen_intermediates(a.out, a.remake_images, a.model)
    if not a.skip_e2e:
        gen_e2e(a.out, a.remake_images, a.model)
    total = sum(p.stat().st_size for p in a.out.iterdir() if p.is_file())
    print(f"wrote {a.out} ({total / 2**20:.2f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
