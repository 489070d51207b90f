//! A ConvGRU's two gate convolutions on 3x3 Winograd, sharing the transformed input.
//!
//! zr = conv_zr([h, x]) and q = conv_q([r * h, x]) read the same x. q's share of x is
//! computed in the zr pass, from the transform zr's layer makes of [h, x] anyway, and
//! kept in the transformed domain; the q pass then transforms only r * h (a third of
//! q's input at the GRUs' 128 + 256 channels) and adds its products to those before
//! the output transform. The sums are those of conv_q over the concatenation, in
//! another order: x's channels first, then r * h's.

use crate::geom::conv2d_geom_dims;
use crate::winograd::{self, Parts, Products, RowWindow, WinogradWeights};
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
    /// The tile rows the products are of when the pass ran on a band of rows
    /// ([`GruConvs::zr_rows`]; the lead rows included).
    window: Option<RowWindow>,
    /// Tile positions, tile columns, and q's outputs (the products' rows per position).
    kk: usize,
    tx: usize,
    o: usize,
}

impl GruProducts {
    /// A copy of the products of the last `rows` tile rows of a band's pass (of every
    /// image), for the next band's pass to put in front of its own
    /// ([`GruConvs::zr_rows`]): the rows whose q this band leaves to the next.
    pub fn last_rows(&self, rows: usize) -> Result<LeadProducts> {
        let Some(w) = self.window.filter(|w| w.tiles >= rows) else {
            return Err(TensorError::Invalid {
                op: "GruProducts::last_rows",
                msg: format!("{rows} tile rows of products of {:?}", self.window),
            });
        };
        let (n, kk) = (self.shape[0], self.kk);
        let (run, sty) = (rows * self.tx, w.tiles * self.tx);
        let mut buf = Vec::with_capacity(kk * self.o * n * run);
        let k_ld = winograd::position_stride(self.o * n * sty);
        for k in 0..kk {
            for oc in 0..self.o {
                for img in 0..n {
                    let at = k * k_ld + oc * n * sty + img * sty + sty - run;
                    buf.extend_from_slice(&self.buf[at..at + run]);
                }
            }
        }
        Ok(LeadProducts {
            buf,
            tile0: w.tile0 + w.tiles - rows,
            rows,
            tx: self.tx,
            n,
            o: self.o,
        })
    }
}

