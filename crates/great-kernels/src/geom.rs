//! Shape checking and output-size arithmetic shared by the reference and the fast paths.
//!
//! Every public op validates its operands here first, so a bad shape from a user (or a
//! mis-wired model) becomes a `TensorError` before any index is computed, and both
//! implementations agree on what a valid call is.

use crate::{Conv2dParams, Conv3dParams, Result, Tensor, TensorError};

/// One convolution, 2-D ones included (as depth 1), in the sizes the loops need.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ConvGeom {
    pub n: usize,
    pub c: usize,
    pub o: usize,
    pub groups: usize,
    /// Input sizes (d, h, w).
    pub i: [usize; 3],
    /// Kernel sizes (kd, kh, kw).
    pub k: [usize; 3],
    pub stride: [usize; 3],
    pub pad: [usize; 3],
    pub dil: [usize; 3],
    /// Output sizes (d, h, w).
    pub out: [usize; 3],
}

impl ConvGeom {
    pub fn cg(&self) -> usize {
        self.c / self.groups
    }
    pub fn og(&self) -> usize {
        self.o / self.groups
    }
    pub fn out_plane(&self) -> usize {
        self.out[0] * self.out[1] * self.out[2]
    }
    pub fn ksize(&self) -> usize {
        self.k[0] * self.k[1] * self.k[2]
    }
}

fn invalid(op: &'static str, msg: String) -> TensorError {
    TensorError::Invalid { op, msg }
}

pub(crate) fn check_bias(op: &'static str, bias: Option<&[f32]>, o: usize) -> Result<()> {
    match bias {
        Some(b) if b.len() != o => Err(TensorError::ShapeMismatch {
            op,
            expected: format!("bias of length {o}"),
            found: vec![b.len()],
        }),
        _ => Ok(()),
    }
}

/// Output size of one axis of a forward convolution, or an error when the (dilated)
/// kernel does not fit the padded input.
fn conv_out(
    op: &'static str,
    axis: &str,
    i: usize,
    k: usize,
    s: usize,
    p: usize,
    d: usize,
) -> Result<usize> {
    if k == 0 || s == 0 || d == 0 {
        return Err(invalid(
            op,
            format!("{axis}: kernel {k}, stride {s} and dilation {d} must all be >= 1"),
        ));
    }
    let span = d * (k - 1) + 1;
    let padded = i + 2 * p;
    if span > padded {
        return Err(invalid(
            op,
            format!("{axis}: kernel extent {span} exceeds padded input {padded}"),
        ));
    }
    Ok((padded - span) / s + 1)
}

pub(crate) fn conv2d_geom(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&[f32]>,
    p: &Conv2dParams,
) -> Result<ConvGeom> {
    conv2d_geom_dims(x.shape(), w, bias, p)
}

/// [`conv2d_geom`] from the input's shape alone.
pub(crate) fn conv2d_geom_dims(
    x: &[usize],
    w: &Tensor,
    bias: Option<&[f32]>,
    p: &Conv2dParams,
) -> Result<ConvGeom> {
    const OP: &str = "conv2d";
    let (n, c, h, wd) = match *x {
        [n, c, h, wd] => (n, c, h, wd),
        _ => {
            return Err(TensorError::Rank {
                op: OP,
                expected: 4,
                found: x.to_vec(),
            })
        }
    };
    let (o, cgw, kh, kw) = w.dims4(OP)?;
    if c == 0 || o == 0 {
        return Err(invalid(
            OP,
            format!("zero channels (input {c}, output {o})"),
        ));
    }
    let g = p.groups;
    if g == 0 || c % g != 0 || o % g != 0 {
        return Err(invalid(
            OP,
            format!("groups {g} must divide input channels {c} and output channels {o}"),
        ));
    }
    if cgw != c / g {
        return Err(TensorError::ShapeMismatch {
            op: OP,
            expected: format!(
                "weight [{o}, {}, kh, kw] for {c} input channels in {g} groups",
                c / g
            ),
            found: w.shape().to_vec(),
        });
    }
    check_bias(OP, bias, o)?;
    let oh = conv_out(OP, "height", h, kh, p.stride.0, p.padding.0, p.dilation.0)?;
    let ow = conv_out(OP, "width", wd, kw, p.stride.1, p.padding.1, p.dilation.1)?;
    Ok(ConvGeom {
        n,
        c,
        o,
        groups: g,
        i: [1, h, wd],
        k: [1, kh, kw],
        stride: [1, p.stride.0, p.stride.1],
        pad: [0, p.padding.0, p.padding.1],
        dil: [1, p.dilation.0, p.dilation.1],
        out: [1, oh, ow],
    })
}

