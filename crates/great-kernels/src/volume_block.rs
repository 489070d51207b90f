//! GREAT's `VolumeTransformerBlock` in one pass over the cost volume: for each pixel, its
//! D disparities attend (one head, sink competition) to the pixel's context feature, then
//! a residual LayerNorm-Linear-SiLU-Linear feed-forward.
//!
//! Written op by op on channels-last copies, the block at 1/4 resolution (C = 8, D = 48)
//! made about a dozen full passes over a 46 MB volume (two permutes, LayerNorms, 8 -> 8
//! and 8 -> 16 GEMMs with k = 8, the residual adds) and was the hourglass's slowest stage
//! (0.39 of 1.1 s at 384x1248). Here a work item is PIXELS neighbouring pixels of one
//! image, read straight from the [N, C, D, H, W] layout (one contiguous run per channel
//! and disparity), with the pixels as the vector lanes of every step and every
//! intermediate in a few KB of scratch.
//!
//! Two exact rewrites save most of the projections' work: the score q_d . k with
//! q_d = W_q n_d + b_q is (W_q^T k) . n_d + b_q . k, so W_q^T k is formed once per pixel
//! instead of W_q n_d once per disparity; and to_out(s_d v) = s_d (W_out v) + b_out. They
//! change the rounding of those sums, not what is computed, and the block is held to its
//! float64 torch golden (tests/blocks.rs) like every other block. Each output element is
//! one fixed sequence of f32 operations (no FMA contraction, the same at every kernel
//! level), so the bits depend neither on the thread count nor on the level.

use crate::gemm::SendPtr;
use crate::isa::Isa;
use great_tensor::{Result, Tensor, TensorError};
use rayon::prelude::*;

/// Pixels per work item: the vector lanes (one AVX-512 register, two AVX2 ones).
const PIXELS: usize = 16;
type Lanes = [f32; PIXELS];

/// A LayerNorm over channels: weight, bias, eps.
#[derive(Debug, Clone, Copy)]
pub struct NormParams<'a> {
    pub weight: &'a [f32],
    pub bias: &'a [f32],
    pub eps: f32,
}

/// A Linear layer: weight [out, in] row-major, bias [out].
#[derive(Debug, Clone, Copy)]
pub struct LinearParams<'a> {
    pub weight: &'a [f32],
    pub bias: &'a [f32],
}

/// The weights of one block with C channels.
#[derive(Debug, Clone, Copy)]
pub struct VolumeBlockParams<'a> {
    /// Query-side LayerNorm (over the volume's channels).
    pub norm: NormParams<'a>,
    /// Key/value-side LayerNorm (over the context's channels).
    pub norm_context: NormParams<'a>,
    /// C -> C.
    pub to_q: LinearParams<'a>,
    /// C -> 2C: keys are the first C outputs, values the last C.
    pub to_kv: LinearParams<'a>,
    /// C -> C.
    pub to_out: LinearParams<'a>,
    /// The score scale (C^-1/2).
    pub scale: f32,
    /// GREAT's sink competition after the softmax over disparities (+ eps, renormalised).
    pub sink_eps: Option<f32>,
    pub ff_norm: NormParams<'a>,
    /// C -> 2C, then SiLU.
    pub ff1: LinearParams<'a>,
    /// 2C -> C.
    pub ff2: LinearParams<'a>,
}

impl VolumeBlockParams<'_> {
    fn check(&self, c: usize) -> Result<()> {
        let norms = [
            ("norm", self.norm),
            ("norm_context", self.norm_context),
            ("ff_norm", self.ff_norm),
        ];
        for (name, n) in norms {
            if n.weight.len() != c || n.bias.len() != c {
                return Err(invalid(format!(
                    "{name}: expected {c} weights and biases, found {} and {}",
                    n.weight.len(),
                    n.bias.len()
                )));
            }
        }
        let linears = [
            ("to_q", self.to_q, c, c),
            ("to_kv", self.to_kv, c, 2 * c),
            ("to_out", self.to_out, c, c),
            ("ff1", self.ff1, c, 2 * c),
            ("ff2", self.ff2, 2 * c, c),
        ];
        for (name, l, cin, cout) in linears {
            if l.weight.len() != cin * cout || l.bias.len() != cout {
                return Err(invalid(format!(
                    "{name}: expected a [{cout}, {cin}] weight and {cout} biases, found {} \
                     weights and {} biases",
                    l.weight.len(),
                    l.bias.len()
                )));
            }
        }
        Ok(())
    }
}

