//! numpy arrays to and from great-tensor tensors.
//!
//! Images: HxWx3 uint8, or float32 with values 0..255, any strides, become the planar
//! `[1, 3, H, W]` float32 tensor of `great_io::read_image`: a uint8 value `v` becomes
//! `v as f32` there and here, so a uint8 array gives the CLI's input bit for bit.

use crate::errors;
use great_tensor::Tensor;
use numpy::ndarray::{Array2, Array3, ArrayView3};
use numpy::{
    IntoPyArray, PyArray2, PyArray3, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;

/// What an array is, for messages: "a 2-D uint8 array of shape (4, 5)".
fn describe(a: &Bound<'_, PyUntypedArray>) -> String {
    let dtype = a
        .dtype()
        .str()
        .map(|s| s.to_string())
        .unwrap_or_else(|_| "?".into());
    // The shape as Python prints it: (4, 5), (7,).
    let dims: Vec<String> = a.shape().iter().map(|d| d.to_string()).collect();
    let shape = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    format!("a {}-D {dtype} array of shape {shape}", a.ndim())
}

fn not_an_array(name: &str, obj: &Bound<'_, PyAny>) -> PyErr {
    let ty = obj
        .get_type()
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "?".into());
    PyTypeError::new_err(format!("{name}: expected a numpy array, got {ty}"))
}

/// `view` (H, W, 3) to planar R, G, B planes.
fn planar<T: Copy>(view: ArrayView3<'_, T>, f: impl Fn(T) -> f32) -> Vec<f32> {
    let (h, w, _) = view.dim();
    let hw = h * w;
    let mut out = vec![0.0f32; 3 * hw];
    for ((y, x, c), &v) in view.indexed_iter() {
        out[c * hw + y * w + x] = f(v);
    }
    out
}

/// An image argument as the `[1, 3, H, W]` tensor the networks take.
pub fn image_from_numpy(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<Tensor> {
    let expected = "expected an HxWx3 uint8 or float32 array (RGB, values 0..255)";
    let data_and_dims = if let Ok(a) = obj.downcast::<PyArray3<u8>>() {
        let ro = a.readonly();
        let v = ro.as_array();
        let (h, w, c) = v.dim();
        (c == 3).then(|| (planar(v, f32::from), h, w))
    } else if let Ok(a) = obj.downcast::<PyArray3<f32>>() {
        let ro = a.readonly();
        let v = ro.as_array();
        if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
            return Err(errors::value(format!(
                "{name}: holds a non-finite value ({bad}); {expected}"
            )));
        }
        let (h, w, c) = v.dim();
        (c == 3).then(|| (planar(v, |x| x), h, w))
    } else {
        None
    };
    match data_and_dims {
        Some((data, h, w)) => {
            Tensor::new(&[1, 3, h, w], data).map_err(|e| errors::internal(e.to_string()))
        }
        None => match obj.downcast::<PyUntypedArray>() {
            Ok(a) => Err(errors::value(format!(
                "{name}: {expected}, got {}",
                describe(a)
            ))),
            Err(_) => Err(not_an_array(name, obj)),
        },
    }
}

/// A disparity argument (HxW float32, or float64 converted) as an `[H, W]` tensor.
pub fn map_from_numpy(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<Tensor> {
    let (data, h, w) = if let Ok(a) = obj.downcast::<PyArray2<f32>>() {
        let ro = a.readonly();
        let v = ro.as_array();
        let (h, w) = v.dim();
        (v.iter().copied().collect::<Vec<f32>>(), h, w)
    } else if let Ok(a) = obj.downcast::<PyArray2<f64>>() {
        let ro = a.readonly();
        let v = ro.as_array();
        let (h, w) = v.dim();
        (v.iter().map(|&x| x as f32).collect(), h, w)
    } else {
        return match obj.downcast::<PyUntypedArray>() {
            Ok(a) => Err(errors::value(format!(
                "{name}: expected an HxW float32 (or float64) array, got {}",
                describe(a)
            ))),
            Err(_) => Err(not_an_array(name, obj)),
        };
    };
    Tensor::new(&[h, w], data).map_err(|e| errors::internal(e.to_string()))
}

/// A single map (`[H, W]` or with leading axes of 1) as an HxW float32 array, without a
/// copy.
pub fn map_to_numpy(py: Python<'_>, t: Tensor) -> PyResult<Bound<'_, PyArray2<f32>>> {
    let s = t.shape();
    if s.len() < 2 || s[..s.len() - 2].iter().any(|&d| d != 1) {
        return Err(errors::internal(format!("not a single map: {s:?}")));
    }
    let (h, w) = (s[s.len() - 2], s[s.len() - 1]);
    let a = Array2::from_shape_vec((h, w), t.into_data())
        .map_err(|e| errors::internal(e.to_string()))?;
    Ok(a.into_pyarray(py))
}

/// A `[1, 3, H, W]` image tensor of 0..255 integers (great_io::read_image) as HxWx3 uint8.
pub fn image_to_numpy<'py>(py: Python<'py>, t: &Tensor) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let (_, c, h, w) = t
        .dims4("image")
        .map_err(|e| errors::internal(e.to_string()))?;
    let d = t.data();
    let hw = h * w;
    // The reader's values are whole numbers 0..255, so the cast is exact.
    let a = Array3::from_shape_fn((h, w, c), |(y, x, ch)| d[ch * hw + y * w + x] as u8);
    Ok(a.into_pyarray(py))
}
