//! Everything a pair's run can produce besides the disparity: the left-right check (the
//! right view through the same network, mirrored), previews, metric depth, point clouds,
//! confidence and mask images, and the benchmark time files. Each product is encoded in
//! memory; the caller commits them all together.

use crate::{Engine, InputPair, Pixels};
use anyhow::{bail, Context, Result};
use great_data::TimeFile;
use great_depth::Calibration;
use great_io::ColorMap;
use great_tensor::Tensor;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The flags shared by single runs and batches.
#[derive(clap::Args, Clone, Debug)]
pub struct ViewArgs {
    /// Camera calibration for --depth / --ply: Middlebury calib.txt, KITTI
    /// calib_cam_to_cam.txt, or one line `fx cx cy baseline` (metres). In a --dataset batch,
    /// `auto` takes each pair's own file (Middlebury / ETH3D scene calib.txt, KITTI
    /// calib_cam_to_cam/NNNNNN.txt).
    #[arg(long, value_name = "FILE")]
    pub calib: Option<String>,
    /// Points farther than this (metres) are left out of point clouds.
    #[arg(long, default_value_t = 100.0, value_name = "METRES")]
    pub max_depth: f64,
    /// Also infer the right view (mirrored pair, same network: about twice the time) and
    /// mark pixels whose left and right disparities differ by more than THRESHOLD px
    /// (default 1) as invalid.
    #[arg(long, value_name = "THRESHOLD", num_args = 0..=1, default_missing_value = "1")]
    pub lr_check: Option<f32>,
    /// Colour map of the previews: turbo, jet, magma, gray or cubehelix.
    #[arg(long, default_value = "turbo", value_parser = great_io::ColorMap::NAMES)]
    pub color: String,
    /// Fixed disparity range of the preview, LO:HI px (default: the values present).
    #[arg(long, value_name = "LO:HI", allow_hyphen_values = true)]
    pub range: Option<String>,
    /// Fixed depth range of the depth preview, LO:HI metres (default: the values present).
    #[arg(long, value_name = "LO:HI", allow_hyphen_values = true)]
    pub depth_range: Option<String>,
}

/// The products of one pair and where each goes.
#[derive(Debug, Clone, Default)]
pub struct Outputs {
    pub disparity: PathBuf,
    pub preview: Option<PathBuf>,
    pub depth: Option<PathBuf>,
    pub depth_preview: Option<PathBuf>,
    pub ply: Option<PathBuf>,
    pub confidence: Option<PathBuf>,
    pub lr_mask: Option<PathBuf>,
    pub time: Option<TimeFile>,
}

impl Outputs {
    /// Every path with the flag that asked for it.
    pub fn all(&self) -> Vec<(&'static str, &Path)> {
        let mut v = vec![("-o", self.disparity.as_path())];
        let opt = [
            ("--preview", &self.preview),
            ("--depth", &self.depth),
            ("--depth-preview", &self.depth_preview),
            ("--ply", &self.ply),
            ("--confidence", &self.confidence),
            ("--lr-mask", &self.lr_mask),
        ];
        for (flag, p) in opt {
            if let Some(p) = p {
                v.push((flag, p.as_path()));
            }
        }
        if let Some(t) = &self.time {
            v.push(("time file", t.path()));
        }
        v
    }

    pub fn needs_calibration(&self) -> bool {
        self.depth.is_some() || self.depth_preview.is_some() || self.ply.is_some()
    }

    /// Every output's extension against what it holds, before any work.
    pub fn check_extensions(&self) -> Result<()> {
        great_io::DisparityFormat::from_path(&self.disparity)?;
        let ext_is =
            |p: &Path, want: &str| p.extension().is_some_and(|e| e.eq_ignore_ascii_case(want));
        for (flag, p) in [
            ("--preview", &self.preview),
            ("--depth-preview", &self.depth_preview),
            ("--confidence", &self.confidence),
            ("--lr-mask", &self.lr_mask),
        ] {
            if let Some(p) = p {
                if !ext_is(p, "png") {
                    bail!(
                        "{flag} {}: this output is a PNG image; name it *.png",
                        p.display()
                    );
                }
            }
        }
        if let Some(p) = &self.depth {
            great_io::DisparityFormat::from_path(p).with_context(|| {
                format!(
                    "--depth {}: use .pfm, .exr, .npy or .png (uint16 millimetres)",
                    p.display()
                )
            })?;
        }
        if let Some(p) = &self.ply {
            if !ext_is(p, "ply") {
                bail!(
                    "--ply {}: a point cloud is written as PLY; name it *.ply",
                    p.display()
                );
            }
        }
        Ok(())
    }
}

/// The options of [`ViewArgs`], parsed.
#[derive(Debug, Clone)]
pub struct Options {
    pub lr_threshold: Option<f32>,
    pub max_depth: f64,
    pub color: ColorMap,
    pub range: Option<(f32, f32)>,
    pub depth_range: Option<(f32, f32)>,
}

