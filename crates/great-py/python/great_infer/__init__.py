"""great_infer: the GREAT-Stereo networks and their baselines on the CPU, numpy in, numpy out.

The great-infer engine (Rust, its own tensor engine) as a Python module: no torch, no
onnxruntime, no GPU; any image size; the same bits as the ``great-infer`` command line.

Example::

    import numpy as np
    from PIL import Image  # or any other reader giving HxWx3 uint8
    import great_infer as gi

    net = gi.load("great_igev.pth")          # the network is told from the keys
    left = np.asarray(Image.open("left.png").convert("RGB"))
    right = np.asarray(Image.open("right.png").convert("RGB"))
    disp = net(left, right)                  # HxW float32, the network's default iterations
    gi.write_disparity("disp.pfm", disp)     # .pfm / .png (KITTI) / .exr / .npy
    print(net.info["title"], net.info["parameters"])

``gi.load("synth:0", model="great-raft")`` gives synthetic weights (a pipeline check, not
real depth). ``gi.networks()`` lists every network. A call releases the GIL; Ctrl-C stops
it with ``KeyboardInterrupt``; several threads may call one network.

Errors: ``FileNotFoundError`` (missing file), ``great_infer.WeightsError`` (a checkpoint
that cannot be loaded), ``ValueError`` (shapes, dtypes, sizes, iterations, max_disp),
``MemoryError`` (a pair larger than the memory available), all with great-infer's own
messages; ``great_infer.Error`` is the base of the package's own exceptions.
"""

from ._native import (
    Error,
    Network,
    WeightsError,
    __version__,
    load,
    networks,
    read_disparity,
    write_disparity,
)

__all__ = [
    "Error",
    "Network",
    "WeightsError",
    "__version__",
    "load",
    "networks",
    "read_disparity",
    "write_disparity",
]
