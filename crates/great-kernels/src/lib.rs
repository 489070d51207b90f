//! great-kernels: the compute-bound kernels of great-infer.
//!
//! GREAT-Stereo spends nearly all of its time in a handful of ops: 2-D and 3-D
//! convolutions (the 3-D ones over the cost volume dominate), transposed convolutions in
//! the hourglass and the feature decoders, the attention cores of the matching, window
//! and volume transformers, and the 1-D bilinear lookup into the cost volume. This crate
//! implements exactly those over [`great_tensor::Tensor`].
//!
//! Every op exists twice. [`reference`] holds plain loops written straight from the
//! PyTorch definitions: they are the fallback and the oracle the tests compare against.
//! The functions at the crate root are the fast paths (im2col + GEMM through
//! `matrixmultiply`, direct loops for depthwise conv, tiled attention), parallelised with
//! rayon over independent output blocks so that every output element is computed by the
//! same sequence of f32 operations for any thread count: results are bit-identical
//! whether one thread runs or sixteen.
//!
//! Hand-written SIMD lives in two places, chosen at run time from what the CPU has
//! ([`Isa`]: AVX-512F, AVX2+FMA or portable; `GREAT_KERNELS_ISA` caps it): the GEMM
//! micro-kernels over weights packed once at load ([`PackedMatrix`], used by the Winograd
//! convolutions), and the Winograd block body, compiled once per level; at the AVX-512
//! level also the direct 2-D and 3-D convolutions (`direct2d`: 3x3 / 5x5 layers Winograd
//! does not take and 3x3x3 stride-2 ones, `direct3d`: the volumes' few-channel 3x3x3
//! layers, `direct_transpose`: k4 s2 p1 transposed layers). Everything else is
//! plain Rust, and matrixmultiply selects its own micro-kernel at run time, so a binary
//! built for plain x86-64 still runs AVX-512 where it exists. docs/performance.md has
//! the measurements.

mod attention;
mod conv;
pub mod counters;
mod depthwise;
mod direct2d;
mod direct3d;
mod direct_transpose;
mod few_outputs;
mod gemm;
mod geom;
mod gru_convs;
mod isa;
mod packed;
pub mod precision;
pub mod reference;
pub mod sample;
mod transpose;
pub mod vmath;
mod volume_block;
mod winograd;

pub use conv::ConvStrategy;
pub use gemm::{gemm, sgemm, sgemm_serial};
pub use gru_convs::{GruConvs, GruProducts, LeadProducts};
pub use isa::Isa;
pub use packed::PackedMatrix;
pub use precision::Precision;
pub use volume_block::{
    volume_transformer_block, volume_transformer_block_at, LinearParams, NormParams,
    VolumeBlockParams,
};
pub use winograd::{tile_rows_inside, Tile as WinogradTile};

pub use great_tensor::{Result, Tensor, TensorError};
use rayon::prelude::*;

/// Parameters of a 2-D convolution (PyTorch `nn.Conv2d`), per axis (height, width).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conv2dParams {
    pub stride: (usize, usize),
    pub padding: (usize, usize),
    pub dilation: (usize, usize),
    pub groups: usize,
}

impl Conv2dParams {
    /// Square stride and padding, dilation 1, one group.
    pub fn new(stride: usize, padding: usize) -> Self {
        Self::hw((stride, stride), (padding, padding))
    }
    /// Per-axis stride and padding (for asymmetric kernels such as 1x5 and 5x1).
    pub fn hw(stride: (usize, usize), padding: (usize, usize)) -> Self {
        Self {
            stride,
            padding,
            dilation: (1, 1),
            groups: 1,
        }
    }
    pub fn groups(self, g: usize) -> Self {
        Self { groups: g, ..self }
    }
    pub fn dilation(self, d: usize) -> Self {
        Self {
            dilation: (d, d),
            ..self
        }
    }
}

/// Parameters of a 3-D convolution (PyTorch `nn.Conv3d`), per axis (depth, height, width).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conv3dParams {
    pub stride: (usize, usize, usize),
    pub padding: (usize, usize, usize),
}

