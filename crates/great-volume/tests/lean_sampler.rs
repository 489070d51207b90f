//! The lean samplers (`new_lean`) against the stored pyramids (`new`): the same output
//! bits for the same inputs, at 1 and 2 threads, on shapes with several pixel blocks per
//! row (the lean lookup works in blocks of 32 pixels), partial last blocks, column ranges
//! clipped at both ends of the row, and disparities / coordinates far outside the row,
//! negative, fractional, exactly integer, infinite and NaN.

use great_tensor::{ops, Tensor};
use great_volume::{CombinedVolumeSampler, CorrPyramid};

/// splitmix64: fixed seeds, reproducible everywhere.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
    fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
    fn tensor(&mut self, shape: &[usize]) -> Tensor {
        let n = shape.iter().product();
        Tensor::new(shape, (0..n).map(|_| self.range(-1.0, 1.0)).collect()).unwrap()
    }
}

/// A per-pixel offset (disparity or flow) of every kind the lookups must survive: mostly
/// smooth in segments of 8..40 pixels with a base in `lo..hi` (as real disparities are, so
/// most blocks read narrow column ranges), with fractional, exactly integer, negative, far
/// out of range (+-4 W, 1e30), infinite and NaN values mixed in.
fn offsets(rng: &mut Rng, b: usize, h: usize, w: usize, lo: f32, hi: f32, nan: bool) -> Tensor {
    let mut v = Vec::with_capacity(b * h * w);
    for _ in 0..b * h {
        let (mut base, mut slope, mut left) = (0.0, 0.0, 0);
        for x in 0..w {
            if left == 0 {
                (base, slope, left) = (rng.range(lo, hi), rng.range(-0.3, 0.3), 8 + rng.below(33));
            }
            left -= 1;
            let smooth = base + slope * x as f32 + rng.range(-1.5, 1.5);
            v.push(match rng.below(100) {
                0..=64 => smooth,
                65..=79 => smooth.round(),
                80..=84 => rng.range(-1.5, 1.5) * w as f32,
                85..=89 => (rng.range(-1.5, 1.5) * w as f32).round(),
                90..=93 => rng.range(-4.0, 4.0) * w as f32,
                94 => 1e30 * rng.range(-1.0, 1.0),
                95 if nan => f32::INFINITY,
                96 if nan => f32::NEG_INFINITY,
                97..=99 if nan => f32::NAN,
                _ => smooth,
            });
        }
    }
    Tensor::new(&[b, 1, h, w], v).unwrap()
}

/// Same bits, or NaN at the same places (a NaN's payload is the hardware's).
fn assert_same(case: &str, stored: &Tensor, lean: &Tensor, tiny: bool) {
    assert_eq!(stored.shape(), lean.shape(), "{case}: shapes");
    let mut nans = 0;
    for (i, (a, b)) in stored.data().iter().zip(lean.data()).enumerate() {
        if a.is_nan() || b.is_nan() {
            assert!(
                a.is_nan() && b.is_nan(),
                "{case}: element {i}: stored {a}, lean {b}"
            );
            nans += 1;
        } else {
            assert_eq!(
                a.to_bits(),
                b.to_bits(),
                "{case}: element {i}: stored {a}, lean {b}"
            );
        }
    }
    // Most taps are finite and inside: a case whose outputs are mostly NaN or zero tests
    // little (the single-pixel shape is exempt: its taps are mostly outside by design).
    let nonzero = stored
        .data()
        .iter()
        .filter(|v| **v != 0.0 && !v.is_nan())
        .count();
    assert!(
        tiny || (nans < stored.len() / 4 && nonzero > stored.len() / 4),
        "{case}: degenerate: {nonzero} nonzero, {nans} NaN of {}",
        stored.len()
    );
}

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
}

