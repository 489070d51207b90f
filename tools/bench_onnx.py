"""Times our torch reference (tools/great_ref) exported to ONNX, under ONNX Runtime on the CPU
(`make bench`, through tools/bench_compare.py). Two steps, so that the timed process holds ONNX
Runtime only and its peak RSS compares with great-infer's and bench_torch.py's:

  bench_onnx.py export --model great_raft --size 384x1248 --iters 32 --out M.onnx [--opset 17]
  bench_onnx.py run --onnx M.onnx [--left L --right R] [--threads 2] [--warmup 0] [--runs 1]
                    [--runtime ort|openvino-f32|openvino-bf16]
  bench_onnx.py both --model great_raft [--size HxW] [--iters N] [--threads T] ...

`export` builds the float32 reference with synth-v1 weights (seed 0), wraps it with the
evaluator's /32 padding and crop (as great_ref.run_pair does) and exports it with
torch.onnx.export at a FIXED input shape and a FIXED iteration count: the GRU loop is traced,
so it is unrolled into the graph. It then runs the file once under ONNX Runtime on the export
inputs and refuses it (exit 1) unless it matches eager torch. `run` imports no torch: it loads
the pair with PIL, makes an InferenceSession on CPUExecutionProvider (intra_op_num_threads =
--threads, inter_op_num_threads = 1, sequential) and times session.run. `both` exports into a
temp dir and times it in a child process. Last line of `run` (and `both`) is machine-readable,
like bench_torch.py's:

  onnx_ref seconds=<median of runs> min_seconds=<fastest> session_seconds=<session creation>
           peak_rss_mib=<getrusage maxrss> iters=32 threads=2 size=384x1248 model=great_raft opset=17 ort=<version>

Exporters (--exporter): `torchscript` (default, needs `onnx`) or `dynamo` (torch.export-based,
needs `onnxscript` too). State with torch 2.15 / onnxruntime 1.32: GREAT-RAFT exports with
torchscript at opset 17; GREAT-IGEV and GREAT-Selective do not (F.fold -> Col2Im needs opset
18, and the tracer records the shift sizes the window attention derives from x.shape as tensors,
which the export of torch.roll refuses), so bench_compare.py reports them as skipped. See
tools/README.md.

--runtime openvino-f32 / openvino-bf16 time the same file under OpenVINO's CPU plugin instead
(compile_model with INFERENCE_NUM_THREADS = --threads, one stream, latency hint, and
INFERENCE_PRECISION_HINT f32 or bf16; bf16 is refused where OpenVINO does not run it).

Requirements: torch for `export`; onnx, onnxruntime, numpy, pillow for `run`
(`/opt/torchenv/bin/pip install onnxruntime onnx`).
"""
from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

TOOLS = Path(__file__).resolve().parent
REPO = TOOLS.parent
# Largest |ORT - torch| / max |torch| accepted at export (float32, the same graph: ~1e-6 expected).
VERIFY_TOL = 1e-3


def parse_size(s: str) -> tuple[int, int]:
    h, w = s.lower().split("x")
    return int(h), int(w)


def load_rgb(path: Path) -> np.ndarray:
    """uint8 RGB file -> float32 [1, 3, H, W] holding 0..255 (great_ref.load_image without torch)."""
    a = np.asarray(Image.open(path).convert("RGB"), dtype=np.float32)
    return np.ascontiguousarray(a.transpose(2, 0, 1)[None])


