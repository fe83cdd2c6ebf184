//! `gidseg predict`: label every point of scans or clouds with a trained checkpoint, in the input's
//! own file convention.

use anyhow::{Context, Result, bail};
use gidseg_geom::units::{Dataset, Shard, Unit, output_path, units_for_input};
use gidseg_io::LabelSchema;
use gidseg_io::schema::IGNORE;
use gidseg_model::predict::{Coverage, Predictor, StepTimes};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime};

/// Output formats of `predict`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum OutFormat {
    /// SemanticKITTI `.label` (uint32 raw ids through learning_map_inv).
    Label,
    /// Semantic3D `.labels` (one raw id a line).
    Labels,
    /// LAS (LAZ for a `.laz` input) with the prediction as classification: a LAS/LAZ input copied
    /// with only the classification changed.
    Las,
    /// PLY with the prediction as `label`: a PLY input copied with only its label property set (or
    /// added); other inputs as binary PLY coloured by class.
    Ply,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CoverageArg {
    /// Samples covering every global voxel (more accurate).
    Full,
    /// One sample of N_v voxels, then the broadcast (the paper's protocol).
    Single,
}

impl From<CoverageArg> for Coverage {
    fn from(c: CoverageArg) -> Coverage {
        match c {
            CoverageArg::Full => Coverage::Full,
            CoverageArg::Single => Coverage::Single,
        }
    }
}

#[derive(clap::Args)]
pub struct PredictArgs {
    /// A checkpoint written by `gidseg train` (RUN/best.safetensors).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// A scan file, a folder of scans or clouds, a LAS / LAZ / PLY / Semantic3D file, or a
    /// SemanticKITTI root (with --sequences).
    #[arg(long)]
    pub input: PathBuf,
    /// Output folder: SemanticKITTI scans go to OUT/sequences/NN/predictions/, other files to OUT/.
    #[arg(long)]
    pub out: PathBuf,
    /// Output format (default: the input's own: label for scans, labels for Semantic3D, las for
    /// LAS/LAZ, ply for PLY).
    #[arg(long, value_enum)]
    pub format: Option<OutFormat>,
    /// Which voxels the network predicts.
    #[arg(long, value_enum, default_value = "full")]
    pub coverage: CoverageArg,
    /// SemanticKITTI sequences of a dataset root, comma-separated (default: all).
    #[arg(long, value_delimiter = ',')]
    pub sequences: Option<Vec<String>>,
    /// Label schema (name or YAML file) when the checkpoint's config names none.
    #[arg(long)]
    pub schema: Option<String>,
    /// Redo scans whose prediction exists and is newer than the checkpoint and the sources.
    #[arg(long)]
    pub force: bool,
    /// Write into an output format whose label ids differ from the checkpoint's schema (a
    /// SemanticKITTI model on a LAS tile) by mapping each class by name (unmatched classes: 0).
    /// Without it such a run is refused.
    #[arg(long)]
    pub force_schema: bool,
    /// Crop radius of prediction, metres (default: the training's `accumulate.crop_radius`, beyond
    /// which points take the nearest predicted voxel's class); `inf` sends every point through the
    /// network.
    #[arg(long)]
    pub crop_radius: Option<f32>,
    /// With `--coverage full`: independent tilings that vote on every voxel (each voxel is seen in
    /// that many random samples; the network's time grows by as much).
    #[arg(long, default_value_t = 1)]
    pub passes: usize,
    /// Seed of the prediction samples.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Threads (default: every core).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Predict only shard I of N (1-based: `--shard 3/8`): every N-th input of the sorted list, so
    /// that N jobs with the same arguments predict everything between them into one OUT. Each
    /// writes OUT/predict_report.part-I-of-N.json; the last to finish merges the parts into
    /// OUT/predict_report.json.
    #[arg(long)]
    pub shard: Option<Shard>,
    /// The device the network runs on: `cpu`, `cuda` or `cuda:N` (a build with the `cuda` feature).
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

/// An input that could not be predicted.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FailedInput {
    pub id: String,
    pub input: PathBuf,
    pub error: String,
}

/// One scan's line of the report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ScanReport {
    pub id: String,
    pub output: PathBuf,
    pub skipped: bool,
    pub points: usize,
    pub voxels: usize,
    pub predicted_voxels: usize,
    pub beyond_radius: usize,
    #[serde(flatten)]
    pub times: StepTimes,
    pub write_ms: f64,
    pub total_ms: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PredictReport {
    pub checkpoint: PathBuf,
    /// The label schema of the checkpoint, which `eval` and `render` read the predictions with.
    pub schema: String,
    pub coverage: Coverage,
    pub scans: Vec<ScanReport>,
    pub predicted: usize,
    pub skipped: usize,
    /// Inputs that could not be predicted (unreadable, not a point cloud...), each with its error;
    /// the others are predicted all the same.
    pub failed: Vec<FailedInput>,
    pub points: usize,
    pub seconds: f64,
    /// Medians over the predicted scans, milliseconds.
    pub median_ms: StepMedians,
    /// The shard of the inputs this report covers (none: all of them, or the merge of every shard's
    /// report, whose `seconds` are then summed over the shards).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
}

