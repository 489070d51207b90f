"""`make bench`: great-infer against our torch reference (and ONNX Runtime, when installed) on the
same pair, for each of GREAT-IGEV, GREAT-RAFT, GREAT-Selective and the baselines IGEV-Stereo and
Selective-IGEV.

Defaults: testdata/bench (384x1248), 32 iterations, 2 threads, --repeat 3. For each model the
sides alternate (ours, torch, [onnx], ours, torch, ...) so that a change in the load of a shared
machine hits all of them alike, and the MEDIAN of the repeats is reported for each side: whole-
process wall time, the side's own inference time (model build and image I/O excluded:
great-infer's --timings "total", bench_torch.py's "torch_ref seconds=", bench_onnx.py's
"onnx_ref seconds=") and peak RSS (ru_maxrss of each child process, so all are measured the same
way), with the ratios to ours.

--scaling (default; --no-scaling skips it) then runs great-infer alone, once per size, at
256x512 and 544x960 (the pair resized with PIL bicubic) and prints seconds per megapixel per
iteration at those sizes and the main one, so that a regression that only shows at some sizes
is seen.

ONNX: if onnxruntime and onnx import, each model is exported once (tools/bench_onnx.py export:
fixed shape, GRU loop unrolled, output checked against torch) and timed in a child process that
holds ONNX Runtime only (bench_onnx.py run). A model that does not export is reported as
skipped, with the reason.

Ends with a markdown table for docs/performance.md, headed by the machine line.
--quick (1 repeat, 128x256, 4 iterations, no scaling) is a smoke test of the whole script.
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parent.parent
MODELS = "great-igev,great-raft,great-selective,igev-stereo,selective-igev"
SCALING_SIZES = ((256, 512), (544, 960))  # besides the main size
ONNX_INSTALL = f"{sys.executable} -m pip install onnxruntime onnx"


def run(cmd: list[str], env: dict[str, str], check: bool = True) -> tuple[float, float, str, bool]:
    """Wall seconds, peak RSS in MiB, combined output and success of one child process."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    out = p.stdout.read().decode(errors="replace")
    _, status, ru = os.wait4(p.pid, 0)  # ru: this child's own rusage, whatever else runs
    wall = time.perf_counter() - t0
    ok = os.waitstatus_to_exitcode(status) == 0
    if check and not ok:
        sys.exit(f"{' '.join(cmd)} failed:\n{out}")
    return wall, ru.ru_maxrss / 1024.0, out, ok


def grab(pattern: str, out: str) -> float:
    m = re.search(pattern, out)
    return float(m.group(1)) if m else float("nan")


def parse_size(s: str) -> tuple[int, int]:
    h, w = s.lower().split("x")
    return int(h), int(w)


def simd_level() -> str:
    """What the CPU offers (great-infer's kernels dispatch on the same flags)."""
    flags: set[str] = set()
    for line in open("/proc/cpuinfo"):
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            break
    if "avx512f" in flags:
        return "avx512f"
    if {"avx2", "fma"} <= flags:
        return "avx2+fma"
    return "baseline"


def image_size(path: Path) -> tuple[int, int]:
    w, h = Image.open(path).size
    return h, w


def pair_at(left: Path, right: Path, size: tuple[int, int], tmp: Path) -> tuple[Path, Path]:
    """The pair itself if it already has this size, else a bicubic resize of it under tmp."""
    if image_size(left) == size:
        return left, right
    h, w = size
    out = []
    for src, name in ((left, "left"), (right, "right")):
        dst = tmp / f"{name}_{h}x{w}.png"
        Image.open(src).convert("RGB").resize((w, h), Image.BICUBIC).save(dst)
        out.append(dst)
    return out[0], out[1]


class Side:
    """The repeats of one side (ours, torch or onnx) for one model."""

    def __init__(self) -> None:
        self.wall: list[float] = []
        self.inf: list[float] = []
        self.rss: list[float] = []

    def add(self, wall: float, rss: float, inf: float) -> None:
        self.wall.append(wall)
        self.rss.append(rss)
        self.inf.append(inf)

    def med(self, what: str) -> float:
        v = getattr(self, what)
        return statistics.median(v) if v else float("nan")


