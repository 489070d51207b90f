//! GREAT's attention layers: row cross-attention (`AttentionLayer`), window attention
//! (`WindowAttentionLayer`, 2-D), outlook attention (`OutlookAttentionLayer`), volume
//! attention (`VolumeAttentionLayer`), the conv feed-forward (`FeedForwardLayer`) and the
//! blocks built from them.
//!
//! 1x1 convolutions on NCHW are the same map as a Linear on NHWC, so the q/k/v/out
//! projections run as Linear on a channels-last copy: one permute in, one out.

use crate::bands::{BandRows, RowConv};
use crate::layers::{Act, Conv2d, LayerNorm, Linear};
use crate::slabs;
use crate::Result;
use great_kernels::{attention, Conv2dParams};
use great_tensor::{ops, Tensor};
use great_weights::WeightPath;
use std::ops::Range;

/// Sink-competition epsilon of every GREAT attention (softmax, +eps, renormalise).
pub const SINK_EPS: f32 = 1e-6;
/// LayerNorm eps inside attention layers.
pub const ATTN_LN_EPS: f32 = 1e-6;
/// LayerNorm eps of feed-forward layers and `VolumeTransformerBlock` (PyTorch default).
pub const FFN_LN_EPS: f32 = 1e-5;

/// A 1x1 conv loaded as a Linear over channels.
fn pointwise(vb: &WeightPath<'_>, cin: usize, cout: usize) -> Result<Linear> {
    let w = vb
        .get("weight", &[cout, cin, 1, 1])?
        .reshape(&[cout, cin])?;
    let b = vb.get("bias", &[cout])?.into_data();
    Ok(Linear::from_parts(w, Some(b)))
}

fn to_nhwc(x: &Tensor) -> Result<Tensor> {
    Ok(ops::permute(x, &[0, 2, 3, 1])?)
}

fn to_nchw(x: &Tensor) -> Result<Tensor> {
    Ok(ops::permute(x, &[0, 3, 1, 2])?)
}

/// Splits the last axis of `kv` ([..., 2c]) into k and v ([..., c] each).
fn split_kv(kv: &Tensor) -> Result<(Tensor, Tensor)> {
    let r = kv.rank() - 1;
    let c = kv.shape()[r] / 2;
    let mut parts = ops::split(kv, &[c, c], r)?;
    let v = parts.pop().expect("two parts");
    let k = parts.pop().expect("two parts");
    Ok((k, v))
}

/// The parameters every pre-norm GREAT attention layer has: LayerNorms of query and
/// context (eps 1e-6), q / kv / out projections `P` and the 1/sqrt(c) scale.
struct Projections<P> {
    norm: LayerNorm,
    norm_context: LayerNorm,
    to_q: P,
    to_kv: P,
    to_out: P,
    scale: f32,
}

impl<P> Projections<P> {
    /// `proj(name, cout)` loads one projection from `c` channels.
    fn load_with(
        vb: &WeightPath<'_>,
        c: usize,
        proj: impl Fn(&str, usize) -> Result<P>,
    ) -> Result<Self> {
        Ok(Self {
            norm: LayerNorm::load(&vb.pp("norm"), c, ATTN_LN_EPS)?,
            norm_context: LayerNorm::load(&vb.pp("norm_context"), c, ATTN_LN_EPS)?,
            to_q: proj("to_q", c)?,
            to_kv: proj("to_kv", 2 * c)?,
            to_out: proj("to_out", c)?,
            scale: (c as f32).powf(-0.5),
        })
    }
}

/// Projections as Linear layers on channels-last tensors (`[..., C]`).
impl Projections<Linear> {
    /// `linear`: projections are `nn.Linear` (volume attention) rather than 1x1 convs.
    fn load(vb: &WeightPath<'_>, c: usize, linear: bool) -> Result<Self> {
        Self::load_with(vb, c, |name, cout| {
            if linear {
                Linear::load(&vb.pp(name), c, cout, true)
            } else {
                pointwise(&vb.pp(name), c, cout)
            }
        })
    }

