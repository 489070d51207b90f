//! great-py: the `great_infer` Python package. Every network of great-infer's registry on
//! the CPU, from numpy arrays, with the same bits as the CLI: the same loader
//! (`great_model::load_model` / `load_synth`), the same input tensors (HxWx3 uint8 becomes
//! the `[1, 3, H, W]` 0..255 float32 tensor `great_io::read_image` gives), the same
//! `StereoModel::infer`, the same huge-page allocator (great-host).
//!
//! A run releases the GIL: it goes to a worker thread while the calling thread waits in
//! short slices, taking the GIL back each time only to let Python handle signals, so
//! Ctrl-C raises `KeyboardInterrupt` (the run is told to stop through the trace's
//! cancellation token) and other Python threads run meanwhile, several of them on one
//! network if they like. Errors are Python exceptions with the library's messages; see
//! `errors.rs` for which exception each error becomes.

mod arrays;
mod errors;
mod network;

use pyo3::prelude::*;
use std::path::PathBuf;

/// The CLI's allocator: blocks of 4 MiB and more get transparent huge pages, which saves
/// a second or more of page faults per 384x1248 pair (great-host). It serves the Rust
/// code of this extension only; Python keeps its own allocator.
#[global_allocator]
static ALLOC: great_host::HugePageHint = great_host::HugePageHint;

/// Every network great-infer runs, by name, in registry order.
#[pyfunction]
fn networks() -> Vec<&'static str> {
    great_model::ModelKind::names()
}

/// An image as the CLI reads it (PNG, JPEG, PPM/PGM, TIFF; grayscale replicated, alpha
/// dropped, 16-bit to its high byte): HxWx3 uint8, ready for a network.
#[pyfunction]
fn read_image<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, numpy::PyArray3<u8>>> {
    let t = py
        .allow_threads(|| great_io::read_image(&path))
        .map_err(errors::io)?;
    arrays::image_to_numpy(py, &t)
}

/// A disparity map as an HxW float32 array, by extension: .pfm, .png (KITTI uint16 / 256),
/// .exr, .npy.
#[pyfunction]
fn read_disparity<'py>(
    py: Python<'py>,
    path: PathBuf,
) -> PyResult<Bound<'py, numpy::PyArray2<f32>>> {
    let t = py
        .allow_threads(|| great_io::read_disparity(&path))
        .map_err(errors::io)?;
    arrays::map_to_numpy(py, t)
}

/// Writes an HxW disparity map (float32, or float64 converted) in the format the
/// extension selects, atomically (a temporary file renamed into place).
#[pyfunction]
fn write_disparity(py: Python<'_>, path: PathBuf, disparity: &Bound<'_, PyAny>) -> PyResult<()> {
    let t = arrays::map_from_numpy("disparity", disparity)?;
    py.allow_threads(|| great_io::write_disparity(&path, &t))
        .map_err(errors::io)
}

#[pymodule]
#[pyo3(name = "_native")]
fn native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // GREAT_HUGE_PAGES=0 / GREAT_KEEP_FREED=0 as for the CLI.
    great_host::configure_allocator();
    let py = m.py();
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("Error", py.get_type::<errors::Error>())?;
    m.add("WeightsError", py.get_type::<errors::WeightsError>())?;
    m.add_class::<network::Network>()?;
    m.add_function(wrap_pyfunction!(network::load, m)?)?;
    m.add_function(wrap_pyfunction!(networks, m)?)?;
    m.add_function(wrap_pyfunction!(read_image, m)?)?;
    m.add_function(wrap_pyfunction!(read_disparity, m)?)?;
    m.add_function(wrap_pyfunction!(write_disparity, m)?)?;
    Ok(())
}
