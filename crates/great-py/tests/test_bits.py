"""The package gives the CLI's bits, for every network of the registry."""

import importlib.metadata
from pathlib import Path

import numpy as np
import pytest

import great_infer as gi
from conftest import ITERS, PAIR, read_pfm, run_cli, same_bits

NETWORKS = gi.networks()


def test_registry_is_listed():
    assert NETWORKS, "no network registered"
    assert len(set(NETWORKS)) == len(NETWORKS)
    assert {"great-igev", "great-raft", "great-selective"} <= set(NETWORKS)


def test_read_image_is_the_png(pair):
    for path, want in zip(PAIR, pair):
        got = gi.read_image(path)
        assert got.dtype == np.uint8 and got.shape == want.shape == (128, 256, 3)
        assert np.array_equal(got, want)


@pytest.mark.parametrize("name", NETWORKS)
def test_synth_equals_cli(name, pair, synth_net, cli_synth_disparity):
    net = synth_net(name)
    assert net.name == name and net.info["name"] == name
    disp = net(*pair, iters=ITERS)
    assert disp.dtype == np.float32 and disp.shape == (128, 256)
    assert np.isfinite(disp).all()
    assert same_bits(disp, cli_synth_disparity(name)), f"{name}: not the CLI's bits"
    # float32 0..255 is the same input as uint8.
    disp_f = net(pair[0].astype(np.float32), pair[1].astype(np.float32), iters=ITERS)
    assert same_bits(disp_f, disp)
    # Non-contiguous views (a crop of a wider array, channels reversed twice) too.
    wide = [np.concatenate([p, p], axis=1)[:, :256] for p in pair]
    bgr = [p[..., ::-1] for p in pair]
    assert same_bits(net(*wide, iters=ITERS), disp)
    assert same_bits(net(bgr[0][..., ::-1], bgr[1][..., ::-1], iters=ITERS), disp)


@pytest.mark.parametrize("name", NETWORKS)
def test_safetensors_file_detected_and_equal_to_cli(name, pair, tmp_path):
    weights = tmp_path / f"{name}.safetensors"
    run_cli("synth", "--model", name, "--seed", "3", "-o", weights)
    net = gi.load(weights)  # no model: told from the keys, as the CLI does
    assert net.name == name
    info = net.info
    assert info["detection"] and info["detection"].startswith(name), info["detection"]
    assert info["weights"] == str(weights)
    assert info["report"]["applied"] > 0 and info["report"]["unused"] == 0
    assert info["parameters"] > 100_000
    out = tmp_path / "cli.pfm"
    cli = run_cli("--weights", weights, "--iters", ITERS, *PAIR, "-o", out)
    # The CLI took the keys for the same network, for the same reason.
    assert f"note: the checkpoint's keys are those of {info['detection']}" in cli.stderr
    assert same_bits(net(*pair, iters=ITERS), read_pfm(out))


def test_own_thread_pool_equals_cli_threads(pair, cli_synth_disparity):
    name = NETWORKS[0]
    net = gi.load("synth:0", model=name, threads=1)
    assert net.info["threads"] == 1
    assert same_bits(net(*pair, iters=ITERS), cli_synth_disparity(name, "--threads", 1))


def test_max_disp_per_call_equals_cli(pair, synth_net, cli_synth_disparity):
    name = NETWORKS[0]
    net = synth_net(name)
    want = cli_synth_disparity(name, "--max-disp", 96)
    assert same_bits(net(*pair, iters=ITERS, max_disp=96), want)
    assert same_bits(gi.load("synth:0", model=name, max_disp=96)(*pair, iters=ITERS), want)
    # The load's own max_disp is still what a plain call uses.
    assert same_bits(net(*pair, iters=ITERS), cli_synth_disparity(name))


