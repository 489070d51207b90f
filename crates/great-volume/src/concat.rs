use great_kernels::{conv2d, Conv2dParams};
use great_tensor::{Result, Tensor, TensorError};
use rayon::prelude::*;

/// `build_concat_volume`: `[N, 2C, D, H, W]` with channels 0..C = left (for every d; the
/// official code does not zero columns < d) and C..2C = right shifted right by d, zero-filled.
/// Plain version, kept as the oracle for [`concat_volume_conv`].
pub fn build_concat_volume(left: &Tensor, right: &Tensor, d: usize) -> Result<Tensor> {
    let (n, c, h, w) = left.dims4("build_concat_volume")?;
    right.expect_shape("build_concat_volume", &[n, c, h, w])?;
    let hw = h * w;
    let mut out = Tensor::zeros(&[n, 2 * c, d, h, w]);
    let o = out.data_mut();
    for b in 0..n {
        for ch in 0..c {
            let l = &left.data()[(b * c + ch) * hw..(b * c + ch + 1) * hw];
            let r = &right.data()[(b * c + ch) * hw..(b * c + ch + 1) * hw];
            for di in 0..d {
                let lo = ((b * 2 * c + ch) * d + di) * hw;
                o[lo..lo + hw].copy_from_slice(l);
                let ro = ((b * 2 * c + c + ch) * d + di) * hw;
                for y in 0..h {
                    for x in di..w {
                        o[ro + y * w + x] = r[y * w + x - di];
                    }
                }
            }
        }
    }
    Ok(out)
}

/// The (1, kh, kw) 3-D convolution (stride 1, padding (0, kh/2, kw/2)) of the concat
/// volume, computed without building it, one disparity slice at a time.
///
/// Because the kernel has depth 1 and the left half is the same for every d, the left
/// half contributes one 2-D conv `L`. The right half at disparity d is the right features
/// shifted by d, so each kernel column kx contributes a vertical-only conv `Y_kx` of the
/// unshifted right features, read at x + kx - pad - d. The only subtlety is the image
/// border: a tap at x' = x + kx - pad outside [0, W) is padding in the volume, and a tap
/// with x' - d < 0 is the shift's zero fill; both are skipped. This is exact: every
/// product of the 3-D conv appears once, in the same per-(kx) grouping.
pub struct ConcatVolumeConv {
    /// `L` with the bias added: [N, O, H, W].
    left: Tensor,
    /// `Y_kx` for each kernel column: [N, O, H, W].
    cols: Vec<Tensor>,
    pw: usize,
    disparities: usize,
}

impl ConcatVolumeConv {
    /// # Shapes
    /// left, right `[N, C, H, W]`, weight `[O, 2C, 1, kh, kw]`, `d` disparities
    pub fn new(
        left: &Tensor,
        right: &Tensor,
        weight: &Tensor,
        bias: Option<&[f32]>,
        d: usize,
    ) -> Result<Self> {
        let (n, c, h, w) = left.dims4("concat_volume_conv")?;
        right.expect_shape("concat_volume_conv", &[n, c, h, w])?;
        let (o, kh, kw) = match weight.shape() {
            &[o, c2, 1, kh, kw] if c2 == 2 * c && kh % 2 == 1 && kw % 2 == 1 => (o, kh, kw),
            s => {
                return Err(TensorError::ShapeMismatch {
                    op: "concat_volume_conv",
                    expected: format!("[O, {}, 1, odd kh, odd kw]", 2 * c),
                    found: s.to_vec(),
                })
            }
        };
        let (ph, pw) = (kh / 2, kw / 2);
        // Split the kernel: left half [O, C, kh, kw]; right half per column [O, C, kh, 1].
        let wd = weight.data();
        let mut wl = vec![0f32; o * c * kh * kw];
        let mut wr: Vec<Vec<f32>> = vec![vec![0f32; o * c * kh]; kw];
        for oc in 0..o {
            for ic in 0..2 * c {
                for y in 0..kh {
                    for x in 0..kw {
                        let v = wd[((oc * 2 * c + ic) * kh + y) * kw + x];
                        if ic < c {
                            wl[((oc * c + ic) * kh + y) * kw + x] = v;
                        } else {
                            wr[x][(oc * c + ic - c) * kh + y] = v;
                        }
                    }
                }
            }
        }
        let left = conv2d(
            left,
            &Tensor::new(&[o, c, kh, kw], wl)?,
            bias,
            &Conv2dParams::hw((1, 1), (ph, pw)),
        )?;
        let cols = wr
            .into_iter()
            .map(|col| {
                conv2d(
                    right,
                    &Tensor::new(&[o, c, kh, 1], col)?,
                    None,
                    &Conv2dParams::hw((1, 1), (ph, 0)),
                )
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            left,
            cols,
            pw,
            disparities: d,
        })
    }

    pub fn disparities(&self) -> usize {
        self.disparities
    }

