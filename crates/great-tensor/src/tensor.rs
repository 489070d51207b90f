use crate::error::{Result, TensorError};
use ndarray::{ArrayViewD, ArrayViewMutD, IxDyn};

/// A contiguous row-major f32 tensor.
///
/// The shape is owned by the tensor and always matches the buffer length; the only way
/// to build one from outside data is [`Tensor::new`], which checks that.
#[derive(PartialEq)]
pub struct Tensor {
    shape: Vec<usize>,
    data: Vec<f32>,
}

impl Clone for Tensor {
    /// Large tensors are copied by all threads (a clone was serial time, the pool idle).
    fn clone(&self) -> Self {
        Self {
            shape: self.shape.clone(),
            data: concat_segments(&[&self.data]),
        }
    }
}

/// From this many elements copies run on all threads.
const PAR_COPY: usize = 1 << 18;
/// Elements per parallel copy job.
const COPY_PIECE: usize = 1 << 16;

/// `segments` joined in order into one buffer; large totals are copied in parallel
/// pieces (the result is the same bytes either way).
pub(crate) fn concat_segments(segments: &[&[f32]]) -> Vec<f32> {
    let total: usize = segments.iter().map(|s| s.len()).sum();
    let mut v: Vec<f32> = Vec::with_capacity(total);
    if total < PAR_COPY {
        for s in segments {
            v.extend_from_slice(s);
        }
        return v;
    }
    use rayon::prelude::*;
    let mut jobs = Vec::with_capacity(total / COPY_PIECE + segments.len());
    let mut rest = &mut v.spare_capacity_mut()[..total];
    for s in segments {
        for src in s.chunks(COPY_PIECE) {
            let (dst, tail) = rest.split_at_mut(src.len());
            jobs.push((dst, src));
            rest = tail;
        }
    }
    jobs.into_par_iter().for_each(|(dst, src)| {
        // SAFETY: dst and src have the same length and do not overlap (dst is fresh
        // capacity); MaybeUninit<f32> has f32's layout.
        unsafe {
            std::ptr::copy_nonoverlapping(src.as_ptr(), dst.as_mut_ptr().cast::<f32>(), src.len())
        }
    });
    // SAFETY: the jobs wrote every element 0..total.
    unsafe { v.set_len(total) };
    v
}

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tensor{:?}", self.shape)
    }
}

impl Tensor {
    /// Wraps `data` as a tensor of `shape`; fails when the lengths disagree.
    pub fn new(shape: &[usize], data: Vec<f32>) -> Result<Self> {
        let expected: usize = shape.iter().product();
        if expected != data.len() {
            return Err(TensorError::DataLength {
                op: "Tensor::new",
                shape: shape.to_vec(),
                expected,
                found: data.len(),
            });
        }
        Ok(Self {
            shape: shape.to_vec(),
            data,
        })
    }

    pub fn zeros(shape: &[usize]) -> Self {
        Self::full(shape, 0.0)
    }

    pub fn full(shape: &[usize], value: f32) -> Self {
        let n: usize = shape.iter().product();
        // Large buffers are filled by all threads: calloc clears reused heap memory with
        // one memset on the calling thread (0.4 s of a GREAT-IGEV run, the pool idle).
        let data = if n >= 1 << 18 {
            use rayon::prelude::*;
            let mut v = Vec::new();
            (0..n)
                .into_par_iter()
                .map(|_| value)
                .collect_into_vec(&mut v);
            v
        } else {
            vec![value; n]
        };
        Self {
            shape: shape.to_vec(),
            data,
        }
    }

    /// A tensor whose element at flat index `i` is `f(i)`.
    pub fn from_fn(shape: &[usize], f: impl FnMut(usize) -> f32) -> Self {
        let n = shape.iter().product();
        Self {
            shape: shape.to_vec(),
            data: (0..n).map(f).collect(),
        }
    }

