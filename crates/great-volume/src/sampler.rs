use crate::lean::{self, decode, sample, BlockPyramid, Needed, OutPtr, RowCorrelation, Tap};
use great_kernels::{grid_sample_1d_to_nchw, matmul};
use great_tensor::{ops, Result, Tensor, TensorError};
use rayon::prelude::*;

/// All-pairs correlation along rows, not scaled (GREAT-IGEV's local volume):
/// `corr[b, y, x1, x2] = sum_c left[b, c, y, x1] * right[b, c, y, x2]`.
///
/// # Shapes
/// left `[B, C, H, W1]`, right `[B, C, H, W2]` -> `[B*H*W1, W2]`
pub fn local_correlation(left: &Tensor, right: &Tensor) -> Result<Tensor> {
    let (b, c, h, w1) = left.dims4("local_correlation")?;
    let (b2, c2, h2, w2) = right.dims4("local_correlation")?;
    if (b, c, h) != (b2, c2, h2) {
        return Err(TensorError::ShapeMismatch {
            op: "local_correlation",
            expected: format!("[{b}, {c}, {h}, W2]"),
            found: right.shape().to_vec(),
        });
    }
    let l = ops::permute(left, &[0, 2, 3, 1])?.reshape(&[b * h, w1, c])?;
    let r = ops::permute(right, &[0, 2, 3, 1])?.reshape(&[b * h, w2, c])?;
    matmul(&l, &r, true)?.reshape(&[b * h * w1, w2])
}

/// Average pool with kernel and stride 2 along the last axis (`avg_pool2d([1,2])`).
pub(crate) fn halve_last(x: &Tensor) -> Result<Tensor> {
    let r = x.rank();
    let w = x.shape()[r - 1];
    let wo = w / 2;
    let rows = x.len().checked_div(w).unwrap_or(0);
    let mut shape = x.shape().to_vec();
    shape[r - 1] = wo;
    let mut out = vec![0f32; rows * wo];
    for i in 0..rows {
        for j in 0..wo {
            out[i * wo + j] = (x.data()[i * w + 2 * j] + x.data()[i * w + 2 * j + 1]) / 2.0;
        }
    }
    Tensor::new(&shape, out)
}

/// How a sampler holds its volumes.
enum CombinedStore {
    /// Per level: global `[P, C, D_l]` and local `[P, 1, W2_l]`, P = B*H*W.
    Pyramids {
        global: Vec<Tensor>,
        local: Vec<Tensor>,
    },
    /// The inputs as given: match features `[B, C, H, W1]` / `[B, C, H, W2]` and the
    /// global volume `[B, Cg, D, H, W]`; every lookup computes its taps from them.
    Lean {
        left: Tensor,
        right: Tensor,
        volume: Tensor,
    },
}

/// `CombinedVolumeSampler` of GREAT-IGEV / -Selective: pyramids of the global (excitive
/// attention) volume over disparity and of the local all-pairs volume over the right
/// image's columns, sampled around the current disparity at every GRU iteration.
///
/// Two ways to hold them, with bit-identical lookups: [`CombinedVolumeSampler::new`] stores
/// both pyramids (P * (Cg * D + W2) floats and half that again per level: 2.5 GB at
/// Middlebury-F's 1/4 resolution); [`CombinedVolumeSampler::new_lean`] keeps only its
/// inputs and computes each lookup's local correlation for the columns its taps read,
/// and the global levels above 0 by the same halving.
pub struct CombinedVolumeSampler {
    store: CombinedStore,
    levels: usize,
    radius: usize,
    dims: (usize, usize, usize),
    channels: usize,
}

