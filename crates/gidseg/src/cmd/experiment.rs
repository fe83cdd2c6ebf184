//! `gidseg experiment`: the paper's comparisons from one command, on the user's data or on simulated
//! streets: `label-ratio` (models x label ratios x seeds: Tables II and III) and `ablation` (the PIM
//! and discriminator variants of Table IV).
//!
//! Every cell (one configuration and seed) is the pipeline a user would run by hand: preprocess at
//! the cell's label ratio (caches are shared between cells with the same preprocessing), train,
//! predict the test scans at full resolution, evaluate. A cell's `result.json` is written last and
//! atomically, so a rerun skips finished cells, resumes a killed training from its last checkpoint,
//! and the tables always reflect finished cells only.

use super::{demo, predict, preprocess, train};
use anyhow::{Context, Result, bail};
use gidseg_eval::tables::{self, CellResult};
use gidseg_geom::units::{Dataset, schema_for};
use gidseg_io::kitti::Sequence;
use gidseg_model::config::ModelKind;
use gidseg_model::run::RunConfig;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The default base config, shipped in configs/.
pub const EXPERIMENT_CONFIG: &str = include_str!("../../../../configs/experiment-sim.toml");

#[derive(clap::Args)]
pub struct ExperimentArgs {
    #[command(subcommand)]
    pub which: Which,
}

#[derive(clap::Subcommand)]
pub enum Which {
    /// Models x label ratios x seeds: Table II (per class, at 5 % where run) and Table III (mIoU by ratio).
    LabelRatio(LabelRatioArgs),
    /// GIDSeg without PIM, with PIM at J = 1 and K = 8, 16, 32, at J = 4, K = 16, and with the discriminator (Table IV).
    Ablation(AblationArgs),
}

#[derive(clap::Args)]
pub struct DataArgs {
    /// The base run config (TOML; see configs/); default: configs/experiment-sim.toml (the quick
    /// demo's data and schedule, the paper's GIDSeg network).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The experiment's folder: data/ (when simulated), caches/, runs/, tables and JSON.
    #[arg(long)]
    pub out: PathBuf,
    /// A SemanticKITTI-layout root to train and test on (default: simulate the quick demo's
    /// streets into OUT/data: four training streets, one unseen test street).
    #[arg(long)]
    pub root: Option<PathBuf>,
    /// Sequences preprocessed for training and validation (the config's [split] picks the entries).
    #[arg(long, value_delimiter = ',')]
    pub train: Option<Vec<String>>,
    /// Test sequences (`08`) or single scans (`00/000002`), predicted and evaluated per point.
    #[arg(long, value_delimiter = ',')]
    pub test: Option<Vec<String>>,
    /// Seeds a configuration (each seed draws its own sparse labels and initialisation).
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// Tilings that vote on each test voxel.
    #[arg(long, default_value_t = 1)]
    pub passes: usize,
    /// Threads (default: every core).
    #[arg(long)]
    pub threads: Option<usize>,
}

#[derive(clap::Args)]
pub struct LabelRatioArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// Label ratios (fractions of each class's labelled points).
    #[arg(long, value_delimiter = ',', default_value = "0.01,0.05,0.1,1.0")]
    pub ratios: Vec<f64>,
    /// Models: gidseg, dgcnn, pointnet, pointnet2.
    #[arg(long, value_delimiter = ',', default_value = "gidseg,dgcnn,pointnet,pointnet2")]
    pub models: Vec<String>,
}

#[derive(clap::Args)]
pub struct AblationArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// The label ratio of every variant.
    #[arg(long, default_value_t = 0.05)]
    pub ratio: f64,
}

/// One configuration at one seed.
struct Cell {
    /// Folder name under runs/.
    name: String,
    row: String,
    column: String,
    seed: u64,
    config: RunConfig,
}