    /// (q, k, v) of channels-last `x` (queries) and `ctx` (keys and values).
    fn qkv(&self, x: &Tensor, ctx: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let last = x.rank() - 1;
        let q = self.to_q.forward(&self.norm.forward(x, last)?)?;
        let last = ctx.rank() - 1;
        let (k, v) = split_kv(&self.to_kv.forward(&self.norm_context.forward(ctx, last)?)?)?;
        Ok((q, k, v))
    }
}

/// `AttentionLayer` (pre-norm, one head, sink competition): every row of `x` attends over
/// the full width of the same row of `ctx`.
///
/// Runs on NCHW throughout: LayerNorm over the channel axis, the q / kv / out projections
/// as 1x1 convolutions (weights packed at load), the attention reading each row's
/// features a channel apart: no channels-last copies, no split of kv.
pub struct AttentionLayer {
    p: Projections<Conv2d>,
}

impl AttentionLayer {
    pub fn load(vb: &WeightPath<'_>, c: usize) -> Result<Self> {
        Ok(Self {
            p: Projections::load_with(vb, c, |name, cout| {
                Conv2d::square(&vb.pp(name), c, cout, 1, 1, 0, true)
            })?,
        })
    }

    /// # Shapes
    /// x, ctx `[N, C, H, W]` -> update `[N, C, H, W]`
    pub fn forward(&self, x: &Tensor, ctx: &Tensor) -> Result<Tensor> {
        let p = &self.p;
        let q = p.to_q.forward(&p.norm.forward(x, 1)?)?;
        let kv = p.to_kv.forward(&p.norm_context.forward(ctx, 1)?)?;
        let o = great_kernels::row_attention_nchw(&q, &kv, p.scale, Some(SINK_EPS))?;
        p.to_out.forward(&o)
    }
}

/// `FeedForwardLayer(c, c, expansion 2, receptive_aug="conv")`.
pub struct FeedForwardLayer {
    norm: LayerNorm,
    in_conv: Conv2d,
    dw: [Conv2d; 3],
    pointwise_conv: Conv2d,
    out_conv: Conv2d,
}

impl FeedForwardLayer {
    pub fn load(vb: &WeightPath<'_>, c: usize) -> Result<Self> {
        let e = 2 * c;
        let dw = |k: usize| {
            Conv2d::load(
                &vb.pp(format!("dw_conv_{k}")),
                e,
                e,
                (k, k),
                Conv2dParams::new(1, k / 2).groups(e),
                true,
            )
        };
        Ok(Self {
            norm: LayerNorm::load(&vb.pp("norm"), c, FFN_LN_EPS)?,
            in_conv: Conv2d::square(&vb.pp("in_conv"), c, e, 1, 1, 0, true)?,
            dw: [dw(3)?, dw(5)?, dw(7)?],
            pointwise_conv: Conv2d::square(
                &vb.pp("pointwise_conv").pp(0),
                3 * e,
                e,
                1,
                1,
                0,
                true,
            )?,
            out_conv: Conv2d::square(&vb.pp("out_conv"), e, c, 1, 1, 0, true)?,
        })
    }

    /// The rows this layer makes of a band of its input's rows (those of its largest
    /// depthwise convolution; the rest is per pixel).
    pub fn band(&self, b: BandRows) -> Option<BandRows> {
        let inner = b.conv(RowConv::of(&self.in_conv))?;
        let mut out = inner;
        for c in &self.dw {
            out = out.meet(&inner.conv(RowConv::of(c))?)?;
        }
        out.conv(RowConv::of(&self.pointwise_conv))?
            .conv(RowConv::of(&self.out_conv))
    }

