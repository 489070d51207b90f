"""Ctrl-C during a run: KeyboardInterrupt, no crash, the network usable afterwards.

The test process sends SIGINT to itself from a timer thread while the main thread waits
for a run, exactly what Ctrl-C in a terminal or a notebook's interrupt does."""

import os
import signal
import threading
import time
import warnings

import pytest

import great_infer as gi
from conftest import same_bits

NAME = gi.networks()[0]


@pytest.fixture(scope="module")
def timing(synth_net, pair):
    """(fixed cost, seconds per GRU iteration) of NAME on the bundled pair."""
    net = synth_net(NAME)

    def run(iters):
        t0 = time.perf_counter()
        net(*pair, iters=iters)
        return time.perf_counter() - t0

    run(1)  # warm
    a, b = run(2), run(10)
    per_iter = max((b - a) / 8, 1e-3)
    return max(a - 2 * per_iter, 0.0), per_iter


def interrupted_run(net, pair, iters, after):
    """Runs `net` with SIGINT sent `after` seconds in; returns (exception, seconds from the
    signal to the exception, whole time), or (None, what happened, whole time) when the run
    ended without one."""
    sent = []

    def fire():
        sent.append(time.perf_counter())
        os.kill(os.getpid(), signal.SIGINT)

    # Python's own Ctrl-C handler, whatever this process inherited: a process started in
    # the background by a shell without job control (`cmd &` in a script) has SIGINT
    # ignored, and Python then leaves it so (both tests failed that way once).
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    timer = threading.Timer(after, fire)
    t0 = time.perf_counter()
    timer.start()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # iterations beyond 128 warn
            net(*pair, iters=iters)
    except KeyboardInterrupt as e:
        t1 = time.perf_counter()
        timer.join()
        return e, t1 - sent[0], t1 - t0
    finally:
        # On every path: the timer stopped (no signal after the run), the handler restored.
        if timer.is_alive():
            timer.cancel()
            timer.join()
        signal.signal(signal.SIGINT, previous)
    ended = time.perf_counter()
    # No interrupt: say whether the signal had gone out before the run ended (a late
    # timer thread is the test's problem, a signal the run ignored is the package's).
    fired = f"signal sent {sent[0] - t0:.2f} s in" if sent else "no signal sent"
    return None, f"{fired}, run ended {ended - t0:.2f} s in", ended - t0


def test_ctrl_c_raises_keyboard_interrupt(synth_net, pair, timing):
    net = synth_net(NAME)
    fixed, per_iter = timing
    want = net(*pair, iters=2)
    iters = max(4, int(1.0 / per_iter))  # about a second of iterations
    full = fixed + iters * per_iter
    err, latency, whole = interrupted_run(net, pair, iters, after=min(0.3, fixed / 2 + 0.05))
    assert isinstance(err, KeyboardInterrupt), f"Ctrl-C did not interrupt the run ({latency})"
    # Never later than the run would have ended (plus scheduling slack).
    assert whole < 2 * full + 2.0, (whole, full)
    # The network is unharmed.
    assert same_bits(net(*pair, iters=2), want)


def test_ctrl_c_stops_the_run_within_an_iteration(synth_net, pair, timing):
    """With the cancellation check once per GRU iteration (Trace::iteration), a run stops within about one
    iteration of the signal (plus the 20 ms signal slice), long before its end."""
    net = synth_net(NAME)
    fixed, per_iter = timing
    iters = max(16, int(6.0 / per_iter))  # at least ~6 s uninterrupted
    full = fixed + iters * per_iter
    after = fixed + 4 * per_iter  # well inside the loop
    err, latency, _ = interrupted_run(net, pair, iters, after=after)
    assert isinstance(err, KeyboardInterrupt), f"Ctrl-C did not interrupt the run ({latency})"
    bound = max(1.0, 4 * per_iter)
    assert latency < bound, (
        f"KeyboardInterrupt {latency:.2f} s after the signal (bound {bound:.2f} s, "
        f"one iteration {per_iter:.3f} s, whole run {full:.1f} s)"
    )