    /// The output at disparity `di`.
    ///
    /// # Shapes
    /// `-> [N, O, H, W]`
    pub fn slice(&self, di: usize) -> Result<Tensor> {
        if di >= self.disparities {
            return Err(TensorError::Invalid {
                op: "ConcatVolumeConv::slice",
                msg: format!("disparity {di} of {}", self.disparities),
            });
        }
        let (_, _, h, w) = self.left.dims4("ConcatVolumeConv::slice")?;
        let hw = h * w;
        let pw = self.pw;
        let mut out = self.left.clone();
        out.data_mut()
            .par_chunks_mut(hw)
            .enumerate()
            .for_each(|(plane, dd)| {
                for (kx, yk) in self.cols.iter().enumerate() {
                    let yk = &yk.data()[plane * hw..(plane + 1) * hw];
                    for y in 0..h {
                        let row = &mut dd[y * w..(y + 1) * w];
                        let src = &yk[y * w..(y + 1) * w];
                        // x' = x + kx - pw must be in [0, W) and x' - d >= 0.
                        let lo = (di + pw).saturating_sub(kx);
                        let hi = (w + pw).saturating_sub(kx).min(w);
                        for x in lo..hi {
                            row[x] += src[x + kx - pw - di];
                        }
                    }
                }
            });
        Ok(out)
    }
}

/// All disparity slices of [`ConcatVolumeConv`] as one volume.
///
/// # Shapes
/// left, right `[N, C, H, W]`, weight `[O, 2C, 1, kh, kw]` -> `[N, O, D, H, W]`
pub fn concat_volume_conv(
    left: &Tensor,
    right: &Tensor,
    weight: &Tensor,
    bias: Option<&[f32]>,
    d: usize,
) -> Result<Tensor> {
    let stem = ConcatVolumeConv::new(left, right, weight, bias, d)?;
    let (n, o, h, w) = stem.left.dims4("concat_volume_conv")?;
    let mut out = Tensor::zeros(&[n, o, d, h, w]);
    for di in 0..d {
        put_depth_slice(&mut out, di, &stem.slice(di)?)?;
    }
    Ok(out)
}

/// Writes `slice` [N, O, H, W] into depth `di` of `volume` [N, O, D, H, W].
pub fn put_depth_slice(volume: &mut Tensor, di: usize, slice: &Tensor) -> Result<()> {
    let (n, o, d, h, w) = volume.dims5("put_depth_slice")?;
    slice.expect_shape("put_depth_slice", &[n, o, h, w])?;
    if di >= d {
        return Err(TensorError::Invalid {
            op: "put_depth_slice",
            msg: format!("depth {di} of {d}"),
        });
    }
    let hw = h * w;
    volume
        .data_mut()
        .par_chunks_mut(d * hw)
        .zip(slice.data().par_chunks(hw))
        .for_each(|(dst, src)| dst[di * hw..(di + 1) * hw].copy_from_slice(src));
    Ok(())
}

/// Rows `rows` of the volume from `slice` [N, O, h, W], a slab whose first row is row
/// `row0` of the volume, into depth `di` of `volume` [N, O, D, H, W].
pub fn put_depth_slice_rows(
    volume: &mut Tensor,
    di: usize,
    slice: &Tensor,
    row0: usize,
    rows: std::ops::Range<usize>,
) -> Result<()> {
    let (n, o, d, h, w) = volume.dims5("put_depth_slice_rows")?;
    let (sn, so, sh, sw) = slice.dims4("put_depth_slice_rows")?;
    if (sn, so, sw) != (n, o, w)
        || di >= d
        || rows.start < row0
        || rows.start > rows.end
        || rows.end > (row0 + sh).min(h)
    {
        return Err(TensorError::Invalid {
            op: "put_depth_slice_rows",
            msg: format!(
                "rows {rows:?} of a slice {:?} from row {row0} into depth {di} of {:?}",
                slice.shape(),
                volume.shape()
            ),
        });
    }
    let (hw, len) = (h * w, rows.len() * w);
    if hw == 0 || len == 0 {
        return Ok(());
    }
    let (at, from) = (di * hw + rows.start * w, (rows.start - row0) * w);
    volume
        .data_mut()
        .par_chunks_mut(d * hw)
        .zip(slice.data().par_chunks(sh * w))
        .for_each(|(dst, src)| dst[at..at + len].copy_from_slice(&src[from..from + len]));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slice_rows_land_at_their_depth_and_rows_only() {
        let (n, o, d, h, w) = (2, 3, 4, 6, 5);
        let mut vol = Tensor::zeros(&[n, o, d, h, w]);
        // A slab of rows 1..5 of depth 2; rows 2..4 of the volume are taken from it.
        let slab = Tensor::from_fn(&[n, o, 4, w], |i| 1.0 + i as f32);
        put_depth_slice_rows(&mut vol, 2, &slab, 1, 2..4).unwrap();
        for (i, &v) in vol.data().iter().enumerate() {
            let (x, y, z, c, b) = (
                i % w,
                i / w % h,
                i / (w * h) % d,
                i / (w * h * d) % o,
                i / (w * h * d * o),
            );
            let want = if z == 2 && (2..4).contains(&y) {
                slab.data()[((b * o + c) * 4 + y - 1) * w + x]
            } else {
                0.0
            };
            assert_eq!(v, want, "at {i}");
        }
        assert!(put_depth_slice_rows(&mut vol, 4, &slab, 1, 2..4).is_err());
        assert!(put_depth_slice_rows(&mut vol, 0, &slab, 1, 0..3).is_err());
        assert!(put_depth_slice_rows(&mut vol, 0, &slab, 1, 3..6).is_err());
    }
}
