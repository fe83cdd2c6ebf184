//! `gidseg label`: serve the labelling page for scans or clouds, and save the sparse labels painted
//! there where `preprocess.sparse.labels_dir` reads them.

use anyhow::{Context, Result, bail};
use gidseg_geom::config::Config;
use gidseg_geom::units::{Dataset, Unit, schema_for, units_for_input};
use gidseg_label::{Options, Scorer, Session};
use gidseg_model::predict::{Coverage, Predictor};
use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;
use std::sync::Mutex;

#[derive(clap::Args)]
pub struct LabelArgs {
    /// What to label: a scan file, a sequence's velodyne folder, a SemanticKITTI root (with
    /// --sequences), a LAS / LAZ / PLY / Semantic3D file, or a folder of them.
    #[arg(long)]
    pub input: PathBuf,
    /// Label schema (name or YAML file): the classes painted and the raw ids written (default: the
    /// checkpoint's, else the paper's six classes for scans, else the format's own).
    #[arg(long)]
    pub schema: Option<String>,
    /// Where the painted .label files go, in the layout `preprocess.sparse.labels_dir` reads
    /// (DIR/sequences/NN/labels/SCAN.label for scans, DIR/STEM.label for other files).
    #[arg(long, default_value = "sparse-labels")]
    pub labels: PathBuf,
    /// A `gidseg predict` output folder: its predictions are shown (and errors, with ground truth).
    #[arg(long)]
    pub predictions: Option<PathBuf>,
    /// A checkpoint: its predictions and how sure it is of each point, to pick what to label next.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// SemanticKITTI sequences of a dataset root, comma-separated (default: all).
    #[arg(long, value_delimiter = ',')]
    pub sequences: Option<Vec<String>>,
    /// Address to listen on. Anything but a loopback address lets other machines in (with the token).
    #[arg(long, default_value = "127.0.0.1")]
    pub bind: IpAddr,
    /// Port (0: any free one).
    #[arg(long, default_value_t = 0)]
    pub port: u16,
    /// The largest window of scans each side the page may accumulate into one map.
    #[arg(long, default_value_t = 10)]
    pub max_window: usize,
}

/// A checkpoint's predictions and margins for the page.
struct CheckpointScorer(Mutex<Predictor>);

impl Scorer for CheckpointScorer {
    fn score(&self, unit: &Unit, dataset: Dataset) -> Result<(Vec<u16>, Vec<f32>), String> {
        let p = self.0.lock().map_err(|_| "an earlier prediction failed".to_string())?;
        let (pred, margin) = p.predict_unit_with_margin(unit, dataset, Coverage::Full, 0).map_err(|e| e.to_string())?;
        Ok((pred.classes, margin))
    }
}

pub fn run(args: LabelArgs) -> Result<()> {
    let predictor = match &args.checkpoint {
        Some(c) => Some(Predictor::load(c, args.schema.as_deref(), &candle_core::Device::Cpu)?),
        None => None,
    };
    // Scans are found with the checkpoint's settings (its accumulation window), so that it can score them.
    let config = predictor.as_ref().map_or_else(Config::default, |p| p.config.preprocess.clone());
    let schema = match (&predictor, &args.schema) {
        (Some(p), _) => p.schema.clone(),
        (None, Some(s)) => gidseg_io::LabelSchema::load(s)?,
        (None, None) => {
            let units = units_for_input(&args.input, args.sequences.as_deref(), &config)?;
            let Some((dataset, _)) = units.first() else { bail!("{}: nothing to label", args.input.display()) };
            let units: Vec<Unit> = units.iter().map(|(_, u)| u.clone()).collect();
            schema_for(*dataset, &config, &units)?
        }
    };
    let opts = Options {
        input: args.input.clone(),
        sequences: args.sequences.clone(),
        schema,
        labels: args.labels.clone(),
        predictions: args.predictions.clone(),
        config,
        max_window: args.max_window,
    };
    let scorer = predictor.map(|p| Box::new(CheckpointScorer(Mutex::new(p))) as Box<dyn Scorer>);
    let session = Session::open(opts, scorer).map_err(anyhow::Error::msg)?;
    let scans = session.scans();
    if !args.bind.is_loopback() {
        tracing::warn!(
            "listening on {}: other machines can reach the page; only the token keeps them from writing",
            args.bind
        );
        eprintln!("warning: --bind {} lets other machines reach the page (the token still guards it)", args.bind);
    }
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get()).min(4);
    let server = gidseg_label::spawn(session, SocketAddr::new(args.bind, args.port), threads)
        .with_context(|| format!("listening on {}:{}", args.bind, args.port))?;
    let (tx, rx) = std::sync::mpsc::channel();
    ctrlc::set_handler(move || {
        let _ = tx.send(());
    })
    .context("installing the Ctrl-C handler")?;
    println!("gidseg label: {scans} scan(s); labels are saved under {}", args.labels.display());
    println!("open {}", server.url());
    println!("(Ctrl-C stops the server; every stroke is saved when it ends)");
    let _ = rx.recv();
    server.stop().context("stopping the server")?;
    println!("stopped; labels are in {}", args.labels.display());
    Ok(())
}