/// Checks the shapes of a combined sampler's inputs: (b, cg, d, h, w) of the volume.
fn combined_dims(
    match_left: &Tensor,
    match_right: &Tensor,
    global_volume: &Tensor,
    levels: usize,
) -> Result<(usize, usize, usize, usize, usize)> {
    let (b, cg, d, h, w) = global_volume.dims5("CombinedVolumeSampler")?;
    let (lb, c, lh, lw) = match_left.dims4("CombinedVolumeSampler")?;
    if (lb, lh, lw) != (b, h, w) || levels == 0 {
        return Err(TensorError::ShapeMismatch {
            op: "CombinedVolumeSampler",
            expected: format!("features [{b}, C, {h}, {w}] and >= 1 level"),
            found: match_left.shape().to_vec(),
        });
    }
    let (rb, rc, rh, _) = match_right.dims4("local_correlation")?;
    if (rb, rc, rh) != (b, c, h) {
        return Err(TensorError::ShapeMismatch {
            op: "local_correlation",
            expected: format!("[{b}, {c}, {h}, W2]"),
            found: match_right.shape().to_vec(),
        });
    }
    Ok((b, cg, d, h, w))
}

fn check_levels(op: &'static str, levels: usize) -> Result<()> {
    if levels > lean::MAX_LEVELS {
        return Err(TensorError::Invalid {
            op,
            msg: format!(
                "{levels} levels: at most {} are supported",
                lean::MAX_LEVELS
            ),
        });
    }
    Ok(())
}

/// `2^lvl` as the stored lookups compute it.
#[inline(always)]
fn scale(lvl: usize) -> f32 {
    (1u32 << lvl) as f32
}

impl CombinedVolumeSampler {
    /// Builds and stores both pyramids.
    ///
    /// # Shapes
    /// match features `[B, C, H, W]`, global volume `[B, Cg, D, H, W]`
    pub fn new(
        match_left: &Tensor,
        match_right: &Tensor,
        global_volume: &Tensor,
        radius: usize,
        levels: usize,
    ) -> Result<Self> {
        let (b, cg, d, h, w) = combined_dims(match_left, match_right, global_volume, levels)?;
        check_levels("CombinedVolumeSampler", levels)?;
        let p = b * h * w;
        let g0 = ops::permute(global_volume, &[0, 3, 4, 1, 2])?.reshape(&[p, cg, d])?;
        let corr = local_correlation(match_left, match_right)?;
        let w2 = corr.shape()[1];
        let l0 = corr.reshape(&[p, 1, w2])?;
        let mut global = vec![g0];
        let mut local = vec![l0];
        for _ in 1..levels {
            global.push(halve_last(global.last().expect("level 0"))?);
            local.push(halve_last(local.last().expect("level 0"))?);
        }
        Ok(Self {
            store: CombinedStore::Pyramids { global, local },
            levels,
            radius,
            dims: (b, h, w),
            channels: cg,
        })
    }

    /// Keeps the inputs themselves (moved in, not copied) and computes every lookup from
    /// them; [`lookup`](Self::lookup) gives the same bits as [`new`](Self::new)'s. It stores
    /// no pyramid (nothing beyond its inputs), and each lookup computes, per block of 32
    /// pixels of a row, the correlation columns its taps read: about 32 + (2r + 2) *
    /// 2^(levels-1) plus the block's disparity spread, instead of all W2.
    ///
    /// # Shapes
    /// match features `[B, C, H, W]` (right: `[B, C, H, W2]`), global volume
    /// `[B, Cg, D, H, W]`
    pub fn new_lean(
        match_left: Tensor,
        match_right: Tensor,
        global_volume: Tensor,
        radius: usize,
        levels: usize,
    ) -> Result<Self> {
        let (b, cg, _, h, w) = combined_dims(&match_left, &match_right, &global_volume, levels)?;
        check_levels("CombinedVolumeSampler", levels)?;
        Ok(Self {
            store: CombinedStore::Lean {
                left: match_left,
                right: match_right,
                volume: global_volume,
            },
            levels,
            radius,
            dims: (b, h, w),
            channels: cg,
        })
    }

    /// The pyramid levels, for tests and traces: (global `[P, C, D_l]`, local
    /// `[P, 1, W2_l]`). Empty for a lean sampler, which stores none.
    pub fn pyramids(&self) -> (&[Tensor], &[Tensor]) {
        match &self.store {
            CombinedStore::Pyramids { global, local } => (global, local),
            CombinedStore::Lean { .. } => (&[], &[]),
        }
    }

    /// Whether this sampler was built by [`new_lean`](Self::new_lean).
    pub fn is_lean(&self) -> bool {
        matches!(self.store, CombinedStore::Lean { .. })
    }

