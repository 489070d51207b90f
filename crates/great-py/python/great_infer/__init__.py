"""great_infer: the GREAT-Stereo networks and their baselines on the CPU, numpy in, numpy out.

The great-infer engine (Rust, its own tensor engine) as a Python module: no torch, no
onnxruntime, no GPU; any image size; the same bits as the ``great-infer`` command line.

Example::

    import great_infer as gi

    net = gi.load("great_igev.pth")          # the network is told from the keys
    left = gi.read_image("left.png")         # HxWx3 uint8, as the CLI reads it
    right = gi.read_image("right.png")       # (or any HxWx3 uint8 array: PIL, cv2[..., ::-1])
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
    read_image,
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
    "read_image",
    "write_disparity",
]