    pub fn scalar(value: f32) -> Self {
        Self {
            shape: vec![],
            data: vec![value],
        }
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn rank(&self) -> usize {
        self.shape.len()
    }

    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn data(&self) -> &[f32] {
        &self.data
    }

    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    pub fn into_data(self) -> Vec<f32> {
        self.data
    }

    /// Size of axis `axis`, checked.
    pub fn dim(&self, axis: usize) -> Result<usize> {
        self.shape
            .get(axis)
            .copied()
            .ok_or_else(|| TensorError::Axis {
                op: "dim",
                axis,
                shape: self.shape.clone(),
            })
    }

    /// Row-major strides in elements.
    pub fn strides(&self) -> Vec<usize> {
        strides_of(&self.shape)
    }

    /// The four sizes of an NCHW tensor, or a rank error naming `op`.
    pub fn dims4(&self, op: &'static str) -> Result<(usize, usize, usize, usize)> {
        match self.shape[..] {
            [n, c, h, w] => Ok((n, c, h, w)),
            _ => Err(TensorError::Rank {
                op,
                expected: 4,
                found: self.shape.clone(),
            }),
        }
    }

    /// The five sizes of an NCDHW tensor, or a rank error naming `op`.
    pub fn dims5(&self, op: &'static str) -> Result<(usize, usize, usize, usize, usize)> {
        match self.shape[..] {
            [n, c, d, h, w] => Ok((n, c, d, h, w)),
            _ => Err(TensorError::Rank {
                op,
                expected: 5,
                found: self.shape.clone(),
            }),
        }
    }

    /// Fails unless the shape is exactly `expected`.
    pub fn expect_shape(&self, op: &'static str, expected: &[usize]) -> Result<()> {
        if self.shape == expected {
            Ok(())
        } else {
            Err(TensorError::ShapeMismatch {
                op,
                expected: format!("{expected:?}"),
                found: self.shape.clone(),
            })
        }
    }

    /// Same data, new shape of equal element count.
    pub fn reshape(self, shape: &[usize]) -> Result<Self> {
        let n: usize = shape.iter().product();
        if n != self.data.len() {
            return Err(TensorError::ShapeMismatch {
                op: "reshape",
                expected: format!("{} elements for {:?}", n, shape),
                found: self.shape,
            });
        }
        Ok(Self {
            shape: shape.to_vec(),
            data: self.data,
        })
    }

    /// Adds a size-1 axis at `axis` (like `torch.unsqueeze`).
    pub fn unsqueeze(self, axis: usize) -> Result<Self> {
        if axis > self.shape.len() {
            return Err(TensorError::Axis {
                op: "unsqueeze",
                axis,
                shape: self.shape,
            });
        }
        let mut shape = self.shape;
        shape.insert(axis, 1);
        Ok(Self {
            shape,
            data: self.data,
        })
    }

    /// Removes a size-1 axis at `axis` (like `torch.squeeze(axis)` on a size-1 axis).
    pub fn squeeze(self, axis: usize) -> Result<Self> {
        if self.shape.get(axis) != Some(&1) {
            return Err(TensorError::Axis {
                op: "squeeze",
                axis,
                shape: self.shape,
            });
        }
        let mut shape = self.shape;
        shape.remove(axis);
        Ok(Self {
            shape,
            data: self.data,
        })
    }

    /// An ndarray view of the data, for layout ops that ndarray already does well.
    pub fn view(&self) -> ArrayViewD<'_, f32> {
        ArrayViewD::from_shape(IxDyn(&self.shape), &self.data).expect("shape matches data")
    }

    pub fn view_mut(&mut self) -> ArrayViewMutD<'_, f32> {
        ArrayViewMutD::from_shape(IxDyn(&self.shape), &mut self.data).expect("shape matches data")
    }

    /// Copies any ndarray (of any layout) into a contiguous tensor.
    pub fn from_array(a: ndarray::ArrayViewD<'_, f32>) -> Self {
        let shape = a.shape().to_vec();
        let data = a
            .as_standard_layout()
            .into_owned()
            .into_raw_vec_and_offset()
            .0;
        Self { shape, data }
    }

    /// Applies `f` to every element in place.
    pub fn map_inplace(&mut self, f: impl Fn(f32) -> f32 + Sync + Send) {
        use rayon::prelude::*;
        self.data.par_chunks_mut(1 << 14).for_each(|c| {
            for v in c {
                *v = f(*v);
            }
        });
    }

    /// A new tensor with `f` applied to every element.
    pub fn map(&self, f: impl Fn(f32) -> f32 + Sync + Send) -> Self {
        let mut out = self.clone();
        out.map_inplace(f);
        out
    }

    /// Largest absolute element-wise difference to `other` (None on shape mismatch).
    pub fn max_abs_diff(&self, other: &Tensor) -> Option<f32> {
        if self.shape != other.shape {
            return None;
        }
        Some(
            self.data
                .iter()
                .zip(&other.data)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, |m, d| {
                    if d.is_nan() || m.is_nan() {
                        f32::NAN
                    } else {
                        m.max(d)
                    }
                }),
        )
    }
}

pub(crate) fn strides_of(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}