/// A shard's report, written as it finishes.
fn part_path(out: &Path, shard: Shard) -> PathBuf {
    out.join(format!("predict_report.part-{}.json", shard.tag()))
}

/// Medians of the step times over the predicted (not skipped) scans.
fn step_medians(scans: &[ScanReport]) -> StepMedians {
    let done: Vec<&ScanReport> = scans.iter().filter(|s| !s.skipped).collect();
    if done.is_empty() {
        return StepMedians::default();
    }
    let med = |f: fn(&ScanReport) -> f64| median(done.iter().map(|s| f(s)).collect());
    StepMedians {
        preprocess: med(|s| s.times.preprocess_ms),
        network: med(|s| s.times.network_ms),
        broadcast: med(|s| s.times.broadcast_ms),
        write: med(|s| s.write_ms),
        total: med(|s| s.total_ms),
    }
}

/// The merged report of every shard of `count`, once all of their parts are in `out` with this
/// checkpoint; `None` while one is missing.
fn merge_parts(out: &Path, count: usize, checkpoint: &Path) -> Option<PredictReport> {
    let mut parts = Vec::with_capacity(count);
    for i in 1..=count {
        let path = part_path(out, Shard::new(i, count).expect("1 <= i <= count"));
        let part: PredictReport = serde_json::from_slice(&std::fs::read(path).ok()?).ok()?;
        if part.checkpoint != checkpoint {
            return None;
        }
        parts.push(part);
    }
    let mut merged = parts[0].clone();
    merged.shard = None;
    for p in &parts[1..] {
        merged.scans.extend(p.scans.iter().cloned());
        merged.failed.extend(p.failed.iter().cloned());
        merged.seconds += p.seconds;
    }
    merged.scans.sort_by(|a, b| a.id.cmp(&b.id));
    merged.failed.sort_by(|a, b| a.id.cmp(&b.id));
    merged.predicted = merged.scans.iter().filter(|s| !s.skipped).count();
    merged.skipped = merged.scans.len() - merged.predicted;
    merged.points = merged.scans.iter().filter(|s| !s.skipped).map(|s| s.points).sum();
    merged.median_ms = step_medians(&merged.scans);
    Some(merged)
}

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct StepMedians {
    pub preprocess: f64,
    pub network: f64,
    pub broadcast: f64,
    pub write: f64,
    pub total: f64,
}

fn extension(format: OutFormat, unit: &Unit) -> &'static str {
    match format {
        OutFormat::Label => "label",
        OutFormat::Labels => "labels",
        OutFormat::Las if unit.cloud_path().extension().is_some_and(|e| e.eq_ignore_ascii_case("laz")) => "laz",
        OutFormat::Las => "las",
        OutFormat::Ply => "ply",
    }
}

fn default_format(dataset: Dataset) -> OutFormat {
    match dataset {
        Dataset::SemanticKitti => OutFormat::Label,
        Dataset::Semantic3d => OutFormat::Labels,
        Dataset::Las => OutFormat::Las,
        Dataset::Ply => OutFormat::Ply,
    }
}

/// The schema whose ids a format's labels are read in; `None` for PLY, whose label property has
/// no id space of its own (it holds the checkpoint's ids).
fn id_space(format: OutFormat) -> Option<&'static str> {
    match format {
        OutFormat::Label => Some("semantic-kitti"),
        OutFormat::Labels => Some("semantic3d"),
        OutFormat::Las => Some("asprs"),
        OutFormat::Ply => None,
    }
}

/// The raw id each of the checkpoint's classes is written as in `format`: `None` for the schema's
/// own ids (the format reads them as the same labels), else the classes mapped by name into the
/// format's schema with `force` (a warning says the mapping), or an error that explains.
fn ids_for(format: OutFormat, schema: &LabelSchema, force: bool, example: &Path) -> Result<Option<Vec<u32>>> {
    let Some(space) = id_space(format) else { return Ok(None) };
    let target = LabelSchema::load(space)?;
    if schema.writes_into(&target) {
        return Ok(None);
    }
    let mapped = schema.map_into(&target);
    let summary: Vec<String> = schema
        .classes()
        .iter()
        .zip(&mapped)
        .map(|(c, m)| match m {
            Some(id) => format!("{} -> {id} {}", c.name, target.raw_name(*id)),
            None => format!("{} -> 0", c.name),
        })
        .collect();
    if !force {
        bail!(
            "{}: the checkpoint's schema {} writes ids that this output's labels (schema {space}) read as other \
             classes; predict into --format ply, train with schema {space}, or pass --force-schema to map the \
             classes by name ({})",
            example.display(),
            schema.name,
            summary.join(", ")
        );
    }
    tracing::warn!("--force-schema: {} classes written as {space} ids: {}", schema.name, summary.join(", "));
    Ok(Some(mapped.into_iter().map(|m| m.unwrap_or(0)).collect()))
}

