"""Write the small PyTorch .pth fixtures of testdata/pth/ (read by
crates/great-weights/tests/pth.rs and the fuzz seeds of crates/great-fuzz).

Every fixture is written by torch.save itself (torch >= 1.6 zip format), or, for the files that
must be refused, by torch.save of a hostile object, by Python's pickle with a persistent_id hook
(the way torch.save pickles, so the archive is real but its tensors say what a test needs), or
by re-packing a torch.save archive with zipfile (truncated, missing or short entries,
compression). Nothing here loads a fixture with a full unpickle.

    /opt/torchenv/bin/python tools/gen_pth_fixtures.py

Valid fixtures get their expected tensors in testdata/pth/expected.safetensors, as
`<fixture>/<key>` with torch's own dtype and the values of
`torch.load(f, weights_only=True)[key].contiguous()`; testdata/pth/README.md lists what each
file holds and, for the refused ones, the error the reader must give. Reruns are
byte-identical. Needs torch, numpy and safetensors.
"""
from __future__ import annotations

import collections
import io
import os
import pickle
import struct
import zipfile
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from safetensors.torch import save_file

OUT = Path(__file__).resolve().parent.parent / "testdata" / "pth"
EXPECTED: dict[str, torch.Tensor] = {}


def save(name: str, obj, expect=None, **kw) -> Path:
    """torch.save `obj` to OUT/name (archive folder = the file stem, as torch names it)."""
    path = OUT / name
    torch.save(obj, path, **kw)
    if expect is not None:
        for k, v in expect.items():
            EXPECTED[f"{Path(name).stem}/{k}"] = v.detach().clone().contiguous()
    return path


# ---------------------------------------------------------------------------------------
# valid files


def dtypes() -> None:
    """Every dtype the reader converts, with values that tell a wrong conversion apart."""
    f32 = torch.tensor([0.0, -0.0, 1.5, -2.25, 3.4028235e38, 1e-45, 1.1754942e-38, 0.1], dtype=torch.float32)
    f16 = torch.tensor([0.0, -0.0, 1.0, -65504.0, 6e-8, 6.1e-5, 0.333, 2.0], dtype=torch.float16)
    bf16 = torch.tensor([1.0, -3.0e38, 1e-38, 0.1, -0.0, 7.0], dtype=torch.bfloat16)
    f64 = torch.tensor([[0.1, -1e300], [1e-300, 3.0]], dtype=torch.float64).clamp(-3e38, 3e38)
    sd = collections.OrderedDict(
        [
            ("layer.f32", f32.reshape(2, 4)),
            ("layer.f16", f16),
            ("layer.bf16", bf16.reshape(3, 2)),
            ("layer.f64", f64),
            ("bn.num_batches_tracked", torch.tensor(123456789012, dtype=torch.int64)),
            ("bn.int32_count.num_batches_tracked", torch.tensor([7, -8], dtype=torch.int32)),
            ("scalar", torch.tensor(2.5)),
            ("empty", torch.zeros(0, 3)),
        ]
    )
    save("dtypes.pth", sd, sd)
    # The same with pickle protocol 4 (SHORT_BINUNICODE, MEMOIZE, FRAME, ...).
    save("protocol4.pth", sd, sd, pickle_protocol=4)


def views() -> None:
    """Non-contiguous and offset views, and several views of one storage."""
    base = torch.arange(60, dtype=torch.float32).reshape(3, 4, 5)
    sd = collections.OrderedDict(
        [
            ("t.transposed", base[0].t()),  # stride (1, 5)
            ("t.permuted", base.permute(2, 0, 1)),  # stride (1, 20, 5)
            ("t.row", base[1, 2]),  # offset 30
            ("t.column", base[2, :, 3]),  # offset 43, stride 5
            ("t.strided", base[:, ::2, 1::2]),  # stride (20, 10, 2), offset 1
            ("t.channels_last", torch.arange(24.0).reshape(1, 2, 3, 4).contiguous(memory_format=torch.channels_last)),
            ("t.whole", base),
            ("h.offset_half", torch.arange(10, dtype=torch.float16)[3:7]),
        ]
    )
    save("views.pth", sd, sd)


