"""synth-v1: deterministic synthetic weights that any language reproduces bit for bit.

The rule (../shared/reference/README.md, "Synthetic weights: rule synth-v1"): for key K
(without any `module.` prefix), shape S and global seed G, element i of the row-major
tensor is a splitmix64 finaliser of fnv1a64(K) ^ G advanced by (i + 1) golden-ratio steps,
mapped to [-1, 1) with 24 bits, then scaled by a per-kind offset/amplitude in float64 and
rounded once to float32. The Rust twin lives in crates/great-weights/src/synth.rs.

Only numpy is needed; torch is optional (for state dicts).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

FNV_OFFSET = 0xCBF29CE484222325
FNV_PRIME = 0x100000001B3
GOLDEN = 0x9E3779B97F4A7C15
M64 = (1 << 64) - 1


def fnv1a64(text: str) -> int:
    h = FNV_OFFSET
    for b in text.encode("utf-8"):
        h ^= b
        h = (h * FNV_PRIME) & M64
    return h


def offset_amp(key: str, shape: tuple[int, ...]) -> tuple[float, float]:
    if key.endswith("running_var"):
        return 1.0, 0.5
    if key.endswith("running_mean"):
        return 0.0, 0.1
    if len(shape) >= 2:
        return 0.0, math.sqrt(3.0 / math.prod(shape[1:]))
    if key.endswith(".weight"):
        return 1.0, 0.2
    return 0.0, 0.1


def synth_array(key: str, shape: tuple[int, ...], seed: int = 0) -> np.ndarray:
    """The synth-v1 tensor for `key` as a numpy array (float32, or int64 zeros for
    num_batches_tracked)."""
    shape = tuple(int(s) for s in shape)
    if key.endswith("num_batches_tracked"):
        return np.zeros(shape, dtype=np.int64)
    n = math.prod(shape)
    s0 = np.uint64(fnv1a64(key) ^ (seed & M64))
    with np.errstate(over="ignore"):
        i = np.arange(1, n + 1, dtype=np.uint64)
        z = s0 + i * np.uint64(GOLDEN)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    u = 2.0 * (z >> np.uint64(40)).astype(np.float64) / float(1 << 24) - 1.0
    off, amp = offset_amp(key, shape)
    return (off + amp * u).astype(np.float32).reshape(shape)


def read_key_list(path: str | Path) -> list[tuple[str, tuple[int, ...], str]]:
    """Parses a `key<TAB>[shape]<TAB>dtype` list (../shared/reference/keys/*.txt)."""
    out = []
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        key, shape, dtype = line.split("\t")
        dims = tuple(int(d) for d in shape.strip("[]").split(",") if d.strip())
        out.append((key, dims, dtype))
    return out


def synth_state_dict(key_list: str | Path, seed: int = 0, prefix: str = ""):
    """A torch state dict of synth-v1 tensors for every key in `key_list`."""
    import torch

    return {
        prefix + key: torch.from_numpy(synth_array(key, shape, seed))
        for key, shape, _ in read_key_list(key_list)
    }


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="Write synth-v1 weights for a key list as safetensors.")
    ap.add_argument("keys")
    ap.add_argument("out")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--prefix", default="")
    a = ap.parse_args()
    from safetensors.numpy import save_file

    save_file(
        {a.prefix + k: synth_array(k, s, a.seed) for k, s, _ in read_key_list(a.keys)},
        a.out,
    )
