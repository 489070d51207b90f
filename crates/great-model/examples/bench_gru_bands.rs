//! IGEV-Stereo's GRU update step (`BasicMultiUpdateBlock`; with `selective` first,
//! Selective-IGEV's `BasicSelectiveMultiUpdateBlock`; synth weights, random inputs) on
//! whole maps and in row bands of the finest level (`MemoryPlan::gru_bands`), at the
//! Middlebury-F 1/4-resolution size by default: wall and CPU time per step (the least of the repetitions), the band rows
//! each part is computed on (the halo recompute), and the peak bytes held while it runs
//! beyond what was held before (the step's transient).
//!
//!     cargo run --release -p great-model --example bench_gru_bands -- [selective] [H W [REPS [ROWS..]]]
//!
//! GRU_KEEP_BUFFERS=1 keeps the kernels' buffers from step to step as the CLI's GRU loop
//! does (by default each step starts without them, so that its transient counts them).
//!
//! H x W is the 1/4-resolution map (default 504 x 744, Middlebury-F padded to 2016 x 2976);
//! ROWS the band rows to try (default 256 192 128).

use great_model::update::{BasicMultiUpdateBlock, BasicSelectiveMultiUpdateBlock, Lookup};
use great_model::{Banding, MemoryPlan, Trace};
use great_tensor::Tensor;
use great_weights::synth::parse_key_list;
use great_weights::Weights;
use std::time::Instant;

// The CLI's allocator: huge pages for the large blocks (fresh 4 KiB pages would cost every
// step their faults), and the count of the bytes held.
#[global_allocator]
static ALLOC: great_host::HugePageHint = great_host::HugePageHint;

/// This process's user + system CPU seconds (/proc/self/stat, clock ticks of 10 ms).
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // Fields 14 and 15 of the line (utime, stime) are 11 and 12 after the ')'.
    (ticks(11) + ticks(12)) / 100.0
}

/// The bytes held now, with the peak reset to them: the second of two
/// [`great_host::stage_peak_heap`] calls (the first resets the peak to now).
fn held_now() -> usize {
    great_host::stage_peak_heap();
    great_host::stage_peak_heap().unwrap_or(0) as usize
}

fn noise(shape: &[usize], seed: u32, scale: f32) -> Tensor {
    Tensor::from_fn(shape, |i| {
        let x = (i as u32)
            .wrapping_mul(2_654_435_761)
            .wrapping_add(seed.wrapping_mul(97_531))
            .rotate_left(13)
            .wrapping_mul(40_503);
        ((x >> 8) as f32 / (1u32 << 23) as f32 - 1.0) * scale
    })
}