class Block(nn.Module):
    """A residual block as upstream writes it: `norm3` registered a second time inside
    `downsample`, so the state dict holds `norm3.*` and `downsample.1.*` on one storage."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1)
        self.norm1 = nn.BatchNorm2d(cout)
        self.norm3 = nn.BatchNorm2d(cout)
        self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1), self.norm3)


class Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.layer1 = nn.Sequential(Block(2, 3))
        self.head = nn.Linear(3, 2)


def shared_dataparallel() -> dict:
    """The official layout: nn.DataParallel(model).state_dict(), `module.` on every key."""
    torch.manual_seed(0)
    net = Net()
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn_like(p))
        for m in net.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.copy_(torch.randn_like(m.running_mean))
                m.running_var.copy_(torch.rand_like(m.running_var) + 0.5)
                m.num_batches_tracked.fill_(17)
    sd = nn.DataParallel(net).state_dict()
    a, b = sd["module.layer1.0.norm3.weight"], sd["module.layer1.0.downsample.1.weight"]
    assert a.untyped_storage().data_ptr() == b.untyped_storage().data_ptr(), "twins must share"
    save("shared_dataparallel.pth", sd, sd)
    return sd


def wrappers(sd: dict) -> None:
    """Each wrapper name of tools/export_checkpoint.py, next to training state."""
    torch.manual_seed(1)
    net = Net()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    net.head(torch.randn(4, 3)).sum().backward()
    opt.step()
    small = collections.OrderedDict((k, v) for k, v in sd.items() if "layer1.0.conv1" in k)
    for name in ("state_dict", "model", "model_state_dict", "net", "module"):
        obj = {"epoch": 7, name: small, "optimizer": opt.state_dict(), "lr": 1e-3, "note": "x", "flags": [True, None]}
        save(f"wrap_{name}.pth", obj, small)
    save("wrap_nested.pth", {"model": {"state_dict": small, "step": 3}}, small)
    # A plain dict with a few non-tensor entries beside the tensors (skipped, with a note).
    mixed = dict(small)
    mixed["epoch"] = 3
    save("mixed_entries.pth", mixed, small)


def big_endian() -> None:
    """torch.save writes native order; a big-endian machine writes `byteorder` = big and
    byte-swapped storages. Made with the torch-layout pickler below (no big-endian machine
    here): the same tensors as `sd`, stored big-endian, one of them transposed."""
    f32 = torch.tensor([[1.0, -2.5], [3.25, 1e-3]])
    f16 = torch.tensor([1.5, -0.25, 65504.0], dtype=torch.float16)
    f64 = torch.tensor([0.1, -7.0], dtype=torch.float64)
    six = torch.arange(6.0)
    obj = collections.OrderedDict(
        [
            ("w.f32", FakeTensor(FakeStorage("FloatStorage", "0", 4), 0, (2, 2), (2, 1))),
            ("w.f16", FakeTensor(FakeStorage("HalfStorage", "1", 3), 0, (3,), (1,))),
            ("w.f64", FakeTensor(FakeStorage("DoubleStorage", "2", 2), 0, (2,), (1,))),
            ("w.t", FakeTensor(FakeStorage("FloatStorage", "3", 6), 0, (3, 2), (1, 3))),
        ]
    )
    be = lambda t: t.numpy().astype(t.numpy().dtype.newbyteorder(">")).tobytes()
    crafted("big_endian.pth", obj, {"0": be(f32), "1": be(f16), "2": be(f64), "3": be(six)}, b"big")
    for k, v in [("w.f32", f32), ("w.f16", f16), ("w.f64", f64), ("w.t", six.reshape(2, 3).t())]:
        EXPECTED[f"big_endian/{k}"] = v.contiguous()


def fixed_info(name: str, compress=zipfile.ZIP_STORED) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
    info.compress_type = compress
    return info


# ---------------------------------------------------------------------------------------
# files that must be refused


class System:
    """A pickle that calls os.system when fully unpickled."""

    def __reduce__(self):
        return (os.system, ("echo great-infer-must-never-run-this > /tmp/great_pth_pwned",))


def hostile() -> None:
    t = torch.ones(2)
    save("os_system.pth", {"w": t, "payload": System()})
    # A whole nn.Module instead of its state dict: its class is outside the allow-list.
    save("whole_module.pth", nn.Linear(2, 1))
    # A numpy scalar in a wrapper (common in training scripts): not on the allow-list either.
    save("numpy_scalar.pth", {"state_dict": {"w": t}, "best": np.float64(0.5)})
    # The legacy (pre-1.6) format.
    save("legacy.pth", {"w": t}, _use_new_zipfile_serialization=False)


def repack(src: Path, dst: str, edit) -> None:
    """Re-pack a torch.save archive entry by entry; edit(name, data) -> data or None (drop)."""
    with zipfile.ZipFile(src) as zin:
        entries = [(i.filename, zin.read(i.filename)) for i in zin.infolist()]
    old = src.stem
    new = Path(dst).stem
    with zipfile.ZipFile(OUT / dst, "w") as zout:
        for name, data in entries:
            name = name.replace(f"{old}/", f"{new}/", 1)
            r = edit(name, data)
            if r is None:
                continue
            data, compress = r if isinstance(r, tuple) else (r, zipfile.ZIP_STORED)
            zout.writestr(fixed_info(name, compress), data)


def broken_archives() -> None:
    sd = collections.OrderedDict([("a.weight", torch.arange(6.0).reshape(2, 3)), ("a.bias", torch.ones(2))])
    src = save("_base.pth", sd)
    raw = src.read_bytes()
    (OUT / "truncated.pth").write_bytes(raw[: len(raw) // 2])
    repack(src, "missing_storage.pth", lambda n, d: None if n.endswith("/data/1") else d)
    repack(src, "short_storage.pth", lambda n, d: d[:-4] if n.endswith("/data/0") else d)
    repack(src, "deflated.pth", lambda n, d: (d, zipfile.ZIP_DEFLATED))
    src.unlink()


class FakeStorage:
    def __init__(self, cls: str, key: str, numel: int):
        self.cls, self.key, self.numel = cls, key, numel


class FakeTensor:
    """Pickles as torch does: _rebuild_tensor_v2(storage, offset, size, stride, False, {})."""

    def __init__(self, storage: FakeStorage, offset: int, size, stride):
        self.args = (storage, offset, tuple(size), tuple(stride), False, collections.OrderedDict())

    def __reduce__(self):
        return (torch._utils._rebuild_tensor_v2, self.args)


class TorchLikePickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, FakeStorage):
            return ("storage", getattr(torch, obj.cls), obj.key, "cpu", obj.numel)
        return None


def crafted(name: str, obj, storages: dict[str, bytes], byteorder: bytes = b"little") -> None:
    """A torch-layout archive around a hand-made pickle (protocol 2, like torch.save)."""
    buf = io.BytesIO()
    TorchLikePickler(buf, protocol=2).dump(obj)
    stem = Path(name).stem
    with zipfile.ZipFile(OUT / name, "w") as z:
        z.writestr(fixed_info(f"{stem}/data.pkl"), buf.getvalue())
        z.writestr(fixed_info(f"{stem}/byteorder"), byteorder)
        for key, data in storages.items():
            z.writestr(fixed_info(f"{stem}/data/{key}"), data)
        z.writestr(fixed_info(f"{stem}/version"), b"3\n")


def crafted_views() -> None:
    six = struct.pack("<6f", *range(6))
    s = FakeStorage("FloatStorage", "0", 6)
    # The view reaches element 7 of a 6-element storage.
    crafted("view_out_of_bounds.pth", collections.OrderedDict([("w", FakeTensor(s, 2, (2, 3), (3, 1)))]), {"0": six})
    # A declared numel larger than the entry: the storage is shorter than the tensor needs.
    big = FakeStorage("FloatStorage", "0", 1 << 60)
    crafted("huge_numel.pth", collections.OrderedDict([("w", FakeTensor(big, 0, (1 << 60,), (1,)))]), {"0": six})
    # One element stretched to 2^40 by a zero stride: more elements than the storage.
    one = FakeStorage("FloatStorage", "0", 1)
    crafted("expanded.pth", collections.OrderedDict([("w", FakeTensor(one, 0, (1 << 40,), (0,)))]), {"0": six[:4]})
    # One storage key declared with two dtypes.
    h = FakeStorage("HalfStorage", "0", 12)
    crafted(
        "storage_conflict.pth",
        collections.OrderedDict([("a", FakeTensor(s, 0, (6,), (1,))), ("b", FakeTensor(h, 0, (12,), (1,)))]),
        {"0": six},
    )


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for p in OUT.glob("*.pth"):
        p.unlink()
    dtypes()
    views()
    sd = shared_dataparallel()
    wrappers(sd)
    big_endian()
    hostile()
    broken_archives()
    crafted_views()
    # Check the valid files with torch's own safe loader, against what we expect.
    for key, want in EXPECTED.items():
        stem, k = key.split("/", 1)
        # torch's weights_only loader has no FRAME opcode (protocol 4); these files are ours
        obj = torch.load(OUT / f"{stem}.pth", weights_only=stem != "protocol4")
        while not all(isinstance(v, torch.Tensor) for v in obj.values()):
            obj = next(obj[w] for w in ("state_dict", "model", "model_state_dict", "net", "module") if w in obj) \
                if any(w in obj and isinstance(obj[w], dict) for w in ("state_dict", "model", "model_state_dict", "net", "module")) \
                else {kk: vv for kk, vv in obj.items() if isinstance(vv, torch.Tensor)}
        got = obj[k].contiguous()
        assert got.dtype == want.dtype and got.shape == want.shape and torch.equal(got, want), key
    save_file(EXPECTED, str(OUT / "expected.safetensors"), metadata={"generator": "tools/gen_pth_fixtures.py"})
    readme = (OUT / "README.md").read_text() if (OUT / "README.md").exists() else ""
    files = sorted(p.name for p in OUT.iterdir() if p.suffix == ".pth")
    missing = [f for f in files if f not in readme]
    total = sum((OUT / f).stat().st_size for f in files)
    print(f"wrote {len(files)} fixtures ({total} bytes) and expected.safetensors ({len(EXPECTED)} tensors)")
    if missing:
        print("README.md does not describe:", ", ".join(missing))


if __name__ == "__main__":
    main()