    /// # Shapes
    /// `[N, C, H, W] -> [N, C, H, W]` (the update; the caller adds the residual)
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.norm.forward(x, 1)?;
        let mut h = self.in_conv.forward_act(&x, Act::Silu)?;
        let f: Vec<Tensor> = self
            .dw
            .iter()
            .map(|c| c.forward(&h))
            .collect::<Result<_>>()?;
        // The three depthwise outputs as channel blocks: no concatenated copy (it was the
        // run's peak-memory point).
        let p = self
            .pointwise_conv
            .forward_cat_act(&[&f[0], &f[1], &f[2]], Act::Silu)?;
        ops::add_(&mut h, &p)?;
        self.out_conv.forward(&h)
    }
}

/// `TransformerBlock` with bi-directional cross attention: (a, b) attend to (b, a).
pub struct TransformerBlock {
    cross_attn: AttentionLayer,
    feedforward: FeedForwardLayer,
}

impl TransformerBlock {
    pub fn load(vb: &WeightPath<'_>, c: usize) -> Result<Self> {
        Ok(Self {
            cross_attn: AttentionLayer::load(&vb.pp("cross_attn"), c)?,
            feedforward: FeedForwardLayer::load(&vb.pp("feedforward"), c)?,
        })
    }

    /// The rows this block makes of a band of its input's rows: the cross attention reads
    /// each row alone, so those of the feed-forward.
    pub fn band(&self, b: BandRows) -> Option<BandRows> {
        self.feedforward.band(b)
    }

    /// # Shapes
    /// `pair` = cat([left, right], batch) `[2N, C, H, W]` -> same.
    pub fn forward(&self, pair: &Tensor) -> Result<Tensor> {
        let n2 = pair.dim(0)?;
        let halves = ops::split(pair, &[n2 / 2, n2 - n2 / 2], 0)?;
        let swapped = ops::cat(&[&halves[1], &halves[0]], 0)?;
        let mut x = pair.clone();
        ops::add_(&mut x, &self.cross_attn.forward(pair, &swapped)?)?;
        let f = self.feedforward.forward(&x)?;
        ops::add_(&mut x, &f)?;
        Ok(x)
    }
}

/// `OutlookAttentionLayer` (pre-norm, one head, stride 1) as GREAT uses it.
///
/// The attention logits come from `to_attn` as NCHW and are reshaped straight to
/// (positions, k*k, k*k) with no permute, so each position reads a scrambled slice of
/// the logit map. That is what the checkpoints were trained with, so it is reproduced.
pub struct OutlookAttentionLayer {
    norm: LayerNorm,
    to_v: Conv2d,
    to_attn: Conv2d,
    to_out: Conv2d,
    k: usize,
    pad: usize,
    scale: f32,
    sink: bool,
}

impl OutlookAttentionLayer {
    pub fn load(vb: &WeightPath<'_>, c: usize, k: usize, pad: usize, sink: bool) -> Result<Self> {
        Ok(Self {
            norm: LayerNorm::load(&vb.pp("norm"), c, ATTN_LN_EPS)?,
            to_v: Conv2d::square(&vb.pp("to_v"), c, c, 1, 1, 0, true)?,
            to_attn: Conv2d::square(&vb.pp("to_attn"), c, k * k * k * k, 1, 1, 0, true)?,
            to_out: Conv2d::square(&vb.pp("to_out"), c, c, 1, 1, 0, true)?,
            k,
            pad,
            scale: (c as f32).powf(-0.5),
            sink,
        })
    }

