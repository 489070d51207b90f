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

impl Drop for Tensor {
    fn drop(&mut self) {
        if self.data.capacity() >= POOL_MIN {
            spare::put(std::mem::take(&mut self.data));
        }
    }
}

/// Buffers of at least this many floats (32 MiB, where glibc's malloc maps fresh pages
/// for every allocation) are kept for reuse when freed: a conv output of the encoders
/// (123 MB at 384x1248) is freed just before the next of the same size is made, and new
/// pages cost the kernel a clear each (1.8-2.0 s of system time per pair on the 2-core
/// AMD EPYC; 1.0-1.6 s with the reuse).
const POOL_MIN: usize = 1 << 23;

/// Freed large buffers, for the next tensor of the same size. A request of another size
/// frees them all, so at most the last few freed buffers are held, only until the next
/// large allocation: the peak did not grow (GREAT-IGEV, RAFT, Selective at 384x1248).
mod spare {
    use std::sync::Mutex;

    static SPARE: Mutex<Vec<Vec<f32>>> = Mutex::new(Vec::new());
    const KEEP: usize = 3;

    pub(super) fn put(v: Vec<f32>) {
        let mut s = SPARE.lock().unwrap_or_else(|e| e.into_inner());
        s.push(v);
        if s.len() > KEEP {
            s.remove(0);
        }
    }

    pub(super) fn release() {
        SPARE.lock().unwrap_or_else(|e| e.into_inner()).clear();
    }

    /// An empty buffer with room for `n` floats: a kept one of capacity exactly `n` for a
    /// large `n`, where there is one; on a miss every kept buffer is freed (a different
    /// size is being made).
    pub(super) fn buffer(n: usize) -> Vec<f32> {
        if n < super::POOL_MIN {
            return Vec::with_capacity(n);
        }
        let mut s = SPARE.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(i) = s.iter().position(|v| v.capacity() == n) {
            let mut v = s.swap_remove(i);
            v.clear();
            return v;
        }
        s.clear();
        drop(s);
        Vec::with_capacity(n)
    }
}

/// Frees the large buffers kept for reuse (see [`Tensor`]'s drop): for a caller about to
/// work only on smaller tensors for a while, to whom they would be resident memory.
pub fn release_spare_buffers() {
    spare::release();
}

/// From this many elements copies run on all threads.
const PAR_COPY: usize = 1 << 18;
/// Elements per parallel copy job.
const COPY_PIECE: usize = 1 << 16;

/// `segments` joined in order into one buffer; large totals are copied in parallel
/// pieces (the result is the same bytes either way).
pub(crate) fn concat_segments(segments: &[&[f32]]) -> Vec<f32> {
    let total: usize = segments.iter().map(|s| s.len()).sum();
    let mut v = spare::buffer(total);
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
            let mut v = spare::buffer(n);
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

    pub fn into_data(mut self) -> Vec<f32> {
        std::mem::take(&mut self.data)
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
    pub fn reshape(mut self, shape: &[usize]) -> Result<Self> {
        let n: usize = shape.iter().product();
        if n != self.data.len() {
            return Err(TensorError::ShapeMismatch {
                op: "reshape",
                expected: format!("{} elements for {:?}", n, shape),
                found: std::mem::take(&mut self.shape),
            });
        }
        self.shape = shape.to_vec();
        Ok(self)
    }

    /// Adds a size-1 axis at `axis` (like `torch.unsqueeze`).
    pub fn unsqueeze(mut self, axis: usize) -> Result<Self> {
        if axis > self.shape.len() {
            return Err(TensorError::Axis {
                op: "unsqueeze",
                axis,
                shape: std::mem::take(&mut self.shape),
            });
        }
        self.shape.insert(axis, 1);
        Ok(self)
    }

    /// Removes a size-1 axis at `axis` (like `torch.squeeze(axis)` on a size-1 axis).
    pub fn squeeze(mut self, axis: usize) -> Result<Self> {
        if self.shape.get(axis) != Some(&1) {
            return Err(TensorError::Axis {
                op: "squeeze",
                axis,
                shape: std::mem::take(&mut self.shape),
            });
        }
        self.shape.remove(axis);
        Ok(self)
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Kept buffers come back fully rewritten: a zeros or a clone of the size of a
    /// dropped tensor full of other values holds only its own values, as does one made
    /// after a miss of another size (which frees the kept ones).
    #[test]
    fn reused_large_buffers_hold_only_new_values() {
        let n = POOL_MIN;
        drop(Tensor::full(&[n], 7.5));
        let z = Tensor::zeros(&[n]);
        assert!(z.data().iter().all(|&v| v == 0.0));
        let src = Tensor::full(&[n], -2.0);
        drop(Tensor::full(&[n], 9.0));
        let c = src.clone();
        assert_eq!(c, src);
        drop((z, c));
        let other = Tensor::full(&[n + 16], 1.0);
        assert!(other.data().iter().all(|&v| v == 1.0));
        let again = Tensor::full(&[n], 4.0);
        assert!(again.data().iter().all(|&v| v == 4.0));
        assert_eq!(again.into_data().len(), n);
    }
}
