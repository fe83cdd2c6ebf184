//! `gidseg tsne`: a t-SNE picture of what the network learned (the paper's Fig. 7): the features of
//! the second-to-last Seg MLP layer of one scan's voxels, a seeded subsample of each ground-truth
//! class, embedded in 2-D and coloured by class.
//!
//! The scan is prepared as prediction prepares it (the checkpoint's preprocessing), the network runs
//! on a tiling of N_v-voxel samples that covers every voxel (as `predict --coverage full`), and each
//! voxel keeps the features of the first sample that holds it. Voxels take the majority class of
//! their labelled points; unlabelled ones are left out.

use anyhow::{Context, Result, bail};
use gidseg_geom::prepare::{Tiling, prepare_unit};
use gidseg_geom::sample::tile_cover;
use gidseg_geom::units::units_for_input;
use gidseg_io::schema::IGNORE;
use gidseg_model::dataset::{gather_sample, to_input};
use gidseg_model::infer::voxel_order;
use gidseg_model::predict::Predictor;
use gidseg_model::step::{side_by_side, worker_pools};
use gidseg_viz::heatmap::thousands;
use gidseg_viz::tsne::{TsneParams, embed, scatter, subsample_per_class};
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Debug, Clone)]
pub struct TsneArgs {
    /// A checkpoint written by `gidseg train` (RUN/best.safetensors).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// One labelled scan or cloud: a scan of a SemanticKITTI sequence (labels from ../labels/), a
    /// LAS / LAZ file (its classification) or a labelled PLY.
    #[arg(long)]
    pub input: PathBuf,
    /// Voxels drawn of each class (all of a class that has fewer).
    #[arg(long, default_value_t = 300)]
    pub per_class: usize,
    /// The PNG to write (atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the network's samples, the subsample, the embedding's start and the drawing order:
    /// the same seed, the same picture.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// t-SNE perplexity (lowered for small subsamples).
    #[arg(long, default_value_t = 30.0)]
    pub perplexity: f32,
    /// t-SNE iterations.
    #[arg(long, default_value_t = 1000)]
    pub iterations: usize,
    /// Label schema (name or YAML file) when the checkpoint's config names none.
    #[arg(long)]
    pub schema: Option<String>,
}

/// What `tsne` did.
pub struct TsneSummary {
    pub voxels: usize,
    pub drawn: usize,
    pub dims: usize,
    pub network_s: f64,
    pub tsne_s: f64,
}

/// Features of every voxel of the scan (row-major, `dims` a row) and each voxel's class.
fn voxel_features(args: &TsneArgs, predictor: &Predictor) -> Result<(Vec<f32>, usize, Vec<u16>, String)> {
    // The voxels' dense classes colour the picture; the training's own sparse label files
    // (`sparse.labels_dir`) are not needed for it.
    let mut cfg = predictor.config.preprocess.clone();
    cfg.sparse.labels_dir = None;
    let cfg = &cfg;
    let units = units_for_input(&args.input, None, cfg)?;
    let (dataset, unit) = match units.as_slice() {
        [one] => one.clone(),
        _ => bail!("{}: give one scan or cloud, not {} of them", args.input.display(), units.len()),
    };
    let prepared = prepare_unit(&unit, dataset, cfg, &predictor.schema, true, Tiling::Tiles)?;
    let n_v = cfg.sample.n_v;
    let device = &predictor.device;
    let (mut features, mut classes, mut dims) = (Vec::new(), Vec::new(), 0);
    for (i, part) in prepared.parts.iter().enumerate() {
        let scan = &part.scan;
        if scan.is_empty() {
            continue;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
        rng.set_stream(i as u64);
        let tiles: Vec<Vec<u32>> =
            tile_cover(scan.len(), n_v, &mut rng).into_iter().map(|t| voxel_order(t.voxel)).collect();
        let pools = worker_pools(tiles.len()).context("starting the network's workers")?;
        let run = |voxel: &Vec<u32>| -> candle_core::Result<Vec<Vec<f32>>> {
            let rows = gather_sample(scan, voxel, &predictor.net.config, None);
            let input = to_input(std::slice::from_ref(&rows), scan.pim_dim(), scan.k, device)?;
            predictor.net.forward(&input, None)?.seg_features.to_vec2::<f32>()
        };
        let outputs = side_by_side(&pools, tiles.iter().collect(), run);
        let mut own: Vec<Option<Vec<f32>>> = vec![None; scan.len()];
        for (out, voxel) in outputs.into_iter().zip(&tiles) {
            let out = out.with_context(|| format!("running the network on {}", unit.id))?;
            for (f, &v) in out.into_iter().zip(voxel) {
                own[v as usize].get_or_insert(f);
            }
        }
        for (v, f) in own.into_iter().enumerate() {
            let f = f.with_context(|| format!("voxel {v} of {} was in no sample", unit.id))?;
            dims = f.len();
            features.extend(f);
            classes.push(scan.labels[v]);
        }
    }
    if classes.iter().all(|&c| c == IGNORE) {
        bail!(
            "{}: no labelled voxel (t-SNE colours the features by their ground-truth class; a scan needs \
             its ../labels/NAME.label, a LAS file its classification, a PLY a label property)",
            args.input.display()
        );
    }
    Ok((features, dims, classes, unit.id))
}

/// Runs the network and t-SNE and writes the picture.
pub fn tsne_picture(args: &TsneArgs) -> Result<TsneSummary> {
    if args.per_class == 0 {
        bail!("--per-class must be at least 1");
    }
    let device = candle_core::Device::Cpu;
    let predictor = Predictor::load(&args.checkpoint, args.schema.as_deref(), &device)?;
    let t0 = Instant::now();
    let (features, dims, classes, id) = voxel_features(args, &predictor)?;
    let network_s = t0.elapsed().as_secs_f64();
    let pick = subsample_per_class(&classes, args.per_class, args.seed);
    if pick.len() < 8 {
        bail!("{}: only {} labelled voxels, too few for t-SNE (8 at least)", args.input.display(), pick.len());
    }
    let sub: Vec<f32> = pick.iter().flat_map(|&i| features[i * dims..(i + 1) * dims].iter().copied()).collect();
    let sub_classes: Vec<u16> = pick.iter().map(|&i| classes[i]).collect();
    let t1 = Instant::now();
    let params = TsneParams { perplexity: args.perplexity, iterations: args.iterations, theta: 0.5, seed: args.seed };
    let points = embed(&sub, dims, &params)?;
    let tsne_s = t1.elapsed().as_secs_f64();
    let title = format!(
        "t-SNE of the Seg features ({dims}-d, second-to-last layer) of {id}: up to {} voxels a class, seed {}",
        args.per_class, args.seed
    );
    let s = scatter(&points, &sub_classes, &predictor.schema, &title, args.seed)?;
    s.canvas.save_png(&args.out)?;
    Ok(TsneSummary { voxels: classes.len(), drawn: pick.len(), dims, network_s, tsne_s })
}

pub fn run(args: TsneArgs) -> Result<()> {
    let s = tsne_picture(&args)?;
    println!(
        "wrote {}: t-SNE of {} of {} voxels ({}-d features; network {:.1} s, t-SNE {:.1} s)",
        args.out.display(),
        thousands(s.drawn as u64),
        thousands(s.voxels as u64),
        s.dims,
        s.network_s,
        s.tsne_s
    );
    Ok(())
}