impl Conv3dParams {
    /// Cubic stride and padding.
    pub fn new(stride: usize, padding: usize) -> Self {
        Self {
            stride: (stride, stride, stride),
            padding: (padding, padding, padding),
        }
    }
}

/// 2-D convolution: x [N, C, H, W], w [O, C/groups, kh, kw] (kernels may be asymmetric),
/// bias of length O. Output [N, O, OH, OW] with OH = (H + 2p - d(kh-1) - 1)/s + 1.
pub fn conv2d(x: &Tensor, w: &Tensor, bias: Option<&[f32]>, p: &Conv2dParams) -> Result<Tensor> {
    let g = geom::conv2d_geom(x, w, bias, p)?;
    let mut out = Tensor::for_overwrite(&[g.n, g.o, g.out[1], g.out[2]]);
    conv::conv_forward(x.data(), w.data(), bias, &g, out.data_mut());
    Ok(out)
}

/// [`conv2d`] into a caller's tensor of the output shape (its content is overwritten,
/// never read), so a model can reuse buffers.
pub fn conv2d_into(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&[f32]>,
    p: &Conv2dParams,
    out: &mut Tensor,
) -> Result<()> {
    let g = geom::conv2d_geom(x, w, bias, p)?;
    out.expect_shape("conv2d_into", &[g.n, g.o, g.out[1], g.out[2]])?;
    conv::conv_forward(x.data(), w.data(), bias, &g, out.data_mut());
    Ok(())
}

/// A 2-D convolution whose weights are prepared once for the strategy that runs them
/// (today: the Winograd-transformed kernels of 3x3 stride-1 convolutions), for layers that
/// are called many times, such as the GRU convolutions of every iteration. Same results
/// as [`conv2d`] with the same operands.
#[derive(Debug, Clone)]
pub struct PreparedConv2d {
    weight: Tensor,
    bias: Option<Vec<f32>>,
    params: Conv2dParams,
    winograd_u: Option<winograd::WinogradWeights>,
    /// A 1x1 layer's weights [O, C] packed for the kernel level's micro-kernel (none at
    /// the portable level, which runs matrixmultiply).
    pointwise: Option<PackedMatrix>,
}

impl PreparedConv2d {
    /// Checks `weight` [O, C/groups, kh, kw] and `bias` (length O) against `params`. A
    /// Winograd layer uses F(2x2, 3x3).
    pub fn new(weight: Tensor, bias: Option<Vec<f32>>, params: Conv2dParams) -> Result<Self> {
        Self::with_winograd_tile(weight, bias, params, WinogradTile::F2)
    }

    /// [`PreparedConv2d::new`] with the Winograd tile a layer should use if it runs on the
    /// Winograd path, as [`WinogradTile::running_at`] the kernel level gives it
    /// (GREAT_KERNELS_WINOGRAD=2 / =4 / =6 override it for every layer).
    pub fn with_winograd_tile(
        weight: Tensor,
        bias: Option<Vec<f32>>,
        params: Conv2dParams,
        tile: WinogradTile,
    ) -> Result<Self> {
        Self::with_kernels(weight, bias, params, tile, Isa::current())
    }

    /// [`PreparedConv2d::with_winograd_tile`] at an explicit kernel level (tests run every
    /// level the CPU has; a level above [`Isa::detected`] is lowered to it).
    pub fn with_kernels(
        weight: Tensor,
        bias: Option<Vec<f32>>,
        params: Conv2dParams,
        tile: WinogradTile,
        isa: Isa,
    ) -> Result<Self> {
        let (o, cg, kh, kw) = weight.dims4("PreparedConv2d")?;
        // The geometry of an input of the kernel's size checks groups, bias and sizes.
        let probe = [1, cg * params.groups, kh.max(1), kw.max(1)];
        let g = geom::conv2d_geom_dims(&probe, &weight, bias.as_deref(), &params)?;
        // The strategy does not depend on the input's spatial size, so the probe decides.
        let winograd = conv::strategy(&g) == ConvStrategy::Winograd3x3;
        let tile = tile.running_at(isa);
        let winograd_u =
            winograd.then(|| winograd::transform_weights_for(tile, isa, weight.data(), o, cg));
        let pointwise = (conv::strategy(&g) == ConvStrategy::Pointwise
            && isa.min(Isa::detected()) > Isa::Portable)
            .then(|| PackedMatrix::new(isa, weight.data(), o, cg));
        Ok(Self {
            weight,
            bias,
            params,
            winograd_u,
            pointwise,
        })
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The Winograd tile this layer runs with, if it runs on the Winograd path.
    pub fn winograd_tile(&self) -> Option<WinogradTile> {
        self.winograd_u.as_ref().map(|u| u.tile())
    }

    pub fn bias(&self) -> Option<&[f32]> {
        self.bias.as_deref()
    }

    pub fn params(&self) -> &Conv2dParams {
        &self.params
    }

    /// x [N, C, H, W] -> [N, O, H', W']
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_act(x, false)
    }

