"""read_disparity / write_disparity round trips, and several Python threads on one network."""

import threading
import time

import numpy as np
import pytest

import great_infer as gi
from conftest import ITERS, read_pfm, same_bits

NAME = gi.networks()[0]


@pytest.fixture(scope="module")
def disp_map():
    rng = np.random.default_rng(7)
    d = (rng.standard_normal((37, 53)) * 40 + 20).astype(np.float32)
    d[0, 0], d[1, 1], d[2, 2] = 0.0, -3.5, 255.996  # zero, negative, near the KITTI top
    return d


@pytest.mark.parametrize("ext", ["pfm", "npy", "exr"])
def test_float_formats_round_trip_exactly(tmp_path, disp_map, ext):
    path = tmp_path / f"d.{ext}"
    gi.write_disparity(path, disp_map)
    back = gi.read_disparity(path)
    assert same_bits(back, disp_map)
    gi.write_disparity(str(path), disp_map.astype(np.float64))  # str paths, float64 input
    assert same_bits(gi.read_disparity(str(path)), disp_map)


def test_pfm_is_the_middlebury_layout(tmp_path, disp_map):
    gi.write_disparity(tmp_path / "d.pfm", disp_map)
    assert same_bits(read_pfm(tmp_path / "d.pfm"), disp_map)


def test_npy_is_numpy_readable(tmp_path, disp_map):
    gi.write_disparity(tmp_path / "d.npy", disp_map)
    assert same_bits(np.load(tmp_path / "d.npy"), disp_map)
    np.save(tmp_path / "n.npy", disp_map)
    assert same_bits(gi.read_disparity(tmp_path / "n.npy"), disp_map)


def test_kitti_png_round_trip(tmp_path, disp_map):
    gi.write_disparity(tmp_path / "d.png", disp_map)
    back = gi.read_disparity(tmp_path / "d.png")
    # KITTI: uint16 round(d * 256), d <= 0 stored as 0 (invalid).
    want = np.where(disp_map > 0, np.minimum(np.round(disp_map.astype(np.float64) * 256), 65535), 0)
    assert back.dtype == np.float32
    assert np.array_equal(back, (want / 256).astype(np.float32))
    assert back[1, 1] == 0.0 and abs(back[2, 2] - 255.996) <= 1 / 512


def test_threads_share_one_network(pair, synth_net):
    net = synth_net(NAME)
    want = net(*pair, iters=ITERS)
    results, errors = [], []

    def worker():
        try:
            results.append(net(*pair, iters=ITERS))
        except Exception as e:  # reported below
            errors.append(e)

    threads = [threading.Thread(target=worker) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert len(results) == 3
    assert all(same_bits(r, want) for r in results)


def test_networks_with_own_pools_coexist(pair):
    one = gi.load("synth:0", model=NAME, threads=1)
    two = gi.load("synth:0", model=NAME, threads=2)
    out = {}

    def run(key, net):
        out[key] = net(*pair, iters=ITERS)

    ts = [threading.Thread(target=run, args=(k, n)) for k, n in (("one", one), ("two", two))]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert same_bits(out["one"], one(*pair, iters=ITERS))
    assert same_bits(out["two"], two(*pair, iters=ITERS))
    assert one.info["threads"] == 1 and two.info["threads"] == 2


def test_gil_is_released_during_a_run(pair, synth_net):
    """Python code keeps running in another thread while a network computes."""
    net = synth_net(NAME)
    ticks = [0]
    stop = threading.Event()

    def count():
        while not stop.is_set():
            ticks[0] += 1
            time.sleep(0.001)

    t = threading.Thread(target=count)
    t.start()
    t0 = time.perf_counter()
    net(*pair, iters=ITERS)
    elapsed = time.perf_counter() - t0
    before = ticks[0]
    stop.set()
    t.join()
    # A held GIL would let the counter run only in the waits' few switch points; free, it
    # ticks about once per millisecond (sleep granularity), so demand a tenth of that.
    assert before >= 0.1 * elapsed * 1000, (before, elapsed)
