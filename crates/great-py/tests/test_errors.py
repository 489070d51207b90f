"""Every bad input is a Python exception with great-infer's message, never a crash."""

import warnings

import numpy as np
import pytest

import great_infer as gi
from conftest import ITERS, PAIR, REPO, run_cli

NAME = gi.networks()[0]


@pytest.fixture(scope="module")
def net():
    return gi.load("synth:0", model=NAME)


def cli_error(*args) -> str:
    p = run_cli(*args, check=False)
    assert p.returncode != 0, f"the CLI accepted {args}"
    return p.stderr


def test_exception_hierarchy():
    assert issubclass(gi.WeightsError, gi.Error) and issubclass(gi.Error, Exception)
    assert gi.WeightsError.__module__ == "great_infer"


def test_missing_weights_file(tmp_path):
    missing = tmp_path / "nope.pth"
    with pytest.raises(FileNotFoundError) as e:
        gi.load(missing)
    assert str(missing) in str(e.value)
    assert str(e.value) in cli_error("--weights", missing, *PAIR, "-o", tmp_path / "o.pfm")


@pytest.mark.parametrize("suffix", [".safetensors", ".pth", ".bin"])
def test_garbage_weights_file(tmp_path, suffix):
    bad = tmp_path / f"garbage{suffix}"
    bad.write_bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(gi.WeightsError) as e:
        gi.load(bad)
    assert str(bad) in str(e.value)
    assert str(e.value) in cli_error("--weights", bad, *PAIR, "-o", tmp_path / "o.pfm")


def test_empty_and_truncated_weights(tmp_path):
    good = tmp_path / "w.safetensors"
    run_cli("synth", "--model", NAME, "-o", good)
    truncated = tmp_path / "t.safetensors"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    empty = tmp_path / "e.safetensors"
    empty.write_bytes(b"")
    for bad in (truncated, empty):
        with pytest.raises(gi.WeightsError):
            gi.load(bad)


def test_wrong_network_and_unknown_name(tmp_path):
    weights = tmp_path / "w.safetensors"
    run_cli("synth", "--model", NAME, "-o", weights)
    other = next(n for n in gi.networks() if n != NAME)
    with pytest.raises(gi.WeightsError) as e:
        gi.load(weights, model=other)
    assert str(e.value) in cli_error("--model", other, "--weights", weights, *PAIR, "-o", tmp_path / "o.pfm")
    with pytest.raises(ValueError, match="unknown model"):
        gi.load("synth:0", model="no-such-net")
    with pytest.raises(ValueError, match="integer seed"):
        gi.load("synth:x")


def key_lines():
    return (REPO / "testdata/keys" / f"{NAME.replace('-', '_')}.txt").read_text().splitlines()


def test_missing_keys_named(tmp_path):
    lines = key_lines()
    dropped = lines[5].split("\t")[0]
    keys = tmp_path / "keys.txt"
    keys.write_text("\n".join(lines[:5] + lines[6:]) + "\n")
    weights = tmp_path / "w.safetensors"
    run_cli("synth", "--keys", keys, "-o", weights)
    with pytest.raises(gi.WeightsError) as e:
        gi.load(weights)
    assert dropped in str(e.value)


def test_unused_keys_warn_or_fail_under_strict(tmp_path, pair):
    keys = tmp_path / "keys.txt"
    keys.write_text("\n".join(key_lines() + ["extra.head.weight\t[4]\tfloat32"]) + "\n")
    weights = tmp_path / "w.safetensors"
    run_cli("synth", "--keys", keys, "-o", weights)
    with pytest.warns(UserWarning, match="extra.head.weight"):
        net = gi.load(weights)
    assert net.info["report"]["unused_keys"] == ["extra.head.weight"]
    with pytest.raises(gi.WeightsError, match="extra.head.weight"):
        gi.load(weights, strict=True)