    /// `relu(self.forward(x))` with the ReLU applied as the outputs are stored on the
    /// Winograd and packed 1x1 paths (one pass over the output less; the same bits).
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_act(x, true)
    }

    fn forward_act(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        let g = geom::conv2d_geom(x, &self.weight, self.bias.as_deref(), &self.params)?;
        let mut out = Tensor::for_overwrite(&[g.n, g.o, g.out[1], g.out[2]]);
        if let Some(a) = &self.pointwise {
            let parts = [(x.data(), g.c)];
            conv::pointwise_packed(&parts, a, self.bias.as_deref(), relu, &g, out.data_mut());
            return Ok(out);
        }
        conv::conv_forward_prepared(
            x.data(),
            self.weight.data(),
            self.winograd_u.as_ref(),
            self.bias.as_deref(),
            relu,
            &g,
            out.data_mut(),
        );
        Ok(out)
    }

    /// [`PreparedConv2d::forward`] of the channel concatenation of `parts` (each
    /// [N, C_i, H, W]), without building it when the Winograd or the pointwise path runs
    /// (pointwise: one GEMM per part accumulating into the output).
    pub fn forward_cat(&self, parts: &[&Tensor]) -> Result<Tensor> {
        self.forward_cat_act(parts, false)
    }

    /// `relu(self.forward_cat(parts))`, fused as in [`PreparedConv2d::forward_relu`].
    pub fn forward_cat_relu(&self, parts: &[&Tensor]) -> Result<Tensor> {
        self.forward_cat_act(parts, true)
    }

    /// This 3x3 Winograd layer on a band of rows: `parts` (channel blocks, each
    /// [N, C_i, H_i, W] with its first map row) hold rows of a map `full_h` rows high, of
    /// which only those in `usable` are read. The output is computed on the tile rows
    /// that read only rows every part holds inside `usable` (or the map's padding), the
    /// whole map's bits, and returned with its first row. With `relu`, fused as in
    /// [`PreparedConv2d::forward_relu`].
    pub fn forward_rows(
        &self,
        parts: &[(&Tensor, usize)],
        usable: (usize, usize),
        full_h: usize,
        relu: bool,
    ) -> Result<(Tensor, usize)> {
        let op = "PreparedConv2d::forward_rows";
        let Some(u) = self.winograd_u.as_ref() else {
            return Err(TensorError::Invalid {
                op,
                msg: "a layer off the Winograd path".into(),
            });
        };
        let BandParts {
            n,
            c,
            w,
            rows: (lo, hi),
            blocks,
        } = BandParts::of(op, parts, usable, full_h)?;
        let tile = u.tile();
        let window = band_window(op, tile, full_h, (lo, hi))?;
        let rows = window.out_rows(tile);
        let g = geom::conv2d_geom_dims(
            &[n, c, rows, w],
            &self.weight,
            self.bias.as_deref(),
            &self.params,
        )?;
        let mut out = Tensor::for_overwrite(&[n, g.o, rows, w]);
        let x = winograd::Parts::rows(blocks);
        let bias = self.bias.as_deref();
        let none = winograd::Products::None;
        winograd::winograd_3x3_rows(&x, u, bias, relu, &g, Some(window), out.data_mut(), none);
        Ok((out, tile.m() * window.tile0))
    }

    fn forward_cat_act(&self, parts: &[&Tensor], relu: bool) -> Result<Tensor> {
        let shape = cat_shape("PreparedConv2d::forward_cat", parts)?;
        let g = geom::conv2d_geom_dims(&shape, &self.weight, self.bias.as_deref(), &self.params)?;
        match (conv::strategy(&g), self.winograd_u.as_ref()) {
            (ConvStrategy::Winograd3x3, Some(u)) => {
                let mut out = Tensor::for_overwrite(&[g.n, g.o, g.out[1], g.out[2]]);
                let parts =
                    winograd::Parts::new(parts.iter().map(|p| (p.data(), p.shape()[1])).collect());
                winograd::winograd_3x3_act(
                    &parts,
                    u,
                    self.bias.as_deref(),
                    relu,
                    &g,
                    out.data_mut(),
                );
                Ok(out)
            }
            (ConvStrategy::Pointwise, _) if self.pointwise.is_some() || parts.len() > 1 => {
                let mut out = Tensor::for_overwrite(&[g.n, g.o, g.out[1], g.out[2]]);
                let parts: Vec<(&[f32], usize)> =
                    parts.iter().map(|p| (p.data(), p.shape()[1])).collect();
                if let Some(a) = &self.pointwise {
                    conv::pointwise_packed(
                        &parts,
                        a,
                        self.bias.as_deref(),
                        relu,
                        &g,
                        out.data_mut(),
                    );
                    return Ok(out);
                }
                conv::pointwise_parts(
                    &parts,
                    self.weight.data(),
                    self.bias.as_deref(),
                    &g,
                    out.data_mut(),
                );
                if relu {
                    conv::relu_(out.data_mut());
                }
                Ok(out)
            }
            _ => self.forward_act(&great_tensor::ops::cat(parts, 1)?, relu),
        }
    }
}