/// "5 %", "0.5 %", "100 %".
fn ratio_label(r: f64) -> String {
    let p = 100.0 * r;
    let s = format!("{p:.2}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    format!("{s} %")
}

/// The data the cells share: where to read, what to train on, what to test on.
struct Data {
    root: PathBuf,
    train: Vec<String>,
    test: Vec<String>,
}

fn data(args: &DataArgs) -> Result<Data> {
    match &args.root {
        Some(root) => {
            let (Some(train), Some(test)) = (&args.train, &args.test) else {
                bail!("--root needs --train (sequences to train on) and --test (sequences or SEQ/SCAN entries)");
            };
            Ok(Data { root: root.clone(), train: train.clone(), test: test.clone() })
        }
        None => {
            let root = args.out.join("data");
            let plan = demo::plan(true);
            println!("simulating the quick demo's streets into {}", root.display());
            for (seq, seed, scans) in plan.train.iter().chain(&plan.test) {
                demo::simulate(&root, seq, *seed, *scans)?;
            }
            let ids = |v: &[(String, u64, usize)]| v.iter().map(|s| s.0.clone()).collect::<Vec<_>>();
            Ok(Data {
                root,
                train: args.train.clone().unwrap_or_else(|| ids(&plan.train)),
                test: args.test.clone().unwrap_or_else(|| ids(&plan.test)),
            })
        }
    }
}

fn base_config(args: &DataArgs) -> Result<RunConfig> {
    match &args.config {
        Some(p) => RunConfig::load(p).map_err(anyhow::Error::msg),
        None => {
            RunConfig::parse(Path::new("configs/experiment-sim.toml"), EXPERIMENT_CONFIG).map_err(anyhow::Error::msg)
        }
    }
}

/// The base config at seed index `i` and label ratio `r`.
fn seeded(base: &RunConfig, i: u64, r: f64) -> RunConfig {
    let mut c = base.clone();
    c.preprocess.seed = base.preprocess.seed + i;
    c.train.seed = base.train.seed + i;
    c.preprocess.sparse.ratio = r;
    c
}

/// Runs (or skips, where done) every cell, then writes the tables.
fn run_cells(args: &DataArgs, cells: Vec<Cell>) -> Result<Vec<CellResult>> {
    if let Some(t) = args.threads {
        rayon::ThreadPoolBuilder::new().num_threads(t).build_global().ok();
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let data = data(args)?;
    let mut results = Vec::new();
    let total = cells.len();
    for (i, cell) in cells.into_iter().enumerate() {
        let dir = args.out.join("runs").join(&cell.name);
        let result_path = dir.join("result.json");
        if let Ok(text) = std::fs::read_to_string(&result_path) {
            let r: CellResult = serde_json::from_str(&text)
                .with_context(|| format!("{}: not a cell result; delete it to redo the cell", result_path.display()))?;
            println!("[{}/{total}] {}: done before (mIoU {:.1} %), skipped", i + 1, cell.name, 100.0 * r.miou);
            results.push(r);
            continue;
        }
        println!("\n[{}/{total}] {} ({}, {}, seed {})", i + 1, cell.name, cell.row, cell.column, cell.seed);
        let r = run_cell(&cell, &dir, &data, args)?;
        println!("  mIoU {:.1} %, OA {:.1} % in {:.0} s", 100.0 * r.miou, 100.0 * r.oa, r.seconds);
        let bytes = serde_json::to_vec_pretty(&r)?;
        gidseg_io::write_atomic(&result_path, |w| std::io::Write::write_all(w, &bytes))?;
        results.push(r);
    }
    Ok(results)
}

fn run_cell(cell: &Cell, dir: &Path, data: &Data, args: &DataArgs) -> Result<CellResult> {
    let started = Instant::now();
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let config_path = dir.join("config.toml");
    let text = cell.config.to_toml();
    gidseg_io::write_atomic(&config_path, |w| std::io::Write::write_all(w, text.as_bytes()))?;
    // Cells with the same preprocessing (every model at one ratio and seed) share one cache.
    let cache = args.out.join("caches").join(&cell.config.preprocess.hash()[..16]);
    preprocess::run(preprocess::PreprocessArgs {
        dataset: preprocess::DatasetArg::SemanticKitti,
        root: data.root.clone(),
        sequences: Some(data.train.clone()),
        config: Some(config_path.clone()),
        out: cache.clone(),
        jobs: None,
    })?;
    let run_dir = dir.join("run");
    let finished = train::run_to_end(train::TrainArgs {
        config: Some(config_path.clone()),
        cache,
        out: run_dir.clone(),
        resume: run_dir.join("last.safetensors").exists(),
        threads: None,
    })?;
    if !finished {
        bail!("interrupted while training {}; the same command resumes it", cell.name);
    }
    let pred_dir = dir.join("predictions");
    let schema = schema_for(Dataset::SemanticKitti, &cell.config.preprocess, &[])?;
    let mut pairs = Vec::new();
    for entry in &data.test {
        // A test entry is a whole sequence ("08") or one of its scans ("00/000002").
        let (seq, scan) = match entry.split_once('/') {
            Some((seq, scan)) => (Sequence::new(&data.root, seq), Some(scan)),
            None => (Sequence::new(&data.root, entry.as_str()), None),
        };
        let pargs = predict::PredictArgs {
            checkpoint: run_dir.join("best.safetensors"),
            input: scan.map_or_else(|| data.root.clone(), |s| seq.scan_path(s)),
            out: pred_dir.clone(),
            format: None,
            coverage: predict::CoverageArg::Full,
            sequences: scan.is_none().then(|| vec![seq.id.clone()]),
            schema: None,
            force: false,
            force_schema: false,
            crop_radius: None,
            passes: args.passes,
            seed: 0,
            threads: None,
            json: false,
        };
        let report = predict::predict(&pargs, true)?;
        predict::failures(&report)?;
        pairs.extend(match scan {
            Some(s) => gidseg_eval::match_scans(
                &Sequence::new(&pred_dir, seq.id.as_str()).prediction_path(s),
                &seq.label_path(s),
                None,
            )?,
            None => gidseg_eval::match_scans(&pred_dir, &data.root, pargs.sequences.as_deref())?,
        });
    }
    let report = gidseg_eval::evaluate_scans(&pairs, &schema)?;
    Ok(CellResult {
        row: cell.row.clone(),
        column: cell.column.clone(),
        seed: cell.seed,
        oa: report.oa,
        macc: report.macc,
        miou: report.miou,
        per_class: report.per_class.iter().map(|c| (c.name.clone(), c.iou)).collect(),
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Writes `name.md` and `name.json` into the experiment's folder.
fn write_tables(out: &Path, name: &str, markdown: &str, json: serde_json::Value) -> Result<()> {
    gidseg_io::write_atomic(&out.join(format!("{name}.md")), |w| std::io::Write::write_all(w, markdown.as_bytes()))?;
    let bytes = serde_json::to_vec_pretty(&json)?;
    gidseg_io::write_atomic(&out.join(format!("{name}.json")), |w| std::io::Write::write_all(w, &bytes))?;
    println!("\n{markdown}\ntables in {}", out.join(format!("{name}.md")).display());
    Ok(())
}

fn class_names(cells: &[CellResult]) -> Vec<String> {
    cells.first().map(|c| c.per_class.iter().map(|(n, _)| n.clone()).collect()).unwrap_or_default()
}

pub fn label_ratio(args: LabelRatioArgs) -> Result<()> {
    let base = base_config(&args.data)?;
    let mut models = Vec::new();
    for m in &args.models {
        models.push(
            ModelKind::parse(m).with_context(|| format!("unknown model `{m}` (gidseg, dgcnn, pointnet, pointnet2)"))?,
        );
    }
    if let Some(r) = args.ratios.iter().find(|r| !(**r > 0.0 && **r <= 1.0)) {
        bail!("label ratio {r} must lie in (0, 1]");
    }
    let mut cells = Vec::new();
    for i in 0..args.data.seeds {
        for &r in &args.ratios {
            for &m in &models {
                let mut config = seeded(&base, i, r);
                config.model.model = m;
                config.resolve();
                cells.push(Cell {
                    name: format!("{}-r{r}-s{i}", m.name()),
                    row: m.title().to_string(),
                    column: ratio_label(r),
                    seed: i,
                    config,
                });
            }
        }
    }
    let results = run_cells(&args.data, cells)?;
    let rows: Vec<String> = models.iter().map(|m| m.title().to_string()).collect();
    // Cells run in the order given (the most wanted ratio first, say); the table reads ascending.
    let mut sorted = args.ratios.clone();
    sorted.sort_by(f64::total_cmp);
    sorted.dedup();
    let columns: Vec<String> = sorted.iter().map(|&r| ratio_label(r)).collect();
    let at = if args.ratios.contains(&0.05) { ratio_label(0.05) } else { columns[0].clone() };
    let seeds = args.data.seeds;
    let markdown = format!(
        "### Per class at {at} labels (test scans, mean ± std over {seeds} seed(s), %)\n\n{}\n\
         ### mIoU by label ratio (test scans, mean ± std over {seeds} seed(s), %)\n\n{}",
        tables::class_table(&results, &rows, &at, &class_names(&results)),
        tables::ratio_table(&results, &rows, &columns),
    );
    let json = serde_json::json!({
        "experiment": "label-ratio",
        "summary": tables::summarise(&results, &rows, &columns),
        "cells": results,
    });
    write_tables(&args.data.out, "label_ratio", &markdown, json)
}

pub fn ablation(args: AblationArgs) -> Result<()> {
    let base = base_config(&args.data)?;
    if !(args.ratio > 0.0 && args.ratio <= 1.0) {
        bail!("label ratio {} must lie in (0, 1]", args.ratio);
    }
    // (row, folder, J, K, pim, discriminator); J = 1 takes the 0.2 m kernel, J = 4 the paper's four.
    let variants: [(&str, &str, usize, usize, bool, bool); 6] = [
        ("Without PIM module", "nopim", 4, 16, false, false),
        ("PIM [J=1, K=8]", "j1k8", 1, 8, true, false),
        ("PIM [J=1, K=16]", "j1k16", 1, 16, true, false),
        ("PIM [J=1, K=32]", "j1k32", 1, 32, true, false),
        ("PIM [J=4, K=16]", "j4k16", 4, 16, true, false),
        ("PIM [J=4, K=16] + Dis", "j4k16dis", 4, 16, true, true),
    ];
    let column = ratio_label(args.ratio);
    let mut cells = Vec::new();
    for i in 0..args.data.seeds {
        for (row, folder, j, k, pim, dis) in variants {
            let mut config = seeded(&base, i, args.ratio);
            config.model.model = ModelKind::Gidseg;
            config.preprocess.pim.gammas =
                if j == 1 { vec![25.0] } else { gidseg_geom::pim::gammas_from_radii(&gidseg_geom::pim::DEFAULT_RADII) };
            config.preprocess.pim.kernels = j;
            config.preprocess.neighbors.k = k;
            config.model.pim = pim;
            config.model.discriminator = dis;
            config.resolve();
            config.validate().map_err(anyhow::Error::msg)?;
            cells.push(Cell {
                name: format!("{folder}-s{i}"),
                row: row.to_string(),
                column: column.clone(),
                seed: i,
                config,
            });
        }
    }
    let results = run_cells(&args.data, cells)?;
    let rows: Vec<String> = variants.iter().map(|v| v.0.to_string()).collect();
    let markdown = format!(
        "### GIDSeg's PIM configurations at {column} labels (test scans, mean ± std over {} seed(s), %)\n\n{}",
        args.data.seeds,
        tables::ablation_table(&results, &rows, &column),
    );
    let json = serde_json::json!({
        "experiment": "ablation",
        "summary": tables::summarise(&results, &rows, std::slice::from_ref(&column)),
        "cells": results,
    });
    write_tables(&args.data.out, "ablation", &markdown, json)
}

pub fn run(args: ExperimentArgs) -> Result<()> {
    match args.which {
        Which::LabelRatio(a) => label_ratio(a),
        Which::Ablation(a) => ablation(a),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ratio_labels() {
        assert_eq!(ratio_label(0.05), "5 %");
        assert_eq!(ratio_label(1.0), "100 %");
        assert_eq!(ratio_label(0.005), "0.5 %");
        assert_eq!(ratio_label(0.1), "10 %");
    }
}