def session(path: Path, threads: int):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def export(model_name: str, size: tuple[int, int], iters: int, out: Path, opset: int, exporter: str,
           threads: int) -> str:
    """Writes and checks the ONNX file; returns a summary. Raises on failure (the caller reports it)."""
    import onnx
    import torch

    sys.path.insert(0, str(TOOLS))
    from great_ref import InputPadder, build_model, load_synth

    class Wrapped(torch.nn.Module):
        """left, right [1, 3, H, W] (0..255) -> disparity [1, 1, H, W]: what run_pair computes."""

        def __init__(self, m: torch.nn.Module):
            super().__init__()
            self.m = m

        def forward(self, left, right):
            padder = InputPadder(left.shape, divis_by=32)  # static shapes: the pad is a constant
            lp, rp = padder.pad(left, right)
            _, up = self.m(lp, rp, iters=iters)
            return padder.unpad(up)

    torch.set_num_threads(threads)
    model = Wrapped(load_synth(build_model(model_name, dtype=torch.float32), seed=0).requires_grad_(False)).eval()
    h, w = size
    # The traced graph does not depend on the pixel values (the only loop is the fixed GRU loop),
    # so random 0..255 images will do; they also serve for the check below.
    g = torch.Generator().manual_seed(0)
    args = tuple(torch.rand(1, 3, h, w, generator=g) * 255 for _ in range(2))
    with torch.no_grad():
        extra = {"external_data": False} if exporter == "dynamo" else {}
        torch.onnx.export(model, args, str(out), input_names=["left", "right"], output_names=["disp"],
                          opset_version=opset, dynamo=exporter == "dynamo", **extra)
        want = model(*args).numpy()
    # Record what the file computes, so `run` reports it without being told.
    m = onnx.load(str(out))
    onnx.helper.set_model_props(m, {"model": model_name, "iters": str(iters), "size": f"{h}x{w}",
                                    "opset": str(opset), "exporter": exporter})
    onnx.save(m, str(out))
    # A file that runs but computes something else would make its timing meaningless.
    (got,) = session(out, threads).run(["disp"], {"left": args[0].numpy(), "right": args[1].numpy()})
    rel = float(np.abs(got - want).max() / max(np.abs(want).max(), 1e-30))
    if not rel <= VERIFY_TOL:
        raise RuntimeError(f"ONNX Runtime output differs from torch: max |diff| / max |ref| = {rel:.2e}")
    return f"exporter={exporter} opset={opset} max_rel_diff={rel:.1e}"


def openvino_model(onnx_path: Path, threads: int, precision: str):
    """The ONNX file compiled by OpenVINO for the CPU: `threads` inference threads, latency mode
    (one stream), and INFERENCE_PRECISION_HINT f32 or bf16 (bf16 only where the CPU has
    AVX512_BF16 or AMX; OpenVINO keeps f32 elsewhere, so the caller checks). Returns
    (run(feeds) -> disp, metadata dict, the precision OpenVINO reports)."""
    import onnx
    import openvino as ov

    meta = {p.key: p.value for p in onnx.load(str(onnx_path), load_external_data=False).metadata_props}
    core = ov.Core()
    compiled = core.compile_model(str(onnx_path), "CPU", {
        "INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
        "INFERENCE_PRECISION_HINT": precision,
    })
    got = str(compiled.get_property("INFERENCE_PRECISION_HINT"))
    request = compiled.create_infer_request()

    def infer(feeds):
        return request.infer(feeds)[compiled.output(0)]

    return infer, meta, got