/// A band's input parts as a windowed Winograd call reads them: images, channels, width,
/// the map rows every part holds inside the usable rows, and the parts' blocks (data,
/// channels, first map row, rows).
pub(crate) struct BandParts<'a> {
    pub(crate) n: usize,
    pub(crate) c: usize,
    pub(crate) w: usize,
    pub(crate) rows: (usize, usize),
    pub(crate) blocks: Vec<(&'a [f32], usize, usize, usize)>,
}

impl<'a> BandParts<'a> {
    /// Checks `parts` (each a tensor and its first map row, of a map `full_h` rows high):
    /// the same images and width, rows inside the map.
    pub(crate) fn of(
        op: &'static str,
        parts: &[(&'a Tensor, usize)],
        usable: (usize, usize),
        full_h: usize,
    ) -> Result<Self> {
        let Some(&(first, _)) = parts.first() else {
            return Err(TensorError::Invalid {
                op,
                msg: "no inputs".into(),
            });
        };
        let (n, _, _, w) = first.dims4(op)?;
        let (mut lo, mut hi, mut c) = (usable.0, usable.1.min(full_h), 0);
        let mut blocks = Vec::with_capacity(parts.len());
        for &(t, row0) in parts {
            let (pn, pc, ph, pw) = t.dims4(op)?;
            if (pn, pw) != (n, w) || row0 + ph > full_h {
                return Err(TensorError::ShapeMismatch {
                    op,
                    expected: format!("[{n}, C, <= {} rows, {w}]", full_h.saturating_sub(row0)),
                    found: t.shape().to_vec(),
                });
            }
            lo = lo.max(row0);
            hi = hi.min(row0 + ph);
            c += pc;
            blocks.push((t.data(), pc, row0, ph));
        }
        Ok(Self {
            n,
            c,
            w,
            rows: (lo, hi),
            blocks,
        })
    }
}

/// The output tile rows a Winograd layer computes from a band holding map rows
/// `rows` of a map `full_h` rows high: those that read only the band's rows or the map's
/// padding (an error where none does).
pub(crate) fn band_window(
    op: &'static str,
    tile: WinogradTile,
    full_h: usize,
    rows: (usize, usize),
) -> Result<winograd::RowWindow> {
    if rows.0 >= rows.1 || rows.1 > full_h {
        return Err(TensorError::Invalid {
            op,
            msg: format!("rows {}..{} of a map {full_h} rows high", rows.0, rows.1),
        });
    }
    winograd::RowWindow::inside(tile, full_h, rows).ok_or_else(|| TensorError::Invalid {
        op,
        msg: format!(
            "rows {}..{} of a map {full_h} rows high hold no whole input tile",
            rows.0, rows.1
        ),
    })
}

/// The [N, C, H, W] of the channel concatenation of `parts` (the same N, H, W each).
pub(crate) fn cat_shape(op: &'static str, parts: &[&Tensor]) -> Result<[usize; 4]> {
    let first = parts.first().ok_or(TensorError::Invalid {
        op,
        msg: "no inputs".into(),
    })?;
    let (n, _, h, w) = first.dims4(op)?;
    let mut channels = 0;
    for p in parts {
        let (pn, pc, ph, pw) = p.dims4(op)?;
        if (pn, ph, pw) != (n, h, w) {
            return Err(TensorError::ShapeMismatch {
                op,
                expected: format!("[{n}, C, {h}, {w}]"),
                found: p.shape().to_vec(),
            });
        }
        channels += pc;
    }
    Ok([n, channels, h, w])
}

/// The strategy [`conv2d`] uses for these operands (for profiles and tests).
pub fn conv2d_strategy(x: &Tensor, w: &Tensor, p: &Conv2dParams) -> Result<ConvStrategy> {
    Ok(conv::strategy(&geom::conv2d_geom(x, w, None, p)?))
}

/// 3-D convolution: x [N, C, D, H, W], w [O, C, kd, kh, kw], bias of length O.
pub fn conv3d(x: &Tensor, w: &Tensor, bias: Option<&[f32]>, p: &Conv3dParams) -> Result<Tensor> {
    let g = geom::conv3d_geom(x, w, bias, p)?;
    let mut out = Tensor::zeros(&[g.n, g.o, g.out[0], g.out[1], g.out[2]]);
    conv::conv_forward(x.data(), w.data(), bias, &g, out.data_mut());
    Ok(out)
}

/// [`conv3d`] into a caller's tensor of the output shape (overwritten, never read).
pub fn conv3d_into(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&[f32]>,
    p: &Conv3dParams,
    out: &mut Tensor,
) -> Result<()> {
    let g = geom::conv3d_geom(x, w, bias, p)?;
    out.expect_shape("conv3d_into", &[g.n, g.o, g.out[0], g.out[1], g.out[2]])?;
    conv::conv_forward(x.data(), w.data(), bias, &g, out.data_mut());
    Ok(())
}

/// The strategy [`conv3d`] uses for these operands.
pub fn conv3d_strategy(x: &Tensor, w: &Tensor, p: &Conv3dParams) -> Result<ConvStrategy> {
    Ok(conv::strategy(&geom::conv3d_geom(x, w, None, p)?))
}

/// PyTorch `ConvTranspose2d`: x [N, C, H, W], w [C, O, kh, kw]; output size per axis
/// (H - 1) * s - 2p + k.
pub fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&[f32]>,
    stride: (usize, usize),
    padding: (usize, usize),
) -> Result<Tensor> {
    let g = geom::trans2d_geom(x, w, bias, stride, padding)?;
    let mut out = Tensor::zeros(&[g.n, g.o, g.out[1], g.out[2]]);
    transpose::conv_transpose_forward(x.data(), w.data(), bias, &g, out.data_mut());
    Ok(out)
}

/// PyTorch `ConvTranspose3d`: x [N, C, D, H, W], w [C, O, kd, kh, kw].
pub fn conv_transpose3d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&[f32]>,
    stride: (usize, usize, usize),
    padding: (usize, usize, usize),
) -> Result<Tensor> {
    let g = geom::trans3d_geom(x, w, bias, stride, padding)?;
    let mut out = Tensor::zeros(&[g.n, g.o, g.out[0], g.out[1], g.out[2]]);
    transpose::conv_transpose_forward(x.data(), w.data(), bias, &g, out.data_mut());
    Ok(out)
}

