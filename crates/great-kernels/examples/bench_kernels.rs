//! Kernel baseline at the real GREAT-IGEV shapes for a 384x1248 input (not a test).
//!
//! `cargo run --release -p great-kernels --example bench_kernels [--quick]`
//!
//! Prints one row per kernel: name, shape, best time and GFLOP/s, in the same format as
//! tools/bench_kernels_torch.py so the two tables line up. The big square sgemm row is the
//! machine's measured f32 peak through matrixmultiply. `--quick` shrinks every spatial
//! size 4x for a smoke run. `--prepared` stops after the prepared GRU layers and the
//! packed GEMMs; `--only NAME --reps N` runs only the prepared layers whose name holds
//! NAME, N times each (the best is printed): on a noisy VM, many runs of one layer are
//! what tells two builds apart.

use great_kernels::{self as k, Conv2dParams, Conv3dParams, Tensor};
use great_tensor::Tensor as T;
use std::time::Instant;

// The CLI's allocator: the large blocks on huge pages, so that the layers' buffers are
// mapped as in a network run (a Winograd block writes its transformed input to 64
// streams far apart, where 4 KiB pages add TLB misses the CLI does not have).
#[global_allocator]
static ALLOC: great_host::HugePageHint = great_host::HugePageHint;

fn rand(shape: &[usize], seed: u64) -> Tensor {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    T::from_fn(shape, |_| {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        ((s >> 40) as f32 / (1u64 << 23) as f32) - 1.0
    })
}

/// `--only NAME` and `--reps N` from the command line (`reps` when not given).
fn only_filter(reps: usize) -> (Option<String>, usize) {
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1).cloned())
    };
    let reps = value("--reps").and_then(|r| r.parse().ok()).unwrap_or(reps);
    (value("--only"), reps)
}

