//! The learning stack builds without the simulator: `cargo tree` of the crates that models,
//! training, data loading and learned policies build on shows no rapier, parry, wgpu or rerun, and
//! none of h2r's simulator or task crates (the H.264 decoder the datasets' videos need may stay).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

/// This package's folder: cargo's `CARGO_MANIFEST_DIR` when it runs the test, else the one the
/// binary was built from (a binary built in another checkout sharing the target folder would
/// otherwise read that checkout's files).
fn manifest_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| env!("CARGO_MANIFEST_DIR").into(), std::path::PathBuf::from)
}

const LEARNING_STACK: &[&str] = &["h2r-types", "h2r-policy", "h2r-nn", "h2r-data", "h2r-models", "h2r-train"];
// The H.264 decoder that training data needs may stay (h2r-data decodes the datasets' videos).
const FORBIDDEN: &[&str] = &["rapier3d", "parry3d", "wgpu", "rerun", "h2r-sim", "h2r-scenes", "h2r-eval"];

fn tree(package: &str) -> Vec<String> {
    let manifest = manifest_dir().join("../Cargo.toml");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(["tree", "--offline", "-e", "normal", "--prefix", "none", "--format", "{p}", "-p", package])
        .arg("--manifest-path")
        .arg(&manifest)
        .output()
        .expect("cargo tree runs");
    assert!(out.status.success(), "cargo tree -p {package}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .map(String::from)
        .collect()
}

#[test]
fn the_learning_stack_depends_on_no_simulator_renderer_or_viewer() {
    for package in LEARNING_STACK {
        let deps = tree(package);
        assert_eq!(deps.first().map(String::as_str), Some(*package));
        let bad: Vec<&String> = deps.iter().filter(|d| FORBIDDEN.contains(&d.as_str())).collect();
        assert!(bad.is_empty(), "{package} depends on {bad:?}");
    }
    // The check sees the simulator where it is.
    assert!(tree("h2r-policy-reference").iter().any(|d| d == "rapier3d"));
}
