//! `gidseg eval`: predicted labels against ground truth, scored as the official SemanticKITTI evaluator does.

use anyhow::{Context, Result, bail};
use gidseg_eval::files::{evaluate_scans, match_scans};
use gidseg_io::LabelSchema;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct EvalArgs {
    /// Predictions: a label file (.label, .labels) or labelled cloud (.las, .laz, .ply), a folder of them,
    /// or a dataset root holding sequences/NN/predictions/*.label.
    #[arg(long)]
    pub pred: PathBuf,
    /// Ground truth, shaped like --pred (a folder is matched by file stem; a dataset root holds
    /// sequences/NN/labels/*.label); a KITTI scan .bin stands for its ../labels/NAME.label.
    #[arg(long)]
    pub gt: PathBuf,
    /// Label schema both sides are mapped with: semantic-kitti, semantic-kitti-6, semantic3d, asprs, or a
    /// schema YAML path. Default: the schema of the checkpoint that wrote the predictions (from the
    /// predict_report.json of their folder), else from the ground truth's format (semantic-kitti for
    /// .label, asprs for LAS/LAZ, semantic3d for .labels).
    #[arg(long)]
    pub schema: Option<String>,
    /// Sequences of a dataset root to score, comma-separated (default: every sequence with labels/).
    #[arg(long, value_delimiter = ',')]
    pub sequences: Option<Vec<String>>,
    /// Print one JSON object instead of the markdown tables.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: EvalArgs) -> Result<()> {
    let scans = match_scans(&args.pred, &args.gt, args.sequences.as_deref())?;
    let schema_name = match (&args.schema, super::predict::prediction_schema(&args.pred)) {
        (Some(name), _) => name.clone(),
        (None, Some((name, report))) => {
            tracing::info!("schema {name}, from {}", report.display());
            name
        }
        // match_scans never returns an empty list; the fallback only keeps this free of a panic.
        (None, None) => match scans.first() {
            Some(first) => first.gt.label_format()?.default_schema().to_string(),
            None => "semantic-kitti".to_string(),
        },
    };
    let schema = LabelSchema::load(&schema_name)?;
    tracing::info!("scoring {} scans with schema {}", scans.len(), schema.name);
    let report = evaluate_scans(&scans, &schema)?;
    if report.scored == 0 {
        bail!(
            "{}: no point scored: all {} points of the ground truth are of classes schema {} ignores, or predicted \
             as one; check --schema",
            args.gt.display(),
            report.points,
            schema.name
        );
    }
    if args.json {
        println!("{}", serde_json::to_string(&report).context("writing the report as JSON")?);
    } else {
        print!("{}", report.markdown());
    }
    Ok(())
}
