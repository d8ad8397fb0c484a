//! Records the git commit the binary is built from (`H2R_GIT_COMMIT`), for results files. A build
//! outside a git checkout records "unknown"; a checkout with uncommitted changes gets "-dirty".

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let commit = git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".into());
    let dirty = git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
    let commit = if dirty && commit != "unknown" { format!("{commit}-dirty") } else { commit };
    println!("cargo:rustc-env=H2R_GIT_COMMIT={commit}");
    // Rebuilt when HEAD moves or the index changes (a commit, a checkout, a stage).
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        for f in ["HEAD", "index", "logs/HEAD"] {
            println!("cargo:rerun-if-changed={dir}/{f}");
        }
    }
    // …and when a tracked source changes without a commit, so that "-dirty" is not left out (a
    // binary built from edited sources once recorded the clean commit it started from).
    for d in ["src", "../policies", "../sim", "../scenes", "../assets", "../Cargo.toml"] {
        println!("cargo:rerun-if-changed={d}");
    }
    println!("cargo:rerun-if-changed=build.rs");
}
