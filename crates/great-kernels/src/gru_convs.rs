//! A ConvGRU's two gate convolutions on 3x3 Winograd, sharing the transformed input.
//!
//! zr = conv_zr([h, x]) and q = conv_q([r * h, x]) read the same x. q's share of x is
//! computed in the zr pass, from the transform zr's layer makes of [h, x] anyway, and
//! kept in the transformed domain; the q pass then transforms only r * h (a third of
//! q's input at the GRUs' 128 + 256 channels) and adds its products to those before
//! the output transform. The sums are those of conv_q over the concatenation, in
//! another order: x's channels first, then r * h's.

use crate::geom::conv2d_geom_dims;
use crate::winograd::{self, Parts, Products, WinogradWeights};
use crate::{PreparedConv2d, Result, Tensor, TensorError};
use std::cell::RefCell;

thread_local! {
    /// Product buffers of finished q passes, for the next zr pass on this thread: a fresh
    /// one per level and iteration was ~35 MB of new pages at 1/4 resolution (KITTI
    /// size) for the kernel to clear each time.
    static SPARE: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
}

/// This thread's kept product buffers are freed (see [`crate::release_thread_buffers`]).
pub(crate) fn release_spare_products() {
    SPARE.with(|s| s.borrow_mut().clear());
}

/// Bytes of product buffers this thread keeps.
pub(crate) fn spare_product_bytes() -> usize {
    SPARE.with(|s| s.borrow().iter().map(|b| b.capacity() * 4).sum())
}

/// The zr pass's products for q (see [`GruConvs::zr`]), used up by [`GruConvs::q`].
pub struct GruProducts {
    buf: Vec<f32>,
    /// The [N, C, H, W] of the zr pass's input, for the check in the q pass.
    shape: [usize; 4],
}

impl Drop for GruProducts {
    fn drop(&mut self) {
        let buf = std::mem::take(&mut self.buf);
        SPARE.with(|s| {
            let mut s = s.borrow_mut();
            // One per GRU level (three at most in these networks).
            if s.len() < 4 {
                s.push(buf);
            }
        });
    }
}

/// A ConvGRU's gate convolutions prepared for the shared pass: zr (the stacked z and r
/// layers) and q, both on 3x3 Winograd with the same tile, reading [h, x] with h first.
#[derive(Debug, Clone)]
pub struct GruConvs {
    zr: PreparedConv2d,
    /// q's kernels on x's channels.
    q_x: WinogradWeights,
    /// q on h's channels, with q's bias.
    q_h: PreparedConv2d,
    h_channels: usize,
}

impl GruConvs {
    /// From the prepared zr and q layers and the channel count of h; `None` when either
    /// does not run on the Winograd path (Winograd off, another kernel size) or their
    /// tiles or kernel levels differ: then the two layers run as they are.
    pub fn new(zr: &PreparedConv2d, q: &PreparedConv2d, h_channels: usize) -> Result<Option<Self>> {
        let (Some(uzr), Some(uq)) = (zr.winograd_u.as_ref(), q.winograd_u.as_ref()) else {
            return Ok(None);
        };
        if uzr.tile() != uq.tile() || uzr.isa() != uq.isa() || zr.params != q.params {
            return Ok(None);
        }
        let (o, c, _, _) = q.weight.dims4("GruConvs")?;
        if zr.weight.dims4("GruConvs")?.1 != c || h_channels == 0 || h_channels >= c {
            return Err(TensorError::Invalid {
                op: "GruConvs::new",
                msg: format!(
                    "zr {:?} and q {:?} with h of {h_channels} channels",
                    zr.weight.shape(),
                    q.weight.shape()
                ),
            });
        }
        let w_h = great_tensor::ops::narrow(&q.weight, 1, 0, h_channels)?;
        let w_x = great_tensor::ops::narrow(&q.weight, 1, h_channels, c - h_channels)?;
        let q_x =
            winograd::transform_weights_for(uq.tile(), uq.isa(), w_x.data(), o, c - h_channels);
        let q_h = PreparedConv2d::with_kernels(w_h, q.bias.clone(), q.params, uq.tile(), uq.isa())?;
        Ok(Some(Self {
            zr: zr.clone(),
            q_x,
            q_h,
            h_channels,
        }))
    }