def test_bad_arrays(net, pair):
    left, right = pair
    bad = {
        "float64": (left.astype(np.float64), right.astype(np.float64)),
        "uint16": (left.astype(np.uint16), right.astype(np.uint16)),
        "int32": (left.astype(np.int32), right.astype(np.int32)),
        "HxW": (left[..., 0], right[..., 0]),
        "HxWx4": (np.dstack([left, left[..., :1]]), np.dstack([right, right[..., :1]])),
        "3xHxW": (left.transpose(2, 0, 1).copy(), right.transpose(2, 0, 1).copy()),
        "batch": (left[None], right[None]),
    }
    for what, (l, r) in bad.items():
        with pytest.raises(ValueError, match="HxWx3 uint8 or float32") as e:
            net(l, r, iters=ITERS)
        assert str(l.shape).replace(" ", "") in str(e.value).replace(" ", ""), what
    with pytest.raises(ValueError, match="equal sizes"):
        net(left, right[:, :128], iters=ITERS)
    with pytest.raises(ValueError, match="too small"):
        net(left[:8, :8], right[:8, :8], iters=ITERS)
    nan = left.astype(np.float32)
    nan[3, 4, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        net(nan, right, iters=ITERS)
    with pytest.raises(TypeError, match="numpy array"):
        net(left.tolist(), right, iters=ITERS)


def test_bad_numbers(net, pair):
    for iters in (0, -1):
        with pytest.raises(ValueError, match="at least 1"):
            net(*pair, iters=iters)
    with pytest.raises(ValueError, match="more than 10000"):
        net(*pair, iters=20_000)
    for md in (0, 100, -32):
        with pytest.raises(ValueError, match="multiple of 32"):
            net(*pair, iters=ITERS, max_disp=md)
        with pytest.raises(ValueError, match="multiple of 32"):
            gi.load("synth:0", model=NAME, max_disp=md)
    with pytest.raises(ValueError, match="larger than the image"):
        net(*pair, iters=ITERS, max_disp=512)
    for threads in (0, 100_000):
        with pytest.raises(ValueError, match="threads"):
            gi.load("synth:0", model=NAME, threads=threads)
    with pytest.raises(MemoryError, match="needs about .* lean memory plan"):
        gi.load("synth:0", model=NAME, max_memory=1 << 20)(*pair, iters=ITERS)
    with pytest.raises(MemoryError, match="memory_plan=.whole"):
        gi.load("synth:0", model=NAME, max_memory=1 << 20, memory_plan="whole")(*pair, iters=ITERS)
    with pytest.raises(ValueError, match="memory_plan must be"):
        gi.load("synth:0", model=NAME, memory_plan="small")


def test_lean_memory_plan_gives_the_same_disparity():
    pair = (np.random.default_rng(3).integers(0, 255, (200, 64, 3), dtype=np.uint8),) * 2
    whole = gi.load("synth:0", model=NAME, memory_plan="whole")(*pair, iters=1)
    lean = gi.load("synth:0", model=NAME, memory_plan="lean")(*pair, iters=1)
    assert np.array_equal(whole.view(np.uint32), lean.view(np.uint32))


def test_disparity_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        gi.read_disparity(tmp_path / "none.pfm")
    with pytest.raises(FileNotFoundError):
        gi.read_image(tmp_path / "none.png")
    (tmp_path / "bad.pfm").write_bytes(b"Pf\n3 3\n-1.0\n\x00\x00")
    with pytest.raises(ValueError, match="malformed PFM"):
        gi.read_disparity(tmp_path / "bad.pfm")
    with pytest.raises(ValueError, match="unsupported output extension"):
        gi.write_disparity(tmp_path / "d.txt", np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="HxW float32"):
        gi.write_disparity(tmp_path / "d.pfm", np.zeros((4, 4, 2), np.float32))
    with pytest.raises(ValueError, match="HxW float32"):
        gi.write_disparity(tmp_path / "d.pfm", np.zeros((4, 4), np.int64))
    assert not list(tmp_path.glob("d.*")), "a refused write left a file"


def test_the_network_still_works_after_errors(net, pair, cli_synth_disparity):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert net(*pair, iters=ITERS).tobytes() == cli_synth_disparity(NAME).tobytes()