    /// # Shapes
    /// `[N, C, H, W] -> [N, C, H, W]` (the update)
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4("OutlookAttentionLayer")?;
        let (kk, hw) = (self.k * self.k, h * w);
        let feats = self.norm.forward(x, 1)?;
        // value windows: [N*HW, kk, C] (unfold's windows, position-major)
        let v = ops::unfold_windows(&self.to_v.forward(&feats)?, self.k, self.pad)?;
        if v.shape() != [n * hw, kk, c] {
            // A padding that changes the map's size (GREAT's layers keep it).
            return Err(crate::ModelError::Input(format!(
                "OutlookAttentionLayer: kernel {} with padding {} does not keep the map's \
                 size ({:?} value windows for {n}x{h}x{w})",
                self.k,
                self.pad,
                v.shape()
            )));
        }
        let mut o = Tensor::zeros(&[n * hw, kk, c]);
        let per = hw * kk * c;
        for b in 0..n {
            let at = b * per..(b + 1) * per;
            self.core(&feats, b, 0, &v.data()[at.clone()], &mut o.data_mut()[at])?;
        }
        drop(v);
        let folded = ops::fold_windows(&o, n, h, w, self.k, self.pad)?;
        self.to_out.forward(&folded)
    }

    /// The attention of image b's positions p0 .. (`v` their value windows, `out` their
    /// outputs, `[P, kk, C]`): logits of position p = floats p * k^4 .. (p + 1) * k^4 of the
    /// image's raw NCHW `to_attn` map read as `[kk, kk]` (the quirk), scaled, softmaxed by
    /// row, times the windows (`great_kernels::vmath::outlook_attention`: the map itself
    /// is never made).
    fn core(&self, feats: &Tensor, b: usize, p0: usize, v: &[f32], out: &mut [f32]) -> Result<()> {
        let (_, c, h, w) = feats.dims4("OutlookAttentionLayer")?;
        let hw = h * w;
        let layer = great_kernels::vmath::OutlookLogits {
            feats: &feats.data()[b * c * hw..(b + 1) * c * hw],
            channels: c,
            positions: hw,
            weight: self.to_attn.weight().data(),
            bias: self.to_attn.bias(),
            kk: self.k * self.k,
            scale: self.scale,
            sink_eps: self.sink.then_some(SINK_EPS),
        };
        great_kernels::vmath::outlook_attention(&layer, p0, v, out);
        Ok(())
    }
}

impl OutlookAttentionLayer {
    /// [`OutlookAttentionLayer::forward`] image by image, in bands of `rows` output rows:
    /// the value windows (k^2 times the values) are then made for one band's positions at
    /// a time.
    ///
    /// A band of output rows is folded from the positions within `pad` rows of it, whose
    /// value windows come from the rows within `pad` of those, so every output row of the
    /// band sums the whole map's terms in the whole map's order; each position's
    /// attention is computed as on the whole map. The same bits as the whole map
    /// (tests/memory_plan.rs).
    ///
    /// # Shapes
    /// `[N, C, H, W] -> [N, C, H, W]` (the update)
    pub fn forward_banded(&self, x: &Tensor, rows: usize) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4("OutlookAttentionLayer")?;
        let (k, pad) = (self.k, self.pad);
        if 2 * pad + 1 != k || h == 0 || w == 0 {
            // Not a map-sized output (GREAT's layers all are): no rows to band.
            return self.forward(x);
        }
        let feats = self.norm.forward(x, 1)?;
        let values = self.to_v.forward(&feats)?;
        let mut folded = Tensor::zeros(&[n, c, h, w]);
        for b in 0..n {
            let feats = ops::narrow(&feats, 0, b, 1)?;
            let values = ops::narrow(&values, 0, b, 1)?;
            let mut out = Tensor::zeros(&[1, c, h, w]);
            for target in slabs::chunks(h, rows) {
                let y = self.band(&feats, &values, target.clone())?;
                let p0 = target.start.saturating_sub(pad);
                slabs::put_rows(&mut out, &y, p0, target)?;
            }
            let len = out.len();
            folded.data_mut()[b * len..(b + 1) * len].copy_from_slice(out.data());
        }
        drop((feats, values));
        self.to_out.forward(&folded)
    }

    /// The fold of the positions within `pad` rows of `target` (rows p0 .. p1 of the
    /// map, p0 = target.start - pad clamped): `[1, C, p1 - p0, W]`, exact on `target`.
    fn band(&self, feats: &Tensor, values: &Tensor, target: Range<usize>) -> Result<Tensor> {
        let (_, c, h, w) = values.dims4("OutlookAttentionLayer")?;
        let (k, pad) = (self.k, self.pad);
        let (p0, p1) = (target.start.saturating_sub(pad), (target.end + pad).min(h));
        let positions = (p1 - p0) * w;
        // Value windows of positions p0 .. p1: the unfold of rows v0 .. v1, positions
        // p0 - v0 .. of it.
        let (v0, v1) = (p0.saturating_sub(pad), (p1 + pad).min(h));
        let windows = ops::unfold_windows(&ops::narrow(values, 2, v0, v1 - v0)?, k, pad)?;
        let v = ops::narrow(&windows, 0, (p0 - v0) * w, positions)?;
        drop(windows);
        let mut o = Tensor::zeros(&[positions, k * k, c]);
        self.core(feats, 0, p0 * w, v.data(), o.data_mut())?;
        drop(v);
        Ok(ops::fold_windows(&o, 1, p1 - p0, w, k, pad)?)
    }
}

