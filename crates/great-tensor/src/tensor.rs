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
        let cap = self.data.capacity();
        if cap >= POOL_MIN || self.data.len() >= MID_MIN || (cap >= MID_MIN && in_band_scope()) {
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

/// While a [`BufferReuse`] is alive, freed buffers from this many floats (1 MiB) up to
/// [`POOL_MIN`] are kept too, up to [`MID_CAP`] floats in all, for
/// [`Tensor::for_overwrite`]: a GRU iteration makes the same ~200 MB of conv outputs
/// each time, and filling each before the kernel overwrote it was ~3% of a GREAT-IGEV
/// run.
const MID_MIN: usize = 1 << 18;
/// 256 MiB of mid-size buffers at most (the oldest are freed first).
const MID_CAP: usize = 1 << 26;

/// Floats of freed large buffers the pool may hold at once (`usize::MAX`: as many as
/// [`spare`] keeps, three); see [`limit_spare_buffers`].
static LARGE_CAP: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(usize::MAX);

/// Caps the freed large buffers kept for reuse at `bytes` in all (`None`: no cap beyond
/// the usual three) and frees what is above it now; returns the previous cap. At full
/// resolution three kept buffers are gigabytes of resident memory no tensor uses, so a
/// run under a memory plan keeps none and pays the fresh pages instead.
pub fn limit_spare_buffers(bytes: Option<usize>) -> Option<usize> {
    let floats = bytes.map_or(usize::MAX, |b| b / std::mem::size_of::<f32>());
    let old = LARGE_CAP.swap(floats, std::sync::atomic::Ordering::SeqCst);
    spare::trim_large();
    (old != usize::MAX).then(|| old * std::mem::size_of::<f32>())
}

/// Live [`BufferReuse`] guards.
static MID_USERS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// Keeps freed mid-size buffers (1 to 32 MiB) for reuse while it lives, and frees them
/// when the last one is dropped: for a loop that makes tensors of the same sizes over
/// and over (the GRU iterations). Outside one they go back to the allocator at once, as
/// the encoders' and volumes' many sizes would only raise the peak (GREAT-Selective
/// 989 -> 1019 MiB with the buffers kept throughout).
pub struct BufferReuse(());

impl BufferReuse {
    pub fn start() -> Self {
        MID_USERS.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        BufferReuse(())
    }
}

impl Drop for BufferReuse {
    fn drop(&mut self) {
        if MID_USERS.fetch_sub(1, std::sync::atomic::Ordering::SeqCst) == 1 {
            spare::release_mid();
        }
    }
}

/// A [`BandReuse`] buffer not asked for in this many requests (of 1 MiB or more) since it
/// was freed is freed: a band loop asks again for its sizes within a few requests, and
/// whatever stays longer is resident memory no tensor uses (RAFT-Stereo's feature network
/// at Middlebury-F, Zen 5: 4 -> 8 -> 16 requests, 2228 / 2271 / 2389 MB peak resident,
/// 2003 without the reuse; the time the same).
const BAND_AGE: usize = 8;

/// Live [`BandReuse`] scopes, and the floats of freed buffers they may keep in all.
static BAND_USERS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
static BAND_CAP: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// While it lives, freed buffers of 1 MiB and more are kept (up to `bytes` in all, the
/// oldest freed first, none longer than [`BAND_AGE`] requests) for tensors of about their
/// size: for loops over row bands, whose buffers come and go per band and differ by a few
/// rows of halo between bands, where the other pools keep nothing (a memory plan's,
/// [`limit_spare_buffers`]) or only buffers of exactly one size. A fresh buffer gets its
/// size class's capacity (at most 1/8 more, not touched, so not resident, until a larger
/// band uses it) and serves any request from 4/5 of its capacity up to it. Without it
/// every band's buffers are fresh pages, a fault and a clear each: 12-17% of the lean
/// plan's streamed feature network and banded context trunk at Middlebury-F (Zen 5). The
/// kept buffers are freed when the last scope ends.
pub struct BandReuse(());

impl BandReuse {
    pub fn start(bytes: usize) -> Self {
        use std::sync::atomic::Ordering::SeqCst;
        BAND_CAP.fetch_max(bytes / std::mem::size_of::<f32>(), SeqCst);
        BAND_USERS.fetch_add(1, SeqCst);
        BandReuse(())
    }
}

impl Drop for BandReuse {
    fn drop(&mut self) {
        use std::sync::atomic::Ordering::SeqCst;
        if BAND_USERS.fetch_sub(1, SeqCst) == 1 {
            BAND_CAP.store(0, SeqCst);
            spare::release_band();
        }
    }
}

fn in_band_scope() -> bool {
    BAND_USERS.load(std::sync::atomic::Ordering::SeqCst) > 0
}

/// The capacity a fresh buffer of `n` floats gets: `n`, or in a [`BandReuse`] scope for
/// `n` of at least [`MID_MIN`] its size class, the least `m * 2^e >= n` with `m` in 8..=16.
fn fresh_capacity(n: usize) -> usize {
    if n < MID_MIN || !in_band_scope() {
        return n;
    }
    let e = (usize::BITS - n.leading_zeros()).saturating_sub(4);
    n.div_ceil(1 << e) << e
}

/// Freed large buffers, for the next large tensor that fits one (and is at least a third
/// of its size). A request that none fits frees the large ones, so at most the last
/// few are held, only until the next large allocation: the peak did not grow (GREAT-IGEV,
/// RAFT, Selective at 384x1248). Mid-size ones stay until [`MID_CAP`] pushes them out.
/// Every buffer's elements are initialised floats (those its tensor last held, and zeros
/// where it grew), so handing it out whole is sound.
mod spare {
    use std::collections::VecDeque;
    use std::sync::Mutex;

    pub(super) struct Pools {
        pub(super) large: Vec<Vec<f32>>,
        mid: VecDeque<Vec<f32>>,
        pub(super) mid_floats: usize,
        /// A [`super::BandReuse`] scope's buffers, oldest first, each with the count of
        /// requests when it was freed; their capacity; the requests so far.
        pub(super) band: VecDeque<(Vec<f32>, usize)>,
        band_floats: usize,
        band_requests: usize,
    }

    static SPARE: Mutex<Pools> = Mutex::new(Pools {
        large: Vec::new(),
        mid: VecDeque::new(),
        mid_floats: 0,
        band: VecDeque::new(),
        band_floats: 0,
        band_requests: 0,
    });
    const KEEP: usize = 3;

    pub(super) fn pools() -> std::sync::MutexGuard<'static, Pools> {
        SPARE.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub(super) fn put(v: Vec<f32>) {
        if v.capacity() >= super::MID_MIN && super::in_band_scope() {
            let cap = super::BAND_CAP.load(std::sync::atomic::Ordering::SeqCst);
            let mut s = pools();
            s.band_floats += v.capacity();
            let at = s.band_requests;
            s.band.push_back((v, at));
            let Pools {
                band, band_floats, ..
            } = &mut *s;
            free_oldest(band, band_floats, |(old, _)| old.capacity(), |f| f > cap);
            return;
        }
        let large = v.capacity() >= super::POOL_MIN;
        if !large && super::MID_USERS.load(std::sync::atomic::Ordering::SeqCst) == 0 {
            return;
        }
        let mut s = pools();
        if large {
            s.large.push(v);
            if s.large.len() > KEEP {
                s.large.remove(0);
            }
            drop(s);
            trim_large();
            return;
        }
        s.mid_floats += v.len();
        s.mid.push_back(v);
        let Pools {
            mid, mid_floats, ..
        } = &mut *s;
        free_oldest(mid, mid_floats, Vec::len, |f| f > super::MID_CAP);
    }

    /// Frees the oldest of `kept` (counted in `floats`, `size` each) while `over(floats)`.
    fn free_oldest<T>(
        kept: &mut VecDeque<T>,
        floats: &mut usize,
        size: impl Fn(&T) -> usize,
        over: impl Fn(usize) -> bool,
    ) {
        while over(*floats) {
            match kept.pop_front() {
                Some(old) => *floats -= size(&old),
                None => break,
            }
        }
    }

    /// Frees the oldest kept large buffers until they hold no more than the cap.
    pub(super) fn trim_large() {
        let cap = super::LARGE_CAP.load(std::sync::atomic::Ordering::SeqCst);
        let mut s = pools();
        while s.large.iter().map(Vec::capacity).sum::<usize>() > cap {
            s.large.remove(0);
        }
    }

    pub(super) fn release() {
        pools().large.clear();
        release_band();
        release_mid();
    }

    pub(super) fn release_band() {
        let mut s = pools();
        s.band.clear();
        s.band_floats = 0;
    }

    pub(super) fn release_mid() {
        let mut s = pools();
        s.mid.clear();
        s.mid_floats = 0;
    }

    /// A kept buffer with room for `n` floats, as it was freed (its length its last
    /// tensor's): for a large `n` the smallest kept one that fits, and a miss frees the
    /// kept large ones (another size is being made); for a mid-size `n` the newest of
    /// length `n`.
    fn kept(n: usize) -> Option<Vec<f32>> {
        let mut s = pools();
        if n >= super::MID_MIN && super::in_band_scope() {
            // The smallest of about n (see BandReuse); a miss keeps the others, unless
            // none asked for them in the last BAND_AGE requests.
            s.band_requests += 1;
            let now = s.band_requests;
            while s
                .band
                .front()
                .is_some_and(|(_, at)| at + super::BAND_AGE < now)
            {
                if let Some((old, _)) = s.band.pop_front() {
                    s.band_floats -= old.capacity();
                }
            }
            let i = s
                .band
                .iter()
                .enumerate()
                .filter(|(_, (v, _))| v.capacity() >= n && v.capacity() * 4 <= n * 5)
                .min_by_key(|(_, (v, _))| v.capacity())
                .map(|(i, _)| i)?;
            let (v, _) = s.band.remove(i)?;
            s.band_floats -= v.capacity();
            return Some(v);
        }
        if n >= super::POOL_MIN {
            // The smallest kept buffer with room for n (one of exactly n first), at most
            // three times n: the encoders' full-resolution buffers serve their
            // half-resolution tensors and the next encoder's full-resolution ones, where
            // fresh pages cost a fault and a clear each (about 0.2 M faults per RAFT pair).
            let fit = s
                .large
                .iter()
                .enumerate()
                .filter(|(_, v)| v.capacity() >= n && v.capacity() <= 3 * n)
                .min_by_key(|(_, v)| (v.capacity(), v.len() != n))
                .map(|(i, _)| i);
            return match fit {
                Some(i) => Some(s.large.swap_remove(i)),
                None => {
                    s.large.clear();
                    None
                }
            };
        }
        if n < super::MID_MIN {
            return None;
        }
        let i = s.mid.iter().rposition(|v| v.len() == n)?;
        let v = s.mid.remove(i)?;
        s.mid_floats -= v.len();
        Some(v)
    }

    /// A kept buffer of exactly `n` initialised floats ([`kept`], cut to `n` or grown
    /// with zeros).
    pub(super) fn take(n: usize) -> Option<Vec<f32>> {
        let mut v = kept(n)?;
        if v.len() >= n {
            v.truncate(n);
        } else {
            // Initialised floats throughout; the grown tail by all threads.
            use rayon::prelude::*;
            v.par_extend(rayon::iter::repeat_n(0.0f32, n - v.len()));
        }
        Some(v)
    }

    /// An empty buffer with room for `n` floats, a kept one where there is one.
    pub(super) fn buffer(n: usize) -> Vec<f32> {
        match kept(n) {
            Some(mut v) => {
                v.clear();
                v
            }
            None => Vec::with_capacity(super::fresh_capacity(n)),
        }
    }
}

/// Frees the buffers kept for reuse (see [`Tensor`]'s drop): for a caller about to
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

    /// A tensor of `shape` for a caller that writes every element before it reads any
    /// (a kernel's output): its values are unspecified. A kept buffer that fits is handed
    /// out as it is (the floats of an earlier tensor, and zeros where a large one grew)
    /// instead of being filled; otherwise it is zeros, as [`Tensor::zeros`].
    pub fn for_overwrite(shape: &[usize]) -> Self {
        let n: usize = shape.iter().product();
        match spare::take(n) {
            Some(data) => Self {
                shape: shape.to_vec(),
                data,
            },
            // Nothing kept of this size: no second look in the pools.
            None => Self::filled(shape, 0.0, || Vec::with_capacity(fresh_capacity(n))),
        }
    }

    pub fn full(shape: &[usize], value: f32) -> Self {
        let n: usize = shape.iter().product();
        Self::filled(shape, value, || spare::buffer(n))
    }

    /// `value` everywhere; a large buffer comes from `buffer` (empty, room for all).
    fn filled(shape: &[usize], value: f32, buffer: impl FnOnce() -> Vec<f32>) -> Self {
        let n: usize = shape.iter().product();
        // Large buffers are filled by all threads: calloc clears reused heap memory with
        // one memset on the calling thread (0.4 s of a GREAT-IGEV run, the pool idle).
        let data = if n >= 1 << 18 {
            use rayon::prelude::*;
            let mut v = buffer();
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

    /// Gives the buffer's room beyond the tensor's elements back to the allocator: for a
    /// tensor that lives long in a buffer reused from a larger one (see [`BandReuse`]),
    /// whose tail pages would stay resident.
    pub fn shrink_to_fit(&mut self) {
        if self.data.capacity() > self.data.len() {
            self.data.shrink_to_fit();
        }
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
        let _one = REUSE_TESTS.lock().unwrap_or_else(|e| e.into_inner());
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

    /// The pools and the reuse scope are global: the tests that use them run one at a time.
    static REUSE_TESTS: std::sync::Mutex<()> = std::sync::Mutex::new(());

    /// A freed large buffer serves a smaller large tensor (up to three times its size)
    /// and, freed again, a larger one up to its capacity: the same memory each time, cut
    /// to the new length or grown with zeros; a buffer more than three times the request
    /// is not used (and a miss frees it).
    #[test]
    fn large_buffers_serve_smaller_and_regrown_sizes() {
        let _one = REUSE_TESTS.lock().unwrap_or_else(|e| e.into_inner());
        release_spare_buffers();
        let (big, small) = (2 * POOL_MIN + 3, POOL_MIN + 5);
        let a = Tensor::full(&[big], 7.5);
        let at = a.data().as_ptr();
        drop(a);
        let b = Tensor::for_overwrite(&[1, small]);
        assert_eq!(b.data().as_ptr(), at, "the big buffer is reused");
        assert_eq!(b.len(), small);
        assert!(b.data().iter().all(|&v| v == 7.5), "cut, not filled");
        drop(b);
        let c = Tensor::for_overwrite(&[big]);
        assert_eq!(c.data().as_ptr(), at, "and grows back within its capacity");
        assert!(c.data()[..small].iter().all(|&v| v == 7.5));
        assert!(
            c.data()[small..].iter().all(|&v| v == 0.0),
            "the tail is zeros"
        );
        drop(c);
        let z = Tensor::zeros(&[small]);
        assert_eq!(z.data().as_ptr(), at);
        assert!(z.data().iter().all(|&v| v == 0.0));
        drop(z);
        let huge = 3 * POOL_MIN + 100;
        drop(Tensor::full(&[huge], 1.0));
        let d = Tensor::for_overwrite(&[POOL_MIN]);
        assert!(
            d.data().iter().all(|&v| v == 0.0),
            "over three times: a miss"
        );
        assert!(spare::pools().large.is_empty(), "which freed the kept ones");
        drop(d);
        release_spare_buffers();
    }

    /// While a BufferReuse lives, a freed mid-size buffer is handed to the next
    /// for_overwrite of its size as it is (its old values: the caller overwrites them);
    /// zeros of that size are still zeros; without a guard, or after the last guard is
    /// dropped, nothing is kept and for_overwrite gives zeros.
    #[test]
    fn for_overwrite_reuses_mid_buffers_only_inside_a_reuse_scope() {
        let _one = REUSE_TESTS.lock().unwrap_or_else(|e| e.into_inner());
        // Sizes no other test makes, so no other thread takes these buffers.
        let n = MID_MIN + 12_345;
        let m = MID_MIN + 54_321;
        drop(Tensor::full(&[n], 3.0));
        assert!(Tensor::for_overwrite(&[n]).data().iter().all(|&v| v == 0.0));

        let reuse = BufferReuse::start();
        let a = Tensor::full(&[1, n], 3.0);
        let at = a.data().as_ptr();
        drop(a);
        let b = Tensor::for_overwrite(&[n, 1]);
        assert_eq!(b.shape(), &[n, 1]);
        assert_eq!(b.data().as_ptr(), at, "the freed buffer is reused");
        assert!(b.data().iter().all(|&v| v == 3.0), "as it was: not filled");
        drop(b);
        assert!(Tensor::zeros(&[n]).data().iter().all(|&v| v == 0.0));
        drop(Tensor::full(&[m], 5.0));
        let other = Tensor::for_overwrite(&[m - 1]);
        assert!(
            other.data().iter().all(|&v| v == 0.0),
            "another size is a miss"
        );
        assert_eq!(other.len(), m - 1);
        drop(other);
        // More than MID_CAP of freed buffers: the oldest go first, the total stays bounded.
        let many = MID_CAP / n + 2;
        let kept: Vec<Tensor> = (0..many).map(|_| Tensor::full(&[n], 1.0)).collect();
        drop(kept);
        assert!(spare::pools().mid_floats <= MID_CAP);
        drop(reuse);
        assert_eq!(spare::pools().mid_floats, 0, "freed with the last guard");
        drop(Tensor::full(&[n], 3.0));
        assert!(Tensor::for_overwrite(&[n]).data().iter().all(|&v| v == 0.0));
    }

    /// In a BandReuse scope a fresh buffer gets its size class's room; freed, it serves a
    /// request a few rows smaller or larger (up to its room, from 4/5 of it) with its old
    /// values (for_overwrite) or fully rewritten (zeros), not one far smaller; a buffer
    /// nobody asks for in BAND_AGE requests is freed, and so is the rest when the scope
    /// ends; outside a scope nothing of these sizes is kept.
    #[test]
    fn band_reuse_serves_nearby_sizes_for_a_few_requests() {
        let _one = REUSE_TESTS.lock().unwrap_or_else(|e| e.into_inner());
        release_spare_buffers();
        // Sizes no other test makes.
        let n = 3 * MID_MIN + 4321;
        let scope = BandReuse::start(64 << 20);
        let a = Tensor::full(&[n], 2.5);
        let room = a.data.capacity();
        assert!(room >= n && room * 8 <= n * 9, "{room} for {n}");
        assert_eq!(room, fresh_capacity(n));
        let at = a.data().as_ptr();
        drop(a);
        let b = Tensor::for_overwrite(&[room]);
        assert_eq!(b.data().as_ptr(), at, "grown up to its room");
        assert!(b.data()[..n].iter().all(|&v| v == 2.5));
        assert!(b.data()[n..].iter().all(|&v| v == 0.0), "the tail is zeros");
        drop(b);
        let c = Tensor::zeros(&[room * 4 / 5 + 1]);
        assert_eq!(c.data().as_ptr(), at, "and cut to a smaller band");
        assert!(c.data().iter().all(|&v| v == 0.0));
        drop(c);
        let d = Tensor::for_overwrite(&[room / 2]);
        assert_ne!(d.data().as_ptr(), at, "half its room: not this buffer");
        assert!(d.data().iter().all(|&v| v == 0.0));
        assert_eq!(spare::pools().band.len(), 1, "a miss keeps it");
        drop(d);
        let other = 5 * MID_MIN + 777;
        for _ in 0..BAND_AGE {
            drop(Tensor::for_overwrite(&[other]));
        }
        assert!(
            spare::pools()
                .band
                .iter()
                .all(|(v, _)| v.capacity() != room),
            "unasked for BAND_AGE requests: freed"
        );
        assert!(!spare::pools().band.is_empty());
        drop(scope);
        assert!(spare::pools().band.is_empty(), "freed with the scope");
        let e = Tensor::full(&[n], 1.0);
        assert_eq!(e.data.capacity(), n, "no room added outside a scope");
        drop(e);
        assert!(spare::pools().band.is_empty());
        let mut f = Tensor::full(&[n], 1.0);
        f.data.reserve_exact(MID_MIN);
        f.shrink_to_fit();
        assert_eq!(f.data.capacity(), n);
        assert!(f.data().iter().all(|&v| v == 1.0));
    }

    /// The ops that make their outputs with for_overwrite write them whole: each result
    /// on a reused NaN-filled buffer has the bits of the same op on fresh zeros.
    #[test]
    fn ops_overwrite_reused_buffers_whole() {
        let _one = REUSE_TESTS.lock().unwrap_or_else(|e| e.into_inner());
        use crate::ops;
        let mut i = 0u32;
        let x = Tensor::from_fn(&[1, 16, 257, 259], |_| {
            i = i.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (i >> 8) as f32 / (1 << 24) as f32 - 0.5
        });
        let runs: [(&str, &dyn Fn() -> Tensor); 3] = [
            ("avg_pool2d", &|| {
                ops::avg_pool2d(&x, ops::Pool2d::square(3, 2, 1)).unwrap()
            }),
            ("bilinear", &|| {
                ops::interpolate_bilinear_ac(&x, 130, 127).unwrap()
            }),
            ("nearest", &|| {
                ops::interpolate_nearest(&x, 127, 130).unwrap()
            }),
        ];
        for (name, f) in runs {
            let fresh = f();
            assert!(fresh.len() >= MID_MIN, "{name}: a kept size");
            let reuse = BufferReuse::start();
            drop(Tensor::full(fresh.shape(), f32::NAN));
            let again = f();
            drop(reuse);
            let bits = |t: &Tensor| t.data().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&fresh), bits(&again), "{name}");
        }
    }
}