@pytest.mark.parametrize("name", NETWORKS)
def test_infer_with_init(name, pair, synth_net):
    net = synth_net(name)
    disp, init = net.infer_with_init(*pair, iters=ITERS)
    assert same_bits(disp, net(*pair, iters=ITERS))
    # 1/4 of the padded size (128x256 needs no padding); the realtime model works at 1/8.
    factor = 8 if name == "raft-stereo-realtime" else 4
    assert init.dtype == np.float32 and init.shape == (128 // factor, 256 // factor)
    assert np.isfinite(init).all()


def test_info_and_defaults(synth_net):
    for name in NETWORKS:
        net = synth_net(name)
        info = net.info
        assert info["default_iters"] == net.default_iters >= 1
        assert info["title"] and info["repo"] and info["max_disp"] == 192
        assert info["detection"] is None  # synth weights are made for the network
        assert info["parameters"] > 100_000
        assert "applied" in info["report"]["text"]
    # The papers' counts (reference README): learnable parameters of the whole state dict.
    paper = {"great-igev": 14_436_744, "great-raft": 12_397_970, "great-selective": 14_979_562,
             "raft-stereo": 11_116_176, "raft-stereo-realtime": 9_865_568,
             "raft-stereo-rvc": 11_108_688, "igev-stereo": 12_598_114, "selective-igev": 13_140_932}
    for name in NETWORKS:
        assert synth_net(name).info["parameters"] == paper[name], name


def test_default_iters_equal_cli(pair, synth_net, tmp_path):
    """A call without iters runs the network's own count, as the CLI without --iters: shown
    on the network with the fewest default iterations (the cheapest to run)."""
    name = min(NETWORKS, key=lambda n: synth_net(n).default_iters)
    net = synth_net(name)
    out = tmp_path / "d.pfm"
    run_cli("--model", name, "--weights", "synth:0", *PAIR, "-o", out)
    assert same_bits(net(*pair), read_pfm(out))


def test_only_numpy_at_runtime_and_typed():
    requires = importlib.metadata.requires("great-infer") or []
    names = [r.split(";")[0].strip() for r in requires if "extra ==" not in r]
    assert [n.split(">")[0].split("=")[0].split("<")[0].strip() for n in names] == ["numpy"]
    pkg = Path(gi.__file__).parent
    assert (pkg / "py.typed").is_file() and (pkg / "_native.pyi").is_file()
    stub = (pkg / "_native.pyi").read_text()
    for name in gi.__all__:
        assert name in stub, f"{name} missing from the stubs"



def _has_bf16() -> bool:
    flags = next((l.split(":", 1)[1].split() for l in open("/proc/cpuinfo") if l.startswith("flags")), [])
    return {"avx512f", "avx512bw", "avx512_bf16"} <= set(flags)


def test_bf16_precision_equals_cli_or_is_refused(pair, tmp_path):
    """precision="bf16": the CLI's --precision bf16 bits where the CPU has AVX512_BF16 (and
    not f32's), a ValueError naming the missing ISA elsewhere; an f32 network loaded after
    it is f32 again (the setting is per load)."""
    name = gi.networks()[0]
    with pytest.raises(ValueError, match="expected f32 or bf16"):
        gi.load("synth:0", model=name, precision="fp16")
    if not _has_bf16():
        with pytest.raises(ValueError, match="AVX512_BF16"):
            gi.load("synth:0", model=name, precision="bf16")
        return
    bf16 = gi.load("synth:0", model=name, precision="bf16")(*pair, iters=ITERS)
    f32 = gi.load("synth:0", model=name)(*pair, iters=ITERS)
    out = tmp_path / "bf16.pfm"
    run_cli("--weights", "synth:0", "--model", name, "--iters", ITERS, "--precision", "bf16",
            PAIR[0], PAIR[1], "-o", out)
    assert same_bits(bf16, read_pfm(out))
    assert not same_bits(bf16, f32)
    f32_cli = tmp_path / "f32.pfm"
    run_cli("--weights", "synth:0", "--model", name, "--iters", ITERS, PAIR[0], PAIR[1], "-o", f32_cli)
    assert same_bits(f32, read_pfm(f32_cli))