/// Whether [`conv_transpose2d`] takes the direct path for these operands (kernel 4,
/// stride 2, padding 1, output channels in 8s, at AVX-512) rather than the phase GEMMs.
pub fn conv_transpose2d_is_direct(
    x: &Tensor,
    w: &Tensor,
    stride: (usize, usize),
    padding: (usize, usize),
) -> Result<bool> {
    Ok(direct_transpose::applies(&geom::trans2d_geom(
        x, w, None, stride, padding,
    )?))
}

/// [`conv_transpose2d_is_direct`] for [`conv_transpose3d`].
pub fn conv_transpose3d_is_direct(
    x: &Tensor,
    w: &Tensor,
    stride: (usize, usize, usize),
    padding: (usize, usize, usize),
) -> Result<bool> {
    Ok(direct_transpose::applies(&geom::trans3d_geom(
        x, w, None, stride, padding,
    )?))
}

/// [`conv_transpose2d`] into a caller's tensor of the output shape (overwritten).
pub fn conv_transpose2d_into(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&[f32]>,
    stride: (usize, usize),
    padding: (usize, usize),
    out: &mut Tensor,
) -> Result<()> {
    let g = geom::trans2d_geom(x, w, bias, stride, padding)?;
    out.expect_shape("conv_transpose2d_into", &[g.n, g.o, g.out[1], g.out[2]])?;
    transpose::conv_transpose_forward(x.data(), w.data(), bias, &g, out.data_mut());
    Ok(())
}

