//! `gidseg render`: a picture of one scan or cloud, a range view or a bird's-eye view, coloured by
//! ground truth, prediction and errors.

use anyhow::{Context, Result, bail};
use gidseg_io::{Format, LabelSchema};
use gidseg_viz::project::{BevView, RangeView, View};
use gidseg_viz::render::{Scene, render};
use gidseg_viz::{heatmap::thousands, labels};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ViewArg {
    /// The spherical range view of a spinning LiDAR (SemanticKITTI's projection).
    Range,
    /// Top-down, the highest point of each pixel on top.
    Bev,
}

#[derive(clap::Args, Debug, Clone)]
pub struct RenderArgs {
    /// The scan or cloud: a KITTI .bin, a nuScenes .pcd.bin, LAS / LAZ, PLY or Semantic3D .txt.
    #[arg(long)]
    pub input: PathBuf,
    /// Ground-truth labels: a .label / .labels file or a labelled cloud (default: the cloud's own
    /// labels where it carries them, as a LAS classification or a PLY label property).
    #[arg(long)]
    pub labels: Option<PathBuf>,
    /// Predicted labels (raw ids, as `gidseg predict` writes them): a .label / .labels file or a
    /// labelled cloud. With ground truth too the picture has three panels: ground truth,
    /// prediction, errors (wrong points red, ignored grey).
    #[arg(long)]
    pub pred: Option<PathBuf>,
    /// Label schema that names and colours the classes: semantic-kitti, semantic-kitti-6,
    /// semantic3d, asprs, or a schema YAML path (default: with --pred, the schema of the checkpoint
    /// that wrote it, from its predict_report.json; else from the labels' format, as `info`).
    #[arg(long)]
    pub schema: Option<String>,
    /// The PNG to write (atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Range view or bird's-eye view (default: the range view for a scan seen from its sensor, the
    /// bird's-eye view for a tile or map without the sensor in it, such as an airborne LAS tile).
    #[arg(long, value_enum)]
    pub view: Option<ViewArg>,
    /// Range view: beams (rows of the projection).
    #[arg(long, default_value_t = 64)]
    pub beams: u32,
    /// Range view: azimuth steps (columns).
    #[arg(long, default_value_t = 2048)]
    pub columns: u32,
    /// Range view: upper edge of the vertical field of view, degrees.
    #[arg(long, default_value_t = 3.0, allow_hyphen_values = true)]
    pub fov_up: f64,
    /// Range view: lower edge of the vertical field of view, degrees.
    #[arg(long, default_value_t = -25.0, allow_hyphen_values = true)]
    pub fov_down: f64,
    /// Range view: pixels each projection row is drawn high.
    #[arg(long, default_value_t = 4)]
    pub row_scale: u32,
    /// Bird's-eye view: metres from the centre to each side (default: 40 around the sensor of a
    /// scan, the whole cloud for a tile without the sensor in it).
    #[arg(long)]
    pub extent: Option<f64>,
    /// Bird's-eye view: pixels a side of each panel (default: 800 around a sensor; for a tile, about
    /// one point a pixel, 256 to 2048).
    #[arg(long)]
    pub pixels: Option<u32>,
}

impl RenderArgs {
    /// Arguments for a render of `input` with the defaults of the command line.
    pub fn new(input: &Path, out: &Path, view: ViewArg) -> RenderArgs {
        RenderArgs {
            input: input.to_path_buf(),
            labels: None,
            pred: None,
            schema: None,
            out: out.to_path_buf(),
            view: Some(view),
            beams: 64,
            columns: 2048,
            fov_up: 3.0,
            fov_down: -25.0,
            row_scale: 4,
            extent: None,
            pixels: None,
        }
    }
}

/// What a render drew, for the one-line summary.
pub struct RenderSummary {
    pub width: u32,
    pub height: u32,
    pub points: usize,
    pub filled: usize,
    pub grid: (u32, u32),
    pub panels: Vec<String>,
    pub classes: Vec<String>,
    pub view: ViewArg,
}

/// `input_schema`: the schema of the checkpoint that wrote the input, where the input is itself a
/// prediction shown alone (see [`render_picture`]).
fn schema_name(args: &RenderArgs, own_labels: bool, input_schema: Option<String>) -> Result<String> {
    if let Some(s) = &args.schema {
        return Ok(s.clone());
    }
    let pred_schema = args.pred.as_deref().and_then(super::predict::prediction_schema).map(|(name, _)| name);
    if let Some(name) = pred_schema.or(input_schema) {
        return Ok(name);
    }
    let from = args.labels.as_deref().or(args.pred.as_deref()).or(own_labels.then_some(args.input.as_path()));
    Ok(match from {
        Some(p) => Format::detect(p)?.default_schema().to_string(),
        None => Format::detect(&args.input)?.default_schema().to_string(),
    })
}

