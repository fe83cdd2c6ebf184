//! `gidseg plot curves|confusion`: a run's training curves from its `log.jsonl`, and the confusion-matrix
//! heatmap of an evaluation report, as PNG.

use anyhow::Result;
use gidseg_viz::{curves, heatmap};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct PlotArgs {
    #[command(subcommand)]
    pub what: PlotWhat,
}

#[derive(clap::Subcommand)]
pub enum PlotWhat {
    /// Loss terms of every step and validation mIoU / OA / mAcc against the epoch, from a run's log.jsonl.
    Curves(CurvesArgs),
    /// The row-normalised confusion matrix of `gidseg eval --json` output (or the demo's report.json).
    Confusion(ConfusionArgs),
}

#[derive(clap::Args, Debug, Clone)]
pub struct CurvesArgs {
    /// A run folder (holding log.jsonl) or a log.jsonl file.
    #[arg(long)]
    pub run: PathBuf,
    /// The PNG to write (atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Title line (default: the run's folder).
    #[arg(long)]
    pub title: Option<String>,
}

#[derive(clap::Args, Debug, Clone)]
pub struct ConfusionArgs {
    /// The JSON of `gidseg eval --json` (or a demo's report.json).
    #[arg(long)]
    pub report: PathBuf,
    /// The PNG to write (atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Title line (default: names the report).
    #[arg(long)]
    pub title: Option<String>,
}

pub fn curves(args: &CurvesArgs) -> Result<()> {
    let log = curves::TrainingLog::read(&args.run)?;
    let title = args.title.clone().unwrap_or_else(|| format!("training run {}", args.run.display()));
    let c = curves::plot(&log, &title)?;
    c.canvas.save_png(&args.out)?;
    println!(
        "wrote {} ({} x {}): {} steps, {} epochs, {} validated",
        args.out.display(),
        c.canvas.width(),
        c.canvas.height(),
        log.steps.len(),
        log.epochs.len(),
        log.validations().len()
    );
    Ok(())
}

pub fn confusion(args: &ConfusionArgs) -> Result<()> {
    let report = heatmap::read_report(&args.report)?;
    let title = args.title.clone().unwrap_or_else(|| default_confusion_title(&report));
    let h = heatmap::plot(&report, &title)?;
    h.canvas.save_png(&args.out)?;
    println!(
        "wrote {} ({} x {}): {} classes, {} scored points",
        args.out.display(),
        h.canvas.width(),
        h.canvas.height(),
        report.classes.len(),
        heatmap::thousands(report.scored)
    );
    Ok(())
}

/// "Confusion matrix, 4 scans, schema semantic-kitti-6".
pub fn default_confusion_title(report: &gidseg_eval::EvalReport) -> String {
    let schema = report.schema.as_deref().map(|s| format!(", schema {s}")).unwrap_or_default();
    format!("Confusion matrix, {} scan{}{schema}", report.scans, if report.scans == 1 { "" } else { "s" })
}

pub fn run(args: PlotArgs) -> Result<()> {
    match args.what {
        PlotWhat::Curves(a) => curves(&a),
        PlotWhat::Confusion(a) => confusion(&a),
    }
}