fn main() {
    let selective = std::env::args().nth(1).as_deref() == Some("selective");
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let (h, w) = (*args.first().unwrap_or(&504), *args.get(1).unwrap_or(&744));
    let reps = *args.get(2).unwrap_or(&3);
    let rows: Vec<usize> = if args.len() > 3 {
        args[3..].to_vec()
    } else {
        vec![256, 192, 128]
    };
    let key_list = if selective {
        great_model::SELECTIVE_KEYS
    } else {
        great_model::IGEV_KEYS
    };
    let keys: Vec<(String, Vec<usize>)> = parse_key_list(key_list)
        .unwrap()
        .into_iter()
        .map(|(k, s, _)| (k, s))
        .collect();
    // No freed buffers kept between steps: each step's transient is its own.
    great_tensor::limit_spare_buffers(Some(0));
    let weights = Weights::synth(&keys, 0);
    let vb = weights.pp("update_block");
    let size = |l: usize| (h.div_ceil(1 << l), w.div_ceil(1 << l));
    let net0: Vec<Tensor> = (0..3)
        .map(|l| noise(&[1, 128, size(l).0, size(l).1], l as u32, 1.0))
        .collect();
    let inp: Vec<Vec<Tensor>> = (0..3)
        .map(|l| {
            (0..3)
                .map(|k| noise(&[1, 128, size(l).0, size(l).1], 10 + 3 * l as u32 + k, 0.5))
                .collect()
        })
        .collect();
    let cv = Lookup::Whole(noise(&[1, 162, h, w], 30, 1.0));
    let disp = noise(&[1, 1, h, w], 31, 4.0);
    // The block's step and its finest level's bands, either network.
    type Step<'a> = Box<dyn Fn(&mut [Tensor; 3], &mut Trace) -> Tensor + 'a>;
    let (step, fine_bands): (Step<'_>, Box<dyn Fn(Banding) -> Vec<_>>) = if selective {
        let block = BasicSelectiveMultiUpdateBlock::load(&vb, 128, 162).unwrap();
        let attn: Vec<Tensor> = (0..3)
            .map(|l| noise(&[1, 1, size(l).0, size(l).1], 40 + l as u32, 0.5).map(|v| v + 0.5))
            .collect();
        let ctx_maps = |small_per_use| {
            let maps: [Tensor; 3] = inp
                .iter()
                .map(|i| i[0].clone())
                .collect::<Vec<_>>()
                .try_into()
                .unwrap();
            block.contexts(maps, small_per_use).unwrap()
        };
        let (held, per_use) = (ctx_maps(false), ctx_maps(true));
        let block = std::rc::Rc::new(block);
        let b2 = block.clone();
        (
            Box::new(move |net: &mut [Tensor; 3], trace: &mut Trace| {
                let banded = trace.plan().gru_bands != Banding::Whole;
                let ctx = if banded { &per_use } else { &held };
                block
                    .forward(net, ctx, &attn, &cv, &disp, trace, "")
                    .unwrap()
            }),
            Box::new(move |banding| b2.fine_bands(h, banding)),
        )
    } else {
        let block = std::rc::Rc::new(BasicMultiUpdateBlock::load(&vb, 128, 162).unwrap());
        let b2 = block.clone();
        (
            Box::new(move |net: &mut [Tensor; 3], trace: &mut Trace| {
                block.forward(net, &inp, &cv, &disp, trace, "").unwrap()
            }),
            Box::new(move |banding| b2.fine_bands(h, banding)),
        )
    };
    println!(
        "{} GRU step at 1/4 resolution {h} x {w}, {} threads, {reps} reps",
        if selective {
            "Selective-IGEV"
        } else {
            "IGEV-Stereo"
        },
        rayon::current_num_threads()
    );
    // GRU_SKIP_WHOLE=1: the bands alone (for a profile; no bit check then).
    let mut configs = match std::env::var("GRU_SKIP_WHOLE").as_deref() {
        Ok("1") => vec![],
        _ => vec![Banding::Whole],
    };
    configs.extend(rows.iter().map(|&r| Banding::Rows(r)));
    let mut reference: Option<Vec<u32>> = None;
    for banding in configs {
        let bands = fine_bands(banding);
        let sum = |f: fn(&great_model::update::FineBand) -> (usize, usize)| {
            bands.iter().map(|b| f(b).1 - f(b).0).sum::<usize>() as f64 / h as f64
        };
        let label = match banding {
            Banding::Whole => "whole".to_string(),
            Banding::Rows(r) => format!("rows {r} ({} bands)", bands.len()),
        };
        let mut trace = Trace::off().with_plan(MemoryPlan {
            gru_bands: banding,
            ..MemoryPlan::lean()
        });
        // As the CLI runs it: whole maps reuse the loop's buffers (GruLoopMemory), the lean
        // plan returns freed blocks to the kernel; GRU_BAND_REUSE_MIB tries a band pool.
        if banding != Banding::Whole {
            great_host::return_freed_blocks();
        }
        let _reuse = (banding == Banding::Whole).then(great_tensor::BufferReuse::start);
        let band_mib: usize = std::env::var("GRU_BAND_REUSE_MIB")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(0);
        let _band = (banding != Banding::Whole && band_mib > 0)
            .then(|| great_tensor::BandReuse::start(band_mib << 20));
        let (mut wall, mut cpu) = (Vec::new(), Vec::new());
        let mut peak = 0;
        for _ in 0..reps {
            let mut net: [Tensor; 3] = net0.clone().try_into().unwrap();
            // GRU_KEEP_BUFFERS=1: the kernels' buffers kept from step to step, as the
            // CLI's GRU loop keeps them (for times; the transient then leaves them out).
            if std::env::var("GRU_KEEP_BUFFERS").as_deref() != Ok("1") {
                great_kernels::release_thread_buffers();
            }
            let held = held_now();
            let (t, c) = (Instant::now(), cpu_seconds());
            let delta = step(&mut net, &mut trace);
            wall.push(t.elapsed().as_secs_f64());
            cpu.push(cpu_seconds() - c);
            let step_peak = great_host::stage_peak_heap().unwrap_or(0) as usize;
            peak = peak.max(step_peak.saturating_sub(held));
            let bits: Vec<u32> = delta
                .data()
                .iter()
                .chain(net[0].data())
                .map(|v| v.to_bits())
                .collect();
            match &reference {
                None => reference = Some(bits),
                Some(r) => assert!(*r == bits, "{label}: not the whole step's bits"),
            }
        }
        // The least of the reps: the machine's other load only ever adds.
        let least = |v: &mut Vec<f64>| v.iter().copied().fold(f64::INFINITY, f64::min);
        let rows_note = if bands.is_empty() {
            String::new()
        } else {
            format!(
                "; rows computed / map rows: motion {:.3}, GRU {:.3}, head {:.3}",
                sum(|b| b.motion),
                sum(|b| b.gru),
                sum(|b| b.head)
            )
        };
        println!(
            "{label:>20}: wall {:.3} s, cpu {:.2} s (least of the reps), transient {:.0} MiB{rows_note}",
            least(&mut wall),
            least(&mut cpu),
            peak as f64 / (1 << 20) as f64
        );
        // An inner band's rows, to read the halos off.
        if let Some(b) = bands.get(1) {
            println!("{:>20}  second band: {b:?}", "");
        }
    }
}
