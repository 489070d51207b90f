"""`make bench`: great-infer against our torch reference (and ONNX Runtime, when installed) on the
same pair, for every network of the registry: GREAT-IGEV, GREAT-RAFT, GREAT-Selective and the
baselines RAFT-Stereo, RAFT-Stereo realtime, IGEV-Stereo, Selective-IGEV.

Defaults: testdata/bench (384x1248), each network's own default iterations (32; 7 for
raft-stereo-realtime, which is also reported in frames per second), 2 threads, --repeat 3. For each model the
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

bf16 (where the CPU has AVX512_BF16; --no-bf16 skips it): great-infer --precision bf16 is a side
of its own, and so is OpenVINO at bf16. OpenVINO (if `openvino` imports; --no-openvino skips it)
times the same exported file as ONNX Runtime (bench_onnx.py run --runtime openvino-f32 / -bf16).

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
MODELS = "great-igev,great-raft,great-selective,raft-stereo,raft-stereo-realtime,igev-stereo,selective-igev"
# The upstream evaluation scripts' iterations (great-infer's per-network defaults).
DEFAULT_ITERS = {"raft-stereo-realtime": 7}
SCALING_SIZES = ((256, 512), (544, 960))  # besides the main size
ONNX_INSTALL = f"{sys.executable} -m pip install onnxruntime onnx openvino"
NAMES = {"ours": "great-infer", "bf16": "ours bf16", "torch": "torch ref", "onnx": "onnxruntime",
         "ov": "openvino f32", "ovbf16": "openvino bf16"}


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


def cpu_flags() -> set[str]:
    for line in open("/proc/cpuinfo"):
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def simd_level() -> str:
    """What the CPU offers (great-infer's kernels dispatch on the same flags)."""
    flags = cpu_flags()
    if {"avx512f", "avx512bw", "avx512_bf16"} <= flags:
        return "avx512f+bf16"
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
    ap.add_argument("--iters", type=int, help="GRU iterations for every model (default: each model's own, 32 or 7)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, help="processes per side and model; medians reported (default 3)")
    ap.add_argument("--torch-runs", type=int, default=1, help="timed runs inside each torch process")
    ap.add_argument("--models", default=MODELS, help=f"comma-separated great-infer model names (default: {MODELS})")
    ap.add_argument("--scaling", action=argparse.BooleanOptionalAction, default=None,
                    help="great-infer alone at 256x512 and 544x960 too (default on, off with --quick)")
    ap.add_argument("--no-onnx", action="store_true", help="skip ONNX Runtime even if it is installed")
    ap.add_argument("--no-openvino", action="store_true", help="skip OpenVINO even if it is installed")
    ap.add_argument("--no-bf16", action="store_true",
                    help="skip the bf16 sides (ours --precision bf16, OpenVINO bf16) even where the CPU has AVX512_BF16")
    ap.add_argument("--quick", action="store_true", help="smoke test: 1 repeat, 128x256, 4 iterations, no scaling")
    a = ap.parse_args()
    # --quick only changes what was not given explicitly.
    quick = {"repeat": 1, "size": (128, 256), "iters": 4, "scaling": False}
    full = {"repeat": 3, "size": None, "iters": None, "scaling": True}
    for k, v in (quick if a.quick else full).items():
        if getattr(a, k) is None:
            setattr(a, k, v)

    env = dict(os.environ, OMP_NUM_THREADS=str(a.threads), RAYON_NUM_THREADS=str(a.threads))
    models = a.models.split(",")
    have_onnx = all(importlib.util.find_spec(m) is not None for m in ("onnxruntime", "onnx"))
    use_onnx = have_onnx and not a.no_onnx
    # OpenVINO reads the same exported file (the export's check needs onnxruntime too).
    use_ov = have_onnx and importlib.util.find_spec("openvino") is not None and not a.no_openvino
    use_bf16 = {"avx512f", "avx512bw", "avx512_bf16"} <= cpu_flags() and not a.no_bf16
    # The exported-model sides: key -> bench_onnx.py --runtime.
    runtimes = {k: v for k, v, on in (("onnx", "ort", use_onnx), ("ov", "openvino-f32", use_ov),
                                      ("ovbf16", "openvino-bf16", use_ov and use_bf16)) if on}
    load_start = open("/proc/loadavg").read().split()[:3]
    tmp_dir = tempfile.TemporaryDirectory(prefix="great-bench-")
    tmp = Path(tmp_dir.name)
    size = a.size or image_size(a.left)
    left, right = pair_at(a.left, a.right, size, tmp)
    h, w = size

    def iters(model: str) -> int:
        return a.iters or DEFAULT_ITERS.get(model, 32)

    def ours_cmd(model: str, l: Path, r: Path, precision: str = "f32") -> list[str]:
        return [str(ROOT / "target/release/great-infer"), "--threads", str(a.threads), "--weights", "synth:0",
                "--model", model, "--iters", str(iters(model)), "--timings", "--precision", precision, str(l),
                str(r), "-o", str(tmp / "disp.pfm")]

    if not have_onnx:
        print(f"ONNX Runtime: skipped (onnxruntime / onnx not importable here); install with: {ONNX_INSTALL}")
    results: dict[str, dict[str, Side]] = {}
    onnx_notes: dict[str, str] = {}
    for model in models:
        sides = results[model] = {k: Side() for k in ("ours", "bf16", "torch", "onnx", "ov", "ovbf16")}
        torch_cmd = [
            sys.executable, "tools/bench_torch.py", "--model", model.replace("-", "_"), "--left", str(left),
            "--right", str(right), "--iters", str(iters(model)), "--threads", str(a.threads), "--warmup", "0",
            "--runs", str(a.torch_runs),
        ]
        onnx_cmds: dict[str, list[str]] = {}
        if runtimes:
            # Exported once per model, outside the timed rounds (its memory is not anyone's peak).
            path = tmp / f"{model}.onnx"
            wall, _, out, ok = run([sys.executable, "tools/bench_onnx.py", "export", "--model", model,
                                    "--size", f"{h}x{w}", "--iters", str(iters(model)), "--threads", str(a.threads),
                                    "--out", str(path)], env, check=False)
            if ok:
                onnx_notes[model] = re.search(r"exporter=\S+ opset=\S+ max_rel_diff=\S+", out).group(0)
                print(f"{model}: ONNX export {wall:.0f} s ({onnx_notes[model]})", flush=True)
                for key, runtime in runtimes.items():
                    onnx_cmds[key] = [sys.executable, "tools/bench_onnx.py", "run", "--onnx", str(path), "--left",
                                      str(left), "--right", str(right), "--threads", str(a.threads), "--runs", "1",
                                      "--runtime", runtime]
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
            if use_bf16:
                wall, rss, out, _ = run(ours_cmd(model, left, right, "bf16"), env)
                sides["bf16"].add(wall, rss, grab(r"total\s+([0-9.]+) s", out))
                line += f", ours bf16 {wall:.1f} s"
            for key in list(onnx_cmds):
                wall, rss, out, ok = run(onnx_cmds[key], env, check=False)
                if ok:
                    sides[key].add(wall, rss, grab(r"onnx_ref seconds=([0-9.]+)", out))
                    line += f", {NAMES[key]} {wall:.1f} s"
                else:  # e.g. out of memory: report and stop timing this side of the model
                    print(f"{model}: {NAMES[key]} run failed, skipped:\n{out.strip()[-800:]}", flush=True)
                    onnx_notes[(model, key)] = "run failed"
                    del onnx_cmds[key]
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
               f"at the start, {' '.join(load)} at the end; pair {a.left} {a.right} at {h}x{w}; iterations "
               f"{a.iters or 'per model (' + ', '.join(f'{m} {iters(m)}' for m in models) + ')'}; "
               f"{a.threads} threads; median of {a.repeat} alternating runs per side")
    print(machine)
    print(f"{'':22}{'':14}{'inference s':>12}{'process s':>11}{'peak MiB':>10}")
    shown = ["ours"] + (["bf16"] if use_bf16 else []) + ["torch"] + list(runtimes)

    def note(model: str, key: str) -> str:
        return onnx_notes.get((model, key), onnx_notes.get(model, "?"))

    for model in models:
        sides = results[model]
        o = sides["ours"]
        for key in shown:
            s = sides[key]
            if key in runtimes and not s.wall:
                print(f"{'':22}{NAMES[key]:14}skipped ({note(model, key)})")
                continue
            print(f"{model if key == 'ours' else '':22}{NAMES[key]:14}{fmt(s.med('inf')):>12}"
                  f"{fmt(s.med('wall')):>11}{fmt(s.med('rss'), '.0f'):>10}")
        for key in shown[1:]:
            s = sides[key]
            if s.wall:
                print(f"{'':22}ratio {key}/ours: inference {s.med('inf') / o.med('inf'):.2f}x, "
                      f"process {s.med('wall') / o.med('wall'):.2f}x, memory {s.med('rss') / o.med('rss'):.2f}x")

    if a.scaling:
        # s / MP / iteration: flat across sizes when the cost is linear in pixels.
        print(f"\ngreat-infer seconds per megapixel per iteration (each model's iterations, inference time; "
              f"{h}x{w}: median above, other sizes one run each)\n")
        print("| model | " + " | ".join(f"{s[0]}x{s[1]}" for s in sizes) + " |")
        print("|---|" + "---:|" * len(sizes))
        for model in models:
            cells = [fmt(scaling[model][s] / (s[0] * s[1] / 1e6) / iters(model), ".3f") for s in sizes]
            print(f"| {model} | " + " | ".join(cells) + " |")

    # Ready for docs/performance.md.
    print(f"\n{machine}\n")
    head = ["model", "iters", "ours process s", "torch process s", "torch/ours", "ours inference s",
            "torch inference s", "ours fps", "torch fps", "ours MiB", "torch MiB"]
    if use_bf16:
        head += ["ours bf16 process s", "f32/bf16"]
    for key in runtimes:
        head += [f"{NAMES[key]} process s", f"{key}/ours"]
    print("| " + " | ".join(head) + " |")
    print("|---|" + "---:|" * (len(head) - 1))
    for model in models:
        o, t = results[model]["ours"], results[model]["torch"]
        # Frames per second of the inference alone (what a real-time user of raft-stereo-realtime sees
        # once the model is loaded).
        cells = [model, str(iters(model)), fmt(o.med("wall")), fmt(t.med("wall")),
                 fmt(t.med("wall") / o.med("wall")) + "x", fmt(o.med("inf")), fmt(t.med("inf")),
                 fmt(1 / o.med("inf")), fmt(1 / t.med("inf")), fmt(o.med("rss"), ".0f"), fmt(t.med("rss"), ".0f")]
        if use_bf16:
            b = results[model]["bf16"]
            cells += [fmt(b.med("wall")), fmt(o.med("wall") / b.med("wall")) + "x"]
        for key in runtimes:
            x = results[model][key]
            cells += ([fmt(x.med("wall")), fmt(x.med("wall") / o.med("wall")) + "x"] if x.wall
                      else [f"skipped ({note(model, key)})", "n/a"])
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