pub(crate) fn conv3d_geom(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&[f32]>,
    p: &Conv3dParams,
) -> Result<ConvGeom> {
    const OP: &str = "conv3d";
    let (n, c, d, h, wd) = x.dims5(OP)?;
    let (o, cw, kd, kh, kw) = w.dims5(OP)?;
    if c == 0 || o == 0 {
        return Err(invalid(
            OP,
            format!("zero channels (input {c}, output {o})"),
        ));
    }
    if cw != c {
        return Err(TensorError::ShapeMismatch {
            op: OP,
            expected: format!("weight [{o}, {c}, kd, kh, kw] for {c} input channels"),
            found: w.shape().to_vec(),
        });
    }
    check_bias(OP, bias, o)?;
    let od = conv_out(OP, "depth", d, kd, p.stride.0, p.padding.0, 1)?;
    let oh = conv_out(OP, "height", h, kh, p.stride.1, p.padding.1, 1)?;
    let ow = conv_out(OP, "width", wd, kw, p.stride.2, p.padding.2, 1)?;
    Ok(ConvGeom {
        n,
        c,
        o,
        groups: 1,
        i: [d, h, wd],
        k: [kd, kh, kw],
        stride: [p.stride.0, p.stride.1, p.stride.2],
        pad: [p.padding.0, p.padding.1, p.padding.2],
        dil: [1, 1, 1],
        out: [od, oh, ow],
    })
}

/// A transposed convolution; `out` is (i - 1) * s - 2p + k per axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct TransGeom {
    pub n: usize,
    pub c: usize,
    pub o: usize,
    pub i: [usize; 3],
    pub k: [usize; 3],
    pub stride: [usize; 3],
    pub pad: [usize; 3],
    pub out: [usize; 3],
}

fn trans_out(
    op: &'static str,
    axis: &str,
    i: usize,
    k: usize,
    s: usize,
    p: usize,
) -> Result<usize> {
    if k == 0 || s == 0 || i == 0 {
        return Err(invalid(
            op,
            format!("{axis}: input {i}, kernel {k} and stride {s} must all be >= 1"),
        ));
    }
    let full = (i - 1) * s + k;
    if 2 * p >= full {
        return Err(invalid(
            op,
            format!("{axis}: padding {p} leaves no output from full size {full}"),
        ));
    }
    Ok(full - 2 * p)
}

pub(crate) fn trans2d_geom(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&[f32]>,
    stride: (usize, usize),
    padding: (usize, usize),
) -> Result<TransGeom> {
    const OP: &str = "conv_transpose2d";
    let (n, c, h, wd) = x.dims4(OP)?;
    let (cw, o, kh, kw) = w.dims4(OP)?;
    if cw != c {
        return Err(TensorError::ShapeMismatch {
            op: OP,
            expected: format!("weight [{c}, O, kh, kw] for {c} input channels"),
            found: w.shape().to_vec(),
        });
    }
    check_bias(OP, bias, o)?;
    let oh = trans_out(OP, "height", h, kh, stride.0, padding.0)?;
    let ow = trans_out(OP, "width", wd, kw, stride.1, padding.1)?;
    Ok(TransGeom {
        n,
        c,
        o,
        i: [1, h, wd],
        k: [1, kh, kw],
        stride: [1, stride.0, stride.1],
        pad: [0, padding.0, padding.1],
        out: [1, oh, ow],
    })
}

pub(crate) fn trans3d_geom(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&[f32]>,
    stride: (usize, usize, usize),
    padding: (usize, usize, usize),
) -> Result<TransGeom> {
    const OP: &str = "conv_transpose3d";
    let (n, c, d, h, wd) = x.dims5(OP)?;
    let (cw, o, kd, kh, kw) = w.dims5(OP)?;
    if cw != c {
        return Err(TensorError::ShapeMismatch {
            op: OP,
            expected: format!("weight [{c}, O, kd, kh, kw] for {c} input channels"),
            found: w.shape().to_vec(),
        });
    }
    check_bias(OP, bias, o)?;
    let od = trans_out(OP, "depth", d, kd, stride.0, padding.0)?;
    let oh = trans_out(OP, "height", h, kh, stride.1, padding.1)?;
    let ow = trans_out(OP, "width", wd, kw, stride.2, padding.2)?;
    Ok(TransGeom {
        n,
        c,
        o,
        i: [d, h, wd],
        k: [kd, kh, kw],
        stride: [stride.0, stride.1, stride.2],
        pad: [padding.0, padding.1, padding.2],
        out: [od, oh, ow],
    })
}

/// `linear`: returns (rows, in, out) after checking x [..., in], w [out, in].
pub(crate) fn linear_geom(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&[f32]>,
) -> Result<(usize, usize, usize)> {
    const OP: &str = "linear";
    if x.rank() == 0 {
        return Err(TensorError::Rank {
            op: OP,
            expected: 1,
            found: x.shape().to_vec(),
        });
    }
    if w.rank() != 2 {
        return Err(TensorError::Rank {
            op: OP,
            expected: 2,
            found: w.shape().to_vec(),
        });
    }
    let (out, inp) = (w.shape()[0], w.shape()[1]);
    let last = x.shape()[x.rank() - 1];
    if last != inp {
        return Err(TensorError::ShapeMismatch {
            op: OP,
            expected: format!("input [..., {inp}] for weight {:?}", w.shape()),
            found: x.shape().to_vec(),
        });
    }
    check_bias(OP, bias, out)?;
    Ok((x.len() / inp.max(1), inp, out))
}