/// (B, C, H, W, W2) feature shapes: W past one, two and three 32-pixel blocks, partial last
/// blocks, a single row, a single pixel, a right image narrower than the left, and C > 256
/// (two k-blocks of matrixmultiply's GEMM, accumulated).
const SHAPES: &[(usize, usize, usize, usize, usize)] = &[
    (1, 16, 1, 77, 77),
    (2, 8, 3, 33, 33),
    (1, 24, 2, 100, 100),
    (1, 12, 2, 70, 45),
    (1, 5, 2, 31, 31),
    (1, 4, 1, 1, 1),
    (1, 300, 1, 40, 40),
];

fn combined_case(
    seed: u64,
    shape: (usize, usize, usize, usize, usize),
    levels: usize,
    radius: usize,
    nan: bool,
) {
    let (b, c, h, w, w2) = shape;
    // D near W/2, so that most global taps fall inside the volume too.
    let (cg, d) = (3, (w / 2).max(5));
    let mut rng = Rng(seed);
    let left = rng.tensor(&[b, c, h, w]);
    let mut right = rng.tensor(&[b, c, h, w2]);
    let mut volume = rng.tensor(&[b, cg, d, h, w]);
    if nan {
        // A NaN feature poisons one correlation column of one row (taps that read it, also
        // with weight 0, give NaN), an infinity one global entry.
        let (y, x2, k) = (rng.below(h), rng.below(w2), rng.below(c));
        right.data_mut()[(k * h + y) * w2 + x2] = f32::NAN;
        let (y, x, g, dd) = (rng.below(h), rng.below(w), rng.below(cg), rng.below(d));
        volume.data_mut()[((g * d + dd) * h + y) * w + x] = f32::INFINITY;
    }
    let disp = offsets(&mut rng, b, h, w, 0.0, 0.5 * w as f32, nan);
    let case = format!("combined seed {seed} {shape:?} levels {levels} r {radius} nan {nan}");
    let stored = pool(1).install(|| {
        CombinedVolumeSampler::new(&left, &right, &volume, radius, levels)
            .unwrap()
            .lookup(&disp)
            .unwrap()
    });
    let lean = CombinedVolumeSampler::new_lean(left, right, volume, radius, levels).unwrap();
    assert!(lean.is_lean() && lean.pyramids().0.is_empty());
    for threads in [1, 2] {
        let out = pool(threads).install(|| lean.lookup(&disp).unwrap());
        assert_same(&format!("{case} threads {threads}"), &stored, &out, w < 8);
    }
    // Row bands of the lookup (a banded GRU level's): the stored lookup's rows.
    for (r0, r1) in [(0, h), (0, 1), (h - 1, h), (h / 2, h)] {
        if r0 >= r1 {
            continue;
        }
        let want = ops::narrow(&stored, 2, r0, r1 - r0).unwrap();
        let rows = pool(2).install(|| lean.lookup_rows(&disp, (r0, r1)).unwrap());
        assert_same(&format!("{case} rows {r0}..{r1}"), &want, &rows, true);
    }
    assert!(lean.lookup_rows(&disp, (0, h + 1)).is_err());
    assert!(lean.lookup_rows(&disp, (1, 1)).is_err());
}

fn corr_case(
    seed: u64,
    shape: (usize, usize, usize, usize, usize),
    levels: usize,
    radius: usize,
    nan: bool,
) {
    let (b, c, h, w, w2) = shape;
    let mut rng = Rng(seed);
    let left = rng.tensor(&[b, c, h, w]);
    let mut right = rng.tensor(&[b, c, h, w2]);
    if nan {
        let (y, x2, k) = (rng.below(h), rng.below(w2), rng.below(c));
        right.data_mut()[(k * h + y) * w2 + x2] = f32::NAN;
    }
    // coords_x = x + flow, flow = -disparity, mostly in the row, some beyond either end.
    let flow = offsets(&mut rng, b, h, w, -0.5 * w as f32, 0.0, nan);
    let coords = Tensor::from_fn(&[b, 1, h, w], |i| (i % w) as f32 + flow.data()[i]);
    let case = format!("corr seed {seed} {shape:?} levels {levels} r {radius} nan {nan}");
    let stored = pool(1).install(|| {
        CorrPyramid::new(&left, &right, levels, radius)
            .unwrap()
            .lookup(&coords)
            .unwrap()
    });
    let lean = CorrPyramid::new_lean(left, right, levels, radius).unwrap();
    assert!(lean.is_lean() && lean.levels().is_empty());
    for threads in [1, 2] {
        let out = pool(threads).install(|| lean.lookup(&coords).unwrap());
        assert_same(&format!("{case} threads {threads}"), &stored, &out, w < 8);
    }
}

