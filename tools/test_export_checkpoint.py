"""Test of tools/export_checkpoint.py on a checkpoint saved the way the official scripts save
theirs: `torch.save(nn.DataParallel(model).state_dict(), path)`.

The model is a stand-in whose registered parameters and buffers reproduce the official
GREAT-IGEV key list (testdata/keys/great_igev.txt) exactly, including the `norm3` module that
each residual block with a downsample registers a second time as `downsample.1`. Its values
are synth-v1 (tools/synth_v1.py, seed 0) loaded with load_state_dict. The exporter runs as a
user runs it (a subprocess), and every key and every bit of its output is checked. Needs torch.

    python tools/test_export_checkpoint.py
"""
from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from safetensors.numpy import load_file

TOOLS = Path(__file__).resolve().parent
sys.path.insert(0, str(TOOLS))
from synth_v1 import read_key_list, synth_array  # noqa: E402

KEYS = TOOLS.parent / "testdata/keys/great_igev.txt"
BUFFERS = ("running_mean", "running_var", "num_batches_tracked")
DTYPES = {"float32": torch.float32, "int64": torch.int64}


class Node(nn.Module):
    """An empty module that children, parameters and buffers are registered into."""


def alias_of(path: str) -> str | None:
    """`X.downsample.1` -> `X.norm3` (the module registered twice upstream)."""
    parts = path.split(".")
    if len(parts) >= 2 and parts[-2:] == ["downsample", "1"]:
        return ".".join(parts[:-2] + ["norm3"])
    return None


def build_model(key_list) -> nn.Module:
    root = Node()
    modules = {"": root}
    for key, shape, dtype in key_list:
        *path, leaf = key.split(".")
        parent = root
        for depth in range(len(path)):
            sub = ".".join(path[: depth + 1])
            if sub not in modules:
                twin = alias_of(sub)
                child = modules[twin] if twin in modules else Node()
                parent.add_module(path[depth], child)
                modules[sub] = child
            parent = modules[sub]
        if leaf in parent._parameters or leaf in parent._buffers:
            continue  # already registered through the twin
        t = torch.zeros(shape, dtype=DTYPES[dtype])
        if leaf in BUFFERS:
            parent.register_buffer(leaf, t)
        else:
            parent.register_parameter(leaf, nn.Parameter(t))
    return root


def check(cond: bool, msg: str) -> None:
    if not cond:
        raise AssertionError(msg)


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def main() -> None:
    key_list = read_key_list(KEYS)
    keys = [k for k, _, _ in key_list]
    model = build_model(key_list)
    check(list(model.state_dict()) == keys, "stand-in model does not reproduce the key order")
    synth = {k: synth_array(k, s, 0) for k, s, _ in key_list}
    model.load_state_dict({k: torch.from_numpy(v) for k, v in synth.items()})
    # What the model holds: in a twin pair the later key in load order (downsample.1) wins.
    expected = {}
    for k in keys:
        src = k
        if ".norm3." in k:
            src = k.replace(".norm3.", ".downsample.1.")
        expected[k] = synth[src]
    sd = model.state_dict()
    for k in keys:
        check(same_bits(sd[k].numpy(), expected[k]), f"stand-in holds unexpected values for {k}")

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        pth = tmp / "great_igev.pth"
        torch.save(nn.DataParallel(model).state_dict(), pth)  # as the official scripts do

        def run(*args):
            subprocess.run([sys.executable, str(TOOLS / "export_checkpoint.py"), *map(str, args)],
                           check=True, capture_output=True, text=True)

        # 1. prefix kept
        out = tmp / "kept.safetensors"
        run(pth, out)
        got = load_file(str(out))
        check(sorted(got) == sorted("module." + k for k in keys), "exported key set differs")
        for k in keys:
            check(same_bits(got["module." + k], expected[k]), f"bits differ for module.{k}")
        # 2. prefix stripped
        out2 = tmp / "stripped.safetensors"
        run(pth, out2, "--strip-module")
        got2 = load_file(str(out2))
        check(sorted(got2) == sorted(keys), "stripped key set differs")
        for k in keys:
            check(same_bits(got2[k], expected[k]), f"bits differ for {k}")
        # 3. a wrapper dict, as training scripts often save
        wrapped = tmp / "wrapped.pth"
        torch.save({"epoch": 3, "state_dict": nn.DataParallel(model).state_dict()}, wrapped)
        out3 = tmp / "wrapped.safetensors"
        run(wrapped, out3)
        got3 = load_file(str(out3))
        check(sorted(got3) == sorted(got), "wrapped export: key set differs")
        check(all(same_bits(got3[k], got[k]) for k in got), "wrapped export: bits differ")
        # 4. a file that is not a checkpoint fails with a message and writes nothing
        junk = tmp / "junk.pth"
        junk.write_bytes(b"not a checkpoint")
        r = subprocess.run([sys.executable, str(TOOLS / "export_checkpoint.py"), str(junk),
                            str(tmp / "junk.safetensors")], capture_output=True, text=True)
        check(r.returncode != 0, "exporting junk succeeded")
        check(not (tmp / "junk.safetensors").exists(), "junk export left a file")

    n = sum(v.size for k, v in synth.items() if not k.endswith("num_batches_tracked"))
    print(f"ok: {len(keys)} keys, {n:,} values exported bit-exactly (prefix kept and stripped)")


if __name__ == "__main__":
    main()