fn invalid(msg: String) -> TensorError {
    TensorError::Invalid {
        op: "volume_transformer_block",
        msg,
    }
}

/// # Shapes
/// volume `[N, C, D, H, W]`, feats `[N, C, H, W]` -> `[N, C, D, H, W]`
pub fn volume_transformer_block(
    volume: &Tensor,
    feats: &Tensor,
    p: &VolumeBlockParams<'_>,
) -> Result<Tensor> {
    volume_transformer_block_at(Isa::current(), volume, feats, p)
}

/// [`volume_transformer_block`] compiled for `isa` (lowered to what the CPU has), for tests.
pub fn volume_transformer_block_at(
    isa: Isa,
    volume: &Tensor,
    feats: &Tensor,
    p: &VolumeBlockParams<'_>,
) -> Result<Tensor> {
    let (n, c, d, h, w) = volume.dims5("volume_transformer_block")?;
    feats.expect_shape("volume_transformer_block", &[n, c, h, w])?;
    p.check(c)?;
    let mut out = Tensor::for_overwrite(volume.shape());
    let hw = h * w;
    if out.is_empty() {
        return Ok(out);
    }
    let shape = Shape { c, d, hw };
    let items = hw.div_ceil(PIXELS);
    let dst = SendPtr(out.data_mut().as_mut_ptr());
    let (vol, ctx) = (volume.data(), feats.data());
    let isa = isa.min(Isa::detected());
    (0..n * items).into_par_iter().for_each_init(
        || Scratch::new(c, d),
        |s, item| {
            let (b, p0) = (item / items, (item % items) * PIXELS);
            let at = Item {
                vol: &vol[b * c * d * hw..(b + 1) * c * d * hw],
                ctx: &ctx[b * c * hw..(b + 1) * c * hw],
                // SAFETY: image b's block of the output; this item alone writes its
                // pixels p0 .. p0 + PIXELS of every channel and disparity.
                out: SendPtr(unsafe { dst.get().add(b * c * d * hw) }),
                p0,
                lanes: PIXELS.min(hw - p0),
            };
            match isa {
                // SAFETY: the level is one the CPU has.
                #[cfg(target_arch = "x86_64")]
                Isa::Avx512 => unsafe { x86::avx512(&shape, p, &at, s) },
                #[cfg(target_arch = "x86_64")]
                Isa::Avx2Fma => unsafe { x86::avx2(&shape, p, &at, s) },
                _ => item_body(&shape, p, &at, s),
            }
        },
    );
    Ok(out)
}

struct Shape {
    c: usize,
    d: usize,
    hw: usize,
}

/// One work item: image-local volume and context, the output's image block.
struct Item<'a> {
    vol: &'a [f32],
    ctx: &'a [f32],
    out: SendPtr<f32>,
    p0: usize,
    lanes: usize,
}

/// Per-thread scratch, all in pixel lanes.
struct Scratch {
    /// The item's volume, [D][C].
    x: Vec<Lanes>,
    /// Scores, then attention weights, [D].
    s: Vec<Lanes>,
    /// C-long temporaries (normalised context, W_q^T k, W_out v, a normalised row, ...).
    t: [Vec<Lanes>; 5],
    /// 2C-long: the keys and values, then the feed-forward's hidden row.
    kv: Vec<Lanes>,
}

impl Scratch {
    fn new(c: usize, d: usize) -> Self {
        let v = |n: usize| vec![[0f32; PIXELS]; n];
        Self {
            x: v(d * c),
            s: v(d),
            t: [v(c), v(c), v(c), v(c), v(c)],
            kv: v(2 * c),
        }
    }
}