/// Python slice `[start:stop]` (None = open) on a length-`len` axis, as a range.
fn py_slice(start: Option<isize>, stop: Option<isize>, len: usize) -> std::ops::Range<usize> {
    let l = len as isize;
    let norm = |v: isize| if v < 0 { (v + l).max(0) } else { v.min(l) };
    let a = start.map_or(0, norm);
    let b = stop.map_or(l, norm);
    (a as usize)..(b.max(a) as usize)
}

/// The region labels of the shifted windows' masks: the three regions per axis follow
/// the Swin slices, including their Python-slice behaviour when a window is a single
/// pixel (shift 0).
struct ShiftRegions {
    /// One label per pixel of the map, row-major.
    label: Vec<f32>,
    w: usize,
    wh: usize,
    ww: usize,
    /// Windows per row.
    kw: usize,
}

impl ShiftRegions {
    fn new(h: usize, w: usize, wh: usize, ww: usize, sh: usize, sw: usize) -> Self {
        let (wh_i, ww_i, sh_i, sw_i) = (wh as isize, ww as isize, sh as isize, sw as isize);
        let hs = [
            py_slice(Some(0), Some(-wh_i), h),
            py_slice(Some(-wh_i), Some(-sh_i), h),
            py_slice(Some(-sh_i), None, h),
        ];
        let ws = [
            py_slice(Some(0), Some(-ww_i), w),
            py_slice(Some(-ww_i), Some(-sw_i), w),
            py_slice(Some(-sw_i), None, w),
        ];
        let mut label = vec![0f32; h * w];
        let mut cnt = 0.0;
        for hr in &hs {
            for wr in &ws {
                for y in hr.clone() {
                    for x in wr.clone() {
                        label[y * w + x] = cnt;
                    }
                }
                cnt += 1.0;
            }
        }
        Self {
            label,
            w,
            wh,
            ww,
            kw: w / ww,
        }
    }

    /// The labels of window `win`'s pixels, in window order.
    fn window(&self, win: usize) -> Vec<f32> {
        let (wy, wx) = (win / self.kw, win % self.kw);
        (0..self.wh * self.ww)
            .map(|i| self.label[(wy * self.wh + i / self.ww) * self.w + wx * self.ww + i % self.ww])
            .collect()
    }

    /// Window `win`'s mask [L, L] (0 inside a region, -100 across regions) into `mask`;
    /// false (and `mask` untouched) when the window lies in one region: an all-zero mask.
    fn mask_into(&self, win: usize, mask: &mut [f32]) -> bool {
        let lab = self.window(win);
        if lab.iter().all(|&v| v == lab[0]) {
            return false;
        }
        let l = lab.len();
        for i in 0..l {
            for j in 0..l {
                mask[i * l + j] = if lab[j] != lab[i] { -100.0 } else { 0.0 };
            }
        }
        true
    }
}

