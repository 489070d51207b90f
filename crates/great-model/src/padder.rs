//! `InputPadder` in "sintel" mode: pad to a multiple of `divis_by`, half before (floor)
//! and the rest after, with replicate padding; crop back after the network.

use crate::Result;
use great_tensor::{ops, Tensor};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputPadder {
    h: usize,
    w: usize,
    /// left, right, top, bottom
    pad: [usize; 4],
}

impl InputPadder {
    pub fn new(h: usize, w: usize, divis_by: usize) -> Self {
        let p = |n: usize| (((n / divis_by) + 1) * divis_by - n) % divis_by;
        let (ph, pw) = (p(h), p(w));
        Self {
            h,
            w,
            pad: [pw / 2, pw - pw / 2, ph / 2, ph - ph / 2],
        }
    }

    /// (left, right, top, bottom)
    pub fn pads(&self) -> [usize; 4] {
        self.pad
    }

    pub fn padded(&self) -> (usize, usize) {
        (
            self.h + self.pad[2] + self.pad[3],
            self.w + self.pad[0] + self.pad[1],
        )
    }

    pub fn pad(&self, x: &Tensor) -> Result<Tensor> {
        let [l, r, t, b] = self.pad;
        Ok(ops::pad_replicate2d(x, l, r, t, b)?)
    }

    pub fn unpad(&self, x: &Tensor) -> Result<Tensor> {
        Ok(ops::crop2d(x, self.pad[2], self.pad[0], self.h, self.w)?)
    }
}