    /// Bytes of the tensors the sampler holds (pyramids, or the lean one's inputs).
    pub fn stored_bytes(&self) -> usize {
        let t: Vec<&Tensor> = match &self.store {
            CombinedStore::Pyramids { global, local } => global.iter().chain(local).collect(),
            CombinedStore::Lean {
                left,
                right,
                volume,
            } => vec![left, right, volume],
        };
        t.iter().map(|t| t.len() * 4).sum()
    }

    /// Number of features per pixel: levels * (C + 1) * (2r + 1).
    pub fn out_channels(&self) -> usize {
        self.levels * (self.channels + 1) * (2 * self.radius + 1)
    }

    /// Samples `[global level 0 (C x taps, channel-major), local level 0 (taps), global
    /// level 1, local level 1, ...]` with global taps at d/2^l + dx and local taps at
    /// (x - d)/2^l + dx, dx in -r..=r, bilinear with zero padding (grid_sample,
    /// align_corners=True).
    ///
    /// # Shapes
    /// disp `[B, 1, H, W]` -> `[B, levels*(C+1)*(2r+1), H, W]`
    pub fn lookup(&self, disp: &Tensor) -> Result<Tensor> {
        let (b, h, w) = self.dims;
        disp.expect_shape("CombinedVolumeSampler::lookup", &[b, 1, h, w])?;
        match &self.store {
            CombinedStore::Pyramids { global, local } => self.lookup_stored(global, local, disp),
            CombinedStore::Lean {
                left,
                right,
                volume,
            } => Ok(self.lookup_lean(left, right, volume, disp, (0, h))),
        }
    }

    /// Rows `[r0, r1)` of [`lookup`](Self::lookup)'s output, `[B, channels, r1 - r0, W]`:
    /// the same bits (a pixel's taps read its own disparity alone). A lean sampler
    /// computes those rows alone; a stored one computes the whole lookup and crops it.
    pub fn lookup_rows(&self, disp: &Tensor, (r0, r1): (usize, usize)) -> Result<Tensor> {
        let (b, h, w) = self.dims;
        disp.expect_shape("CombinedVolumeSampler::lookup_rows", &[b, 1, h, w])?;
        if r0 >= r1 || r1 > h {
            return Err(TensorError::Invalid {
                op: "CombinedVolumeSampler::lookup_rows",
                msg: format!("rows {r0}..{r1} of a map {h} rows high"),
            });
        }
        match &self.store {
            CombinedStore::Pyramids { global, local } => {
                ops::narrow(&self.lookup_stored(global, local, disp)?, 2, r0, r1 - r0)
            }
            CombinedStore::Lean {
                left,
                right,
                volume,
            } => Ok(self.lookup_lean(left, right, volume, disp, (r0, r1))),
        }
    }

    fn lookup_stored(&self, global: &[Tensor], local: &[Tensor], disp: &Tensor) -> Result<Tensor> {
        let (b, h, w) = self.dims;
        let p = b * h * w;
        let taps = 2 * self.radius + 1;
        let r = self.radius as f32;
        let per_level = (self.channels + 1) * taps;
        let total = self.out_channels();
        let mut out = Tensor::for_overwrite(&[b, total, h, w]);
        for (lvl, (g, l)) in global.iter().zip(local).enumerate() {
            let s = scale(lvl);
            // Every tap is written below (Tensor::zeros would fill first).
            let (mut gx, mut lx) = (
                Tensor::for_overwrite(&[p, taps]),
                Tensor::for_overwrite(&[p, taps]),
            );
            gx.data_mut()
                .par_chunks_mut(taps)
                .zip(lx.data_mut().par_chunks_mut(taps))
                .zip(disp.data().par_iter())
                .enumerate()
                .for_each(|(i, ((g, l), &dv))| {
                    let x = (i % w) as f32;
                    for t in 0..taps {
                        let dx = t as f32 - r;
                        g[t] = dx + dv / s;
                        l[t] = x / s - dv / s + dx;
                    }
                });
            // Straight into the output's channels: global C x taps, then local taps.
            let base = lvl * per_level;
            grid_sample_1d_to_nchw(g, &gx, &mut out, base)?;
            let at = base + self.channels * taps;
            grid_sample_1d_to_nchw(l, &lx, &mut out, at)?;
        }
        Ok(out)
    }

