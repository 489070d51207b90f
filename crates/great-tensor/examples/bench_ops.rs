//! Memory-bound ops on the networks' real shapes (384x1248 pair), time per call, best of
//! `--reps N` (default 7), so that a change to one op's loops can be measured alone:
//! InstanceNorm on RAFT-Stereo's feature maps (layer1 to layer3), alone and followed by a
//! ReLU as a second pass or fused into the norm's; pool2x (avg_pool2d 3x3 stride 2) on
//! the GRU hidden states at 1/4 and 1/8 resolution.
use great_tensor::{ops, Tensor};

fn best_of(reps: usize, mut f: impl FnMut()) -> f64 {
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t = std::time::Instant::now();
        f();
        best = best.min(t.elapsed().as_secs_f64());
    }
    best
}

fn filled(shape: &[usize]) -> Tensor {
    Tensor::from_fn(shape, |i| ((i * 2654435761) % 1000) as f32 * 1e-3 - 0.3)
}

fn main() {
    let reps = std::env::args()
        .skip_while(|a| a != "--reps")
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or(7);
    for shape in [
        [2usize, 64, 384, 1248],
        [2, 96, 192, 624],
        [2, 128, 96, 312],
    ] {
        let n: usize = shape.iter().product();
        let mut x = filled(&shape);
        let t = best_of(reps, || ops::instance_norm_(&mut x, 1e-5).unwrap());
        println!(
            "instance_norm_ {shape:?}: {:.3} ms, {:.2} ns/element",
            t * 1e3,
            t * 1e9 / n as f64
        );
        // The encoders' relu(norm(y)): two passes against the fused one.
        let t2 = best_of(reps, || {
            ops::instance_norm_(&mut x, 1e-5).unwrap();
            ops::relu_(&mut x);
        });
        let t1 = best_of(reps, || {
            ops::instance_norm_map_(&mut x, 1e-5, ops::relu_f).unwrap()
        });
        println!(
            "  then relu_: {:.3} ms; instance_norm_map_ relu_f: {:.3} ms",
            t2 * 1e3,
            t1 * 1e3
        );
    }
    // As in the GRU loop, outputs reuse the buffers freed by the previous call.
    let _reuse = great_tensor::BufferReuse::start();
    for shape in [[1usize, 128, 96, 312], [1, 128, 48, 156]] {
        let x = filled(&shape);
        let pool = ops::Pool2d::square(3, 2, 1);
        let n = shape.iter().product::<usize>() / 4;
        let t = best_of(reps, || {
            std::hint::black_box(ops::avg_pool2d(&x, pool).unwrap());
        });
        println!(
            "avg_pool2d 3x3 s2 {shape:?}: {:.3} ms, {:.2} ns/output",
            t * 1e3,
            t * 1e9 / n as f64
        );
    }
}
