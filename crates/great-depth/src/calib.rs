//! Calibration files: the rectified left camera's intrinsics, the baseline and the
//! principal-point offset between the two cameras.

use crate::DepthError;
use std::path::Path;

/// The pinhole model of a rectified stereo pair, lengths in metres, pixels 0-based.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Distance between the camera centres, metres.
    pub baseline: f64,
    /// `cx_right - cx_left` in px (Middlebury's `doffs`): depth = fx * B / (d + doffs).
    pub doffs: f64,
    /// The image size the calibration is for, when the file says (Middlebury width/height).
    pub size: Option<(usize, usize)>,
}

impl Calibration {
    /// Reads a calibration file, recognising its format by content: Middlebury
    /// (`cam0=[...]`, `doffs=`, `baseline=` in millimetres), KITTI (`P_rect_02:` and
    /// `P_rect_03:`, or `P2:` / `P3:`, 3x4 projection matrices whose fourth column holds
    /// `-fx * t_x`: the baseline is the difference over fx, in metres) or one line
    /// `fx cx cy baseline` (baseline in metres, fy = fx, doffs = 0).
    pub fn from_file(path: &Path) -> Result<Self, DepthError> {
        let text = std::fs::read_to_string(path).map_err(|source| DepthError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// [`Self::from_file`] on text; `path` only names the file in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, DepthError> {
        let c = if text.contains("cam0") && text.contains('=') {
            middlebury(text, path)?
        } else if ["P_rect_02", "P2:", "P_rect_03", "P3:"]
            .iter()
            .any(|k| text.contains(k))
        {
            kitti(text, path)?
        } else {
            plain(text, path)?
        };
        let err = |msg: String| DepthError::Calib {
            path: path.to_path_buf(),
            format: "the",
            msg,
        };
        for (name, v) in [("fx", c.fx), ("fy", c.fy), ("baseline", c.baseline)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(err(format!("{name} must be a positive number, got {v}")));
            }
        }
        for (name, v) in [("cx", c.cx), ("cy", c.cy), ("doffs", c.doffs)] {
            if !v.is_finite() {
                return Err(err(format!("{name} must be a finite number, got {v}")));
            }
        }
        Ok(c)
    }

    /// Fails when the file names an image size other than `w x h`.
    pub fn check_size(&self, path: &Path, w: usize, h: usize) -> Result<(), DepthError> {
        match self.size {
            Some((cw, ch)) if (cw, ch) != (w, h) => Err(DepthError::SizeMismatch {
                path: path.to_path_buf(),
                cw,
                ch,
                w,
                h,
            }),
            _ => Ok(()),
        }
    }

    /// Depth in metres of disparity `d`, or `None` where `d + doffs <= 0` (or `d` is not
    /// finite): such a point is at or beyond infinity.
    pub fn depth(&self, d: f32) -> Option<f64> {
        let s = d as f64 + self.doffs;
        (d.is_finite() && s > 0.0).then(|| self.fx * self.baseline / s)
    }
}

fn numbers(s: &str) -> Result<Vec<f64>, String> {
    s.split(|c: char| c.is_whitespace() || c == ';' || c == ',' || c == '[' || c == ']')
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| format!("{t:?} is not a number"))
        })
        .collect()
}

fn middlebury(text: &str, path: &Path) -> Result<Calibration, DepthError> {
    let err = |msg: String| DepthError::Calib {
        path: path.to_path_buf(),
        format: "Middlebury",
        msg,
    };
    let field = |key: &str| -> Option<&str> {
        text.lines().find_map(|l| {
            let (k, v) = l.split_once('=')?;
            (k.trim() == key).then(|| v.trim())
        })
    };
    let need = |key: &str| field(key).ok_or_else(|| err(format!("no `{key}=` line")));
    let cam0 = numbers(need("cam0")?).map_err(|m| err(format!("cam0: {m}")))?;
    if cam0.len() != 9 {
        return Err(err(format!(
            "cam0 has {} numbers, a 3x3 matrix has 9",
            cam0.len()
        )));
    }
    let scalar = |key: &str| -> Result<f64, DepthError> {
        let v = numbers(need(key)?).map_err(|m| err(format!("{key}: {m}")))?;
        match v[..] {
            [x] => Ok(x),
            _ => Err(err(format!("{key} should be one number"))),
        }
    };
    let baseline_mm = scalar("baseline")?;
    let doffs = match field("doffs") {
        Some(_) => scalar("doffs")?,
        None => 0.0,
    };
    let size = match (field("width"), field("height")) {
        (Some(_), Some(_)) => Some((scalar("width")? as usize, scalar("height")? as usize)),
        _ => None,
    };
    Ok(Calibration {
        fx: cam0[0],
        fy: cam0[4],
        cx: cam0[2],
        cy: cam0[5],
        baseline: baseline_mm / 1000.0,
        doffs,
        size,
    })
}

fn kitti(text: &str, path: &Path) -> Result<Calibration, DepthError> {
    let err = |msg: String| DepthError::Calib {
        path: path.to_path_buf(),
        format: "KITTI",
        msg,
    };
    let matrix = |keys: &[&str]| -> Result<Vec<f64>, DepthError> {
        let line = text
            .lines()
            .find_map(|l| {
                let (k, v) = l.split_once(':')?;
                keys.contains(&k.trim()).then_some(v)
            })
            .ok_or_else(|| err(format!("no `{}:` line", keys[0])))?;
        let v = numbers(line).map_err(|m| err(format!("{}: {m}", keys[0])))?;
        if v.len() != 12 {
            return Err(err(format!(
                "{} has {} numbers, a 3x4 matrix has 12",
                keys[0],
                v.len()
            )));
        }
        Ok(v)
    };
    let p2 = matrix(&["P_rect_02", "P2"])?;
    let p3 = matrix(&["P_rect_03", "P3"])?;
    let fx = p2[0];
    if fx == 0.0 {
        return Err(err("P_rect_02 has fx = 0".into()));
    }
    // P = K [I | t] with t_x = -B for the right camera relative to the left: the fourth
    // column holds fx * t_x, so B = (P2[0,3] - P3[0,3]) / fx.
    Ok(Calibration {
        fx,
        fy: p2[5],
        cx: p2[2],
        cy: p2[6],
        baseline: (p2[3] - p3[3]) / fx,
        doffs: p3[2] - p2[2],
        size: None,
    })
}

fn plain(text: &str, path: &Path) -> Result<Calibration, DepthError> {
    let lines: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .collect();
    let [line] = lines[..] else {
        return Err(DepthError::UnknownFormat {
            path: path.to_path_buf(),
        });
    };
    let v = numbers(line).map_err(|_| DepthError::UnknownFormat {
        path: path.to_path_buf(),
    })?;
    let [fx, cx, cy, baseline] = v[..] else {
        return Err(DepthError::Calib {
            path: path.to_path_buf(),
            format: "plain",
            msg: format!("expected 4 numbers `fx cx cy baseline`, got {}", v.len()),
        });
    };
    Ok(Calibration {
        fx,
        fy: fx,
        cx,
        cy,
        baseline,
        doffs: 0.0,
        size: None,
    })
}