    /// The lean lookup, block by block of [`lean::BLOCK`] pixels of a row: the positions
    /// and bilinear arithmetic of [`lookup_stored`](Self::lookup_stored), on a block
    /// pyramid of the columns those taps read and on the block's global rows halved here.
    /// Rows `[r0, r1)` of the output alone.
    fn lookup_lean(
        &self,
        left: &Tensor,
        right: &Tensor,
        volume: &Tensor,
        disp: &Tensor,
        (r0, r1): (usize, usize),
    ) -> Tensor {
        let (b, h, w) = self.dims;
        let out_h = r1 - r0;
        let (c, w2) = (left.shape()[1], right.shape()[3]);
        let (cg, d) = (self.channels, volume.shape()[2]);
        let levels = self.levels;
        let taps = 2 * self.radius + 1;
        let r = self.radius as f32;
        let per_level = (cg + 1) * taps;
        let total = self.out_channels();
        let hw = h * w;
        let mut out = Tensor::for_overwrite(&[b, total, out_h, w]);
        let dst = OutPtr::new(out.data_mut());
        let corr = RowCorrelation {
            left: left.data(),
            right: right.data(),
            c,
            h,
            w1: w,
            w2,
        };
        let (vol, dv_all) = (volume.data(), disp.data());
        let blocks = w.div_ceil(lean::BLOCK);
        let out_hw = out_h * w;
        (0..b * out_h * blocks).into_par_iter().for_each_init(
            CombinedScratch::default,
            |s, item| {
                let (out_row, x0) = (item / blocks, (item % blocks) * lean::BLOCK);
                let n = lean::BLOCK.min(w - x0);
                let (bi, y) = (out_row / out_h, r0 + out_row % out_h);
                let row = bi * h + y;
                let pix0 = bi * hw + y * w + x0;
                let dv = &dv_all[pix0..pix0 + n];
                // Channel ch's run of the block's n pixels in the output.
                // SAFETY: (bi, ch, y, x0 .. x0 + n) belongs to this block alone, and `out`
                // is borrowed mutably until every block is done.
                let run = |ch: usize| unsafe {
                    dst.run((bi * total + ch) * out_hw + (y - r0) * w + x0, n)
                };

                // Local taps as [level][tap][pixel], and the columns they read.
                s.taps.clear();
                let mut need = Needed::new();
                for lvl in 0..levels {
                    let (sc, wl) = (scale(lvl), w2 >> lvl);
                    for t in 0..taps {
                        let dx = t as f32 - r;
                        for (i, &dv) in dv.iter().enumerate() {
                            let x = (x0 + i) as f32;
                            let tap = decode(x / sc - dv / sc + dx, wl);
                            need.add(tap, lvl, wl);
                            s.taps.push(tap);
                        }
                    }
                }
                corr.block_pyramid(row, (x0, n), need, levels, None, &mut s.pyr);
                for lvl in 0..levels {
                    let wl = w2 >> lvl;
                    let ch0 = lvl * per_level + cg * taps;
                    for t in 0..taps {
                        let tv = &s.taps[(lvl * taps + t) * n..(lvl * taps + t + 1) * n];
                        for (i, (o, &tap)) in run(ch0 + t).iter_mut().zip(tv).enumerate() {
                            let (chunk, start) = s.pyr.level(i, lvl);
                            *o = sample(chunk, start, wl, tap);
                        }
                    }
                }

                // The block's global rows as [Cg][PAD_LO + D_l + PAD_HI][pixel], each level
                // the halving of the one before along D (as halve_last does per pixel),
                // level 0 copied from the [B, Cg, D, H, W] volume (n contiguous pixels per
                // channel and disparity). The zero rows around each channel's D_l stand for
                // the taps' reads outside 0..D_l, so sampling needs no branch per channel.
                let v0 = bi * cg * d * hw + y * w + x0;
                let (mut dl, mut prows) = (d, 0);
                for lvl in 0..levels {
                    let rows = GPAD_LO + dl + GPAD_HI;
                    s.halved.clear();
                    s.halved.resize(cg * rows * n, 0.0);
                    for ci in 0..cg {
                        for j in 0..dl {
                            let o = (ci * rows + GPAD_LO + j) * n;
                            let o = &mut s.halved[o..o + n];
                            if lvl == 0 {
                                let a = v0 + (ci * d + j) * hw;
                                o.copy_from_slice(&vol[a..a + n]);
                            } else {
                                let a = (ci * prows + GPAD_LO + 2 * j) * n;
                                let (lo, hi) = (&s.global[a..a + n], &s.global[a + n..a + 2 * n]);
                                for ((o, a), b) in o.iter_mut().zip(lo).zip(hi) {
                                    *o = (a + b) / 2.0;
                                }
                            }
                        }
                    }
                    std::mem::swap(&mut s.global, &mut s.halved);
                    let sc = scale(lvl);
                    s.gtaps.clear();
                    for t in 0..taps {
                        let dx = t as f32 - r;
                        s.gtaps.extend(dv.iter().map(|&dv| {
                            // Row of the tap's left read and its weight; a Zero tap reads two
                            // zero rows with weight 0 (+0, as sample.rs), a NaN tap weighs
                            // them by NaN (NaN, as sample.rs).
                            match decode(dx + dv / sc, dl) {
                                Tap::At(i0, f) => (((i0 + GPAD_LO as isize) as usize) * n, f),
                                Tap::Zero => (0, 0.0),
                                Tap::Nan => (0, f32::NAN),
                            }
                        }));
                    }
                    let ch0 = lvl * per_level;
                    for ci in 0..cg {
                        let g = &s.global[ci * rows * n..(ci + 1) * rows * n];
                        for t in 0..taps {
                            let tv = &s.gtaps[t * n..(t + 1) * n];
                            let o = run(ch0 + ci * taps + t);
                            for (i, (o, &(a, f))) in o.iter_mut().zip(tv).enumerate() {
                                *o = (1.0 - f) * g[a + i] + f * g[a + n + i];
                            }
                        }
                    }
                    (dl, prows) = (dl / 2, rows);
                }
            },
        );
        out
    }
}