/// [`conv_transpose3d`] into a caller's tensor of the output shape (overwritten).
pub fn conv_transpose3d_into(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&[f32]>,
    stride: (usize, usize, usize),
    padding: (usize, usize, usize),
    out: &mut Tensor,
) -> Result<()> {
    let g = geom::trans3d_geom(x, w, bias, stride, padding)?;
    out.expect_shape(
        "conv_transpose3d_into",
        &[g.n, g.o, g.out[0], g.out[1], g.out[2]],
    )?;
    transpose::conv_transpose_forward(x.data(), w.data(), bias, &g, out.data_mut());
    Ok(())
}

/// `nn.Linear` over the last axis: x [..., in], w [out, in] -> [..., out].
pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&[f32]>) -> Result<Tensor> {
    let (rows, inp, outn) = geom::linear_geom(x, w, bias)?;
    let mut shape = x.shape().to_vec();
    *shape.last_mut().expect("rank >= 1") = outn;
    let mut out = Tensor::zeros(&shape);
    gemm(
        rows,
        inp,
        outn,
        1.0,
        x.data(),
        w.data(),
        true,
        0.0,
        out.data_mut(),
    );
    if let Some(b) = bias {
        // In parallel: on one thread this was serial time with the pool idle.
        out.data_mut()
            .par_chunks_exact_mut(outn.max(1))
            .with_min_len((1 << 14) / outn.max(1) + 1)
            .for_each(|row| {
                for (v, &bv) in row.iter_mut().zip(b) {
                    *v += bv;
                }
            });
    }
    Ok(out)
}

