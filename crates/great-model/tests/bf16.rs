//! `--precision bf16` on every official end-to-end case (testdata/official/{e2e,baselines}:
//! the authors' 128x256 pair, synth-v1 seed 0) against the authors' float64 disparity.
//!
//! The bound is the acceptance rule of the reference README (mean <= 4 t_mean, p99 <= 4 t_p99,
//! max <= 8 t_max) with t = torch's own bf16 error on the same case instead of its f32 error
//! (tools/gen_bf16_stats.py: tools/great_ref under torch.autocast("cpu", bfloat16), written
//! to testdata/official/bf16_error_stats.json): the rule's reasoning, two computations of one
//! function at one precision, applied at bf16. (Our bf16 rounds only the operands of the
//! packed GEMMs and keeps sums, activations and maps in f32, autocast also stores the
//! convolutions' outputs in bf16; measured, ours is below torch's on the mean of every case,
//! docs/numerics.md.) It also checks that bf16 really ran (more error than f32's).
//!
//! Its own test binary: the weight precision is process-wide. Where the CPU has no
//! AVX512_BF16, the request must be refused with the message the CLI shows, and nothing
//! else runs.
mod common;

use great_model::{precision, Precision, Trace};
use great_tensor::testing::{load_golden, testdata};

const CASES: &[(&str, &str, usize)] = &[
    ("official/e2e", "great-igev", 4),
    ("official/e2e", "great-igev", 32),
    ("official/e2e", "great-raft", 4),
    ("official/e2e", "great-raft", 32),
    ("official/e2e", "great-selective", 4),
    ("official/e2e", "great-selective", 32),
    ("official/baselines", "raft-stereo", 4),
    ("official/baselines", "raft-stereo", 32),
    ("official/baselines", "raft-stereo-realtime", 7),
    ("official/baselines", "raft-stereo-rvc", 4),
    ("official/baselines", "igev-stereo", 32),
    ("official/baselines", "selective-igev", 32),
];

/// The weight precision is process-wide: the tests of this file take turns.
static PRECISION: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn bf16_within_torch_bf16_error_on_every_official_case() {
    let _turn = PRECISION.lock().unwrap_or_else(|e| e.into_inner());
    if !precision::bf16_available() {
        let err = precision::set_weight_precision(Precision::Bf16).unwrap_err();
        assert!(err.to_string().contains("AVX512_BF16"), "{err}");
        eprintln!("bf16 not available here ({err}): refusal checked, nothing else to run");
        return;
    }
    let stats = common::read_json(&testdata("official").join("bf16_error_stats.json"));
    for &(folder, model, iters) in CASES {
        let dir = testdata(folder);
        let file = model.replace('-', "_");
        let golden = load_golden(&dir.join(format!("{file}.safetensors")));
        let left = common::load_rgb(&dir.join("left.png"));
        let right = common::load_rgb(&dir.join("right.png"));
        let truth = &golden[&format!("disp_it{iters}_f64")];
        let run = |p: Precision| {
            precision::set_weight_precision(p).unwrap();
            let net = common::synth_model(model, 0, 192);
            net.infer(&left, &right, iters, &mut Trace::off())
                .unwrap()
                .disparity
        };
        let f32_out = run(Precision::F32);
        let bf16_out = run(Precision::Bf16);
        let case = format!("{file}_it{iters}");
        let ours = common::err_stats(bf16_out.data(), truth.data());
        let ours_f32 = common::err_stats(f32_out.data(), truth.data());
        let torch = common::torch_f32_error(&stats, &case);
        eprintln!(
            "{case}: bf16 mean {:.3e} p99 {:.3e} max {:.3e} | torch bf16 {:.3e} {:.3e} {:.3e} | ours f32 {:.3e} {:.3e} {:.3e}",
            ours.0, ours.1, ours.2, torch.0, torch.1, torch.2, ours_f32.0, ours_f32.1, ours_f32.2
        );
        assert!(
            ours.0 > ours_f32.0,
            "{case}: bf16 gave f32's error or less: did it run?"
        );
        assert!(
            ours.0 <= 4.0 * torch.0 && ours.1 <= 4.0 * torch.1 && ours.2 <= 8.0 * torch.2,
            "{case}: bf16 error outside the rule with torch's bf16 error as t"
        );
    }
    precision::set_weight_precision(Precision::F32).unwrap();
}

/// bf16 keeps the f32 path's bit-reproducibility at any thread count (each output of the
/// bf16 micro-kernel is one fixed sequence of operations whatever the split): every network
/// on a padded 27x61 pair (27x101 for the realtime one), 2 iterations, 1, 2 and 3 threads.
#[test]
fn bf16_is_bit_identical_for_1_2_3_threads() {
    let _turn = PRECISION.lock().unwrap_or_else(|e| e.into_inner());
    if !precision::bf16_available() {
        return; // refusal checked by the other test
    }
    precision::set_weight_precision(Precision::Bf16).unwrap();
    let dir = testdata("official/e2e");
    for model in great_model::ModelKind::names() {
        let w = if model == "raft-stereo-realtime" {
            101
        } else {
            61
        };
        let crop = |t: &great_tensor::Tensor| great_tensor::ops::crop2d(t, 0, 0, 27, w).unwrap();
        let left = crop(&common::load_rgb(&dir.join("left.png")));
        let right = crop(&common::load_rgb(&dir.join("right.png")));
        let net = common::synth_model(model, 0, 192);
        let bits = common::bits_at_1_2_3_threads(|| {
            vec![
                net.infer(&left, &right, 2, &mut Trace::off())
                    .unwrap()
                    .disparity,
            ]
        });
        assert!(
            bits[1] == bits[0] && bits[2] == bits[0],
            "{model}: bf16 differs across threads"
        );
    }
    precision::set_weight_precision(Precision::F32).unwrap();
}
