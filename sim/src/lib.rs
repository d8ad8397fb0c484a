//! h2r-sim: the simulated robot workspace of the h2r harness.
//!
//! - [`robot`]: the xArm 7 from its URDF, forward and inverse kinematics.
//! - [`physics`]: rapier world, the robot as a multibody with friction-grasping fingers, objects.
//! - [`controller`]: TCP targets at 30 Hz → IK → joint motor targets.
//! - [`render`]: the renderer-side scene and the headless wgpu renderer.
//! - [`scene_fill`]: the renderer-side scene filled from the simulated world.
//!
//! Conventions (DESIGN.md §4): SI units, z up, table top at z = 0, robot base at the origin.

#![forbid(unsafe_code)]

pub mod controller;
pub mod hand;
pub mod human;
pub mod math;
pub mod mesh_io;
pub mod physics;
pub mod render;
/// The seeded generator and hash (from `h2r-types`).
pub use h2r_types::rng;
pub mod robot;
pub mod scene_fill;
pub mod teleop;
pub mod video;

/// Path of the asset folder: `H2R_ASSETS` if set, else `assets/` at the workspace root this was
/// built from, else the first `assets/` (one holding `tasks/`) above the executable or the current
/// directory — so a binary copied elsewhere, or built in a clone whose build cache another clone
/// filled, still finds the checkout's assets.
#[must_use]
pub fn assets_dir() -> std::path::PathBuf {
    if let Ok(p) = std::env::var("H2R_ASSETS") {
        return p.into();
    }
    let built = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("assets");
    if built.join("tasks").is_dir() {
        return built;
    }
    let starts = [std::env::current_exe().ok(), std::env::current_dir().ok()];
    starts
        .iter()
        .flatten()
        .flat_map(|s| s.ancestors())
        .map(|a| a.join("assets"))
        .find(|a| a.join("tasks").is_dir())
        .unwrap_or(built)
}

/// The bundled xArm 7 URDF.
#[must_use]
pub fn xarm7_urdf() -> std::path::PathBuf {
    assets_dir().join("robots").join("xarm7").join("xarm7.urdf")
}

pub use h2r_types::tomlfile::toml_message;
