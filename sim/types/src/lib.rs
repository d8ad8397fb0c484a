//! h2r-types: the plain data and small utilities every h2r crate shares, with no simulator,
//! renderer or learning framework behind them (serde, nalgebra, png, tempfile and toml only).
//!
//! - [`pose`]: `Pose` (serialisable position + quaternion) and the f64 `Iso` it stands for;
//! - [`image`]: 8-bit RGB images and PNG files;
//! - [`rng`]: the one seeded generator (xoshiro256**) and the one stable hash (FNV-1a) of h2r;
//! - [`hand`]: the 21 hand keypoints' names and the indices the teleop uses;
//! - [`fsutil`]: atomic writes (a temporary file in the same folder, persisted by rename);
//! - [`tomlfile`]: reading a TOML file into a type, with errors that name the file and line;
//! - the control rate every episode runs at, [`CONTROL_HZ`].

#![forbid(unsafe_code)]

pub mod fsutil;
pub mod hand;
pub mod image;
pub mod pose;
pub mod rng;
pub mod tomlfile;

pub use image::RgbImage;
pub use pose::{Iso, Pose};
pub use rng::{fnv1a, Rng};

/// Control frames per second of every episode (the paper's teleop and datasets run at 30 Hz):
/// `SimConfig::control_hz`'s default and the frame rate of every video h2r writes.
pub const CONTROL_HZ: u32 = 30;