/// Best wall time of `reps` runs (after one warm-up run when `warm`).
fn time(reps: usize, warm: bool, mut f: impl FnMut()) -> f64 {
    if warm {
        f();
    }
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

/// The f32 FMA peak of our own GEMM microkernel (the packed kernel the Winograd convs and
/// the GRU run on, at the level this CPU dispatches): every thread multiplies an A of 128
/// x 256 by B panels of 256 x 240 (about what a Winograd block's GEMM is, all of it in
/// L2) into its own C, many times over. What the kernel can reach on this machine, the
/// denominator of every "fraction of peak" in docs/performance.md.
fn packed_peak(precision: k::Precision) {
    use rayon::prelude::*;
    let (m, kd, n) = (128, 256, 240);
    let isa = k::Isa::current();
    let a = rand(&[m, kd], 21);
    let packed = k::PackedMatrix::new_in(isa, precision, a.data(), m, kd);
    if precision == k::Precision::Bf16 && !packed.is_bf16() {
        return; // no AVX512_BF16 here
    }
    let nr = packed.panel_width().unwrap_or(n);
    let b = rand(&[n.div_ceil(nr) * kd * nr], 22);
    let threads = rayon::current_num_threads();
    let reps = 400;
    let t = time(3, true, || {
        (0..threads).into_par_iter().for_each(|_| {
            let mut c = vec![0f32; m * n];
            for _ in 0..reps {
                // SAFETY: B holds ceil(n / NR) panels of kd x NR (or kd x n at the portable
                // level), C m x n at stride n, distinct from both.
                unsafe { packed.gemm_panels(n, b.data().as_ptr(), c.as_mut_ptr(), n) };
            }
            std::hint::black_box(&c);
        })
    });
    // bf16: the B panels' conversion per call is in the time, as in the network.
    row(
        if packed.is_bf16() {
            "packed_peak_bf16"
        } else {
            "packed_peak"
        },
        &format!("{threads} x {reps} x {m}x{kd}x{n} ({isa:?})"),
        t,
        2.0 * (threads * reps * m * kd * n) as f64,
    );
}

/// A Winograd block's 36 GEMMs as the block runs them: 36 distinct packed kernels (O x C)
/// on 36 distinct transformed inputs (C x n in panels), each thread its own inputs: the
/// kernels stream from L3 as in the network, unlike [`packed_gemm_case`]'s one hot pair.
fn packed_block_case(o: usize, c: usize, n: usize) {
    packed_block_tiles(6, o, c, n);
}

/// [`packed_block_case`] for input tiles of side `t` (t * t GEMMs, tiles of (t - 2)^2
/// outputs): t = 8 is what F(6x6, 3x3) would run. The last column is the GEMMs' time per
/// output of the layer (ns per output pixel and thread), the measure to compare tiles by.
fn packed_block_tiles(t: usize, o: usize, c: usize, n: usize) {
    use rayon::prelude::*;
    let isa = k::Isa::current();
    let kk = t * t;
    let us: Vec<k::PackedMatrix> = (0..kk)
        .map(|i| k::PackedMatrix::new(isa, rand(&[o, c], 40 + i as u64).data(), o, c))
        .collect();
    let Some(nr) = us[0].panel_width() else {
        return;
    };
    let ks = c * n.div_ceil(nr) * nr;
    let threads = rayon::current_num_threads();
    let mut bufs: Vec<(Tensor, Vec<f32>)> = (0..threads)
        .map(|t| (rand(&[kk * ks], 90 + t as u64), vec![0f32; kk * o * n]))
        .collect();
    let t = time(3, true, || {
        bufs.par_iter_mut().for_each(|(v, m)| {
            for (i, u) in us.iter().enumerate() {
                // SAFETY: v holds 36 inputs of ceil(n / NR) panels of C x NR, m 36 outputs
                // of O x n; distinct buffers.
                unsafe {
                    u.gemm_panels(
                        n,
                        v.data().as_ptr().add(i * ks),
                        m.as_mut_ptr().add(i * o * n),
                        n,
                    )
                }
            }
        })
    });
    let per_output = t * 1e9 / (threads * n * (kk.isqrt() - 2).pow(2)) as f64;
    println!(
        "{:<28} {:<36} {:>10.1} {:>10.1} {per_output:>8.2} ns/px",
        format!("packed_block_{kk}"),
        format!("{threads} x {kk} x {o}x{c}x{n} ({isa:?})"),
        t * 1e3,
        2.0 * (threads * kk * o * c * n) as f64 / t / 1e9,
    );
}

fn row(name: &str, shape: &str, secs: f64, flops: f64) {
    println!(
        "{name:<28} {shape:<36} {:>10.1} {:>10.1}",
        secs * 1e3,
        flops / secs / 1e9
    );
}

#[allow(clippy::too_many_arguments)]
fn conv2d_case(
    name: &str,
    c: usize,
    o: usize,
    h: usize,
    w: usize,
    kk: usize,
    s: usize,
    reps: usize,
) {
    let x = rand(&[1, c, h, w], 1);
    let wt = rand(&[o, c, kk, kk], 2);
    let b = vec![0.1f32; o];
    let p = Conv2dParams::new(s, kk / 2);
    let (oh, ow) = (
        (h + 2 * (kk / 2) - kk) / s + 1,
        (w + 2 * (kk / 2) - kk) / s + 1,
    );
    let flops = 2.0 * (o * c * kk * kk * oh * ow) as f64;
    let t = time(reps, true, || {
        std::hint::black_box(k::conv2d(&x, &wt, Some(&b), &p).unwrap());
    });
    row(
        name,
        &format!("{c}->{o} {kk}x{kk} s{s} @ {h}x{w}"),
        t,
        flops,
    );
}

/// A layer prepared once (its Winograd kernels transformed and packed at load, as the
/// model's GRU layers are), timed per forward call, at the level `GREAT_KERNELS_ISA` leaves.
fn prepared_case(
    name: &str,
    c: usize,
    o: usize,
    h: usize,
    w: usize,
    tile: k::WinogradTile,
    reps: usize,
) {
    let (only, reps) = only_filter(reps);
    if only.is_some_and(|o| !name.contains(&o)) {
        return;
    }
    let x = rand(&[1, c, h, w], 1);
    let wt = rand(&[o, c, 3, 3], 2);
    let conv = k::PreparedConv2d::with_winograd_tile(
        wt,
        Some(vec![0.1f32; o]),
        Conv2dParams::new(1, 1),
        tile,
    )
    .unwrap();
    let flops = 2.0 * (o * c * 9 * h * w) as f64;
    let t = time(reps, true, || {
        std::hint::black_box(conv.forward(&x).unwrap());
    });
    row(
        name,
        &format!("{c}->{o} 3x3 @ {h}x{w} {}", k::Isa::current().name()),
        t,
        flops,
    );
}

/// A prepared 1x1 layer (GREAT-Selective's small ConvGRU: packed weights above the
/// portable level, matrixmultiply at it).
fn prepared_pointwise_case(name: &str, c: usize, o: usize, h: usize, w: usize) {
    let (only, reps) = only_filter(3);
    if only.is_some_and(|o| !name.contains(&o)) {
        return;
    }
    let x = rand(&[1, c, h, w], 1);
    let wt = rand(&[o, c, 1, 1], 2);
    let conv = k::PreparedConv2d::new(wt, Some(vec![0.1f32; o]), Conv2dParams::new(1, 0)).unwrap();
    let t = time(reps, true, || {
        std::hint::black_box(conv.forward(&x).unwrap());
    });
    row(
        name,
        &format!("{c}->{o} 1x1 @ {h}x{w} {}", k::Isa::current().name()),
        t,
        2.0 * (o * c * h * w) as f64,
    );
}

#[allow(clippy::too_many_arguments)]
fn conv3d_case(
    name: &str,
    c: usize,
    o: usize,
    d: usize,
    h: usize,
    w: usize,
    s: usize,
    reps: usize,
    warm: bool,
) {
    let x = rand(&[1, c, d, h, w], 3);
    let wt = rand(&[o, c, 3, 3, 3], 4);
    let p = Conv3dParams::new(s, 1);
    let out = |n: usize| (n + 2 - 3) / s + 1;
    let flops = 2.0 * (o * c * 27) as f64 * (out(d) * out(h) * out(w)) as f64;
    let t = time(reps, warm, || {
        std::hint::black_box(k::conv3d(&x, &wt, None, &p).unwrap());
    });
    row(
        name,
        &format!("{c}->{o} 3x3x3 s{s} @ {d}x{h}x{w}"),
        t,
        flops,
    );
}

/// One thread's pre-packed GEMM at the shape of one Winograd work block of the GRU
/// (O x C weights times C x 112 tiles), B in panels: the micro-kernel's own speed.
fn packed_gemm_case(m: usize, kd: usize, n: usize) {
    let isa = k::Isa::current();
    let a = rand(&[m, kd], 7);
    let packed = k::PackedMatrix::new(isa, a.data(), m, kd);
    let pn = packed.panel_width().unwrap_or(n);
    let b = rand(&[n.div_ceil(pn) * pn * kd], 8);
    let mut c = vec![0f32; m * n];
    let reps = 200;
    let t = time(3, true, || {
        for _ in 0..reps {
            // SAFETY: b holds ceil(n / pn) panels of kd x pn, c is m x n.
            unsafe { packed.gemm_panels(n, b.data().as_ptr(), c.as_mut_ptr(), n) };
        }
        std::hint::black_box(&c);
    });
    row(
        "packed_gemm_1thread",
        &format!("{m}x{kd}x{n} {}", isa.name()),
        t / reps as f64,
        2.0 * (m * kd * n) as f64,
    );
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let q = if quick { 4 } else { 1 };
    let (h4, w4) = (96 / q, 312 / q);
    println!(
        "great-kernels, {} rayon threads ({})",
        rayon::current_num_threads(),
        if quick {
            "quick: sizes / 4"
        } else {
            "GREAT-IGEV at 384x1248"
        }
    );
    println!(
        "{:<28} {:<36} {:>10} {:>10}",
        "name", "shape", "best ms", "GFLOP/s"
    );

    for (tile, tname) in [(k::WinogradTile::F2, "f2"), (k::WinogradTile::F4, "f4")] {
        prepared_case(
            &format!("prep_{tname}_3x3_384_128_gru"),
            384,
            128,
            h4,
            w4,
            tile,
            3,
        );
        prepared_case(
            &format!("prep_{tname}_3x3_256_128_gru"),
            256,
            128,
            h4,
            w4,
            tile,
            3,
        );
    }
    // A GRU's zr pass is about 384 -> 384 (z and r, and q's part from x, share the
    // transformed input).
    prepared_case(
        "prep_f4_3x3_384_384_zr",
        384,
        384,
        h4,
        w4,
        k::WinogradTile::F4,
        3,
    );
    prepared_case(
        "prep_f4_3x3_384_256_zr",
        384,
        256,
        h4,
        w4,
        k::WinogradTile::F4,
        3,
    );
    // The coarser GRU levels' passes (1/8: 384 -> 384 zr with q's share, 384 -> 128 q;
    // 1/16: 256 -> 384, 256 -> 128) and the disparity head's 128 -> 256 at 1/4: small
    // maps, where a block's fixed costs and the threads' balance weigh more.
    for (name, c, o, hh, ww) in [
        ("prep_f4_3x3_384_384_zr8", 384, 384, h4 / 2, w4 / 2),
        ("prep_f4_3x3_384_128_q8", 384, 128, h4 / 2, w4 / 2),
        ("prep_f4_3x3_256_384_zr16", 256, 384, h4 / 4, w4 / 4),
        ("prep_f4_3x3_256_128_q16", 256, 128, h4 / 4, w4 / 4),
        ("prep_f4_3x3_128_256_head", 128, 256, h4, w4),
    ] {
        prepared_case(name, c, o, hh, ww, k::WinogradTile::F4, 3);
    }
    // The same layers on F(6x6, 3x3) (the IGEV family's update block and the RAFT family's
    // ConvGRUs at AVX-512).
    for (name, c, o, hh, ww) in [
        ("prep_f6_3x3_384_384_zr", 384, 384, h4, w4),
        ("prep_f6_3x3_384_256_zr", 384, 256, h4, w4),
        ("prep_f6_3x3_384_128_gru", 384, 128, h4, w4),
        ("prep_f6_3x3_256_128_gru", 256, 128, h4, w4),
        ("prep_f6_3x3_128_256_head", 128, 256, h4, w4),
        ("prep_f6_3x3_384_384_zr8", 384, 384, h4 / 2, w4 / 2),
        ("prep_f6_3x3_384_128_q8", 384, 128, h4 / 2, w4 / 2),
        ("prep_f6_3x3_256_384_zr16", 256, 384, h4 / 4, w4 / 4),
        ("prep_f6_3x3_256_128_q16", 256, 128, h4 / 4, w4 / 4),
        ("prep_f6_3x3_384_16_xin", 384, 16, h4, w4),
        ("prep_f6_3x3_16_128_xout", 16, 128, h4, w4),
    ] {
        prepared_case(name, c, o, hh, ww, k::WinogradTile::F6, 3);
    }
    // Transform-bound shapes: the input transform of a GRU layer (few outputs), its
    // output transform (few inputs).
    prepared_case(
        "prep_f4_3x3_384_16_xin",
        384,
        16,
        h4,
        w4,
        k::WinogradTile::F4,
        3,
    );
    for c in [16, 32, 64, 128] {
        prepared_case(
            &format!("prep_f4_3x3_{c}_16_xin"),
            c,
            16,
            h4,
            w4,
            k::WinogradTile::F4,
            3,
        );
    }
    prepared_case(
        "prep_f4_3x3_16_128_xout",
        16,
        128,
        h4,
        w4,
        k::WinogradTile::F4,
        3,
    );
    // The encoders' layer1 / layer2 (64 channels at 1/2 resolution, 96 at 1/4) on F(4x4).
    prepared_case(
        "prep_f4_3x3_64_64_enc",
        64,
        64,
        2 * h4,
        2 * w4,
        k::WinogradTile::F4,
        3,
    );
    prepared_case(
        "prep_f2_3x3_128_128_cnet",
        128,
        128,
        h4,
        w4,
        k::WinogradTile::F2,
        3,
    );
    prepared_pointwise_case("prep_1x1_512_256_gru", 512, 256, h4, w4);
    prepared_pointwise_case("prep_1x1_162_64_motion", 162, 64, h4, w4);
    if only_filter(0).0.is_some() {
        return;
    }
    packed_gemm_case(128, 384, 112);
    packed_gemm_case(256, 384, 112);
    packed_block_case(256, 384, 78);
    packed_block_case(256, 384, 234);
    // F(4x4) at AVX-512 (blocks of 112 tiles) against what F(6x6) would run on the same
    // 1/4-resolution rows (two rows of 52 tiles), per output (docs/performance.md, issue
    // 28, fifth round).
    for &(o, c) in &[(384, 384), (128, 384)] {
        packed_block_tiles(6, o, c, 112);
        packed_block_tiles(8, o, c, 104);
    }
    // `--prepared`: only the prepared (load-time packed) GRU layers above.
    if std::env::args().any(|a| a == "--prepared") {
        return;
    }

    let n = 2048 / q;
    let a = rand(&[n, n], 5);
    let b = rand(&[n, n], 6);
    let mut c = T::zeros(&[n, n]);
    let t = time(3, true, || {
        k::gemm(n, n, n, 1.0, a.data(), b.data(), false, 0.0, c.data_mut());
    });
    row(
        "sgemm_peak",
        &format!("{n}x{n}x{n}"),
        t,
        2.0 * (n * n * n) as f64,
    );

    packed_peak(k::Precision::F32);
    packed_peak(k::Precision::Bf16);

    conv2d_case("conv2d_3x3_128_gru", 128, 128, h4, w4, 3, 1, 3);
    conv2d_case("conv2d_3x3_256_1_head", 256, 1, h4, w4, 3, 1, 5);
    conv2d_case("conv2d_3x3_384_128_gru", 384, 128, h4, w4, 3, 1, 2);
    conv2d_case("conv2d_7x7_3_64_stem", 3, 64, 384 / q, 1248 / q, 7, 1, 2);
    conv3d_case("conv3d_3x3x3_8_8", 8, 8, 48 / q, h4, w4, 1, 2, true);
    conv3d_case("conv3d_3x3x3_8_16_s2", 8, 16, 48 / q, h4, w4, 2, 2, true);
    conv3d_case("conv3d_3x3x3_96_48", 96, 48, 48 / q, h4, w4, 1, 1, false);

    let x = rand(&[1, 16, 24 / q, 48 / q, 156 / q], 7);
    let wt = rand(&[16, 8, 4, 4, 4], 8);
    let flops = 2.0 * (16 * 8 * 64) as f64 * x.len() as f64 / 16.0;
    let t = time(2, true, || {
        std::hint::black_box(k::conv_transpose3d(&x, &wt, None, (2, 2, 2), (1, 1, 1)).unwrap());
    });
    row(
        "deconv3d_k4s2_16_8",
        &format!("16->8 k4 s2 @ {}x{}x{}", 24 / q, 48 / q, 156 / q),
        t,
        flops,
    );

    // IGEV's geometry lookup at level 0 (8 channels of 48 disparities, 9 consecutive taps
    // a pixel) and the 1-channel correlation beside it, at every level the CPU has.
    for &(c, wi) in &[(8usize, 48 / q), (1, w4)] {
        let p = h4 * w4;
        let input = rand(&[p, c, wi], 31);
        let xs = T::from_fn(&[p, 9], |i| {
            (i % 9) as f32 - 4.0 + ((i / 9 * 7919) % 1000) as f32 / 1000.0 * wi as f32
        });
        let mut out = T::zeros(&[1, c * 9, h4, w4]);
        for isa in k::Isa::available() {
            let t = time(5, true, || {
                k::grid_sample_1d_to_nchw_at(isa, &input, &xs, &mut out, 0).unwrap();
            });
            println!(
                "{:<28} {:<36} {:>10.2} {:>10}",
                "lookup_geometry",
                format!("{p} px x {c} x 9 taps, w {wi} {}", isa.name()),
                t * 1e3,
                "-"
            );
        }
    }

    // Matching attention: one row of W = 312 pixels per image row, 2 images x 96 rows.
    let (bq, l, dd) = (192 / q, w4, 128);
    let qq = rand(&[bq, l, dd], 9);
    let kk = rand(&[bq, l, dd], 10);
    let vv = rand(&[bq, l, dd], 11);
    let flops = 4.0 * (bq * l * l * dd) as f64;
    let t = time(3, true, || {
        std::hint::black_box(k::attention(&qq, &kk, &vv, 0.088, None, Some(1e-6)).unwrap());
    });
    row(
        "attention_row_sink",
        &format!("{bq}x{l}x{l} d{dd}"),
        t,
        flops,
    );
}