/// `generate_shift_window_attn_mask` (2-D): [K*K, L, L] with 0 inside a region and -100
/// across regions, where the three regions per axis follow the Swin slices, including
/// their Python-slice behaviour when a window is a single pixel (shift 0).
pub fn shift_window_mask(
    h: usize,
    w: usize,
    wh: usize,
    ww: usize,
    sh: usize,
    sw: usize,
) -> Result<Tensor> {
    let regions = ShiftRegions::new(h, w, wh, ww, sh, sw);
    let (kh, kw) = (h / wh, w / ww);
    let l = wh * ww;
    let mut mask = vec![0f32; kh * kw * l * l];
    for (win, m) in mask
        .chunks_exact_mut((l * l).max(1))
        .enumerate()
        .take(kh * kw)
    {
        regions.mask_into(win, m);
    }
    Ok(Tensor::new(&[kh * kw, l, l], mask)?)
}

/// The shifted windows' attention one window at a time, each with its own mask of
/// [`shift_window_mask`] (the windows inside one region share an all-zero one): the
/// masks of all windows at once are [K*K, L, L], 8.8 GB at 1/4 of Middlebury's full size
/// (64 windows of 63 x 93 pixels), where one is 137 MB. Every score gets the same mask
/// value added in the same kernel, and a window's rows do not depend on the others, so
/// the same bits.
///
/// # Shapes
/// q, k, v `[N * K*K, L, C]` (windows of image n at n * K*K ..) -> `[N * K*K, L, C]`
fn shifted_window_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f32,
    regions: &ShiftRegions,
    windows: usize,
) -> Result<Tensor> {
    let (b, l, c) = match q.shape() {
        &[b, l, c] => (b, l, c),
        s => {
            return Err(great_tensor::TensorError::Rank {
                op: "shifted_window_attention",
                expected: 3,
                found: s.to_vec(),
            }
            .into())
        }
    };
    let mut out = Tensor::zeros(&[b, l, c]);
    let mut zero: Option<Tensor> = None;
    let mut mask = Tensor::zeros(&[0]);
    for bi in 0..b {
        if mask.len() != l * l {
            mask = Tensor::zeros(&[1, l, l]);
        }
        let own = regions.mask_into(bi % windows.max(1), mask.data_mut());
        let m = if own {
            &mask
        } else {
            &*zero.get_or_insert_with(|| Tensor::zeros(&[1, l, l]))
        };
        let one = |t: &Tensor| ops::narrow(t, 0, bi, 1);
        let o = attention(&one(q)?, &one(k)?, &one(v)?, scale, Some(m), Some(SINK_EPS))?;
        out.data_mut()[bi * l * c..(bi + 1) * l * c].copy_from_slice(o.data());
    }
    Ok(out)
}

/// `WindowAttentionLayer` in its 2-D form (swin_1d=False), self-attention.
pub struct WindowAttentionLayer {
    p: Projections<Linear>,
}

impl WindowAttentionLayer {
    pub fn load(vb: &WeightPath<'_>, c: usize) -> Result<Self> {
        Ok(Self {
            p: Projections::load(vb, c, false)?,
        })
    }

    /// # Shapes
    /// x, ctx `[N, C, H, W]` with H, W divisible by `splits` -> update `[N, C, H, W]`
    pub fn forward(&self, x: &Tensor, ctx: &Tensor, splits: usize, shift: bool) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4("WindowAttentionLayer")?;
        if splits == 0 || h % splits != 0 || w % splits != 0 {
            return Err(crate::ModelError::Input(format!(
                "window attention: {h}x{w} does not split into {splits}x{splits} windows"
            )));
        }
        let (wh, ww) = (h / splits, w / splits);
        let (sh, sw) = (wh / 2, ww / 2);
        let (q, k, v) = self.p.qkv(&to_nhwc(x)?, &to_nhwc(ctx)?)?;
        let shifts = [-(sh as isize), -(sw as isize)];
        let windows = |t: Tensor| -> Result<Tensor> {
            let t = if shift {
                ops::roll(&t, &shifts, &[1, 2])?
            } else {
                t
            };
            let t = t.reshape(&[n, splits, wh, splits, ww, c])?;
            Ok(ops::permute(&t, &[0, 1, 3, 2, 4, 5])?.reshape(&[
                n * splits * splits,
                wh * ww,
                c,
            ])?)
        };
        let (q, k, v) = (windows(q)?, windows(k)?, windows(v)?);
        let o = if shift {
            let regions = ShiftRegions::new(h, w, wh, ww, sh, sw);
            shifted_window_attention(&q, &k, &v, self.p.scale, &regions, splits * splits)?
        } else {
            attention(&q, &k, &v, self.p.scale, None, Some(SINK_EPS))?
        };
        let o = o.reshape(&[n, splits, splits, wh, ww, c])?;
        let mut o = ops::permute(&o, &[0, 1, 3, 2, 4, 5])?.reshape(&[n, h, w, c])?;
        if shift {
            o = ops::roll(&o, &[sh as isize, sw as isize], &[1, 2])?;
        }
        to_nchw(&self.p.to_out.forward(&o)?)
    }
}

