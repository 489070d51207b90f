"""Checks tools/great_ref against the authors' own outputs (../shared/reference/golden or its
copy testdata/official): end to end at 128x256 (4 and 32 iterations, float64 and float32) for
GREAT-IGEV, GREAT-RAFT and GREAT-Selective (e2e/), the baselines (baselines/: raft_stereo,
igev_stereo and selective_igev 4 and 32, raft_stereo_realtime 4 and 7, raft_stereo_rvc 4
iterations), and every named intermediate of the 64x128 1-iteration float64 GREAT-IGEV case.

  /opt/torchenv/bin/python tools/check_official.py [--golden DIR] [--models great_igev,great_raft,great_selective,raft_stereo,...]
                                                   [--skip-e2e] [--skip-intermediates] [--skip-f32]

The 4-iteration result of each dtype is a snapshot of the 32-iteration run (run_pair_multi:
the same operations in the same order as a separate 4-iteration run).

Pass criteria: our f64 disparity within 1e-9 relative (max |diff| / max |ref|) of theirs; our f32
within the reference README acceptance rule against their f64 (t from their error_stats.json);
every intermediate within 1e-7 of its max |value| (f64 computations stored as float32:
rounding alone is <= 6e-8; a missing outlook sink competition gives 2e-7..6e-7, f64 position
embeddings break the 1e-9 end-to-end match).
Exit status 1 on any failure.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from great_ref import BASELINES, MODELS, build_model, capture_intermediates, load_image, load_synth, run_pair_multi  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


def default_golden() -> Path:
    for p in (REPO / "testdata" / "official", REPO.parent / "shared" / "reference" / "golden"):
        if (p / "e2e" / "great_igev.safetensors").exists():
            return p
    raise FileNotFoundError("official goldens not found")


def err_stats(a: np.ndarray, ref: np.ndarray) -> dict:
    d = np.abs(a.astype(np.float64) - ref.astype(np.float64)).ravel()
    return {"mean": float(d.mean()), "p99": float(np.percentile(d, 99)), "max": float(d.max())}


def acceptance(e: dict, t: dict) -> bool:
    """Reference README: mean <= max(4 t_mean, 2e-5), p99 <= max(4 t_p99, 1e-4), max <= max(8 t_max, 1e-3)."""
    return (e["mean"] <= max(4 * t["disp_meanabs"], 2e-5) and e["p99"] <= max(4 * t["disp_p99abs"], 1e-4)
            and e["max"] <= max(8 * t["disp_maxabs"], 1e-3))


# The baselines' goldens (golden/baselines): iterations per key list; the RAFT-Stereo ones store
# no init (IGEV-Stereo's and Selective-IGEV's do).
BASELINE_ITERS = {"raft_stereo": (4, 32), "raft_stereo_realtime": (4, 7), "raft_stereo_rvc": (4,),
                  "igev_stereo": (4, 32), "selective_igev": (4, 32)}


def check_e2e(g: Path, rows: list, name: str = "great_igev", dtypes=(torch.float64, torch.float32)) -> bool:
    """Official e2e case of model `name` (golden/e2e, 4 and 32 iterations), or of a baseline
    (golden/baselines, BASELINE_ITERS, disparity only). For GREAT-RAFT `init` is the
    low-resolution x flow (coords1 - coords0 after the last iteration, minus the disparity), as in
    the official file."""
    folder = g / ("baselines" if name in BASELINE_ITERS else "e2e")
    iters_list = BASELINE_ITERS.get(name, (4, 32))
    ref = load_file(str(folder / f"{name}.safetensors"))
    stats = json.loads((folder / "error_stats.json").read_text())
    left, right = load_image(folder / "left.png"), load_image(folder / "right.png")
    ok = True
    for dtype in dtypes:
        tag = "f64" if dtype == torch.float64 else "f32"
        model = load_synth(build_model(name, dtype=dtype), seed=0)
        t0 = time.time()
        runs = run_pair_multi(model, left, right, iters_list)
        print(f"  ran {name} e2e {tag} it{'+it'.join(map(str, iters_list))} in {time.time() - t0:.1f}s", flush=True)
        for iters in iters_list:
            init, disp = runs[iters]
            disp = disp[0, 0].double().numpy()
            init = init.double().numpy()
            t_case = stats[f"{name}_it{iters}"]
            for what, ours, key in (("disp", disp, f"disp_it{iters}"), ("init", init, f"init_it{iters}")):
                if f"{key}_f64" not in ref:
                    continue
                theirs64 = ref[f"{key}_f64"].reshape(ours.shape)
                e = err_stats(ours, theirs64)
                scale = float(np.abs(theirs64).max())
                if tag == "f64":
                    good = e["max"] <= 1e-9 * scale
                    rule = "max <= 1e-9*|ref|"
                elif what == "disp":
                    good = acceptance(e, t_case)
                    rule = (f"README rule (limits {max(4 * t_case['disp_meanabs'], 2e-5):.2e} "
                            f"{max(4 * t_case['disp_p99abs'], 1e-4):.2e} {max(8 * t_case['disp_maxabs'], 1e-3):.2e})")
                else:
                    good = e["max"] <= max(8 * t_case["init_maxabs"], 1e-3)
                    rule = f"max <= max(8 t_init, 1e-3) = {max(8 * t_case['init_maxabs'], 1e-3):.2e}"
                ok &= good
                rows.append((f"{name} e2e {what} it{iters} ours-{tag} vs f64", e["mean"], e["p99"], e["max"],
                             e["max"] / scale, rule, good))
                if tag == "f32":  # for information: theirs f32 vs ours f32
                    e2 = err_stats(ours, ref[f"{key}_f32"].reshape(ours.shape))
                    rows.append((f"  (info) {name} {what} it{iters} ours-f32 vs theirs-f32", e2["mean"], e2["p99"],
                                 e2["max"], e2["max"] / scale, "-", None))
    return ok


def check_intermediates(g: Path, rows: list, tol: float = 1e-7) -> bool:
    d = g / "intermediates"
    ref = load_file(str(d / "great_igev_intermediates_f64.safetensors"))
    names = [ln.split("\t")[0] for ln in (d / "INDEX.txt").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    model = load_synth(build_model("great_igev", dtype=torch.float64), seed=0)
    ours = capture_intermediates(model, load_image(d / "left.png"), load_image(d / "right.png"), names, iters=1)
    ok = True
    for n in names:
        r = ref[n].astype(np.float64)
        o = ours[n].double().numpy()
        if o.shape != r.shape:
            rows.append((f"int {n} SHAPE {o.shape} vs {r.shape}", 0, 0, 0, 0, "shape", False))
            ok = False
            continue
        e = err_stats(o, r)
        scale = max(float(np.abs(r).max()), 1e-30)
        good = e["max"] <= tol * scale
        ok &= good
        rows.append((f"int {n}", e["mean"], e["p99"], e["max"], e["max"] / scale, f"rel <= {tol:g}", good))
    # the 64x128 case end to end as well (1 iteration)
    e2e = load_file(str(d / "great_igev.safetensors"))
    key = next((k for k in e2e if k.startswith("disp") and k.endswith("f64")), None)
    if key is not None:
        disp = ours["gru_iter0.disp_up"][0, 0].double().numpy()
        r = e2e[key].reshape(disp.shape)
        e = err_stats(disp, r)
        good = e["max"] <= 1e-9 * float(np.abs(r).max())
        ok &= good
        rows.append((f"int-case {key} ours-f64", e["mean"], e["p99"], e["max"], e["max"] / np.abs(r).max(),
                     "max <= 1e-9*|ref|", good))
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--golden", type=Path, default=None)
    ap.add_argument("--skip-e2e", action="store_true")
    ap.add_argument("--skip-intermediates", action="store_true")
    ap.add_argument("--skip-f32", action="store_true", help="float64 end-to-end runs only")
    ap.add_argument("--models", default=",".join(MODELS + BASELINES),
                    help="comma-separated subset of " + ",".join(MODELS + BASELINES))
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    g = a.golden or default_golden()
    print(f"goldens: {g}")
    rows: list = []
    ok = True
    if not a.skip_intermediates:
        ok &= check_intermediates(g, rows)
    if not a.skip_e2e:
        dtypes = (torch.float64,) if a.skip_f32 else (torch.float64, torch.float32)
        for name in a.models.split(","):
            folder = g / ("baselines" if name in BASELINE_ITERS else "e2e")
            if not (folder / f"{name}.safetensors").exists():
                print(f"  {name}: no official e2e golden in {folder}; FAIL")
                ok = False
                continue
            ok &= check_e2e(g, rows, name, dtypes)
    w = max(len(r[0]) for r in rows)
    print(f"{'case':<{w}}  {'mean':>10} {'p99':>10} {'max':>10} {'max/|ref|':>10}  rule / result")
    for name, mean, p99, mx, rel, rule, good in rows:
        res = "" if good is None else ("ok" if good else "FAIL")
        print(f"{name:<{w}}  {mean:10.3e} {p99:10.3e} {mx:10.3e} {rel:10.3e}  {rule} {res}")
    print("ALL PASS" if ok else "SOME FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