/// LayerNorm over the rows of `x` (one row per channel) into `y`, lane by lane, as
/// great_tensor's layer_norm computes each row: mean, then the centred sum of squares.
#[inline(always)]
fn layer_norm(x: &[Lanes], n: NormParams<'_>, y: &mut [Lanes]) {
    let count = x.len() as f32;
    let mut mean = [0f32; PIXELS];
    for r in x {
        for l in 0..PIXELS {
            mean[l] += r[l];
        }
    }
    mean.iter_mut().for_each(|m| *m /= count);
    let mut var = [0f32; PIXELS];
    for r in x {
        for l in 0..PIXELS {
            var[l] += (r[l] - mean[l]) * (r[l] - mean[l]);
        }
    }
    var.iter_mut()
        .for_each(|v| *v = 1.0 / (*v / count + n.eps).sqrt());
    for ((r, o), (&w, &b)) in x.iter().zip(y.iter_mut()).zip(n.weight.iter().zip(n.bias)) {
        for l in 0..PIXELS {
            o[l] = (r[l] - mean[l]) * var[l] * w + b;
        }
    }
}

/// `y = W x` (no bias), W [y.len(), x.len()] row-major; each output summed over the
/// inputs in order.
#[inline(always)]
fn matvec(w: &[f32], x: &[Lanes], y: &mut [Lanes]) {
    for (o, row) in y.iter_mut().zip(w.chunks_exact(x.len())) {
        let mut acc = [0f32; PIXELS];
        for (xi, &wi) in x.iter().zip(row) {
            for l in 0..PIXELS {
                acc[l] += wi * xi[l];
            }
        }
        *o = acc;
    }
}

/// Rows `start + i * stride` (`lanes` floats each) of `src` into the lanes of `rows`, the
/// lanes past the image's end zero.
#[inline(always)]
fn load_rows(rows: &mut [Lanes], src: &[f32], start: usize, stride: usize, lanes: usize) {
    for (i, r) in rows.iter_mut().enumerate() {
        r[..lanes].copy_from_slice(&src[start + i * stride..][..lanes]);
        r[lanes..].fill(0.0);
    }
}

#[inline(always)]
fn add_bias(y: &mut [Lanes], b: &[f32]) {
    for (o, &bi) in y.iter_mut().zip(b) {
        o.iter_mut().for_each(|v| *v += bi);
    }
}