/// `VolumeAttentionLayer` (pre-norm, one head, sink): at every pixel the D disparity
/// samples of the volume are queries and the pixel's context feature is the only key, so
/// the softmax runs over the query (disparity) axis.
pub struct VolumeAttentionLayer {
    p: Projections<Linear>,
}

impl VolumeAttentionLayer {
    pub fn load(vb: &WeightPath<'_>, c: usize) -> Result<Self> {
        Ok(Self {
            p: Projections::load(vb, c, true)?,
        })
    }

    /// # Shapes
    /// vol `[P, D, C]` (P = N*H*W pixels), ctx `[P, C]` -> update `[P, D, C]`
    pub fn forward(&self, vol: &Tensor, ctx: &Tensor) -> Result<Tensor> {
        let (p, d, c) = match vol.shape() {
            &[p, d, c] => (p, d, c),
            s => {
                return Err(great_tensor::TensorError::Rank {
                    op: "VolumeAttentionLayer",
                    expected: 3,
                    found: s.to_vec(),
                }
                .into())
            }
        };
        let (q, k, v) = self.p.qkv(vol, ctx)?;
        let mut out = Tensor::zeros(&[p, d, c]);
        let (qd, kd, vd) = (q.data(), k.data(), v.data());
        let scale = self.p.scale;
        use rayon::prelude::*;
        out.data_mut()
            .par_chunks_mut(d * c)
            .enumerate()
            .for_each(|(pi, o)| {
                let kp = &kd[pi * c..(pi + 1) * c];
                let vp = &vd[pi * c..(pi + 1) * c];
                let mut s: Vec<f32> = (0..d)
                    .map(|di| {
                        qd[(pi * d + di) * c..(pi * d + di + 1) * c]
                            .iter()
                            .zip(kp)
                            .map(|(a, b)| a * b)
                            .sum::<f32>()
                            * scale
                    })
                    .collect();
                ops::softmax_slice(&mut s, Some(SINK_EPS));
                for di in 0..d {
                    for ci in 0..c {
                        o[di * c + ci] = s[di] * vp[ci];
                    }
                }
            });
        self.p.to_out.forward(&out)
    }
}

/// `VolumeTransformerBlock`: volume attention then LayerNorm-Linear-SiLU-Linear, both residual.
pub struct VolumeTransformerBlock {
    volume_attn: VolumeAttentionLayer,
    ff_norm: LayerNorm,
    ff1: Linear,
    ff2: Linear,
}

impl VolumeTransformerBlock {
    pub fn load(vb: &WeightPath<'_>, c: usize) -> Result<Self> {
        let ff = vb.pp("feedforward");
        Ok(Self {
            volume_attn: VolumeAttentionLayer::load(&vb.pp("volume_attn"), c)?,
            ff_norm: LayerNorm::load(&ff.pp(0), c, FFN_LN_EPS)?,
            ff1: Linear::load(&ff.pp(1), c, 2 * c, true)?,
            ff2: Linear::load(&ff.pp(3), 2 * c, c, true)?,
        })
    }