def fmt(x: float, spec: str = ".2f") -> str:
    return "n/a" if x != x else format(x, spec)  # x != x: NaN (a side skipped or not parsed)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--left", type=Path, default=Path("testdata/bench/left.png"))
    ap.add_argument("--right", type=Path, default=Path("testdata/bench/right.png"))
    ap.add_argument("--size", type=parse_size, help="HxW: resize the pair to it first (default: its own size)")
    ap.add_argument("--iters", type=int, help="GRU iterations (default 32)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, help="processes per side and model; medians reported (default 3)")
    ap.add_argument("--torch-runs", type=int, default=1, help="timed runs inside each torch process")
    ap.add_argument("--models", default=MODELS, help=f"comma-separated great-infer model names (default: {MODELS})")
    ap.add_argument("--scaling", action=argparse.BooleanOptionalAction, default=None,
                    help="great-infer alone at 256x512 and 544x960 too (default on, off with --quick)")
    ap.add_argument("--no-onnx", action="store_true", help="skip ONNX Runtime even if it is installed")
    ap.add_argument("--quick", action="store_true", help="smoke test: 1 repeat, 128x256, 4 iterations, no scaling")
    a = ap.parse_args()
    # --quick only changes what was not given explicitly.
    quick = {"repeat": 1, "size": (128, 256), "iters": 4, "scaling": False}
    full = {"repeat": 3, "size": None, "iters": 32, "scaling": True}
    for k, v in (quick if a.quick else full).items():
        if getattr(a, k) is None:
            setattr(a, k, v)

    env = dict(os.environ, OMP_NUM_THREADS=str(a.threads), RAYON_NUM_THREADS=str(a.threads))
    models = a.models.split(",")
    have_onnx = all(importlib.util.find_spec(m) is not None for m in ("onnxruntime", "onnx"))
    use_onnx = have_onnx and not a.no_onnx
    load_start = open("/proc/loadavg").read().split()[:3]
    tmp_dir = tempfile.TemporaryDirectory(prefix="great-bench-")
    tmp = Path(tmp_dir.name)
    size = a.size or image_size(a.left)
    left, right = pair_at(a.left, a.right, size, tmp)
    h, w = size

    def ours_cmd(model: str, l: Path, r: Path) -> list[str]:
        return [str(ROOT / "target/release/great-infer"), "--threads", str(a.threads), "--weights", "synth:0",
                "--model", model, "--iters", str(a.iters), "--timings", str(l), str(r),
                "-o", str(tmp / "disp.pfm")]

    if not have_onnx:
        print(f"ONNX Runtime: skipped (onnxruntime / onnx not importable here); install with: {ONNX_INSTALL}")
    results: dict[str, dict[str, Side]] = {}
    onnx_notes: dict[str, str] = {}
    for model in models:
        sides = results[model] = {"ours": Side(), "torch": Side(), "onnx": Side()}
        torch_cmd = [
            sys.executable, "tools/bench_torch.py", "--model", model.replace("-", "_"), "--left", str(left),
            "--right", str(right), "--iters", str(a.iters), "--threads", str(a.threads), "--warmup", "0",
            "--runs", str(a.torch_runs),
        ]
        onnx_cmd = None
        if use_onnx:
            # Exported once per model, outside the timed rounds (its memory is not anyone's peak).
            path = tmp / f"{model}.onnx"
            wall, _, out, ok = run([sys.executable, "tools/bench_onnx.py", "export", "--model", model,
                                    "--size", f"{h}x{w}", "--iters", str(a.iters), "--threads", str(a.threads),
                                    "--out", str(path)], env, check=False)
            if ok:
                onnx_notes[model] = re.search(r"exporter=\S+ opset=\S+ max_rel_diff=\S+", out).group(0)
                print(f"{model}: ONNX export {wall:.0f} s ({onnx_notes[model]})", flush=True)
                onnx_cmd = [sys.executable, "tools/bench_onnx.py", "run", "--onnx", str(path), "--left", str(left),
                            "--right", str(right), "--threads", str(a.threads), "--runs", "1"]
            else:
                # The exception line of the traceback (some messages go on with a graph dump).
                lines = out.strip().splitlines() or ["no output"]
                reason = next((l for l in reversed(lines) if re.match(r"[\w.]*(Error|Exception): ", l)), lines[-1])
                onnx_notes[model] = "export failed"
                print(f"{model}: ONNX export failed, skipped: {reason[:400]}", flush=True)
        last_ours = ""
        for i in range(a.repeat):
            wall, rss, last_ours, _ = run(ours_cmd(model, left, right), env)
            sides["ours"].add(wall, rss, grab(r"total\s+([0-9.]+) s", last_ours))
            wall, rss, out, _ = run(torch_cmd, env)
            sides["torch"].add(wall, rss, grab(r"torch_ref seconds=([0-9.]+)", out))
            line = f"{model} round {i + 1}/{a.repeat}: ours {sides['ours'].wall[-1]:.1f} s, torch {wall:.1f} s"
            if onnx_cmd:
                wall, rss, out, ok = run(onnx_cmd, env, check=False)
                if ok:
                    sides["onnx"].add(wall, rss, grab(r"onnx_ref seconds=([0-9.]+)", out))
                    line += f", onnx {wall:.1f} s"
                else:  # e.g. out of memory: report and stop timing this model's ONNX side
                    print(f"{model}: ONNX Runtime run failed, skipped:\n{out.strip()[-800:]}", flush=True)
                    onnx_notes[model] = "run failed"
                    onnx_cmd = None
            print(line + " (process wall)", flush=True)
        print(f"== {model}\n{last_ours.strip()}", flush=True)

    # Scaling: ours alone, one run per extra size; the main size's figure is the median above.
    scaling: dict[str, dict[tuple[int, int], float]] = {}
    sizes = sorted({size, *SCALING_SIZES} if a.scaling else {size}, key=lambda s: s[0] * s[1])
    if a.scaling:
        for model in models:
            scaling[model] = {size: results[model]["ours"].med("inf")}
            for s in sizes:
                if s == size:
                    continue
                l, r = pair_at(a.left, a.right, s, tmp)
                _, _, out, _ = run(ours_cmd(model, l, r), env)
                scaling[model][s] = grab(r"total\s+([0-9.]+) s", out)
                print(f"{model} at {s[0]}x{s[1]}: inference {scaling[model][s]:.2f} s", flush=True)
    tmp_dir.cleanup()

    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    load = open("/proc/loadavg").read().split()[:3]
    machine = (f"machine: {cpu}, {os.cpu_count()} cores, SIMD {simd_level()}, load average {' '.join(load_start)} "
               f"at the start, {' '.join(load)} at the end; pair {a.left} {a.right} at {h}x{w}; {a.iters} iterations; "
               f"{a.threads} threads; median of {a.repeat} alternating runs per side")
    print(machine)
    print(f"{'':16}{'':14}{'inference s':>12}{'process s':>11}{'peak MiB':>10}")
    names = {"ours": "great-infer", "torch": "torch ref", "onnx": "onnxruntime"}
    for model in models:
        sides = results[model]
        o = sides["ours"]
        for key in ("ours", "torch", "onnx"):
            s = sides[key]
            if key == "onnx" and not s.wall:
                if use_onnx:
                    print(f"{'':16}{names[key]:14}skipped ({onnx_notes.get(model, '?')})")
                continue
            print(f"{model if key == 'ours' else '':16}{names[key]:14}{fmt(s.med('inf')):>12}"
                  f"{fmt(s.med('wall')):>11}{fmt(s.med('rss'), '.0f'):>10}")
        for key in ("torch", "onnx"):
            s = sides[key]
            if s.wall:
                print(f"{'':16}ratio {key}/ours: inference {s.med('inf') / o.med('inf'):.2f}x, "
                      f"process {s.med('wall') / o.med('wall'):.2f}x, memory {s.med('rss') / o.med('rss'):.2f}x")

    if a.scaling:
        # s / MP / iteration: flat across sizes when the cost is linear in pixels.
        print(f"\ngreat-infer seconds per megapixel per iteration ({a.iters} iterations, inference time; "
              f"{h}x{w}: median above, other sizes one run each)\n")
        print("| model | " + " | ".join(f"{s[0]}x{s[1]}" for s in sizes) + " |")
        print("|---|" + "---:|" * len(sizes))
        for model in models:
            cells = [fmt(scaling[model][s] / (s[0] * s[1] / 1e6) / a.iters, ".3f") for s in sizes]
            print(f"| {model} | " + " | ".join(cells) + " |")

    # Ready for docs/performance.md.
    print(f"\n{machine}\n")
    head = ["model", "ours process s", "torch process s", "torch/ours", "ours inference s", "torch inference s",
            "ours MiB", "torch MiB"]
    if use_onnx:
        head += ["onnx process s", "onnx/ours"]
    print("| " + " | ".join(head) + " |")
    print("|---|" + "---:|" * (len(head) - 1))
    for model in models:
        o, t, x = (results[model][k] for k in ("ours", "torch", "onnx"))
        cells = [model, fmt(o.med("wall")), fmt(t.med("wall")), fmt(t.med("wall") / o.med("wall")) + "x",
                 fmt(o.med("inf")), fmt(t.med("inf")), fmt(o.med("rss"), ".0f"), fmt(t.med("rss"), ".0f")]
        if use_onnx:
            cells += ([fmt(x.med("wall")), fmt(x.med("wall") / o.med("wall")) + "x"] if x.wall
                      else [f"skipped ({onnx_notes.get(model, '?')})", "n/a"])
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