/// `matmul`: the batch, matrix sizes and per-side batch counts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct MatmulGeom {
    pub batch: usize,
    pub ba: usize,
    pub bb: usize,
    pub m: usize,
    pub k: usize,
    pub n: usize,
    /// Both inputs were rank 2, so the output is too.
    pub rank2: bool,
}

fn batch_dims(op: &'static str, t: &Tensor) -> Result<(usize, usize, usize)> {
    match t.shape()[..] {
        [r, c] => Ok((1, r, c)),
        [b, r, c] => Ok((b, r, c)),
        _ => Err(TensorError::Rank {
            op,
            expected: 3,
            found: t.shape().to_vec(),
        }),
    }
}

pub(crate) fn matmul_geom(a: &Tensor, b: &Tensor, trans_b: bool) -> Result<MatmulGeom> {
    const OP: &str = "matmul";
    let (ba, m, k) = batch_dims(OP, a)?;
    let (bb, r, c) = batch_dims(OP, b)?;
    let (kb, n) = if trans_b { (c, r) } else { (r, c) };
    if kb != k {
        return Err(TensorError::ShapeMismatch {
            op: OP,
            expected: format!(
                "b with inner size {k} (a is {:?}, trans_b = {trans_b})",
                a.shape()
            ),
            found: b.shape().to_vec(),
        });
    }
    if ba != bb && ba != 1 && bb != 1 {
        return Err(TensorError::ShapeMismatch {
            op: OP,
            expected: format!("b with batch {ba} or 1 (a is {:?})", a.shape()),
            found: b.shape().to_vec(),
        });
    }
    Ok(MatmulGeom {
        batch: ba.max(bb),
        ba,
        bb,
        m,
        k,
        n,
        rank2: a.rank() == 2 && b.rank() == 2,
    })
}

/// `attention`: (b, lq, lk, d, dv, mask batches).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct AttnGeom {
    pub b: usize,
    pub lq: usize,
    pub lk: usize,
    pub d: usize,
    pub dv: usize,
    pub masks: usize,
}

fn dims3(op: &'static str, t: &Tensor) -> Result<(usize, usize, usize)> {
    match t.shape()[..] {
        [a, b, c] => Ok((a, b, c)),
        _ => Err(TensorError::Rank {
            op,
            expected: 3,
            found: t.shape().to_vec(),
        }),
    }
}

pub(crate) fn attention_geom(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
) -> Result<AttnGeom> {
    const OP: &str = "attention";
    let (b, lq, d) = dims3(OP, q)?;
    let (bk, lk, dk) = dims3(OP, k)?;
    let (bv, lv, dv) = dims3(OP, v)?;
    if bk != b || dk != d {
        return Err(TensorError::ShapeMismatch {
            op: OP,
            expected: format!("k [{b}, Lk, {d}]"),
            found: k.shape().to_vec(),
        });
    }
    if bv != b || lv != lk {
        return Err(TensorError::ShapeMismatch {
            op: OP,
            expected: format!("v [{b}, {lk}, Dv]"),
            found: v.shape().to_vec(),
        });
    }
    if lk == 0 {
        return Err(invalid(
            OP,
            "no keys (Lk = 0): softmax over an empty axis".into(),
        ));
    }
    let masks = match mask {
        None => 0,
        Some(m) => {
            let (mm, mq, mk) = dims3(OP, m)?;
            if mm == 0 || b % mm != 0 || mq != lq || mk != lk {
                return Err(TensorError::ShapeMismatch {
                    op: OP,
                    expected: format!("mask [M, {lq}, {lk}] with M dividing {b}"),
                    found: m.shape().to_vec(),
                });
            }
            mm
        }
    };
    Ok(AttnGeom {
        b,
        lq,
        lk,
        d,
        dv,
        masks,
    })
}

/// `grid_sample_1d`: (n, c, w, k).
pub(crate) fn sample_geom(input: &Tensor, xs: &Tensor) -> Result<(usize, usize, usize, usize)> {
    const OP: &str = "grid_sample_1d";
    let (n, c, w) = dims3(OP, input)?;
    let (nx, k) = match xs.shape()[..] {
        [a, b] => (a, b),
        _ => {
            return Err(TensorError::Rank {
                op: OP,
                expected: 2,
                found: xs.shape().to_vec(),
            })
        }
    };
    if nx != n {
        return Err(TensorError::ShapeMismatch {
            op: OP,
            expected: format!("xs [{n}, K]"),
            found: xs.shape().to_vec(),
        });
    }
    Ok((n, c, w, k))
}