#[test]
fn combined_lean_matches_stored_bit_for_bit() {
    let mut seed = 1;
    for &shape in SHAPES {
        for levels in 1..=4 {
            for radius in [4, 1] {
                combined_case(seed, shape, levels, radius, false);
                seed += 1;
            }
        }
    }
}

#[test]
fn combined_lean_matches_stored_with_nan_and_infinity() {
    let mut seed = 1000;
    for &shape in SHAPES {
        for levels in 1..=4 {
            combined_case(seed, shape, levels, 4, true);
            seed += 1;
        }
    }
}

#[test]
fn corr_lean_matches_stored_bit_for_bit() {
    let mut seed = 2000;
    for &shape in SHAPES {
        for levels in 1..=4 {
            for radius in [4, 1] {
                corr_case(seed, shape, levels, radius, false);
                seed += 1;
            }
        }
    }
}

#[test]
fn corr_lean_matches_stored_with_nan_and_infinity() {
    let mut seed = 3000;
    for &shape in SHAPES {
        for levels in 1..=4 {
            corr_case(seed, shape, levels, 4, true);
            seed += 1;
        }
    }
}

/// A NaN correlation column read only with weight 0 (integer positions, the tap's right
/// neighbour): stored gives NaN there, so the lean block must compute that column too.
#[test]
fn lean_reads_the_weight_zero_neighbour() {
    let (b, c, h, w) = (1, 8, 1, 64);
    let mut rng = Rng(77);
    let left = rng.tensor(&[b, c, h, w]);
    let mut right = rng.tensor(&[b, c, h, w]);
    // Column 40 of the right features is NaN; with disparity 0 and radius 1, pixel 35's
    // taps sit exactly on 34, 35, 36 (reading 35, 36, 37 as right neighbours with weight
    // 0): only the taps of pixels 39..=41 reach column 40 at level 0.
    right.data_mut()[3 * w + 40] = f32::NAN;
    let coords = Tensor::from_fn(&[b, 1, h, w], |i| (i % w) as f32);
    let stored = CorrPyramid::new(&left, &right, 1, 1)
        .unwrap()
        .lookup(&coords)
        .unwrap();
    let lean = CorrPyramid::new_lean(left, right, 1, 1)
        .unwrap()
        .lookup(&coords)
        .unwrap();
    let nan_at: Vec<usize> = (0..3 * w).filter(|&i| stored.data()[i].is_nan()).collect();
    // Taps t = 0, 1, 2 of pixel x at x - 1 + t; the tap at 39 reads 40 with weight 0.
    assert_eq!(
        nan_at,
        vec![40, 41, w + 39, w + 40, 2 * w + 38, 2 * w + 39],
        "stored"
    );
    for i in 0..3 * w {
        let (a, l) = (stored.data()[i], lean.data()[i]);
        assert!(
            a.to_bits() == l.to_bits() || (a.is_nan() && l.is_nan()),
            "element {i}"
        );
    }
}