/// Batched matmul: a [B, M, K] (or [M, K]), b [B, K, N] (or [K, N]); with `trans_b`, b is
/// [B, N, K]. A batch of 1 on either side broadcasts.
pub fn matmul(a: &Tensor, b: &Tensor, trans_b: bool) -> Result<Tensor> {
    let g = geom::matmul_geom(a, b, trans_b)?;
    let shape: Vec<usize> = if g.rank2 {
        vec![g.m, g.n]
    } else {
        vec![g.batch, g.m, g.n]
    };
    let mut out = Tensor::zeros(&shape);
    let (mk, kn, mn) = (g.m * g.k, g.k * g.n, g.m * g.n);
    let (ad, bd) = (a.data(), b.data());
    let one = |i: usize, c: &mut [f32], serial: bool| {
        let a0 = if g.ba == 1 { 0 } else { i * mk };
        let b0 = if g.bb == 1 { 0 } else { i * kn };
        let (rsb, csb) = if trans_b {
            (1, g.k as isize)
        } else {
            (g.n as isize, 1)
        };
        // SAFETY: a0.. is an [m, k] block of a, b0.. a [k, n] (or [n, k]) block of b, and
        // c an [m, n] block of the output; the geometry check guarantees the sizes.
        unsafe {
            let f = if serial { sgemm_serial } else { sgemm };
            f(
                g.m,
                g.k,
                g.n,
                1.0,
                ad.as_ptr().add(a0),
                g.k as isize,
                1,
                bd.as_ptr().add(b0),
                rsb,
                csb,
                0.0,
                c.as_mut_ptr(),
                g.n as isize,
                1,
            )
        }
    };
    if mn > 0 {
        if g.batch == 1 {
            one(0, out.data_mut(), false);
        } else {
            out.data_mut()
                .par_chunks_mut(mn)
                .enumerate()
                .for_each(|(i, c)| one(i, c, true));
        }
    }
    Ok(out)
}

/// Attention core: q [B, Lq, D], k [B, Lk, D], v [B, Lk, Dv] -> [B, Lq, Dv].
///
/// s = q k^T * scale (+ mask[b % M] when a mask [M, Lq, Lk] is given), softmax over the
/// key axis; with `sink_eps = Some(e)` the probabilities get + e and are divided by their
/// new sum (GREAT's "sink competition"); out = attn v.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f32,
    mask: Option<&Tensor>,
    sink_eps: Option<f32>,
) -> Result<Tensor> {
    let g = geom::attention_geom(q, k, v, mask)?;
    let mut out = Tensor::zeros(&[g.b, g.lq, g.dv]);
    use attention::Operand;
    attention::attention_forward(
        Operand::contiguous(q.data(), g.lq, g.d),
        Operand::contiguous(k.data(), g.lk, g.d),
        Operand::contiguous(v.data(), g.lk, g.dv),
        scale,
        mask.map(|m| m.data()),
        sink_eps,
        &g,
        out.data_mut(),
        attention::Strided::contiguous(g.lq, g.dv),
    );
    Ok(out)
}

/// Row attention on NCHW maps, as GREAT's `AttentionLayer` computes it: every pixel of row
/// y of image n attends over row y of the same image of `kv`. q [N, C, H, W]; kv
/// [N, 2C, H, W] holds the keys in its first C channels and the values in the rest (the
/// `to_kv` projection's output, unsplit) -> [N, C, H, W]. The same result as [`attention`]
/// on the rows permuted to [N * H, W, C], without the permuted copies.
pub fn row_attention_nchw(
    q: &Tensor,
    kv: &Tensor,
    scale: f32,
    sink_eps: Option<f32>,
) -> Result<Tensor> {
    let (n, c, h, w) = q.dims4("row_attention_nchw")?;
    if kv.shape() != [n, 2 * c, h, w] {
        return Err(TensorError::ShapeMismatch {
            op: "row_attention_nchw",
            expected: format!("kv [{n}, {}, {h}, {w}] (keys then values)", 2 * c),
            found: kv.shape().to_vec(),
        });
    }
    if w == 0 {
        return Err(TensorError::Invalid {
            op: "row_attention_nchw",
            msg: "rows of width 0: softmax over an empty axis".into(),
        });
    }
    let mut out = Tensor::zeros(&[n, c, h, w]);
    if attention::row_attention_packed(
        q.data(),
        kv.data(),
        (n, c, h, w),
        scale,
        sink_eps,
        out.data_mut(),
    ) {
        return Ok(out);
    }
    let g = geom::AttnGeom {
        b: n * h,
        lq: w,
        lk: w,
        d: c,
        dv: c,
        masks: 1,
    };
    use attention::Operand;
    attention::attention_forward(
        Operand::nchw_rows(q.data(), c, h, w, 0),
        Operand::nchw_rows(kv.data(), 2 * c, h, w, 0),
        Operand::nchw_rows(kv.data(), 2 * c, h, w, c),
        scale,
        None,
        sink_eps,
        &g,
        out.data_mut(),
        attention::Strided::nchw_rows(c, h, w, 0).0,
    );
    Ok(out)
}

