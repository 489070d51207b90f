"""`make bench`: great-infer and our torch reference on the same 384x1248 pair, 32
iterations, 2 threads, for each of GREAT-IGEV, GREAT-RAFT and GREAT-Selective (ours, then
torch, model by model, in this run); prints both times, the ratios and both peak memories
(ru_maxrss of each child process, so both are measured the same way).

Each side also reports its own inference time (model build and image I/O excluded):
great-infer through --timings, tools/bench_torch.py on its last line.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run(cmd: list[str], env: dict[str, str]) -> tuple[float, float, str]:
    """Wall seconds, peak RSS in MiB and combined output of one child process."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    out = p.stdout.read().decode()
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{out}")
    return wall, ru.ru_maxrss / 1024.0, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--left", default="testdata/bench/left.png")
    ap.add_argument("--right", default="testdata/bench/right.png")
    ap.add_argument("--iters", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--torch-runs", type=int, default=1)
    ap.add_argument("--models", default="great-igev,great-raft,great-selective",
                    help="comma-separated great-infer model names (default: all three)")
    a = ap.parse_args()
    env = dict(os.environ, OMP_NUM_THREADS=str(a.threads), RAYON_NUM_THREADS=str(a.threads))
    out_dir = Path(os.environ.get("TMPDIR", "/tmp"))
    rows = []
    for model in a.models.split(","):
        ours_cmd = [
            str(ROOT / "target/release/great-infer"), "--threads", str(a.threads), "--weights", "synth:0",
            "--model", model, "--iters", str(a.iters), "--timings", a.left, a.right,
            "-o", str(out_dir / "great_bench_disp.pfm"),
        ]
        torch_cmd = [
            sys.executable, "tools/bench_torch.py", "--model", model.replace("-", "_"), "--left", a.left,
            "--right", a.right, "--iters", str(a.iters), "--threads", str(a.threads), "--warmup", "0",
            "--runs", str(a.torch_runs),
        ]
        o_wall, o_rss, o_out = run(ours_cmd, env)
        m = re.search(r"total\s+([0-9.]+) s", o_out)
        o_inf = float(m.group(1)) if m else float("nan")
        t_wall, t_rss, t_out = run(torch_cmd, env)
        m = re.search(r"torch_ref seconds=([0-9.]+)", t_out)
        t_inf = float(m.group(1)) if m else float("nan")
        print(f"== {model}\n{o_out.strip()}", flush=True)
        rows.append((model, o_inf, o_wall, o_rss, t_inf, t_wall, t_rss))
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    load = open("/proc/loadavg").read().split()[:3]
    print(f"machine: {cpu}, {os.cpu_count()} cores, load average {' '.join(load)} at the end; "
          f"pair {a.left} {a.right}; {a.iters} iterations; {a.threads} threads")
    print(f"{'':16}{'':14}{'inference s':>12}{'process s':>11}{'peak MiB':>10}")
    for model, o_inf, o_wall, o_rss, t_inf, t_wall, t_rss in rows:
        print(f"{model:16}{'great-infer':14}{o_inf:12.2f}{o_wall:11.2f}{o_rss:10.0f}")
        print(f"{'':16}{'torch ref':14}{t_inf:12.2f}{t_wall:11.2f}{t_rss:10.0f}")
        print(f"{'':16}ratio torch/ours: inference {t_inf / o_inf:.2f}x, process {t_wall / o_wall:.2f}x, "
              f"memory {t_rss / o_rss:.2f}x")


if __name__ == "__main__":
    main()