#[test]
fn lean_constructors_refuse_bad_shapes() {
    let f = |s: &[usize]| Tensor::zeros(s);
    let vol = f(&[1, 2, 4, 3, 5]);
    assert!(
        CombinedVolumeSampler::new_lean(f(&[1, 4, 3, 6]), f(&[1, 4, 3, 5]), vol.clone(), 4, 2)
            .is_err()
    );
    assert!(
        CombinedVolumeSampler::new_lean(f(&[1, 4, 3, 5]), f(&[1, 5, 3, 5]), vol.clone(), 4, 2)
            .is_err()
    );
    assert!(
        CombinedVolumeSampler::new_lean(f(&[1, 4, 3, 5]), f(&[1, 4, 3, 5]), vol.clone(), 4, 0)
            .is_err()
    );
    assert!(CombinedVolumeSampler::new_lean(
        f(&[1, 4, 3, 5]),
        f(&[1, 4, 3, 5]),
        vol.clone(),
        4,
        17
    )
    .is_err());
    let s = CombinedVolumeSampler::new_lean(f(&[1, 4, 3, 5]), f(&[1, 4, 3, 5]), vol, 4, 2).unwrap();
    assert!(s.lookup(&f(&[1, 1, 3, 4])).is_err());
    assert!(CorrPyramid::new_lean(f(&[1, 4, 3, 5]), f(&[1, 4, 2, 5]), 4, 4).is_err());
    assert!(CorrPyramid::new_lean(f(&[1, 4, 3, 5]), f(&[1, 4, 3, 5]), 0, 4).is_err());
    assert!(CorrPyramid::new_lean(f(&[1, 4, 3, 5]), f(&[1, 4, 3, 5]), 17, 4).is_err());
    let p = CorrPyramid::new_lean(f(&[1, 4, 3, 5]), f(&[1, 4, 3, 5]), 4, 4).unwrap();
    assert!(p.lookup(&f(&[1, 1, 3, 6])).is_err());
    assert_eq!(p.stored_bytes(), 2 * 4 * 3 * 5 * 4);
}

/// A level narrower than one column (W2 or D below 2^level) has rows of width 0: the
/// stored lookup used to panic there (great_kernels' sampler split its input rows with
/// `chunks_exact(0)`); both now give zeros for its channels, as a zero-padded sample of an
/// empty row is.
#[test]
fn a_level_of_width_zero_samples_zeros() {
    let mut rng = Rng(5);
    let (left, right) = (rng.tensor(&[1, 6, 2, 3]), rng.tensor(&[1, 6, 2, 3]));
    let coords = Tensor::from_fn(&[1, 1, 2, 3], |i| (i % 3) as f32 - 0.25);
    let stored = CorrPyramid::new(&left, &right, 3, 1)
        .unwrap()
        .lookup(&coords)
        .unwrap();
    let lean = CorrPyramid::new_lean(left.clone(), right.clone(), 3, 1).unwrap();
    let lean = lean.lookup(&coords).unwrap();
    // Channels [level 2: 6..9) of [1, 9, 2, 3]: width 3 >> 2 = 0.
    assert!(
        stored.data()[6 * 6..].iter().all(|v| v.to_bits() == 0),
        "{:?}",
        stored.data()
    );
    assert_eq!(stored.data(), lean.data());

    let volume = rng.tensor(&[1, 2, 3, 2, 3]);
    let disp = Tensor::from_fn(&[1, 1, 2, 3], |i| 0.5 * i as f32);
    let stored = CombinedVolumeSampler::new(&left, &right, &volume, 1, 3).unwrap();
    let stored = stored.lookup(&disp).unwrap();
    let lean = CombinedVolumeSampler::new_lean(left, right, volume, 1, 3).unwrap();
    let lean = lean.lookup(&disp).unwrap();
    // Level 2 (channels 18..27 of (2 + 1) * 3 per level): D and W2 are 3 >> 2 = 0 wide.
    assert!(
        stored.data()[18 * 6..].iter().all(|v| v.to_bits() == 0),
        "{:?}",
        stored.data()
    );
    assert_eq!(stored.data(), lean.data());
}
