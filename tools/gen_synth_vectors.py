"""Writes testdata/synth/synth_v1_vectors.safetensors: synth-v1 tensors computed by the Python
twin (tools/synth_v1.py) for a handful of keys of every kind and three seeds, which the Rust
test crates/great-weights/tests/synth_vectors.rs compares bit for bit.

Each tensor is stored under `s<seed>/<key>`; the seed is also in the metadata. numpy and
safetensors are the only requirements (no torch).

    python tools/gen_synth_vectors.py [--out testdata/synth/synth_v1_vectors.safetensors]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from safetensors.numpy import save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from synth_v1 import synth_array  # noqa: E402

SEEDS = [0, 7, (1 << 63) + 5]

# (key, shape): one of each rule branch, real names from the GREAT-IGEV key list where it
# has them.
KEYS = [
    ("cnet.conv1.weight", (24, 3, 3, 3)),  # conv weight, rank 4
    ("cnet.conv1.bias", (64,)),  # bias
    ("cnet.norm1.weight", (64,)),  # BN weight (rank 1 .weight)
    ("cnet.norm1.bias", (64,)),  # BN bias
    ("cnet.norm1.running_mean", (64,)),
    ("cnet.norm1.running_var", (64,)),
    ("cnet.norm1.num_batches_tracked", ()),  # int64 zeros
    ("blocks.0.attn.qkv.weight", (48, 16)),  # rank-2 Linear
    ("volume.conv.weight", (8, 4, 3, 3, 3)),  # conv3d, rank 5
    ("scalar.gain", ()),  # rank 0, not .weight
    ("ünï.weight", (5,)),  # non-ASCII key: fnv1a64 of UTF-8 bytes
]

# Outlook attention's to_attn weight, as named in GREAT-IGEV: [2401, 8, 1, 1].
OUTLOOK = (
    "excitive_attention_volume.global_context_refiner.feature_encoder_4.outlook_self_attn.to_attn.weight",
    (2401, 8, 1, 1),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    root = Path(__file__).resolve().parent.parent
    ap.add_argument("--out", default=str(root / "testdata/synth/synth_v1_vectors.safetensors"))
    a = ap.parse_args()
    tensors = {}
    index = []
    for seed in SEEDS:
        # The outlook to_attn weight is large (77 KB); two seeds keep the file < 200 KB.
        big = [OUTLOOK] if seed != SEEDS[1] else []
        for key, shape in KEYS + big:
            name = f"s{seed}/{key}"
            tensors[name] = np.ascontiguousarray(synth_array(key, shape, seed))
            index.append([name, key, seed])
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(out), metadata={"index": json.dumps(index), "rule": "synth-v1"})
    print(f"wrote {out} ({out.stat().st_size} bytes, {len(tensors)} tensors)")


if __name__ == "__main__":
    main()