def run(onnx_path: Path, left: Path, right: Path, threads: int, warmup: int, runs: int,
        runtime: str = "ort") -> str:
    t0 = time.perf_counter()
    feeds = {"left": load_rgb(left), "right": load_rgb(right)}
    if runtime == "ort":
        import onnxruntime as ort

        sess = session(onnx_path, threads)
        meta = sess.get_modelmeta().custom_metadata_map
        want = [i.shape for i in sess.get_inputs()]
        if any(list(f.shape) != list(s) for f, s in zip(feeds.values(), want)):
            sys.exit(f"the ONNX model has fixed input shapes {want}; the pair is {list(feeds['left'].shape)}")

        def infer(f):
            return sess.run(["disp"], f)[0]

        tag = f"ort={ort.__version__}"
    else:
        import openvino as ov

        precision = runtime.removeprefix("openvino-")
        infer, meta, got = openvino_model(onnx_path, threads, precision)
        # OpenVINO reports the type it settled on (e.g. <Type: 'bfloat16'>).
        if {"f32": "float32", "bf16": "bfloat16"}[precision] not in got:
            sys.exit(f"OpenVINO runs {got}, not {precision}, on this CPU")
        tag = f"openvino={ov.__version__} precision={precision}"
    session_s = time.perf_counter() - t0
    times = []
    for i in range(warmup + runs):
        t0 = time.perf_counter()
        disp = infer(feeds)
        dt = time.perf_counter() - t0
        kind = "warm-up" if i < warmup else "run"
        print(f"{kind} {i + 1}: {dt:.2f} s (disp mean {float(disp.mean()):.3f})", flush=True)
        if i >= warmup:
            times.append(dt)
    rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    h, w = feeds["left"].shape[-2:]
    return (f"onnx_ref seconds={statistics.median(times):.2f} min_seconds={min(times):.2f} "
            f"session_seconds={session_s:.2f} peak_rss_mib={rss_mib:.0f} iters={meta.get('iters', '?')} "
            f"threads={threads} size={h}x{w} model={meta.get('model', '?')} opset={meta.get('opset', '?')} "
            f"{tag}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    pe = sub.add_parser("export", help="export one model to ONNX and check it against torch")
    pr = sub.add_parser("run", help="time an exported model under ONNX Runtime (no torch imported)")
    pb = sub.add_parser("both", help="export into a temp dir, then time it in a child process")
    for p in (pe, pb):
        p.add_argument("--model", default="great_igev", help="great_igev, great_raft or great_selective")
        p.add_argument("--iters", type=int, default=32)
        p.add_argument("--opset", type=int, default=17)
        p.add_argument("--exporter", choices=("torchscript", "dynamo"), default="torchscript")
    pe.add_argument("--size", type=parse_size, default=(384, 1248), help="HxW of the fixed input shape")
    pe.add_argument("--out", type=Path, required=True)
    pe.add_argument("--threads", type=int, default=2)
    pr.add_argument("--onnx", type=Path, required=True)
    pr.add_argument("--runtime", choices=("ort", "openvino-f32", "openvino-bf16"), default="ort",
                    help="ONNX Runtime (CPU provider) or OpenVINO's CPU plugin at an inference precision")
    for p in (pr, pb):
        p.add_argument("--left", type=Path, default=REPO / "testdata/bench/left.png")
        p.add_argument("--right", type=Path, default=REPO / "testdata/bench/right.png")
        p.add_argument("--threads", type=int, default=2)
        p.add_argument("--warmup", type=int, default=0)
        p.add_argument("--runs", type=int, default=1)
    pb.add_argument("--size", type=parse_size, help="HxW: resize the pair to it (PIL bicubic) first")
    a = ap.parse_args()
    if hasattr(a, "model"):
        a.model = a.model.replace("-", "_")

    if a.cmd == "export":
        t0 = time.perf_counter()
        summary = export(a.model, a.size, a.iters, a.out, a.opset, a.exporter, a.threads)
        print(f"onnx_export seconds={time.perf_counter() - t0:.1f} {summary} bytes={a.out.stat().st_size} "
              f"model={a.model} size={a.size[0]}x{a.size[1]} iters={a.iters}")
    elif a.cmd == "run":
        print(run(a.onnx, a.left, a.right, a.threads, a.warmup, a.runs, a.runtime))
    else:
        with tempfile.TemporaryDirectory(prefix="great-onnx-") as d:
            tmp = Path(d)
            left, right = a.left, a.right
            if a.size is not None:
                h, w = a.size
                left, right = tmp / "left.png", tmp / "right.png"
                for src, dst in ((a.left, left), (a.right, right)):
                    Image.open(src).convert("RGB").resize((w, h), Image.BICUBIC).save(dst)
            h, w = load_rgb(left).shape[-2:]
            onnx_path = tmp / "model.onnx"
            me = [sys.executable, __file__]
            subprocess.run(me + ["export", "--model", a.model, "--size", f"{h}x{w}", "--iters", str(a.iters),
                                 "--opset", str(a.opset), "--exporter", a.exporter, "--threads", str(a.threads),
                                 "--out", str(onnx_path)], check=True)
            # A child of its own, so the export's memory is not in the timed process's peak RSS.
            subprocess.run(me + ["run", "--onnx", str(onnx_path), "--left", str(left), "--right", str(right),
                                 "--threads", str(a.threads), "--warmup", str(a.warmup), "--runs", str(a.runs)],
                           check=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
