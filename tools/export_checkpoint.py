"""Convert an official GREAT-Stereo PyTorch checkpoint (.pth) to safetensors, once.

great-infer reads safetensors only (no pickle, no torch). This script loads the checkpoint on
the CPU, takes every parameter and buffer of its state dict (unwrapping a {"state_dict": ...}
or {"model": ...} wrapper if there is one), makes each tensor contiguous and unshared (the
official models register some modules twice, e.g. `norm3` / `downsample.1`, so their state
dicts hold the same storage under two names, which safetensors refuses), and writes them under
the same keys. Keys keep their `module.` prefix (from nn.DataParallel) unless
--strip-module is given; great-infer strips it on load either way. Dtypes are kept
(float32, or float16/bfloat16 which great-infer converts) unless --float32 is given.

    python tools/export_checkpoint.py great_igev.pth great_igev.safetensors
    python tools/export_checkpoint.py great_igev.pth out.safetensors --strip-module

Requires torch and safetensors. The output is written to a temporary name and renamed, so a
failed run leaves no half-written file.
"""
from __future__ import annotations

import argparse
import os
import pickle
import sys
from pathlib import Path

import torch

WRAPPERS = ("state_dict", "model", "model_state_dict", "net", "module")


def load_checkpoint(path: str, trust: bool = False):
    """torch.load on the CPU, with weights_only=True unless `trust` (a pickle can run code)."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if not trust:
            raise SystemExit(
                f"error: {path} holds objects that torch.load(weights_only=True) refuses "
                f"({e}).\nIf you trust the file, rerun with --trust to unpickle it fully."
            )
        return torch.load(path, map_location="cpu", weights_only=False)


def find_state_dict(obj, where: str = "checkpoint") -> dict:
    """The dict of tensors inside a loaded checkpoint (a state dict, a wrapper dict that
    holds one under a known name, or a whole nn.Module)."""
    if isinstance(obj, torch.nn.Module):
        return obj.state_dict()
    if not isinstance(obj, dict):
        raise SystemExit(f"error: {where} is a {type(obj).__name__}, not a state dict")
    if obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return obj
    for name in WRAPPERS:
        if name in obj and isinstance(obj[name], (dict, torch.nn.Module)):
            return find_state_dict(obj[name], f"{where}[{name!r}]")
    tensors = {k: v for k, v in obj.items() if isinstance(v, torch.Tensor)}
    if not tensors:
        raise SystemExit(f"error: no tensors found in {where} (keys: {list(obj)[:10]})")
    skipped = [k for k in obj if k not in tensors]
    print(f"warning: skipping {len(skipped)} non-tensor entries: {skipped[:10]}", file=sys.stderr)
    return tensors


def export(state: dict, out: str, strip_module: bool = False, float32: bool = False,
           source: str = "") -> dict:
    """Writes `state` (key -> tensor) as safetensors at `out`; returns what was written."""
    from safetensors.torch import save_file

    keys = list(state)
    prefixed = [k.startswith("module.") for k in keys]
    if strip_module and not all(prefixed):
        if any(prefixed):
            raise SystemExit("error: only some keys start with `module.`; refusing to strip")
        strip_module = False  # nothing to strip
    tensors = {}
    for k in keys:
        t = state[k].detach().cpu()
        if float32 and t.is_floating_point():
            t = t.to(torch.float32)
        name = k[len("module."):] if strip_module else k
        if name in tensors:
            raise SystemExit(f"error: two keys map to `{name}`")
        # clone: no two entries may share storage in a safetensors file
        tensors[name] = t.clone().contiguous()
    out_path = Path(out)
    tmp = out_path.with_name(f".{out_path.name}.{os.getpid()}.tmp")
    meta = {"format": "pt", "exporter": "great-infer tools/export_checkpoint.py"}
    if source:
        meta["source"] = Path(source).name
    try:
        save_file(tensors, str(tmp), metadata=meta)
        os.replace(tmp, out_path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return tensors


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Convert a GREAT-Stereo .pth checkpoint to safetensors.")
    ap.add_argument("checkpoint", help="the official .pth file")
    ap.add_argument("out", help="the .safetensors file to write")
    ap.add_argument("--strip-module", action="store_true",
                    help="remove the `module.` prefix (great-infer strips it anyway)")
    ap.add_argument("--float32", action="store_true", help="convert float tensors to float32")
    ap.add_argument("--trust", action="store_true",
                    help="allow a full unpickle when weights_only=True refuses the file")
    a = ap.parse_args(argv)
    state = find_state_dict(load_checkpoint(a.checkpoint, a.trust))
    tensors = export(state, a.out, a.strip_module, a.float32, a.checkpoint)
    n_params = sum(t.numel() for t in tensors.values() if t.is_floating_point())
    dtypes = sorted({str(t.dtype).replace("torch.", "") for t in tensors.values()})
    print(f"wrote {a.out}: {len(tensors)} tensors, {n_params:,} float values, dtypes {dtypes}")


if __name__ == "__main__":
    main()