    /// The zr layer as it runs. q runs on the same path with the same parameters and
    /// tile (checked in [`GruConvs::new`]), so this is both passes' row geometry: every
    /// output tile is computed from its own input tile, wherever the tile lies on the
    /// tile grid (the products of x are stored and added per tile), which lets a band of
    /// rows on that grid give the whole map's bits.
    pub fn zr_conv(&self) -> &PreparedConv2d {
        &self.zr
    }

    /// zr of [h, x] (`parts`: h, then x's blocks, each [N, C_i, H, W]), and q's share of
    /// x for [`GruConvs::q`].
    pub fn zr(&self, parts: &[&Tensor]) -> Result<(Tensor, GruProducts)> {
        let shape = crate::cat_shape("GruConvs::zr", parts)?;
        if parts[0].shape()[1] != self.h_channels {
            return Err(TensorError::ShapeMismatch {
                op: "GruConvs::zr",
                expected: format!("h of {} channels first", self.h_channels),
                found: parts[0].shape().to_vec(),
            });
        }
        let g = conv2d_geom_dims(
            &shape,
            &self.zr.weight,
            self.zr.bias.as_deref(),
            &self.zr.params,
        )?;
        let u = self.zr.winograd_u.as_ref().expect("checked in new");
        let len = winograd::products_len(u.tile(), &g, self.q_x.rows());
        let kept = SPARE.with(|s| {
            let mut s = s.borrow_mut();
            // The smallest that fits (the levels' sizes differ 4x each), else the largest,
            // to be replaced by one that fits: the levels (and the bands of a banded
            // level) run one after another, so one buffer of the largest size serves them
            // all, where keeping one of each size would hold them all.
            let fit = s
                .iter()
                .enumerate()
                .filter(|(_, b)| b.len() >= len)
                .min_by_key(|(_, b)| b.len());
            let (i, _) = fit.or_else(|| s.iter().enumerate().max_by_key(|(_, b)| b.len()))?;
            Some(s.swap_remove(i))
        });
        // Too small: freed before the new one is made. The zr pass stores every product
        // it reads back, so a kept buffer's old values never matter.
        let mut buf = match kept {
            Some(b) if b.len() >= len => b,
            small => {
                drop(small);
                vec![0.0; len]
            }
        };
        let mut out = Tensor::for_overwrite(&[g.n, g.o, g.out[1], g.out[2]]);
        let x = Parts::new(parts.iter().map(|p| (p.data(), p.shape()[1])).collect());
        let products = Products::Store {
            side: &self.q_x,
            row0: self.h_channels,
            buf: &mut buf,
        };
        let bias = self.zr.bias.as_deref();
        winograd::winograd_3x3_with(&x, u, bias, &g, out.data_mut(), products);
        Ok((out, GruProducts { buf, shape }))
    }

    /// q of [rh, x] from rh ([N, h channels, H, W]) and the zr pass's products of x.
    pub fn q(&self, rh: &Tensor, mut products: GruProducts) -> Result<Tensor> {
        let [n, _, h, w] = products.shape;
        let want = [n, self.h_channels, h, w];
        if rh.shape() != want {
            return Err(TensorError::ShapeMismatch {
                op: "GruConvs::q",
                expected: format!("{want:?}"),
                found: rh.shape().to_vec(),
            });
        }
        let g = conv2d_geom_dims(
            &want,
            &self.q_h.weight,
            self.q_h.bias.as_deref(),
            &self.q_h.params,
        )?;
        let u = self.q_h.winograd_u.as_ref().expect("same path as q");
        let mut out = Tensor::for_overwrite(&[g.n, g.o, g.out[1], g.out[2]]);
        let x = Parts::new(vec![(rh.data(), self.h_channels)]);
        let bias = self.q_h.bias.as_deref();
        let products = Products::Accumulate(&mut products.buf);
        winograd::winograd_3x3_with(&x, u, bias, &g, out.data_mut(), products);
        Ok(out)
    }
}