/// The schema of the checkpoint that wrote the predictions at `pred` (a file or folder), from the
/// `predict_report.json` of its output folder (the first found in `pred` and its parents).
pub fn prediction_schema(pred: &Path) -> Option<(String, PathBuf)> {
    let start = if pred.is_dir() { Some(pred) } else { pred.parent() };
    start?.ancestors().take(5).find_map(|dir| {
        let report = dir.join("predict_report.json");
        let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).ok()?).ok()?;
        Some((json.get("schema")?.as_str()?.to_string(), report))
    })
}

fn mtime(p: &Path) -> Option<SystemTime> {
    std::fs::metadata(p).and_then(|m| m.modified()).ok()
}

/// A prediction is current when it is newer than the checkpoint and every source.
fn is_current(output: &Path, checkpoint: &Path, unit: &Unit) -> bool {
    let Some(t) = mtime(output) else { return false };
    std::iter::once(checkpoint)
        .chain(unit.sources.iter().map(|p| p.as_path()))
        .all(|s| mtime(s).is_some_and(|m| m <= t))
}

fn median(mut v: Vec<f64>) -> f64 {
    gidseg_geom::bench::median(&mut v)
}

/// Predicts one unit and writes its labels (`ids`: the raw id of each class where the output's id
/// space is not the checkpoint's); returns the prediction and when the write began.
fn predict_and_write(
    predictor: &Predictor,
    unit: &Unit,
    dataset: Dataset,
    coverage: Coverage,
    seed: u64,
    ids: &Option<Vec<u32>>,
    output: &Path,
) -> Result<(gidseg_model::predict::UnitPrediction, Instant)> {
    let pred = predictor.predict_unit(unit, dataset, coverage, seed)?;
    let t = Instant::now();
    let raw = match ids {
        None => predictor.raw_labels(&pred.classes),
        Some(ids) => pred.classes.iter().map(|&c| if c == IGNORE { 0 } else { ids[c as usize] }).collect(),
    };
    if let Some(dir) = output.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    // In the input's own LAS/LAZ or PLY format the output is the input file with new labels;
    // otherwise the cloud is written anew.
    let source = unit.cloud_path();
    if gidseg_io::can_write_like(&source, output) {
        gidseg_io::write_prediction_like(&source, output, &raw)?;
    } else {
        gidseg_io::write_prediction(output, &pred.cloud, &raw, &predictor.schema)?;
    }
    Ok((pred, t))
}

