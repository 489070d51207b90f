"""Shared helpers of the great_infer tests: the repository's files, the release CLI, and
readers of PNG and PFM independent of the package (stdlib + numpy), so a test compares the
package with something it did not compute itself."""

import os
import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np
import pytest

import great_infer as gi

REPO = Path(__file__).resolve().parents[3]
PAIR = (REPO / "testdata/official/e2e/left.png", REPO / "testdata/official/e2e/right.png")
# Few iterations keep the suite fast; equality of bits does not depend on the count.
ITERS = 2


def cli_binary() -> Path:
    path = Path(os.environ.get("GREAT_INFER_BIN", REPO / "target/release/great-infer"))
    if not path.is_file():
        pytest.fail(f"{path} not found: build the CLI first (cargo build --release -p great-infer)")
    return path


def run_cli(*args, check=True) -> subprocess.CompletedProcess:
    p = subprocess.run([str(cli_binary()), *map(str, args)], capture_output=True, text=True)
    if check and p.returncode != 0:
        raise AssertionError(f"great-infer {' '.join(map(str, args))} failed:\n{p.stderr}")
    return p


def decode_png_rgb8(path: Path) -> np.ndarray:
    """An 8-bit RGB, non-interlaced PNG (the bundled pairs) as HxWx3 uint8."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    pos, idat, header = 8, b"", None
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + n]
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    w, h, depth, color, _, _, interlace = header
    assert (depth, color, interlace) == (8, 2, 0), f"{path}: only 8-bit RGB is decoded here"
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + 3 * w)
    out = np.zeros((h, 3 * w), np.int32)
    prev = np.zeros(3 * w, np.int32)
    for y in range(h):
        f, line = raw[y, 0], raw[y, 1:].astype(np.int32)
        if f == 0:
            cur = line
        elif f == 2:
            cur = (line + prev) & 255
        else:  # Sub, Average, Paeth depend on the pixel to the left: one pixel at a time.
            cur = np.zeros_like(line)
            for x in range(3 * w):
                a = cur[x - 3] if x >= 3 else 0
                b = prev[x]
                c = prev[x - 3] if x >= 3 else 0
                if f == 1:
                    pred = a
                elif f == 3:
                    pred = (a + b) // 2
                else:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                cur[x] = (line[x] + pred) & 255
        out[y] = cur
        prev = cur
    return out.reshape(h, w, 3).astype(np.uint8)


def read_pfm(path: Path) -> np.ndarray:
    """A one-channel little-endian PFM (rows bottom to top) as HxW float32."""
    data = Path(path).read_bytes()
    parts = data.split(b"\n", 3)
    assert parts[0] == b"Pf", parts[0]
    w, h = map(int, parts[1].split())
    assert float(parts[2]) < 0, "little-endian"
    return np.frombuffer(parts[3], "<f4", count=w * h).reshape(h, w)[::-1].copy()


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


@pytest.fixture(scope="session")
def pair():
    return decode_png_rgb8(PAIR[0]), decode_png_rgb8(PAIR[1])


@pytest.fixture(scope="session")
def cli_synth_disparity(tmp_path_factory):
    """The CLI's disparity of the bundled pair per network (synth:0, ITERS), cached."""
    cache = {}
    out_dir = tmp_path_factory.mktemp("cli")

    def get(name: str, *extra) -> np.ndarray:
        key = (name, extra)
        if key not in cache:
            out = out_dir / f"{name}{''.join(map(str, extra))}.pfm"
            run_cli("--model", name, "--weights", "synth:0", "--iters", ITERS, *extra, *PAIR, "-o", out)
            cache[key] = read_pfm(out)
        return cache[key]

    return get


@pytest.fixture(scope="session")
def synth_net():
    """One loaded synth:0 network per name, cached (loading is the slow part of a test)."""
    cache = {}

    def get(name: str) -> gi.Network:
        if name not in cache:
            cache[name] = gi.load("synth:0", model=name)
        return cache[name]

    return get
