//! `h2r train vpm`: the CLI side of `h2r_train::vpm` (the loss curve PNG after each checkpoint).

use std::path::Path;

use anyhow::{Context, Result};
use h2r_train::vpm::{train_vpm, TrainArgs, TrainSummary};

use crate::chart::LossChart;

/// Draws `<run>/loss.png` and `loss.svg` from `<run>/losses.jsonl`.
pub fn draw_loss_curve(run: &Path) -> Result<()> {
    let log = run.join("losses.jsonl");
    let text = std::fs::read_to_string(&log).with_context(|| format!("cannot read {}", log.display()))?;
    let title = format!("{} loss (log scale)", run.file_name().and_then(|n| n.to_str()).unwrap_or("training"));
    let chart = LossChart::from_jsonl(&title, &text);
    h2r_types::fsutil::write_atomic(&run.join("loss.svg"), chart.svg().as_bytes())
        .with_context(|| format!("cannot write {}/loss.svg", run.display()))?;
    h2r_types::fsutil::write_atomic(&run.join("loss.png"), &chart.png()?)
        .with_context(|| format!("cannot write {}/loss.png", run.display()))
}

/// Runs (or resumes) a VPM training stage, drawing the loss curve at every checkpoint.
pub fn run_train_vpm(args: &TrainArgs) -> Result<TrainSummary> {
    let mut hook = |run: &Path| draw_loss_curve(run);
    train_vpm(args, &mut hook)
}