fn parse_range(flag: &str, s: &Option<String>) -> Result<Option<(f32, f32)>> {
    let Some(s) = s else {
        return Ok(None);
    };
    let parsed = s
        .split_once(':')
        .and_then(|(a, b)| Some((a.trim().parse::<f32>().ok()?, b.trim().parse::<f32>().ok()?)));
    match parsed {
        Some((lo, hi)) if lo.is_finite() && hi.is_finite() && lo < hi => Ok(Some((lo, hi))),
        _ => bail!("{flag} {s:?}: expected LO:HI with LO < HI, e.g. 0:192"),
    }
}

impl Options {
    pub fn from_args(v: &ViewArgs) -> Result<Self> {
        if let Some(t) = v.lr_check {
            if !(t.is_finite() && t > 0.0) {
                bail!("--lr-check {t}: the threshold is a positive number of pixels");
            }
        }
        if v.max_depth.is_nan() || v.max_depth <= 0.0 {
            bail!("--max-depth {}: a positive number of metres", v.max_depth);
        }
        Ok(Self {
            lr_threshold: v.lr_check,
            max_depth: v.max_depth,
            color: ColorMap::from_name(&v.color).unwrap_or(ColorMap::Turbo),
            range: parse_range("--range", &v.range)?,
            depth_range: parse_range("--depth-range", &v.depth_range)?,
        })
    }
}

/// Reads and checks a calibration file for images of `w x h`.
pub fn load_calibration(path: &Path, w: usize, h: usize) -> Result<Calibration> {
    let c = Calibration::from_file(path)?;
    c.check_size(path, w, h)?;
    Ok(c)
}

/// An 8-bit grayscale PNG of `values` in [0, 1] (255 = 1).
fn gray_png(path: &Path, h: usize, w: usize, values: impl Iterator<Item = f32>) -> Result<Vec<u8>> {
    let bytes: Vec<u8> = values
        .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    great_io::encode_gray8_png(h, w, &bytes).map_err(|msg| {
        anyhow::Error::new(great_io::IoError::Encode {
            path: path.to_path_buf(),
            format: "PNG",
            msg,
        })
    })
}

/// What one pair produced: the files, the network time and the final disparity.
pub struct Produced {
    pub files: Vec<(PathBuf, Vec<u8>)>,
    pub compute: Duration,
    pub disparity: Tensor,
}

/// Runs the network (twice with the left-right check) and encodes every product.
pub fn produce(
    engine: &Engine,
    input: &InputPair,
    names: (&Path, &Path),
    calib: Option<&Calibration>,
    opts: &Options,
    outs: &Outputs,
) -> Result<Produced> {
    let t0 = Instant::now();
    let mut disp = engine.infer(input, names)?;
    let (h, w) = input.size;
    let mut files = Vec::new();
    if let Some(threshold) = opts.lr_threshold {
        // The right view's disparity: the mirrored pair swapped is a left-right pair again
        // (the right image mirrored becomes the left one), and its result mirrored back is
        // the disparity of every right-image pixel.
        let mirrored = InputPair {
            left: Pixels::new(great_depth::flip_horizontal(&input.right.tensor()?)),
            right: Pixels::new(great_depth::flip_horizontal(&input.left.tensor()?)),
            size: input.size,
        };
        let right_disp =
            great_depth::flip_horizontal(&engine.infer(&mirrored, (names.1, names.0))?);
        let check = great_depth::lr_check(&disp, &right_disp, threshold)?;
        for (d, ok) in disp.data_mut().iter_mut().zip(&check.valid) {
            if !ok {
                *d = f32::INFINITY;
            }
        }
        if let Some(p) = &outs.confidence {
            files.push((
                p.clone(),
                gray_png(p, h, w, check.confidence.iter().copied())?,
            ));
        }
        if let Some(p) = &outs.lr_mask {
            let m = check.valid.iter().map(|&v| if v { 1.0 } else { 0.0 });
            files.push((p.clone(), gray_png(p, h, w, m)?));
        }
    }
    let compute = t0.elapsed();
    files.insert(
        0,
        (
            outs.disparity.clone(),
            great_io::encode_disparity(&outs.disparity, &disp)?,
        ),
    );
    if let Some(p) = &outs.preview {
        files.push((
            p.clone(),
            great_io::encode_preview_png(p, &disp, opts.color, opts.range)?,
        ));
    }
    if outs.needs_calibration() {
        let Some(calib) = calib else {
            bail!("--depth, --depth-preview and --ply need --calib");
        };
        let depth = great_depth::depth_map(&disp, calib)?;
        if let Some(p) = &outs.depth {
            files.push((p.clone(), great_io::encode_depth(p, &depth)?));
        }
        if let Some(p) = &outs.depth_preview {
            files.push((
                p.clone(),
                great_io::encode_preview_png(p, &depth, opts.color, opts.depth_range)?,
            ));
        }
        if let Some(p) = &outs.ply {
            let pts = great_depth::point_cloud(
                &disp,
                &input.left.tensor()?,
                calib,
                Some(opts.max_depth),
            )?;
            files.push((p.clone(), great_depth::encode_ply(&pts)));
        }
    }
    if let Some(t) = &outs.time {
        files.push((
            t.path().to_path_buf(),
            t.content(compute.as_secs_f64()).into_bytes(),
        ));
    }
    Ok(Produced {
        files,
        compute,
        disparity: disp,
    })
}
