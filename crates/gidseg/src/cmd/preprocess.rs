//! `gidseg preprocess`: a dataset's scans (or sub-maps) into the network's cache, incrementally.

use anyhow::{Context, Result, bail};
use gidseg_geom::cache::{self, Outcome};
use gidseg_geom::config::Config;
use gidseg_geom::units::{self, Dataset};
use std::path::PathBuf;

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum DatasetArg {
    /// ROOT/sequences/NN/{velodyne,labels,poses.txt,calib.txt}
    SemanticKitti,
    /// ROOT/*.txt with *.labels beside them
    Semantic3d,
    /// ROOT/*.las, *.laz
    Las,
    /// ROOT/*.ply
    Ply,
}

impl From<DatasetArg> for Dataset {
    fn from(d: DatasetArg) -> Dataset {
        match d {
            DatasetArg::SemanticKitti => Dataset::SemanticKitti,
            DatasetArg::Semantic3d => Dataset::Semantic3d,
            DatasetArg::Las => Dataset::Las,
            DatasetArg::Ply => Dataset::Ply,
        }
    }
}

#[derive(clap::Args)]
pub struct PreprocessArgs {
    /// The dataset's layout.
    #[arg(long, value_enum, required_unless_present = "merge")]
    pub dataset: Option<DatasetArg>,
    /// The dataset's folder, or one file of a pose-less dataset (LAS / LAZ, PLY, Semantic3D).
    #[arg(long, required_unless_present = "merge")]
    pub root: Option<PathBuf>,
    /// SemanticKITTI sequences to process, comma-separated (default: every sequence under ROOT).
    #[arg(long, value_delimiter = ',')]
    pub sequences: Option<Vec<String>>,
    /// Config (TOML): a run config (its `[preprocess]` section, as in configs/) or a bare
    /// preprocessing config; without it, the paper's defaults. Its `sparse` keys choose the
    /// annotations: `ratio` of each class's labelled points (1.0: every labelled point, as for a
    /// tile classified by hand), `labels_dir` a folder of your own sparse .label files instead,
    /// `export = true` writes the annotations used under CACHE/sparse/ (docs/formats.md).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The cache folder (made if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Scans processed at once (default: every core).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Do only shard I of N (1-based: `--shard 3/8`): every N-th unit of the sorted list, so that
    /// N jobs with the same arguments (a Slurm array, GNU parallel, N machines on one file system)
    /// do the whole run between them. Each records its units in OUT/manifest.part-I-of-N.json;
    /// the last to finish merges the parts into OUT/manifest.json.
    #[arg(long, conflicts_with = "merge")]
    pub shard: Option<units::Shard>,
    /// Only merge the finished shards' manifest parts in OUT into OUT/manifest.json (what the last
    /// shard does by itself); an error names the shard that has not finished.
    #[arg(long)]
    pub merge: bool,
}

/// The preprocessing settings of a config file: a run config's `[preprocess]` section, or the
/// whole file where it is a bare preprocessing config.
pub fn load_preprocess_config(path: &std::path::Path) -> Result<Config> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let is_run_config = text.parse::<toml::Table>().map(|t| t.contains_key("preprocess")).unwrap_or(false);
    if is_run_config {
        Ok(gidseg_model::run::RunConfig::parse(path, &text).map_err(anyhow::Error::msg)?.preprocess)
    } else {
        Ok(Config::parse(path, &text)?)
    }
}

pub fn run(args: PreprocessArgs) -> Result<()> {
    if args.merge {
        return match cache::merge(&args.out)? {
            cache::Merge::Done { shards, entries } => {
                println!("merged {shards} shards into {}: {entries} units", args.out.join(cache::MANIFEST).display());
                Ok(())
            }
            cache::Merge::Waiting(why) => bail!("{}: cannot merge: {why}", args.out.display()),
        };
    }
    let cfg = match &args.config {
        Some(p) => load_preprocess_config(p)?,
        None => Config::default(),
    };
    let (Some(dataset), Some(root)) = (args.dataset, args.root.as_ref()) else {
        bail!("--dataset and --root are needed unless --merge")
    };
    let dataset: Dataset = dataset.into();
    let units = units::discover(dataset, root, args.sequences.as_deref(), &cfg)?;
    units::check_sparse_files(&cfg, dataset, &units)?;
    if units.is_empty() {
        bail!("{}: no {} data found", root.display(), dataset.name());
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.jobs.unwrap_or(0))
        .build()
        .context("cannot start the worker threads")?;
    let mine = args.shard.map_or(units.len(), |s| s.select(&units).count());
    let bar = indicatif::ProgressBar::new(mine as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} scans, {per_sec}, ETA {eta} {msg}",
        )
        .expect("a valid template"),
    );
    let summary = pool.install(|| {
        cache::run(&units, dataset, &cfg, &args.out, args.shard, &|r| {
            if let Outcome::Failed(msg) = &r.outcome {
                bar.suspend(|| eprintln!("failed: {}: {msg}", r.id));
            }
            bar.set_message(r.id.clone());
            bar.inc(1);
        })
    })?;
    bar.finish_and_clear();
    if let Some(shard) = summary.shard {
        print!("shard {shard}: ");
    }
    println!(
        "{} {}: {} done, {} skipped (already current), {} failed; {} points -> {} voxels in {} cache entries; {:.1} s",
        summary.units,
        if dataset == Dataset::SemanticKitti { "scans" } else { "files" },
        summary.done,
        summary.skipped,
        summary.failed.len(),
        summary.points,
        summary.voxels,
        summary.entries,
        summary.seconds
    );
    if summary.skipped == summary.units {
        println!("every entry in {} is current: nothing to do", args.out.display());
    }
    if let Some(shard) = summary.shard {
        let part = cache::part_path(&args.out, shard);
        if summary.merged {
            println!(
                "recorded in {}; all {} shards' parts merged into {}",
                part.display(),
                shard.count(),
                args.out.join(cache::MANIFEST).display()
            );
        } else {
            println!("recorded in {}; the last shard to finish merges the parts", part.display());
        }
    }
    for (id, msg) in &summary.failed {
        println!("failed: {id}: {msg}");
    }
    if !summary.failed.is_empty() {
        bail!("{} of {} units failed (see above); the cache holds the rest", summary.failed.len(), summary.units);
    }
    Ok(())
}
