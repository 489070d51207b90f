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
fn halve_last(x: &Tensor) -> Result<Tensor> {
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

/// `CombinedVolumeSampler` of GREAT-IGEV / -Selective: pyramids of the global (excitive
/// attention) volume over disparity and of the local all-pairs volume over the right
/// image's columns, sampled around the current disparity at every GRU iteration.
pub struct CombinedVolumeSampler {
    /// Per level: `[P, C, D_l]`, P = B*H*W.
    global: Vec<Tensor>,
    /// Per level: `[P, 1, W2_l]`.
    local: Vec<Tensor>,
    radius: usize,
    dims: (usize, usize, usize),
    channels: usize,
}

impl CombinedVolumeSampler {
    /// # Shapes
    /// match features `[B, C, H, W]`, global volume `[B, Cg, D, H, W]`
    pub fn new(
        match_left: &Tensor,
        match_right: &Tensor,
        global_volume: &Tensor,
        radius: usize,
        levels: usize,
    ) -> Result<Self> {
        let (b, cg, d, h, w) = global_volume.dims5("CombinedVolumeSampler")?;
        let (lb, _, lh, lw) = match_left.dims4("CombinedVolumeSampler")?;
        if (lb, lh, lw) != (b, h, w) || levels == 0 {
            return Err(TensorError::ShapeMismatch {
                op: "CombinedVolumeSampler",
                expected: format!("features [{b}, C, {h}, {w}] and >= 1 level"),
                found: match_left.shape().to_vec(),
            });
        }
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
            global,
            local,
            radius,
            dims: (b, h, w),
            channels: cg,
        })
    }

    /// The pyramid levels, for tests: (global `[P, C, D_l]`, local `[P, 1, W2_l]`).
    pub fn pyramids(&self) -> (&[Tensor], &[Tensor]) {
        (&self.global, &self.local)
    }

    /// Number of features per pixel: levels * (C + 1) * (2r + 1).
    pub fn out_channels(&self) -> usize {
        self.global.len() * (self.channels + 1) * (2 * self.radius + 1)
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
        let p = b * h * w;
        let taps = 2 * self.radius + 1;
        let r = self.radius as f32;
        let per_level = (self.channels + 1) * taps;
        let total = self.out_channels();
        let mut out = Tensor::for_overwrite(&[b, total, h, w]);
        for (lvl, (g, l)) in self.global.iter().zip(&self.local).enumerate() {
            let s = (1u32 << lvl) as f32;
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
}

/// RAFT-Stereo's all-pairs correlation pyramid and lookup (GREAT-RAFT's
/// `CostVolumeSampler`): `corr[b, y, x1, x2] = <left[:, y, x1], right[:, y, x2]> / sqrt(C)`,
/// avg-pooled by `[1, 2]` `num_levels` times, so `num_levels + 1` levels exist (as upstream;
/// the last one is never read). Each lookup samples the first `num_levels` of them at the
/// absolute column `x1' / 2^l + dx`, dx in -r..=r.
pub struct CorrPyramid {
    /// Per level: `[P, 1, W2_l]`, P = B*H*W1.
    levels: Vec<Tensor>,
    num_levels: usize,
    radius: usize,
    dims: (usize, usize, usize),
}

impl CorrPyramid {
    /// # Shapes
    /// left `[B, C, H, W1]`, right `[B, C, H, W2]`
    pub fn new(left: &Tensor, right: &Tensor, num_levels: usize, radius: usize) -> Result<Self> {
        let (b, c, h, w) = left.dims4("CorrPyramid")?;
        if num_levels == 0 {
            return Err(TensorError::Invalid {
                op: "CorrPyramid",
                msg: "at least one level is needed".into(),
            });
        }
        let mut corr = local_correlation(left, right)?;
        // `cost_volume / torch.sqrt(torch.tensor(D).float())`: a division by the f32 root.
        let root = (c as f32).sqrt();
        corr.map_inplace(|v| v / root);
        let w2 = corr.shape()[1];
        let mut levels = vec![corr.reshape(&[b * h * w, 1, w2])?];
        for _ in 0..num_levels {
            levels.push(halve_last(levels.last().expect("level 0"))?);
        }
        Ok(Self {
            levels,
            num_levels,
            radius,
            dims: (b, h, w),
        })
    }

    /// Every level built (`num_levels + 1`), `[P, 1, W2_l]`, for tests.
    pub fn levels(&self) -> &[Tensor] {
        &self.levels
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
        let p = b * h * w;
        let taps = 2 * self.radius + 1;
        let r = self.radius as f32;
        let total = self.out_channels();
        let mut out = Tensor::for_overwrite(&[b, total, h, w]);
        for (lvl, vol) in self.levels[..self.num_levels].iter().enumerate() {
            let s = (1u32 << lvl) as f32;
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
}