/// [`grid_sample_1d`] written straight into channels `ch0 .. ch0 + C * K` of an NCHW map:
/// input [P, C, W] and xs [P, K] with P = N * H * W of `out` [N, CT, H, W]; pixel p =
/// (n, y, x) puts its sample (c, k) at out[n, ch0 + c * K + k, y, x]. The same values as
/// [`grid_sample_1d`] followed by the permute, without the intermediate tensors.
pub fn grid_sample_1d_to_nchw(
    input: &Tensor,
    xs: &Tensor,
    out: &mut Tensor,
    ch0: usize,
) -> Result<()> {
    grid_sample_1d_to_nchw_at(Isa::current(), input, xs, out, ch0)
}

/// [`grid_sample_1d_to_nchw`] at kernel level `isa` (lowered to what the CPU has); every
/// level gives the same bits.
pub fn grid_sample_1d_to_nchw_at(
    isa: Isa,
    input: &Tensor,
    xs: &Tensor,
    out: &mut Tensor,
    ch0: usize,
) -> Result<()> {
    let (p, c, w, k) = geom::sample_geom(input, xs)?;
    let (n, ct, h, wo) = out.dims4("grid_sample_1d_to_nchw")?;
    if n * h * wo != p || ch0 + c * k > ct {
        return Err(TensorError::ShapeMismatch {
            op: "grid_sample_1d_to_nchw",
            expected: format!("out [N, >= {}, H, W] with N*H*W = {p}", ch0 + c * k),
            found: out.shape().to_vec(),
        });
    }
    sample::grid_sample_1d_to_nchw_forward(
        isa.min(Isa::detected()),
        input.data(),
        xs.data(),
        (p, c, w, k),
        (h * wo, ct, ch0),
        out.data_mut(),
    );
    Ok(())
}

/// The stereo lookup: `F.grid_sample` (bilinear, zero padding, align_corners=True) on an
/// [N, C, 1, W] input, taking pixel x coordinates directly: input [N, C, W], xs [N, K]
/// -> [N, C, K]. A neighbour outside [0, W-1] contributes zero, so x = -0.5 gives
/// 0.5 * input[0] and x = -1 or x = W gives 0.
pub fn grid_sample_1d(input: &Tensor, xs: &Tensor) -> Result<Tensor> {
    let (n, c, w, k) = geom::sample_geom(input, xs)?;
    let mut out = Tensor::zeros(&[n, c, k]);
    sample::grid_sample_1d_forward(input.data(), xs.data(), (n, c, w, k), out.data_mut());
    Ok(out)
}

/// Frees the buffers the threads of the current pool (and this one) keep between calls:
/// the Winograd blocks' (~25 MB a thread at 384x1248) and the GRU's q-pass products. For
/// the end of a GRU loop: held into a batch's next pair they were ~90 MiB more at its
/// earlier, larger peak (GREAT-IGEV at 384x1248: 954 -> 1040 MiB from the second pair on),
/// and the next pair grows them again at little cost.
pub fn release_thread_buffers() {
    on_every_thread(|| {
        gru_convs::release_spare_products();
        winograd::release_scratch();
        packed::release_bf16_buffer();
    });
    winograd::release_shared();
}

/// Bytes of the buffers [`release_thread_buffers`] frees, summed over the threads of the
/// current pool and this one.
pub fn thread_buffer_bytes() -> usize {
    on_every_thread(|| {
        gru_convs::spare_product_bytes() + winograd::scratch_bytes() + packed::bf16_buffer_bytes()
    })
    .into_iter()
    .sum::<usize>()
        + winograd::shared_bytes()
}

/// `f`'s results on every thread of the current pool, and on this thread when it is not
/// one of them (then the pool is the global one), each thread once.
fn on_every_thread<T: Send>(f: impl Fn() -> T + Sync) -> Vec<T> {
    let mut all = rayon::broadcast(|_| f());
    if rayon::current_thread_index().is_none() {
        all.push(f());
    }
    all
}
