"""Type stubs of great_infer's native module (see great_infer's docstring)."""

import os
from typing import List, Optional, Tuple, TypedDict, Union

import numpy as np
import numpy.typing as npt

__version__: str

StrPath = Union[str, "os.PathLike[str]"]
# HxWx3, RGB, values 0..255: uint8 (exactly the CLI's input), or float32.
Image = Union[npt.NDArray[np.uint8], npt.NDArray[np.float32]]

class Error(Exception):
    """Base of great_infer's own errors."""

class WeightsError(Error):
    """A checkpoint that cannot be loaded: unknown network, missing or mis-shaped keys,
    a corrupt file, non-finite weights, unused keys with strict=True."""

class LoadReport(TypedDict):
    applied: int
    unused: int
    training_only: int
    unused_keys: List[str]
    alias_warnings: List[str]
    prefix_stripped: bool
    text: str

class NetworkInfo(TypedDict):
    name: str
    title: str
    repo: str
    parameters: int  # learnable parameters of the state dict, as the papers count them
    default_iters: int
    max_disp: int
    threads: int
    weights: str
    detection: Optional[str]
    report: LoadReport

class Network:
    """A loaded network. Calls release the GIL; several threads may call one network."""

    @property
    def name(self) -> str: ...
    @property
    def default_iters(self) -> int: ...
    @property
    def info(self) -> NetworkInfo:
        """Name, title, upstream repository, learnable parameter count, default iterations,
        max_disp, threads, the weights' source, why the keys were taken for this network
        (None for synth weights) and the load report."""
    def __call__(
        self,
        left: Image,
        right: Image,
        iters: Optional[int] = None,
        max_disp: Optional[int] = None,
    ) -> npt.NDArray[np.float32]:
        """HxW float32 disparity of a rectified pair of HxWx3 images of one size (at
        least 16x16). iters: GRU iterations (default: the network's own, see
        default_iters); max_disp: a multiple of 32 (default: load's; another value builds
        the network once more from the same weights)."""
    def infer_with_init(
        self,
        left: Image,
        right: Image,
        iters: Optional[int] = None,
        max_disp: Optional[int] = None,
    ) -> Tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """(disparity, init): init is the official forward's first output at the network's
        working resolution, 1/4 of the padded size (1/8 for raft-stereo-realtime; inputs are
        padded to multiples of 32): for the IGEV family (great-igev,
        great-selective, igev-stereo, selective-igev) the initial disparity before any GRU
        iteration; for the RAFT family (great-raft, raft-stereo*) the final low-resolution
        x-flow, i.e. minus the disparity."""

def load(
    weights: StrPath,
    model: Optional[str] = None,
    threads: Optional[int] = None,
    max_disp: int = 192,
    strict: bool = False,
    max_memory: Optional[int] = None,
    memory_plan: str = "auto",
    precision: str = "f32",
) -> Network:
    """Loads a .pth or safetensors checkpoint, or "synth:SEED" (synthetic weights). model:
    one of networks(); None tells it from the keys (synth: the first network). threads:
    the network's own worker pool; None: every core. strict: fail on unused keys.
    max_memory: bytes a call may use (default: the memory available). memory_plan: "auto"
    (whole maps where their estimate fits, else the lean plan: the same output in less
    memory, somewhat slower), "whole" or "lean". precision: "f32" (default) or "bf16" (the
    CLI's --precision: bf16 products with f32 sums, only on CPUs with AVX512_BF16, else
    ValueError)."""

def networks() -> List[str]:
    """Every network, by name, in registry order."""

def read_image(path: StrPath) -> npt.NDArray[np.uint8]:
    """An image as the CLI reads it (PNG, JPEG, PPM/PGM, TIFF; grayscale replicated, alpha
    dropped, 16-bit to the high byte): HxWx3 uint8 RGB."""

def read_disparity(path: StrPath) -> npt.NDArray[np.float32]:
    """An HxW float32 map from .pfm, .png (KITTI uint16 / 256), .exr or .npy."""

def write_disparity(path: StrPath, disparity: npt.NDArray[np.floating]) -> None:
    """Writes an HxW map (float32, or float64 converted) as .pfm, .png (KITTI), .exr or
    .npy, by extension, atomically."""