    /// One pass over the volume (great_kernels::volume_transformer_block), the same
    /// function as [`VolumeTransformerBlock::forward_unfused`].
    ///
    /// # Shapes
    /// volume `[N, C, D, H, W]`, feats `[N, C, H, W]` -> `[N, C, D, H, W]`
    pub fn forward(&self, volume: &Tensor, feats: &Tensor) -> Result<Tensor> {
        let p = &self.volume_attn.p;
        let linears = (
            p.to_q.params(),
            p.to_kv.params(),
            p.to_out.params(),
            self.ff1.params(),
            self.ff2.params(),
        );
        let (Some(to_q), Some(to_kv), Some(to_out), Some(ff1), Some(ff2)) = linears else {
            // Every projection of the official block has a bias; without one, op by op.
            return self.forward_unfused(volume, feats);
        };
        let params = great_kernels::VolumeBlockParams {
            norm: p.norm.params(),
            norm_context: p.norm_context.params(),
            to_q,
            to_kv,
            to_out,
            scale: p.scale,
            sink_eps: Some(SINK_EPS),
            ff_norm: self.ff_norm.params(),
            ff1,
            ff2,
        };
        Ok(great_kernels::volume_transformer_block(
            volume, feats, &params,
        )?)
    }

    /// The block op by op on channels-last copies, as the official code writes it: the
    /// statement [`VolumeTransformerBlock::forward`] is tested against.
    pub fn forward_unfused(&self, volume: &Tensor, feats: &Tensor) -> Result<Tensor> {
        let (n, c, d, h, w) = volume.dims5("VolumeTransformerBlock")?;
        let mut v = ops::permute(volume, &[0, 3, 4, 2, 1])?.reshape(&[n * h * w, d, c])?;
        let ctx = ops::permute(feats, &[0, 2, 3, 1])?.reshape(&[n * h * w, c])?;
        let upd = self.volume_attn.forward(&v, &ctx)?;
        ops::add_(&mut v, &upd)?;
        let mut f = self.ff1.forward(&self.ff_norm.forward(&v, 2)?)?;
        Act::Silu.apply_(&mut f);
        let f = self.ff2.forward(&f)?;
        ops::add_(&mut v, &f)?;
        Ok(ops::permute(
            &v.reshape(&[n, h, w, d, c])?,
            &[0, 4, 3, 1, 2],
        )?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Window by window with each window's own mask: the bits of one call with the masks
    /// of all windows (two images, windows inside one region and across regions).
    #[test]
    fn shifted_windows_one_at_a_time_equal_all_masks_at_once() {
        let (n, splits, h, w, c) = (2, 3, 12, 9, 4);
        let (wh, ww) = (h / splits, w / splits);
        let (sh, sw) = (wh / 2, ww / 2);
        let (b, l) = (n * splits * splits, wh * ww);
        let t = |seed: usize| {
            Tensor::from_fn(&[b, l, c], move |i| {
                (((i * 37 + seed * 11) % 23) as f32 - 11.0) / 7.0
            })
        };
        let (q, k, v) = (t(1), t(2), t(3));
        let mask = shift_window_mask(h, w, wh, ww, sh, sw).unwrap();
        let all = attention(&q, &k, &v, 0.5, Some(&mask), Some(SINK_EPS)).unwrap();
        let regions = ShiftRegions::new(h, w, wh, ww, sh, sw);
        let one = shifted_window_attention(&q, &k, &v, 0.5, &regions, splits * splits).unwrap();
        let bits = |t: &Tensor| t.data().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert!(bits(&one) == bits(&all));
        // Both kinds of window occur.
        let mut scratch = vec![0f32; l * l];
        let own = (0..splits * splits)
            .filter(|&win| regions.mask_into(win, &mut scratch))
            .count();
        assert!(
            own > 0 && own < splits * splits,
            "{own} windows with a mask"
        );
    }
}