/// Zero rows below and above a channel's D_l global rows in the lean lookup's scratch: a
/// decoded tap's left index is -2 ..= D_l + 1, and it reads that and the next.
const GPAD_LO: usize = 2;
const GPAD_HI: usize = 3;

/// Per-task scratch of the lean combined lookup: a few hundred KB at Middlebury size.
#[derive(Default)]
struct CombinedScratch {
    taps: Vec<Tap>,
    /// Global taps: (offset of the left read's row in a channel's rows, weight).
    gtaps: Vec<(usize, f32)>,
    pyr: BlockPyramid,
    global: Vec<f32>,
    halved: Vec<f32>,
}

/// How a pyramid holds its levels.
enum CorrStore {
    /// Per level: `[P, 1, W2_l]`, P = B*H*W1.
    Levels(Vec<Tensor>),
    /// The match features as given, `[B, C, H, W1]` / `[B, C, H, W2]`.
    Lean { left: Tensor, right: Tensor },
}

/// RAFT-Stereo's all-pairs correlation pyramid and lookup (GREAT-RAFT's
/// `CostVolumeSampler`): `corr[b, y, x1, x2] = <left[:, y, x1], right[:, y, x2]> / sqrt(C)`,
/// avg-pooled by `[1, 2]` `num_levels` times, so `num_levels + 1` levels exist (as upstream;
/// the last one is never read). Each lookup samples the first `num_levels` of them at the
/// absolute column `x1' / 2^l + dx`, dx in -r..=r.
///
/// [`CorrPyramid::new`] stores the levels (P * W2 * ~2 floats); [`CorrPyramid::new_lean`]
/// keeps the features and computes each lookup's taps from them, with the same bits.
pub struct CorrPyramid {
    store: CorrStore,
    num_levels: usize,
    radius: usize,
    dims: (usize, usize, usize),
}

