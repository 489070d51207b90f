"""Full-size check of great-infer's .pth reader (outside CI; needs torch and a release build).

For each model (GREAT-IGEV, GREAT-RAFT, GREAT-Selective) this builds the stand-in module of
tools/test_export_checkpoint.py (its registered parameters and buffers reproduce the official
key list, `norm3` registered a second time as `downsample.1`), loads synth-v1 weights (seed 0),
saves it as the official scripts do, `torch.save(nn.DataParallel(model).state_dict(), pth)`,
and a wrapped copy `{"epoch": 3, "state_dict": ...}`; then it makes two safetensors files from
the plain one, with torch (`tools/export_checkpoint.py`) and without (`great-infer convert`),
and runs great-infer on one pair from each of the four files. The disparity files must be
byte-identical. A model the binary does not run yet must fail the same way from every file.

    cargo build --release -p great-infer
    /opt/torchenv/bin/python tools/check_pth_e2e.py [--models great_igev] [--iters 4]

Prints one line per model and exits 1 on any difference. ~1-2 min per model on 2 cores.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.nn as nn

TOOLS = Path(__file__).resolve().parent
ROOT = TOOLS.parent
sys.path.insert(0, str(TOOLS))
from synth_v1 import read_key_list, synth_array  # noqa: E402
from test_export_checkpoint import build_model  # noqa: E402

MODELS = ("great_igev", "great_raft", "great_selective")


def make_pth(model_name: str, tmp: Path) -> tuple[Path, Path, int]:
    key_list = read_key_list(ROOT / "testdata" / "keys" / f"{model_name}.txt")
    model = build_model(key_list)
    assert list(model.state_dict()) == [k for k, _, _ in key_list], "stand-in key order"
    model.load_state_dict({k: torch.from_numpy(synth_array(k, s, 0)) for k, s, _ in key_list})
    sd = nn.DataParallel(model).state_dict()
    plain = tmp / f"{model_name}.pth"
    torch.save(sd, plain)
    wrapped = tmp / f"{model_name}_wrapped.pth"
    torch.save({"epoch": 3, "state_dict": sd}, wrapped)
    return plain, wrapped, len(key_list)


def run(cmd: list, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kw)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    ap.add_argument("--iters", type=int, default=4)
    ap.add_argument("--pair", default="crop64x128", help="testdata/igev/<pair>_{left,right}.png")
    ap.add_argument("--bin", default=str(ROOT / "target" / "release" / "great-infer"))
    a = ap.parse_args()
    binary = Path(a.bin)
    if not binary.exists():
        print(f"error: {binary} not found: cargo build --release -p great-infer", file=sys.stderr)
        return 2
    left = ROOT / "testdata" / "igev" / f"{a.pair}_left.png"
    right = ROOT / "testdata" / "igev" / f"{a.pair}_right.png"
    failed = False
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for m in a.models:
            t0 = time.time()
            plain, wrapped, nkeys = make_pth(m, tmp)
            st_torch = tmp / f"{m}_torch.safetensors"
            r = run([sys.executable, TOOLS / "export_checkpoint.py", plain, st_torch])
            assert r.returncode == 0, r.stderr
            st_ours = tmp / f"{m}_convert.safetensors"
            r = run([binary, "convert", plain, st_ours])
            assert r.returncode == 0, r.stderr
            outs, errs = {}, {}
            for name, w in [("pth", plain), ("wrapped pth", wrapped),
                            ("export_checkpoint.py", st_torch), ("great-infer convert", st_ours)]:
                out = tmp / f"{m}_{name.replace(' ', '_')}.pfm"
                r = run([binary, "--weights", w, "--iters", a.iters, "--strict", left, right, "-o", out])
                if r.returncode == 0:
                    outs[name] = out.read_bytes()
                else:
                    errs[name] = r.stderr.replace(str(w), "W").strip().splitlines()[-1]
            dt = time.time() - t0
            size = plain.stat().st_size
            if outs and not errs:
                same = len({v for v in outs.values()}) == 1
                failed |= not same
                status = "byte-identical" if same else "DIFFERENT: " + ", ".join(
                    f"{k}={hash(v) & 0xffff:04x}" for k, v in outs.items())
                print(f"{m}: {nkeys} keys, .pth {size / 1e6:.1f} MB, {a.pair} {a.iters} it: "
                      f"4 files -> {status} ({len(next(iter(outs.values())))} bytes), {dt:.0f} s")
            elif errs and not outs:
                same = len(set(errs.values())) == 1
                failed |= not same
                print(f"{m}: not run by this build; {'same error from all 4 files' if same else 'DIFFERENT errors'}: "
                      f"{next(iter(errs.values()))}")
            else:
                failed = True
                print(f"{m}: some files ran, some failed: {errs}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
