//! Time and memory of the stored and the lean samplers at the real 1/4-resolution shapes:
//! `new` + one lookup, then more lookups (a GRU iteration's each), peak resident memory.
//!
//! `cargo run --release -p great-volume --example lean_sampler_sizes -- igev|raft
//! kitti|middlebury stored|lean` (one process per run, so the peaks do not mix):
//! igev = GREAT-IGEV's CombinedVolumeSampler (C 96, Cg 8, D 48, 2 levels, radius 4),
//! raft = RAFT-Stereo's CorrPyramid (C 256, 4 levels, radius 4); kitti = a 384x1248 input
//! (96 x 312 at 1/4), middlebury = Middlebury-F (504 x 744 at 1/4).

use great_tensor::Tensor;
use great_volume::{CombinedVolumeSampler, CorrPyramid};
use std::time::Instant;

fn features(shape: &[usize], seed: u32) -> Tensor {
    let mut k = seed;
    Tensor::from_fn(shape, |_| {
        k = k.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        (k >> 8) as f32 / (1u32 << 24) as f32 - 0.5
    })
}

/// A smooth disparity field in 0..48 (1/4-resolution pixels), as a GRU iterate.
fn disparity(h: usize, w: usize) -> Tensor {
    Tensor::from_fn(&[1, 1, h, w], |i| {
        let (y, x) = ((i / w) as f32, (i % w) as f32);
        (24.0 + 18.0 * (x / 40.0).sin() * (y / 55.0).cos()).clamp(0.0, 47.5)
    })
}

fn peak_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// CPU seconds of this process so far (user + system, all threads; 10 ms ticks): a
/// measure that a busy neighbour on the machine disturbs less than wall time.
fn cpu_s() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the ")" closing the command name: state is field 3, utime 14, stime 15.
    let rest = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<f64> = rest
        .split_whitespace()
        .filter_map(|v| v.parse().ok())
        .collect();
    // rest starts at field 3 (state, not numeric, dropped by the parse filter): utime and
    // stime are fields 14 and 15, i.e. indices 10 and 11 of the numeric fields from 4 on.
    f.get(10)
        .zip(f.get(11))
        .map_or(f64::NAN, |(u, s)| (u + s) / 100.0)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (net, size, mode, repeat) = match &args[..] {
        [n, s, m] => (n, s, m, 1),
        [n, s, m, r] => (n, s, m, r.parse::<usize>()?.max(1)),
        _ => {
            return Err(
                "usage: igev|raft kitti|middlebury stored|lean [lookups after the first]".into(),
            )
        }
    };
    let (h, w) = match size.as_str() {
        "kitti" => (96, 312),
        "middlebury" => (504, 744),
        _ => return Err(format!("size {size}").into()),
    };
    let lean = match mode.as_str() {
        "stored" => false,
        "lean" => true,
        _ => return Err(format!("mode {mode}").into()),
    };
    let disp = disparity(h, w);
    let (build, first, cpu_first, second, cpu, bytes) = match net.as_str() {
        "igev" => {
            let (c, cg, d) = (96, 8, 48);
            let left = features(&[1, c, h, w], 1);
            let right = features(&[1, c, h, w], 2);
            let volume = features(&[1, cg, d, h, w], 3);
            let (t, cpu0) = (Instant::now(), cpu_s());
            let s = if lean {
                CombinedVolumeSampler::new_lean(left, right, volume, 4, 2)?
            } else {
                let s = CombinedVolumeSampler::new(&left, &right, &volume, 4, 2)?;
                drop((left, right, volume));
                s
            };
            let build = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let out = s.lookup(&disp)?;
            let first = t.elapsed().as_secs_f64();
            let cpu_first = cpu_s() - cpu0;
            drop(out);
            let (t, c0) = (Instant::now(), cpu_s());
            for _ in 0..repeat {
                std::hint::black_box(s.lookup(&disp)?);
            }
            let cpu = (cpu_s() - c0) / repeat as f64;
            let second = t.elapsed().as_secs_f64() / repeat as f64;
            (build, first, cpu_first, second, cpu, s.stored_bytes())
        }
        "raft" => {
            let c = 256;
            let left = features(&[1, c, h, w], 1);
            let right = features(&[1, c, h, w], 2);
            let coords = Tensor::from_fn(&[1, 1, h, w], |i| (i % w) as f32 - disp.data()[i]);
            let (t, cpu0) = (Instant::now(), cpu_s());
            let p = if lean {
                CorrPyramid::new_lean(left, right, 4, 4)?
            } else {
                let p = CorrPyramid::new(&left, &right, 4, 4)?;
                drop((left, right));
                p
            };
            let build = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let out = p.lookup(&coords)?;
            let first = t.elapsed().as_secs_f64();
            let cpu_first = cpu_s() - cpu0;
            drop(out);
            let (t, c0) = (Instant::now(), cpu_s());
            for _ in 0..repeat {
                std::hint::black_box(p.lookup(&coords)?);
            }
            let cpu = (cpu_s() - c0) / repeat as f64;
            let second = t.elapsed().as_secs_f64() / repeat as f64;
            (build, first, cpu_first, second, cpu, p.stored_bytes())
        }
        _ => return Err(format!("net {net}").into()),
    };
    println!(
        "{net} {size} {mode}: new {build:.3} s, new + lookup {:.3} s ({cpu_first:.2} CPU s), next lookup {second:.3} s ({cpu:.3} CPU s; mean of {repeat}), \
         stores {:.1} MiB, peak resident {:.0} MiB, {} threads",
        build + first,
        bytes as f64 / (1 << 20) as f64,
        peak_mib(),
        rayon::current_num_threads()
    );
    Ok(())
}
