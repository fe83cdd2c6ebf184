//! `gidseg bench`: timings of the pipeline's stages on real data, with the Python yardsticks beside.

use anyhow::{Context, Result, bail};
use gidseg_geom::bench::{BenchReport, STEPS};
use gidseg_geom::config::Config;
use serde_json::json;
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub command: BenchCommand,
}

#[derive(clap::Subcommand)]
pub enum BenchCommand {
    /// Time the preprocessing of one scan step by step (window 0, as the reference does).
    Preprocess(PreprocessBenchArgs),
}

#[derive(clap::Args)]
pub struct PreprocessBenchArgs {
    /// The scan (any format gidseg reads; the yardstick takes KITTI .bin).
    #[arg(long)]
    pub scan: PathBuf,
    /// Threads to time with (default: 1 and 2).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Timed runs after one warm-up; medians are reported.
    #[arg(long, default_value_t = 21)]
    pub runs: usize,
    /// Print one JSON object instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Preprocessing config (TOML); default: the paper's.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// A Python with numpy and scipy: also runs the yardstick (`--reference`) on the scan in the
    /// same sitting and prints the ratios.
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// The yardstick script.
    #[arg(long, default_value = "../shared/bench/preprocess_ref.py")]
    pub reference: PathBuf,
}

pub fn run(args: BenchArgs) -> Result<()> {
    match args.command {
        BenchCommand::Preprocess(a) => preprocess(a),
    }
}

/// The yardstick's step names, in [`STEPS`] order.
const PY_STEPS: [&str; 8] = ["crop", "vox01", "vox02", "sample", "tree01", "knn16", "rbf", "bcast"];

/// Runs `preprocess_ref.py --variants scipy` and reads its median column: step -> ms.
fn python_reference(py: &PathBuf, script: &PathBuf, scan: &PathBuf, runs: usize) -> Result<BTreeMap<String, f64>> {
    let out = std::process::Command::new(py)
        .arg(script)
        .arg(scan)
        .args(["--variants", "scipy", "--runs", &runs.max(5).to_string()])
        .output()
        .with_context(|| format!("cannot run {} {}", py.display(), script.display()))?;
    if !out.status.success() {
        bail!("{}: {}", script.display(), String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or("failed"));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let mut steps = BTreeMap::new();
    for line in text.lines() {
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        if cells.len() >= 3 && (PY_STEPS.contains(&cells[1]) || cells[1] == "total") {
            let ms = cells[2].split_whitespace().next().and_then(|v| v.parse::<f64>().ok());
            if let Some(ms) = ms {
                steps.insert(cells[1].to_string(), ms);
            }
        }
    }
    if !steps.contains_key("total") {
        bail!("{}: no timing table in its output", script.display());
    }
    Ok(steps)
}

fn preprocess(args: PreprocessBenchArgs) -> Result<()> {
    let cfg = match &args.config {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    let cloud = gidseg_io::read_cloud(&args.scan)?;
    let threads = args.threads.map_or_else(|| vec![1, 2], |t| vec![t]);
    let mut reports: Vec<BenchReport> = Vec::new();
    for &t in &threads {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(t).build().context("cannot start threads")?;
        reports.push(pool.install(|| gidseg_geom::bench::bench(&cloud, &cfg, args.runs))?);
    }
    let py = match &args.python {
        Some(p) => Some(python_reference(p, &args.reference, &args.scan, args.runs)?),
        None => None,
    };
    let py_ms = |i: usize| py.as_ref().and_then(|p| p.get(PY_STEPS[i]).copied());
    let first = &reports[0];
    if args.json {
        let steps =
            |r: &BenchReport| r.steps.iter().map(|(s, v)| (s.clone(), json!(v))).collect::<serde_json::Map<_, _>>();
        let mut obj = json!({
            "scan": args.scan.display().to_string(),
            "threads": first.threads,
            "runs": first.runs,
            "total_ms": first.total_ms,
            "steps": steps(first),
            "sizes": first.sizes,
            "by_threads": reports.iter().map(|r| json!({"threads": r.threads, "total_ms": r.total_ms, "steps": steps(r)})).collect::<Vec<_>>(),
        });
        if let Some(p) = &py {
            obj["python_scipy_ms"] = json!(p);
            obj["speedup"] = json!(p["total"] / first.total_ms);
        }
        println!("{obj}");
        return Ok(());
    }
    let s = first.sizes;
    println!(
        "{}: {} points, cropped {}, 0.1 m voxels {}, 0.2 m voxels {}, samples {}, mean valid neighbours {:.2}",
        args.scan.display(),
        s.raw,
        s.cropped,
        s.dense_voxels,
        s.global_voxels,
        s.samples,
        s.mean_valid_neighbors
    );
    println!("milliseconds, median of {} runs after one warm-up", first.runs);
    let mut head = String::from("| step |");
    let mut rule = String::from("|---|");
    for r in &reports {
        head += &format!(" {} thread{} |", r.threads, if r.threads == 1 { "" } else { "s" });
        rule += "---:|";
    }
    if py.is_some() {
        head += " python scipy | speedup (1 thread) |";
        rule += "---:|---:|";
    }
    println!("{head}\n{rule}");
    for (i, step) in STEPS.iter().enumerate() {
        let mut row = format!("| {step} |");
        for r in &reports {
            row += &format!(" {:.3} |", r.steps[i].1);
        }
        if let Some(p) = py_ms(i) {
            row += &format!(" {p:.2} | {:.1}x |", p / first.steps[i].1);
        }
        println!("{row}");
    }
    let mut row = String::from("| **total** |");
    for r in &reports {
        row += &format!(" **{:.3}** |", r.total_ms);
    }
    if let Some(p) = py.as_ref().and_then(|p| p.get("total")) {
        row += &format!(" **{p:.2}** | **{:.1}x** |", p / first.total_ms);
    }
    println!("{row}");
    Ok(())
}
