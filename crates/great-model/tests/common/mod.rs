//! Shared helpers of the model tests: images, synth weights, the acceptance rule.
#![allow(dead_code)]

use great_model::{
    load_synth, GreatIgev, IgevConfig, LoadOptions, ModelKind, RunConfig, StereoModel, IGEV_KEYS,
};
use great_tensor::Tensor;
use great_weights::{synth::parse_key_list, Weights};
use std::path::Path;

/// An 8-bit RGB PNG as `[1, 3, H, W]` with values 0..255.
pub fn load_rgb(path: &Path) -> Tensor {
    let img = image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut data = vec![0f32; 3 * h * w];
    for (x, y, p) in img.enumerate_pixels() {
        for c in 0..3 {
            data[(c * h + y as usize) * w + x as usize] = p[c] as f32;
        }
    }
    Tensor::new(&[1, 3, h, w], data).unwrap()
}

pub fn igev_keys() -> Vec<(String, Vec<usize>)> {
    parse_key_list(IGEV_KEYS)
        .unwrap()
        .into_iter()
        .map(|(k, s, _)| (k, s))
        .collect()
}

pub fn synth_igev(seed: u64) -> GreatIgev {
    synth_igev_max_disp(seed, 192)
}

pub fn synth_igev_max_disp(seed: u64, max_disp: usize) -> GreatIgev {
    let w = Weights::synth(&igev_keys(), seed).with_policy(great_model::keys::EXCITIVE_POLICY);
    let cfg = IgevConfig {
        max_disp,
        ..IgevConfig::default()
    };
    GreatIgev::load(&w, cfg).expect("model builds from synth weights")
}

/// `model` (a registry name) with synth-v1 weights of `seed`, through the registry.
pub fn synth_model(model: &str, seed: u64, max_disp: usize) -> Box<dyn StereoModel> {
    let kind = ModelKind::from_name(model).unwrap_or_else(|| panic!("{model}: not registered"));
    let opts = LoadOptions {
        model: Some(kind),
        config: RunConfig { max_disp },
        strict: true,
    };
    load_synth(seed, &opts)
        .unwrap_or_else(|e| panic!("{model}: {e}"))
        .model
}

/// mean, p99, max of |a - b|.
pub fn err_stats(a: &[f32], b: &[f32]) -> (f64, f64, f64) {
    let mut d: Vec<f64> = a
        .iter()
        .zip(b)
        .map(|(x, y)| {
            if x.is_finite() {
                (*x as f64 - *y as f64).abs()
            } else {
                f64::INFINITY
            }
        })
        .collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    d.sort_by(|x, y| x.partial_cmp(y).unwrap());
    let p99 = d[((d.len() as f64 * 0.99).ceil() as usize).saturating_sub(1)];
    (mean, p99, *d.last().unwrap())
}

/// The acceptance rule of the reference README: with t = torch-f32's error against the
/// float64 truth, ours must satisfy mean <= max(4 t_mean, 2e-5), p99 <= max(4 t_p99, 1e-4),
/// max <= max(8 t_max, 1e-3).
pub fn accept(name: &str, ours: (f64, f64, f64), torch: (f64, f64, f64)) {
    let lim = (
        (4.0 * torch.0).max(2e-5),
        (4.0 * torch.1).max(1e-4),
        (8.0 * torch.2).max(1e-3),
    );
    eprintln!(
        "{name}: ours mean {:.3e} p99 {:.3e} max {:.3e} | limits {:.3e} {:.3e} {:.3e} | torch f32 {:.3e} {:.3e} {:.3e}",
        ours.0, ours.1, ours.2, lim.0, lim.1, lim.2, torch.0, torch.1, torch.2
    );
    assert!(
        ours.0 <= lim.0 && ours.1 <= lim.1 && ours.2 <= lim.2,
        "{name}: outside the acceptance rule"
    );
}

/// torch-f32's (mean, p99, max) disparity error against float64 for `case` in an
/// error_stats.json written by the reference tools.
pub fn torch_f32_error(stats: &serde_json::Value, case: &str) -> (f64, f64, f64) {
    let c = &stats[case];
    let f = |k: &str| {
        c[k].as_f64()
            .unwrap_or_else(|| panic!("{case}.{k} missing in error_stats.json"))
    };
    (f("disp_meanabs"), f("disp_p99abs"), f("disp_maxabs"))
}

pub fn torch_init_error(stats: &serde_json::Value, case: &str) -> f64 {
    stats[case]["init_maxabs"]
        .as_f64()
        .unwrap_or_else(|| panic!("{case}.init_maxabs missing"))
}

pub fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(
        &std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
    )
    .unwrap()
}

/// `f`'s output bits in rayon pools of 1, 2 and 3 threads.
pub fn bits_at_1_2_3_threads(
    f: impl Fn() -> Vec<great_tensor::Tensor> + Sync,
) -> Vec<Vec<Vec<u32>>> {
    [1, 2, 3]
        .iter()
        .map(|&n| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .unwrap();
            pool.install(&f)
                .iter()
                .map(|t| t.data().iter().map(|v| v.to_bits()).collect())
                .collect()
        })
        .collect()
}