/// Predicts every unit of `args.input`; returns the report (also written to OUT/predict_report.json).
pub fn predict(args: &PredictArgs, quiet: bool) -> Result<PredictReport> {
    let start = Instant::now();
    let device = gidseg_model::device::parse(&args.device)?;
    let mut predictor = Predictor::load(&args.checkpoint, args.schema.as_deref(), &device)?;
    predictor.passes = args.passes;
    predictor.set_crop_radius(args.crop_radius);
    let mut units = units_for_input(&args.input, args.sequences.as_deref(), &predictor.config.preprocess)?;
    if units.is_empty() {
        bail!("{}: nothing to predict", args.input.display());
    }
    if let Some(shard) = args.shard {
        units = shard.select(&units).cloned().collect();
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let bar = if quiet { ProgressBar::hidden() } else { ProgressBar::new(units.len() as u64) };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} scans, {per_sec}, ETA {eta} {msg}",
        )
        .expect("a valid template"),
    );
    let coverage: Coverage = args.coverage.into();
    // The label ids each output format gets, decided once a format (before its first network run);
    // a refused format fails its inputs, the others go on.
    let mut ids: std::collections::HashMap<OutFormat, Result<Option<Vec<u32>>, String>> = Default::default();
    let mut scans = Vec::with_capacity(units.len());
    let mut failed = Vec::new();
    for (dataset, unit) in &units {
        let format = args.format.unwrap_or_else(|| default_format(*dataset));
        let output = output_path(&args.out, unit, extension(format, unit));
        bar.set_message(unit.id.clone());
        if !args.force && is_current(&output, &args.checkpoint, unit) {
            scans.push(ScanReport {
                id: unit.id.clone(),
                output,
                skipped: true,
                points: 0,
                voxels: 0,
                predicted_voxels: 0,
                beyond_radius: 0,
                times: StepTimes::default(),
                write_ms: 0.0,
                total_ms: 0.0,
            });
            bar.inc(1);
            continue;
        }
        let first = !ids.contains_key(&format);
        let format_ids = ids.entry(format).or_insert_with(|| {
            ids_for(format, &predictor.schema, args.force_schema, &unit.cloud_path()).map_err(|e| crate::one_line(&e))
        });
        // One input that cannot be read or written is reported and skipped; the others go on.
        let outcome = match format_ids {
            Err(e) if first => Err(anyhow::anyhow!("{e}")),
            Err(_) => {
                Err(anyhow::anyhow!("{}: refused as the first input of this format", unit.cloud_path().display()))
            }
            Ok(format_ids) => predict_and_write(&predictor, unit, *dataset, coverage, args.seed, format_ids, &output),
        };
        let (pred, t) = match outcome {
            Ok(done) => done,
            Err(e) => {
                let error = crate::one_line(&e);
                bar.suspend(|| eprintln!("failed: {}: {error}", unit.id));
                failed.push(FailedInput { id: unit.id.clone(), input: unit.cloud_path(), error });
                bar.inc(1);
                continue;
            }
        };
        let write_ms = t.elapsed().as_secs_f64() * 1e3;
        let times = pred.times;
        scans.push(ScanReport {
            id: pred.id,
            output,
            skipped: false,
            points: pred.cloud.len(),
            voxels: pred.voxels,
            predicted_voxels: pred.predicted_voxels,
            beyond_radius: pred.beyond_radius,
            times,
            write_ms,
            total_ms: times.preprocess_ms + times.network_ms + times.broadcast_ms + write_ms,
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    let predicted = scans.iter().filter(|s| !s.skipped).count();
    let report = PredictReport {
        checkpoint: args.checkpoint.clone(),
        schema: predictor.schema.name.clone(),
        coverage,
        predicted,
        skipped: scans.len() - predicted,
        failed,
        points: scans.iter().filter(|s| !s.skipped).map(|s| s.points).sum(),
        seconds: start.elapsed().as_secs_f64(),
        median_ms: step_medians(&scans),
        scans,
        shard: args.shard,
    };
    let write = |path: &Path, report: &PredictReport| -> Result<()> {
        let json = serde_json::to_vec_pretty(report)?;
        gidseg_io::write_atomic(path, |w| std::io::Write::write_all(w, &json))?;
        Ok(())
    };
    match args.shard {
        None => write(&args.out.join("predict_report.json"), &report)?,
        Some(shard) => {
            write(&part_path(&args.out, shard), &report)?;
            // The last shard to finish finds every part and writes the whole run's report (two
            // finishing at once both write the same one).
            if let Some(merged) = merge_parts(&args.out, shard.count(), &args.checkpoint) {
                write(&args.out.join("predict_report.json"), &merged)?;
            }
        }
    }
    Ok(report)
}

/// The run's error where inputs failed (after the others are written and reported).
pub fn failures(report: &PredictReport) -> Result<()> {
    if report.failed.is_empty() {
        return Ok(());
    }
    let total = report.failed.len() + report.scans.len();
    bail!("{} of {total} inputs could not be predicted (see above); the rest are predicted", report.failed.len())
}

pub fn run(args: PredictArgs) -> Result<()> {
    if let Some(t) = args.threads {
        rayon::ThreadPoolBuilder::new().num_threads(t).build_global().ok();
    }
    let report = predict(&args, args.json)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return failures(&report);
    }
    let m = &report.median_ms;
    println!(
        "predicted {} scans ({} points), skipped {} already current, in {:.1} s; outputs in {}",
        report.predicted,
        report.points,
        report.skipped,
        report.seconds,
        args.out.display()
    );
    if report.predicted > 0 {
        println!("| step | median ms a scan |\n|---|---:|");
        for (name, v) in [
            ("preprocess", m.preprocess),
            ("network", m.network),
            ("broadcast", m.broadcast),
            ("write", m.write),
            ("total", m.total),
        ] {
            println!("| {name} | {v:.1} |");
        }
    }
    match args.shard {
        None => println!("report: {}", args.out.join("predict_report.json").display()),
        Some(shard) => {
            println!("shard {shard}'s report: {}", part_path(&args.out, shard).display());
            if merge_parts(&args.out, shard.count(), &args.checkpoint).is_some() {
                println!("every shard has finished: {}", args.out.join("predict_report.json").display());
            }
        }
    }
    failures(&report)
}
