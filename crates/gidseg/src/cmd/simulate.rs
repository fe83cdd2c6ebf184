//! `gidseg simulate`: a synthetic labelled LiDAR sequence in the SemanticKITTI layout.

use anyhow::{Context, Result};
use gidseg_sim::SimOptions;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct SimulateArgs {
    /// Dataset root: the sequence is written to DIR/sequences/NN/.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Number of scans (10 Hz, about 0.8 m apart).
    #[arg(long, default_value_t = 10)]
    pub scans: usize,
    /// Seed of the scene, the drive and the sensor noise; the same seed gives the same files.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Sequence id, two digits.
    #[arg(long, value_name = "NN", default_value = "00")]
    pub sequence: String,
}

pub fn run(args: SimulateArgs) -> Result<()> {
    let opts = SimOptions { sequence: args.sequence, scans: args.scans, seed: args.seed, ..SimOptions::new(&args.out) };
    let bar = ProgressBar::new(opts.scans as u64);
    bar.set_style(
        ProgressStyle::with_template("{spinner} simulating [{bar:30}] {pos}/{len} scans, {eta} left")
            .expect("a valid progress template")
            .progress_chars("=> "),
    );
    let result = gidseg_sim::simulate_with_progress(&opts, |done| bar.set_position(done as u64));
    bar.finish_and_clear();
    let summary = result.with_context(|| format!("simulating into {}", args.out.display()))?;
    println!(
        "wrote {} scans to {} ({} points, {}-{} a scan, {} raw classes, seed {})",
        summary.scans,
        summary.sequence_dir.display(),
        summary.points,
        summary.min_points,
        summary.max_points,
        summary.class_counts.len(),
        opts.seed
    );
    Ok(())
}
