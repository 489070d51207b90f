//! great-depth: what a disparity map becomes once the cameras are known.
//!
//! [`Calibration`] reads the calibration files users have (Middlebury `calib.txt`, KITTI
//! `calib_cam_to_cam.txt`, a plain `fx cx cy baseline` line) into the pinhole model of the
//! rectified left camera; [`depth_map`] turns disparity into metric depth
//! `z = fx * B / (d + doffs)`; [`point_cloud`] back-projects each valid pixel into the left
//! camera's frame (x right, y down, z forward, metres) coloured from the left image, and
//! [`encode_ply`] writes it as a binary little-endian PLY; [`lr_check`] compares the left
//! view's disparity with the right view's and marks the pixels where they disagree.
//! Everything here is exact arithmetic on given maps, so it is tested on synthetic scenes
//! with closed-form answers.

mod calib;
mod cloud;
mod error;
mod lrcheck;

pub use calib::Calibration;
pub use cloud::{depth_map, encode_ply, point_cloud, Point};
pub use error::DepthError;
pub use lrcheck::{flip_horizontal, lr_check, LrCheck};
