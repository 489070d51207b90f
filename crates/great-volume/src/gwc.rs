use great_tensor::{Result, Tensor, TensorError};
use rayon::prelude::*;

/// `build_gwc_volume` (IGEV-Stereo's group-wise correlation volume): for each of `groups`
/// groups of C / groups channels, the channel mean of left * right shifted right by d,
/// zero for the columns x < d:
/// `vol[b, g, d, y, x] = mean_{c in g} left[b, c, y, x] * right[b, c, y, x - d]`.
///
/// Each `[H, W]` slice of the output is one work item, summed over its channels in order
/// and divided by the group size (the official `.mean(dim=2)`), so the bits do not depend
/// on the thread count.
///
/// # Shapes
/// left, right `[B, C, H, W]` -> `[B, groups, D, H, W]`
pub fn build_gwc_volume(left: &Tensor, right: &Tensor, d: usize, groups: usize) -> Result<Tensor> {
    let (n, c, h, w) = left.dims4("build_gwc_volume")?;
    right.expect_shape("build_gwc_volume", &[n, c, h, w])?;
    if groups == 0 || c % groups != 0 {
        return Err(TensorError::ShapeMismatch {
            op: "build_gwc_volume",
            expected: format!("channels divisible by {groups} groups"),
            found: left.shape().to_vec(),
        });
    }
    let per = c / groups;
    let hw = h * w;
    let mut out = Tensor::zeros(&[n, groups, d, h, w]);
    if out.is_empty() {
        return Ok(out);
    }
    let (l, r) = (left.data(), right.data());
    out.data_mut()
        .par_chunks_mut(hw)
        .enumerate()
        .for_each(|(item, slice)| {
            let di = item % d;
            let g = (item / d) % groups;
            let b = item / (d * groups);
            if di >= w {
                return; // every column is left of the shift: all zero
            }
            let cols = w - di;
            for y in 0..h {
                let acc = &mut slice[y * w + di..(y + 1) * w];
                for ch in g * per..(g + 1) * per {
                    let row = ((b * c + ch) * h + y) * w;
                    let lr = &l[row + di..row + w];
                    let rr = &r[row..row + cols];
                    for ((a, &lv), &rv) in acc.iter_mut().zip(lr).zip(rr) {
                        *a += lv * rv;
                    }
                }
                let k = per as f32;
                acc.iter_mut().for_each(|a| *a /= k);
            }
        });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition, in float64 per element, against the kernel (same products, same
    /// channel order: only the final rounding of the mean differs).
    #[test]
    fn matches_the_definition() {
        let (n, c, h, w, d, g) = (2, 12, 3, 7, 9, 4);
        let l = Tensor::from_fn(&[n, c, h, w], |i| ((i * 37 % 101) as f32 - 50.0) / 17.0);
        let r = Tensor::from_fn(&[n, c, h, w], |i| ((i * 53 % 97) as f32 - 48.0) / 13.0);
        let v = build_gwc_volume(&l, &r, d, g).unwrap();
        assert_eq!(v.shape(), &[n, g, d, h, w]);
        let per = c / g;
        for b in 0..n {
            for gi in 0..g {
                for di in 0..d {
                    for y in 0..h {
                        for x in 0..w {
                            let mut want = 0f64;
                            if x >= di {
                                for ch in gi * per..(gi + 1) * per {
                                    let at = |t: &Tensor, xx: usize| {
                                        t.data()[((b * c + ch) * h + y) * w + xx] as f64
                                    };
                                    want += at(&l, x) * at(&r, x - di);
                                }
                                want /= per as f64;
                            }
                            let got = v.data()[(((b * g + gi) * d + di) * h + y) * w + x] as f64;
                            assert!(
                                (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                                "{got} vs {want}"
                            );
                            if x < di {
                                assert_eq!(got, 0.0);
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn bad_group_count_is_an_error() {
        let t = Tensor::zeros(&[1, 10, 2, 2]);
        assert!(build_gwc_volume(&t, &t, 3, 4).is_err());
        assert!(build_gwc_volume(&t, &t, 3, 0).is_err());
        assert!(build_gwc_volume(&t, &Tensor::zeros(&[1, 10, 2, 3]), 3, 5).is_err());
    }
}