/// Products of x kept from one band's zr pass for the next band's ([`GruProducts::last_rows`]):
/// `rows` tile rows from tile row `tile0`, [k][o][image][tile row][tile column].
pub struct LeadProducts {
    buf: Vec<f32>,
    tile0: usize,
    rows: usize,
    tx: usize,
    n: usize,
    o: usize,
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
        let blocks = parts
            .iter()
            .map(|p| (p.data(), p.shape()[1], 0, shape[2]))
            .collect();
        self.zr_pass(&shape, blocks, None, None)
    }

    /// [`GruConvs::zr`] on a band: `parts` (h, then x's blocks; each a tensor and its
    /// first map row) hold rows of maps `full_h` rows high, of which those in `usable`
    /// are read; zr is computed on the tile rows that read only such rows (or the map's
    /// padding), the whole map's bits, and returned with its first row. `lead`, the
    /// products the band above's pass kept of the tile rows just above
    /// ([`GruProducts::last_rows`]), goes in front of this pass's, so that
    /// [`GruConvs::q_rows`] finishes those rows too.
    pub fn zr_rows(
        &self,
        parts: &[(&Tensor, usize)],
        usable: (usize, usize),
        full_h: usize,
        lead: Option<&LeadProducts>,
    ) -> Result<(Tensor, usize, GruProducts)> {
        let op = "GruConvs::zr_rows";
        let crate::BandParts {
            n,
            c,
            w,
            rows: (lo, hi),
            blocks,
        } = crate::BandParts::of(op, parts, usable, full_h)?;
        let tile = self.zr.winograd_u.as_ref().expect("checked in new").tile();
        let window = crate::band_window(op, tile, full_h, (lo, hi))?;
        if let Some(l) = lead {
            let tx = w.div_ceil(tile.m());
            if (l.n, l.tx, l.tile0 + l.rows, l.o) != (n, tx, window.tile0, self.q_x.rows()) {
                return Err(TensorError::Invalid {
                    op,
                    msg: format!(
                        "products of tile rows {}..{} before a pass from tile row {}",
                        l.tile0,
                        l.tile0 + l.rows,
                        window.tile0
                    ),
                });
            }
        }
        let shape = [n, c, window.out_rows(tile), w];
        let (zr, products) = self.zr_pass(&shape, blocks, Some(window), lead)?;
        Ok((zr, tile.m() * window.tile0, products))
    }

    /// The zr pass on `blocks` ((data, channels, first map row, rows) each, `shape` their
    /// concatenation's with the window's rows) over `window` (the whole map when `None`),
    /// with `lead`'s products in front of its own.
    fn zr_pass(
        &self,
        shape: &[usize; 4],
        blocks: Vec<(&[f32], usize, usize, usize)>,
        window: Option<RowWindow>,
        lead: Option<&LeadProducts>,
    ) -> Result<(Tensor, GruProducts)> {
        if blocks.first().map(|b| b.1) != Some(self.h_channels) {
            return Err(TensorError::ShapeMismatch {
                op: "GruConvs::zr",
                expected: format!("h of {} channels first", self.h_channels),
                found: shape.to_vec(),
            });
        }
        let g = conv2d_geom_dims(
            shape,
            &self.zr.weight,
            self.zr.bias.as_deref(),
            &self.zr.params,
        )?;
        let u = self.zr.winograd_u.as_ref().expect("checked in new");
        let tile = u.tile();
        let tx = g.i[2].div_ceil(tile.m());
        let lead_rows = lead.map_or(0, |l| l.rows);
        let ty = window.map_or(g.i[1].div_ceil(tile.m()), |w| w.tiles);
        let o = self.q_x.rows();
        // Position k's products at k * k_ld ([`winograd::position_stride`]).
        let k_ld = winograd::position_stride(o * g.n * (lead_rows + ty) * tx);
        let len = tile.kk() * k_ld;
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
        // The lead rows first: [k][o][image][tile row][tile column].
        if let Some(l) = lead {
            let (sty, run) = (lead_rows + ty, lead_rows * tx);
            for k in 0..tile.kk() {
                for oc in 0..o {
                    for img in 0..g.n {
                        let src = ((k * o + oc) * g.n + img) * run;
                        let dst = k * k_ld + oc * g.n * sty * tx + img * sty * tx;
                        buf[dst..dst + run].copy_from_slice(&l.buf[src..src + run]);
                    }
                }
            }
        }
        let rows = window.map_or(g.out[1], |w| w.out_rows(tile));
        let mut out = Tensor::for_overwrite(&[g.n, g.o, rows, g.out[2]]);
        let x = Parts::rows(blocks);
        let products = Products::Store {
            side: &self.q_x,
            row0: self.h_channels,
            buf: &mut buf,
            lead: lead_rows,
        };
        let bias = self.zr.bias.as_deref();
        winograd::winograd_3x3_rows(&x, u, bias, false, &g, window, out.data_mut(), products);
        let window = window.map(|w| RowWindow {
            tile0: w.tile0 - lead_rows,
            tiles: w.tiles + lead_rows,
            ..w
        });
        Ok((
            out,
            GruProducts {
                buf,
                shape: *shape,
                window,
                kk: tile.kk(),
                tx,
                o,
            },
        ))
    }

    /// q of [rh, x] from rh ([N, h channels, H, W]) and the zr pass's products of x.
    pub fn q(&self, rh: &Tensor, mut products: GruProducts) -> Result<Tensor> {
        let [n, _, h, w] = products.shape;
        if products.window.is_some() {
            return Err(TensorError::Invalid {
                op: "GruConvs::q",
                msg: "products of a band's zr pass (q_rows finishes them)".into(),
            });
        }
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
        let products = Products::Accumulate {
            buf: &mut products.buf,
            store_ty: h.div_ceil(u.tile().m()),
            rows_before: 0,
        };
        winograd::winograd_3x3_with(&x, u, bias, &g, out.data_mut(), products);
        Ok(out)
    }

    /// q of [rh, x] on a band, after [`GruConvs::zr_rows`]: rh ([N, h channels, H', W]
    /// each) in pieces of rows one after the other (each with its first map row: r * h
    /// of the rows the band above left, then of zr's rows); q is computed on the tile
    /// rows that read only those rows and whose products of x the pass holds, the whole
    /// map's bits, and returned with its first row.
    pub fn q_rows(
        &self,
        rh: &[(&Tensor, usize)],
        mut products: GruProducts,
    ) -> Result<(Tensor, usize)> {
        let op = "GruConvs::q_rows";
        let [n, _, _, w] = products.shape;
        let Some(zr_window) = products.window else {
            return Err(TensorError::Invalid {
                op,
                msg: "products of a whole-map zr pass (q finishes them)".into(),
            });
        };
        if rh.is_empty() || rh.len() > winograd::MAX_SEGMENTS {
            return Err(TensorError::Invalid {
                op,
                msg: format!("r * h in {} pieces", rh.len()),
            });
        }
        let (rh_row0, mut end) = (rh[0].1, rh[0].1);
        let mut pieces = Vec::with_capacity(rh.len());
        for &(t, row0) in rh {
            let (rn, rc, rows, rw) = t.dims4(op)?;
            if (rn, rc, rw) != (n, self.h_channels, w) || row0 != end {
                return Err(TensorError::ShapeMismatch {
                    op,
                    expected: format!("[{n}, {}, H, {w}] from row {end}", self.h_channels),
                    found: t.shape().to_vec(),
                });
            }
            pieces.push((t.data(), row0, rows));
            end += rows;
        }
        let rows = end - rh_row0;
        let u = self.q_h.winograd_u.as_ref().expect("same path as q");
        let tile = u.tile();
        let full_h = zr_window.full_h;
        let inside = crate::band_window(op, tile, full_h, (rh_row0, rh_row0 + rows))?;
        let tile0 = inside.tile0.max(zr_window.tile0);
        let end = (inside.tile0 + inside.tiles).min(zr_window.tile0 + zr_window.tiles);
        if tile0 >= end {
            return Err(TensorError::Invalid {
                op,
                msg: format!(
                    "rows {rh_row0}..{} of r * h and zr's tile rows {}..{} share no tile",
                    rh_row0 + rows,
                    zr_window.tile0,
                    zr_window.tile0 + zr_window.tiles
                ),
            });
        }
        let window = RowWindow {
            full_h,
            tile0,
            tiles: end - tile0,
        };
        let g = conv2d_geom_dims(
            &[n, self.h_channels, rows, w],
            &self.q_h.weight,
            self.q_h.bias.as_deref(),
            &self.q_h.params,
        )?;
        let mut out = Tensor::for_overwrite(&[n, g.o, window.out_rows(tile), w]);
        let x = Parts::segments(vec![(self.h_channels, pieces)]);
        let bias = self.q_h.bias.as_deref();
        let products = Products::Accumulate {
            buf: &mut products.buf,
            store_ty: zr_window.tiles,
            rows_before: tile0 - zr_window.tile0,
        };
        winograd::winograd_3x3_rows(
            &x,
            u,
            bias,
            false,
            &g,
            Some(window),
            out.data_mut(),
            products,
        );
        Ok((out, tile.m() * tile0))
    }
}