#[inline(always)]
fn item_body(sh: &Shape, p: &VolumeBlockParams<'_>, it: &Item<'_>, s: &mut Scratch) {
    let Shape { c, d, hw } = *sh;
    let lanes = it.lanes;
    let [cn, kq, vo, xn, x1] = &mut s.t;
    // The context's keys and values. Lanes past the image's end hold zeros (a zero row
    // normalises to the LayerNorm's bias: finite, and never written out).
    load_rows(x1, it.ctx, it.p0, hw, lanes);
    layer_norm(x1, p.norm_context, cn);
    matvec(p.to_kv.weight, cn, &mut s.kv);
    add_bias(&mut s.kv, p.to_kv.bias);
    let (k, v) = s.kv.split_at(c);
    // kq = W_q^T k and kb = b_q . k, so that score_d = kq . n_d + kb.
    kq.iter_mut().for_each(|r| *r = [0f32; PIXELS]);
    let mut kb = [0f32; PIXELS];
    for ((row, kr), &bq) in p.to_q.weight.chunks_exact(c).zip(k).zip(p.to_q.bias) {
        for (acc, &wq) in kq.iter_mut().zip(row) {
            for l in 0..PIXELS {
                acc[l] += wq * kr[l];
            }
        }
        for l in 0..PIXELS {
            kb[l] += bq * kr[l];
        }
    }
    matvec(p.to_out.weight, v, vo);

    // Scores over the disparities.
    for di in 0..d {
        let x = &mut s.x[di * c..(di + 1) * c];
        load_rows(x, it.vol, di * hw + it.p0, d * hw, lanes);
        layer_norm(x, p.norm, xn);
        let mut acc = [0f32; PIXELS];
        for (nr, kr) in xn.iter().zip(kq.iter()) {
            for l in 0..PIXELS {
                acc[l] += kr[l] * nr[l];
            }
        }
        for l in 0..PIXELS {
            s.s[di][l] = (acc[l] + kb[l]) * p.scale;
        }
    }
    // Softmax over the disparities (as vmath's softmax: the maximum, exp, divided by the
    // sum; then the sink's + eps and a second division).
    let mut m = [f32::NEG_INFINITY; PIXELS];
    for r in &s.s {
        for l in 0..PIXELS {
            m[l] = if r[l] > m[l] { r[l] } else { m[l] };
        }
    }
    let mut sum = [0f32; PIXELS];
    for r in s.s.iter_mut() {
        for l in 0..PIXELS {
            r[l] = crate::vmath::exp(r[l] - m[l]);
            sum[l] += r[l];
        }
    }
    for r in s.s.iter_mut() {
        for l in 0..PIXELS {
            r[l] /= sum[l];
        }
    }
    if let Some(eps) = p.sink_eps {
        let mut sum = [0f32; PIXELS];
        for r in s.s.iter_mut() {
            for l in 0..PIXELS {
                r[l] += eps;
                sum[l] += r[l];
            }
        }
        for r in s.s.iter_mut() {
            for l in 0..PIXELS {
                r[l] /= sum[l];
            }
        }
    }

    // Per disparity: x1 = x + s_d W_out v + b_out; out = x1 + ff2(silu(ff1(ff_norm(x1)))).
    let hid = &mut s.kv[..];
    for di in 0..d {
        let sd = s.s[di];
        let x = &s.x[di * c..(di + 1) * c];
        for (((o, xr), vr), &bo) in x1.iter_mut().zip(x).zip(vo.iter()).zip(p.to_out.bias) {
            for l in 0..PIXELS {
                o[l] = xr[l] + (sd[l] * vr[l] + bo);
            }
        }
        layer_norm(x1, p.ff_norm, xn);
        matvec(p.ff1.weight, xn, hid);
        for (r, &b) in hid.iter_mut().zip(p.ff1.bias) {
            for v in r.iter_mut() {
                let z = *v + b;
                *v = z * crate::vmath::sigmoid(z);
            }
        }
        // ff_norm's output is used up: ff2's goes there.
        matvec(p.ff2.weight, hid, xn);
        for (co, ((xr, f), &b)) in x1.iter().zip(xn.iter()).zip(p.ff2.bias).enumerate() {
            // SAFETY: channel co, disparity di, pixels p0 .. p0 + lanes of this item's
            // image block (see volume_transformer_block_at).
            let dst = unsafe {
                std::slice::from_raw_parts_mut(it.out.get().add((co * d + di) * hw + it.p0), lanes)
            };
            for (l, o) in dst.iter_mut().enumerate() {
                *o = xr[l] + (f[l] + b);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{item_body, Item, Scratch, Shape, VolumeBlockParams};

    /// `item_body` compiled with the target features `$features`.
    macro_rules! level {
        ($name:ident, $features:literal) => {
            /// # Safety
            /// The CPU must have the features this copy is compiled with.
            #[target_feature(enable = $features)]
            pub(super) unsafe fn $name(
                sh: &Shape,
                p: &VolumeBlockParams<'_>,
                it: &Item<'_>,
                s: &mut Scratch,
            ) {
                item_body(sh, p, it, s)
            }
        };
    }
    level!(avx2, "avx2,fma");
    level!(avx512, "avx512f");
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: u32, scale: f32) -> Vec<f32> {
        let mut r = great_tensor::testing::Rng::new(u64::from(seed));
        (0..n).map(|_| r.uniform() * scale).collect()
    }

    fn ln64(x: &[f64], n: NormParams<'_>) -> Vec<f64> {
        let c = x.len() as f64;
        let m = x.iter().sum::<f64>() / c;
        let v = x.iter().map(|a| (a - m) * (a - m)).sum::<f64>() / c;
        let inv = 1.0 / (v + n.eps as f64).sqrt();
        x.iter()
            .zip(n.weight.iter().zip(n.bias))
            .map(|(a, (&w, &b))| (a - m) * inv * w as f64 + b as f64)
            .collect()
    }

    fn lin64(x: &[f64], l: LinearParams<'_>) -> Vec<f64> {
        l.weight
            .chunks_exact(x.len())
            .zip(l.bias)
            .map(|(r, &b)| r.iter().zip(x).map(|(&w, a)| w as f64 * a).sum::<f64>() + b as f64)
            .collect()
    }

    /// The block as the official code writes it (q per disparity, to_out after the
    /// weighting), in float64.
    fn reference(
        vol: &[f32],
        ctx: &[f32],
        n: usize,
        c: usize,
        d: usize,
        hw: usize,
        p: &VolumeBlockParams<'_>,
    ) -> Vec<f64> {
        let mut out = vec![0f64; vol.len()];
        for b in 0..n {
            for px in 0..hw {
                let cx: Vec<f64> = (0..c)
                    .map(|ci| ctx[(b * c + ci) * hw + px] as f64)
                    .collect();
                let kv = lin64(&ln64(&cx, p.norm_context), p.to_kv);
                let (k, v) = kv.split_at(c);
                let xs: Vec<Vec<f64>> = (0..d)
                    .map(|di| {
                        (0..c)
                            .map(|ci| vol[((b * c + ci) * d + di) * hw + px] as f64)
                            .collect()
                    })
                    .collect();
                let mut s: Vec<f64> = xs
                    .iter()
                    .map(|x| {
                        let q = lin64(&ln64(x, p.norm), p.to_q);
                        q.iter().zip(k).map(|(a, b)| a * b).sum::<f64>() * p.scale as f64
                    })
                    .collect();
                let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                s.iter_mut().for_each(|a| *a = (*a - m).exp());
                let sum: f64 = s.iter().sum();
                s.iter_mut().for_each(|a| *a /= sum);
                if let Some(eps) = p.sink_eps {
                    s.iter_mut().for_each(|a| *a += eps as f64);
                    let sum: f64 = s.iter().sum();
                    s.iter_mut().for_each(|a| *a /= sum);
                }
                for (di, x) in xs.iter().enumerate() {
                    let a: Vec<f64> = v.iter().map(|vv| s[di] * vv).collect();
                    let upd = lin64(&a, p.to_out);
                    let x1: Vec<f64> = x.iter().zip(&upd).map(|(a, u)| a + u).collect();
                    let h: Vec<f64> = lin64(&ln64(&x1, p.ff_norm), p.ff1)
                        .into_iter()
                        .map(|z| z / (1.0 + (-z).exp()))
                        .collect();
                    let f = lin64(&h, p.ff2);
                    for ci in 0..c {
                        out[((b * c + ci) * d + di) * hw + px] = x1[ci] + f[ci];
                    }
                }
            }
        }
        out
    }

    /// Against the float64 statement at shapes with partial pixel items and several
    /// images, sharp and flat softmaxes, at every level this CPU runs, all levels giving
    /// the same bits.
    #[test]
    fn matches_float64_statement_at_every_level() {
        for (case, &(n, c, d, h, w, score_scale)) in [
            (2, 8, 13, 5, 11, 4.0f32),
            (1, 16, 6, 3, 16, 0.5),
            (1, 4, 1, 1, 3, 1.0),
        ]
        .iter()
        .enumerate()
        {
            let seed = 100 * case as u32;
            let hw = h * w;
            let w_of = |k: usize, i: u32, s: f32| values(k, seed + i, s);
            let (nw, nb) = (w_of(c, 1, 0.5), w_of(c, 2, 0.2));
            let (cw, cb) = (w_of(c, 3, 0.5), w_of(c, 4, 0.2));
            let (fw, fb) = (w_of(c, 5, 0.5), w_of(c, 6, 0.2));
            let nw: Vec<f32> = nw.iter().map(|v| v + 1.0).collect();
            let cw: Vec<f32> = cw.iter().map(|v| v + 1.0).collect();
            let fw: Vec<f32> = fw.iter().map(|v| v + 1.0).collect();
            let lin = |cin: usize, cout: usize, i: u32, s: f32| {
                (
                    w_of(cin * cout, i, s / (cin as f32).sqrt()),
                    w_of(cout, i + 50, 0.1),
                )
            };
            let q = lin(c, c, 10, score_scale);
            let kv = lin(c, 2 * c, 11, score_scale);
            let o = lin(c, c, 12, 1.0);
            let f1 = lin(c, 2 * c, 13, 1.7);
            let f2 = lin(2 * c, c, 14, 1.7);
            let lp =
                |(w, b): &(Vec<f32>, Vec<f32>)| -> (Vec<f32>, Vec<f32>) { (w.clone(), b.clone()) };
            let (q, kv, o, f1, f2) = (lp(&q), lp(&kv), lp(&o), lp(&f1), lp(&f2));
            let p = VolumeBlockParams {
                norm: NormParams {
                    weight: &nw,
                    bias: &nb,
                    eps: 1e-6,
                },
                norm_context: NormParams {
                    weight: &cw,
                    bias: &cb,
                    eps: 1e-6,
                },
                to_q: LinearParams {
                    weight: &q.0,
                    bias: &q.1,
                },
                to_kv: LinearParams {
                    weight: &kv.0,
                    bias: &kv.1,
                },
                to_out: LinearParams {
                    weight: &o.0,
                    bias: &o.1,
                },
                scale: (c as f32).powf(-0.5),
                sink_eps: Some(1e-6),
                ff_norm: NormParams {
                    weight: &fw,
                    bias: &fb,
                    eps: 1e-5,
                },
                ff1: LinearParams {
                    weight: &f1.0,
                    bias: &f1.1,
                },
                ff2: LinearParams {
                    weight: &f2.0,
                    bias: &f2.1,
                },
            };
            let vol =
                Tensor::new(&[n, c, d, h, w], values(n * c * d * hw, seed + 20, 2.0)).unwrap();
            let ctx = Tensor::new(&[n, c, h, w], values(n * c * hw, seed + 21, 2.0)).unwrap();
            let want = reference(vol.data(), ctx.data(), n, c, d, hw, &p);
            let scale = want.iter().fold(0f64, |m, v| m.max(v.abs()));
            let mut first: Option<Tensor> = None;
            for isa in Isa::available() {
                let got = volume_transformer_block_at(isa, &vol, &ctx, &p).unwrap();
                assert_eq!(got.shape(), vol.shape());
                let worst = got
                    .data()
                    .iter()
                    .zip(&want)
                    .map(|(&g, &e)| (g as f64 - e).abs())
                    .fold(0f64, f64::max);
                // f32 rounding of sums over <= 2C = 32 terms and a softmax over D: measured
                // at most 4.5e-7 of the scale here; the bound is about 2x that. Leaving out
                // the sink's + 1e-6 errs by 1.3e-5 of it, a wrong term by O(1).
                assert!(
                    worst <= 1e-6 * scale,
                    "case {case} {isa:?}: max |d| {worst:.3e}, scale {scale:.3}"
                );
                match &first {
                    None => first = Some(got),
                    Some(f) => assert!(
                        f.data()
                            .iter()
                            .zip(got.data())
                            .all(|(a, b)| a.to_bits() == b.to_bits()),
                        "case {case}: {isa:?} differs in bits from the portable level"
                    ),
                }
            }
        }
    }

    #[test]
    fn mis_shaped_weights_are_refused() {
        let z = vec![0f32; 64];
        let n = NormParams {
            weight: &z[..4],
            bias: &z[..4],
            eps: 1e-6,
        };
        let l = |k: usize, o: usize| LinearParams {
            weight: &z[..k],
            bias: &z[..o],
        };
        let mut p = VolumeBlockParams {
            norm: n,
            norm_context: n,
            to_q: l(16, 4),
            to_kv: l(32, 8),
            to_out: l(16, 4),
            scale: 0.5,
            sink_eps: None,
            ff_norm: n,
            ff1: l(32, 8),
            ff2: l(32, 4),
        };
        let vol = Tensor::zeros(&[1, 4, 2, 2, 2]);
        let ctx = Tensor::zeros(&[1, 4, 2, 2]);
        assert!(volume_transformer_block(&vol, &ctx, &p).is_ok());
        p.to_kv = l(16, 8);
        let e = volume_transformer_block(&vol, &ctx, &p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("to_kv") && e.contains("[8, 4]"), "{e}");
        p.to_kv = l(32, 8);
        let bad_ctx = Tensor::zeros(&[1, 4, 2, 3]);
        assert!(volume_transformer_block(&vol, &bad_ctx, &p).is_err());
    }
}
