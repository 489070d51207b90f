//! Depth maps and coloured point clouds from disparity.

use crate::{Calibration, DepthError};
use great_tensor::Tensor;

fn map_dims(what: &'static str, t: &Tensor) -> Result<(usize, usize), DepthError> {
    match *t.shape() {
        [h, w] => Ok((h, w)),
        ref s => Err(DepthError::Shape {
            what,
            expected: vec![0, 0],
            found: s.to_vec(),
        }),
    }
}

/// Metric depth `[H, W]` (metres) of a disparity map `[H, W]`: `fx * B / (d + doffs)`, and
/// +inf where `d + doffs <= 0` or `d` is not finite (no finite depth: the invalid marker of
/// the float formats, as Middlebury marks unknown values).
pub fn depth_map(disp: &Tensor, calib: &Calibration) -> Result<Tensor, DepthError> {
    map_dims("disparity", disp)?;
    Ok(disp.map(|d| calib.depth(d).map_or(f32::INFINITY, |z| z as f32)))
}

/// One point of a cloud: position in the left camera's frame (metres; x right, y down,
/// z forward) and colour.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub rgb: [u8; 3],
}

/// Back-projects every pixel with a valid depth no farther than `max_depth` (metres):
/// `z = fx B / (d + doffs)`, `x = (u - cx) z / fx`, `y = (v - cy) z / fy` with (u, v) the
/// pixel's column and row. `left` is the `[1, 3, H, W]` 0..255 image the disparity belongs
/// to; points are in row-major pixel order.
pub fn point_cloud(
    disp: &Tensor,
    left: &Tensor,
    calib: &Calibration,
    max_depth: Option<f64>,
) -> Result<Vec<Point>, DepthError> {
    let (h, w) = map_dims("disparity", disp)?;
    if left.shape() != [1, 3, h, w] {
        return Err(DepthError::Shape {
            what: "left image for the point colours",
            expected: vec![1, 3, h, w],
            found: left.shape().to_vec(),
        });
    }
    let (d, img) = (disp.data(), left.data());
    let plane = h * w;
    let mut pts = Vec::new();
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            let Some(z) = calib.depth(d[i]) else {
                continue;
            };
            if max_depth.is_some_and(|m| z > m) {
                continue;
            }
            let x = (u as f64 - calib.cx) * z / calib.fx;
            let y = (v as f64 - calib.cy) * z / calib.fy;
            let c = |k: usize| img[k * plane + i].round().clamp(0.0, 255.0) as u8;
            pts.push(Point {
                x: x as f32,
                y: y as f32,
                z: z as f32,
                rgb: [c(0), c(1), c(2)],
            });
        }
    }
    Ok(pts)
}

/// A binary little-endian PLY (format 1.0) of the points: per vertex float x, y, z and uchar
/// red, green, blue, 15 bytes.
pub fn encode_ply(points: &[Point]) -> Vec<u8> {
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment great-infer: left camera frame, metres, x right, y down, z forward\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        points.len()
    );
    let mut out = Vec::with_capacity(header.len() + 15 * points.len());
    out.extend_from_slice(header.as_bytes());
    for p in points {
        for v in [p.x, p.y, p.z] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&p.rgb);
    }
    out
}