/// Checks a correlation's features: (b, c, h, w1).
fn corr_dims(
    left: &Tensor,
    right: &Tensor,
    num_levels: usize,
) -> Result<(usize, usize, usize, usize)> {
    let (b, c, h, w) = left.dims4("CorrPyramid")?;
    if num_levels == 0 {
        return Err(TensorError::Invalid {
            op: "CorrPyramid",
            msg: "at least one level is needed".into(),
        });
    }
    check_levels("CorrPyramid", num_levels)?;
    let (rb, rc, rh, _) = right.dims4("local_correlation")?;
    if (rb, rc, rh) != (b, c, h) {
        return Err(TensorError::ShapeMismatch {
            op: "local_correlation",
            expected: format!("[{b}, {c}, {h}, W2]"),
            found: right.shape().to_vec(),
        });
    }
    Ok((b, c, h, w))
}

/// `torch.sqrt(torch.tensor(D).float())`: the f32 root the correlation is divided by.
fn corr_root(c: usize) -> f32 {
    (c as f32).sqrt()
}

impl CorrPyramid {
    /// Builds and stores the `num_levels + 1` levels.
    ///
    /// # Shapes
    /// left `[B, C, H, W1]`, right `[B, C, H, W2]`
    pub fn new(left: &Tensor, right: &Tensor, num_levels: usize, radius: usize) -> Result<Self> {
        let (b, c, h, w) = corr_dims(left, right, num_levels)?;
        let mut corr = local_correlation(left, right)?;
        // `cost_volume / torch.sqrt(torch.tensor(D).float())`: a division by the f32 root.
        let root = corr_root(c);
        corr.map_inplace(|v| v / root);
        let w2 = corr.shape()[1];
        let mut levels = vec![corr.reshape(&[b * h * w, 1, w2])?];
        for _ in 0..num_levels {
            levels.push(halve_last(levels.last().expect("level 0"))?);
        }
        Ok(Self {
            store: CorrStore::Levels(levels),
            num_levels,
            radius,
            dims: (b, h, w),
        })
    }

    /// Keeps the features themselves (moved in, not copied) and computes every lookup from
    /// them; [`lookup`](Self::lookup) gives the same bits as [`new`](Self::new)'s. It stores
    /// no level, and each lookup computes, per block of 32 pixels of a row, the correlation
    /// columns its taps read: about 32 + (2r + 2) * 2^(num_levels-1) plus the block's spread
    /// of matches, instead of all W2.
    ///
    /// # Shapes
    /// left `[B, C, H, W1]`, right `[B, C, H, W2]`
    pub fn new_lean(left: Tensor, right: Tensor, num_levels: usize, radius: usize) -> Result<Self> {
        let (b, _, h, w) = corr_dims(&left, &right, num_levels)?;
        Ok(Self {
            store: CorrStore::Lean { left, right },
            num_levels,
            radius,
            dims: (b, h, w),
        })
    }

    /// Every level built (`num_levels + 1`), `[P, 1, W2_l]`, for tests and traces. Empty for
    /// a lean pyramid, which stores none.
    pub fn levels(&self) -> &[Tensor] {
        match &self.store {
            CorrStore::Levels(levels) => levels,
            CorrStore::Lean { .. } => &[],
        }
    }

    /// Whether this pyramid was built by [`new_lean`](Self::new_lean).
    pub fn is_lean(&self) -> bool {
        matches!(self.store, CorrStore::Lean { .. })
    }

    /// Bytes of the tensors the pyramid holds (levels, or the lean one's features).
    pub fn stored_bytes(&self) -> usize {
        match &self.store {
            CorrStore::Levels(levels) => levels.iter().map(|t| t.len() * 4).sum(),
            CorrStore::Lean { left, right } => (left.len() + right.len()) * 4,
        }
    }

    /// Number of features per pixel: num_levels * (2r + 1).
    pub fn out_channels(&self) -> usize {
        self.num_levels * (2 * self.radius + 1)
    }