/// The view asked for, else the range view for a scan seen from its sensor and the bird's-eye view
/// for a tile or map without the sensor in it.
fn view_of(args: &RenderArgs, cloud: &gidseg_io::PointCloud) -> Result<View> {
    let sensor_view = || if gidseg_viz::project::holds_sensor(cloud) { ViewArg::Range } else { ViewArg::Bev };
    Ok(match args.view.unwrap_or_else(sensor_view) {
        ViewArg::Range => {
            if args.beams == 0 || args.columns == 0 || args.beams > 1024 || args.columns > 16384 {
                bail!("--beams must be 1..1024 and --columns 1..16384, not {} and {}", args.beams, args.columns);
            }
            let ordered = args.fov_up.is_finite() && args.fov_down.is_finite() && args.fov_up > args.fov_down;
            if !ordered || args.fov_up > 90.0 || args.fov_down < -90.0 {
                bail!(
                    "--fov-up ({}) must lie above --fov-down ({}), both within +-90 degrees",
                    args.fov_up,
                    args.fov_down
                );
            }
            if !(1..=32).contains(&args.row_scale) {
                bail!("--row-scale must be 1..32, not {}", args.row_scale);
            }
            View::Range(RangeView {
                rows: args.beams,
                columns: args.columns,
                fov_up: args.fov_up,
                fov_down: args.fov_down,
                row_scale: args.row_scale,
                column_scale: 1,
            })
        }
        ViewArg::Bev => {
            if let Some(p) = args.pixels.filter(|p| !(16..=8192).contains(p)) {
                bail!("--pixels must be 16..8192, not {p}");
            }
            if let Some(e) = args.extent.filter(|e| !(e.is_finite() && *e > 0.0)) {
                bail!("--extent must be a positive number of metres, not {e}");
            }
            View::Bev(BevView::around(cloud, args.extent, args.pixels))
        }
    })
}

/// Reads the inputs, draws, writes the PNG.
pub fn render_picture(args: &RenderArgs) -> Result<RenderSummary> {
    let cloud = gidseg_io::read_cloud(&args.input)?;
    let own_labels = args.labels.is_none() && cloud.labels.is_some();
    // A cloud that `gidseg predict` wrote (its predict_report.json beside it) shown alone: its
    // labels are the prediction, read with the schema of the checkpoint that wrote them.
    let input_schema = (own_labels && args.pred.is_none())
        .then(|| super::predict::prediction_schema(&args.input).map(|(name, _)| name))
        .flatten();
    let as_prediction = input_schema.is_some();
    let schema = LabelSchema::load(&schema_name(args, own_labels, input_schema)?)?;
    let own = || labels::classes(&schema, &args.input, cloud.labels.as_deref().unwrap_or_default());
    let truth = match (&args.labels, own_labels && !as_prediction) {
        (Some(path), _) => Some(labels::read_classes(&schema, path, cloud.len())?),
        (None, true) => Some(own()?),
        (None, false) => None,
    };
    let pred = match &args.pred {
        Some(path) => Some(labels::read_classes(&schema, path, cloud.len())?),
        None if as_prediction => Some(own()?),
        None => None,
    };
    let view = view_of(args, &cloud)?;
    let name = args.input.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let title = if truth.is_some() || pred.is_some() {
        format!("{name}: {}, schema {}", view.describe(), schema.name)
    } else {
        format!("{name}: {}", view.describe())
    };
    let scene = Scene { cloud: &cloud, truth: truth.as_deref(), pred: pred.as_deref(), schema: &schema, title };
    let r = render(&scene, &view).with_context(|| format!("rendering {}", args.input.display()))?;
    r.canvas.save_png(&args.out)?;
    Ok(RenderSummary {
        width: r.canvas.width(),
        height: r.canvas.height(),
        points: cloud.len(),
        filled: r.filled_pixels,
        grid: view.grid(),
        panels: r.panels.iter().map(|p| p.title.clone()).collect(),
        classes: r.classes.iter().map(|&c| schema.classes()[c as usize].name.clone()).collect(),
        view: if matches!(view, View::Range(_)) { ViewArg::Range } else { ViewArg::Bev },
    })
}

pub fn run(args: RenderArgs) -> Result<()> {
    let s = render_picture(&args)?;
    let view = match s.view {
        ViewArg::Range => "range view",
        ViewArg::Bev => "bird's-eye view",
    };
    let total = s.grid.0 as usize * s.grid.1 as usize;
    let share = s.filled as f64 / total.max(1) as f64;
    println!(
        "wrote {} ({} x {}): {view} of {} points, {} of {} x {} pixels filled ({:.1} %); panels: {}; classes: {}",
        args.out.display(),
        s.width,
        s.height,
        thousands(s.points as u64),
        thousands(s.filled as u64),
        s.grid.0,
        s.grid.1,
        100.0 * s.filled as f64 / total.max(1) as f64,
        s.panels.join(" | "),
        if s.classes.is_empty() { "none (coloured by remission)".to_string() } else { s.classes.join(", ") },
    );
    if share < NEARLY_EMPTY {
        let other = match s.view {
            ViewArg::Range => "--view bev (a cloud not seen from one spinning sensor at the origin)",
            ViewArg::Bev => "a smaller --pixels or another --extent",
        };
        eprintln!("warning: {}: only {:.2} % of the pixels are drawn; try {other}", args.out.display(), 100.0 * share);
    }
    Ok(())
}

/// Below this share of filled pixels a picture shows next to nothing, and the run says so.
const NEARLY_EMPTY: f64 = 0.01;