    /// Samples `[level 0 taps, level 1 taps, ...]` at `x1 / 2^l + dx` (bilinear, zero
    /// padding: grid_sample with align_corners=True).
    ///
    /// # Shapes
    /// coords_x (absolute x of the match, `coords1[:, :1]`) `[B, 1, H, W]` ->
    /// `[B, num_levels*(2r+1), H, W]`
    pub fn lookup(&self, coords_x: &Tensor) -> Result<Tensor> {
        let (b, h, w) = self.dims;
        coords_x.expect_shape("CorrPyramid::lookup", &[b, 1, h, w])?;
        match &self.store {
            CorrStore::Levels(levels) => self.lookup_stored(levels, coords_x),
            CorrStore::Lean { left, right } => Ok(self.lookup_lean(left, right, coords_x)),
        }
    }

    fn lookup_stored(&self, levels: &[Tensor], coords_x: &Tensor) -> Result<Tensor> {
        let (b, h, w) = self.dims;
        let p = b * h * w;
        let taps = 2 * self.radius + 1;
        let r = self.radius as f32;
        let total = self.out_channels();
        let mut out = Tensor::for_overwrite(&[b, total, h, w]);
        for (lvl, vol) in levels[..self.num_levels].iter().enumerate() {
            let s = scale(lvl);
            let mut xs = Tensor::for_overwrite(&[p, taps]);
            xs.data_mut()
                .par_chunks_mut(taps)
                .zip(coords_x.data().par_iter())
                .for_each(|(o, &x)| {
                    for (t, v) in o.iter_mut().enumerate() {
                        *v = (t as f32 - r) + x / s;
                    }
                });
            grid_sample_1d_to_nchw(vol, &xs, &mut out, lvl * taps)?;
        }
        Ok(out)
    }

    /// The lean lookup, block by block of [`lean::BLOCK`] pixels of a row: the positions
    /// and bilinear arithmetic of [`lookup_stored`](Self::lookup_stored) on a block
    /// pyramid of the columns those taps read.
    fn lookup_lean(&self, left: &Tensor, right: &Tensor, coords_x: &Tensor) -> Tensor {
        let (b, h, w) = self.dims;
        let (c, w2) = (left.shape()[1], right.shape()[3]);
        let levels = self.num_levels;
        let taps = 2 * self.radius + 1;
        let r = self.radius as f32;
        let total = self.out_channels();
        let hw = h * w;
        let mut out = Tensor::for_overwrite(&[b, total, h, w]);
        let dst = OutPtr::new(out.data_mut());
        let corr = RowCorrelation {
            left: left.data(),
            right: right.data(),
            c,
            h,
            w1: w,
            w2,
        };
        let root = corr_root(c);
        let xs_all = coords_x.data();
        let blocks = w.div_ceil(lean::BLOCK);
        (0..b * h * blocks).into_par_iter().for_each_init(
            || (Vec::new(), BlockPyramid::default()),
            |(tapv, pyr), item| {
                let (row, x0) = (item / blocks, (item % blocks) * lean::BLOCK);
                let n = lean::BLOCK.min(w - x0);
                let (bi, y) = (row / h, row % h);
                let pix0 = bi * hw + y * w + x0;
                let xs = &xs_all[pix0..pix0 + n];
                // Taps as [level][tap][pixel], and the columns they read.
                tapv.clear();
                let mut need = Needed::new();
                for lvl in 0..levels {
                    let (sc, wl) = (scale(lvl), w2 >> lvl);
                    for t in 0..taps {
                        for &x in xs {
                            let tap = decode((t as f32 - r) + x / sc, wl);
                            need.add(tap, lvl, wl);
                            tapv.push(tap);
                        }
                    }
                }
                corr.block_pyramid(row, (x0, n), need, levels, Some(root), pyr);
                for lvl in 0..levels {
                    let wl = w2 >> lvl;
                    for t in 0..taps {
                        let ch = lvl * taps + t;
                        // SAFETY: (bi, ch, y, x0 .. x0 + n) belongs to this block alone,
                        // and `out` is borrowed mutably until every block is done.
                        let o = unsafe { dst.run((bi * total + ch) * hw + y * w + x0, n) };
                        let tv = &tapv[ch * n..(ch + 1) * n];
                        for (i, (o, &tap)) in o.iter_mut().zip(tv).enumerate() {
                            let (chunk, start) = pyr.level(i, lvl);
                            *o = sample(chunk, start, wl, tap);
                        }
                    }
                }
            },
        );
        out
    }
}
