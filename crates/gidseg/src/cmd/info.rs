//! `gidseg info`: what a point-cloud file holds.

use anyhow::Result;
use gidseg_io::{Format, LabelSchema, PointCloud, schema::IGNORE};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct InfoArgs {
    /// The point-cloud file (.bin, .pcd.bin, .txt, .las, .laz, .ply).
    pub path: PathBuf,
    /// A separate label file for it (SemanticKITTI .label, Semantic3D .labels).
    #[arg(long)]
    pub labels: Option<PathBuf>,
    /// Label schema: semantic-kitti, semantic-kitti-6, semantic3d, asprs, or a schema YAML path.
    /// Default: from the format (semantic-kitti for .label, asprs for LAS/LAZ, semantic3d for .labels).
    #[arg(long)]
    pub schema: Option<String>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Info {
    path: String,
    format: String,
    points: usize,
    non_finite: usize,
    bbox_min: Option<[f64; 3]>,
    bbox_max: Option<[f64; 3]>,
    intensity_min: Option<f32>,
    intensity_max: Option<f32>,
    has_rgb: bool,
    schema: Option<String>,
    /// Name -> points: the schema's category names where it defines categories (semantic-kitti-6),
    /// else the raw label names, so a file's own classes are shown as it stores them.
    labels: BTreeMap<String, usize>,
    /// Training class name -> points, through the schema's learning map.
    classes: BTreeMap<String, usize>,
    /// The training classes in the schema's order, for the text table.
    #[serde(skip)]
    class_order: Vec<String>,
    /// Points whose label the schema ignores (unlabeled, outlier, noise...).
    ignored: usize,
    /// Raw label id -> (name, points), as stored in the file.
    raw_labels: BTreeMap<u32, (String, usize)>,
    /// LAS / LAZ only: the header (version, point format, scale, offset, CRS, extra dimensions,
    /// VLRs) and the stored 16-bit intensity range.
    #[serde(skip_serializing_if = "Option::is_none")]
    las: Option<LasInfo>,
}

#[derive(Serialize)]
struct LasInfo {
    #[serde(flatten)]
    header: gidseg_io::lasfile::LasHeader,
    intensity_raw_min: Option<u16>,
    intensity_raw_max: Option<u16>,
}

pub fn run(args: InfoArgs) -> Result<()> {
    let format = Format::detect(&args.path)?;
    let mut cloud: PointCloud = gidseg_io::read_cloud(&args.path)?;
    let mut label_format = format;
    if let Some(lp) = &args.labels {
        label_format = Format::detect(lp)?;
        cloud.labels = Some(gidseg_io::read_labels(lp, cloud.len())?);
    }
    let non_finite = cloud.count_non_finite();
    if non_finite > 0 {
        tracing::warn!("{}: {non_finite} points with non-finite coordinates", args.path.display());
    }
    // Bounds in the file's own frame (the cloud stores xyz relative to its f64 origin).
    let bounds = cloud.bounds().map(|b| {
        let world = |v: [f32; 3]| -> [f64; 3] { std::array::from_fn(|a| cloud.origin[a] + v[a] as f64) };
        (world(b.min), world(b.max))
    });
    let irange = cloud.intensity_range();
    let mut info = Info {
        path: args.path.display().to_string(),
        format: format.name(),
        points: cloud.len(),
        non_finite,
        bbox_min: bounds.map(|b| b.0),
        bbox_max: bounds.map(|b| b.1),
        intensity_min: irange.map(|r| r.0),
        intensity_max: irange.map(|r| r.1),
        has_rgb: cloud.rgb.is_some(),
        schema: None,
        labels: BTreeMap::new(),
        classes: BTreeMap::new(),
        class_order: Vec::new(),
        ignored: 0,
        raw_labels: BTreeMap::new(),
        las: match format {
            // The reader maps the stored u16 to [0, 1] by / 65535, which the product undoes exactly.
            Format::Las { .. } => Some(LasInfo {
                header: gidseg_io::lasfile::describe(&args.path)?,
                intensity_raw_min: irange.map(|r| (r.0 * 65535.0).round() as u16),
                intensity_raw_max: irange.map(|r| (r.1 * 65535.0).round() as u16),
            }),
            _ => None,
        },
    };
    if let Some(labels) = &cloud.labels {
        let schema_name = args.schema.clone().unwrap_or_else(|| label_format.default_schema().to_string());
        let schema = LabelSchema::load(&schema_name)?;
        let label_path = args.labels.clone().unwrap_or_else(|| args.path.clone());
        let classes = schema.map_labels(&label_path, labels)?;
        let mut raw_counts: BTreeMap<u32, usize> = BTreeMap::new();
        for &l in labels {
            *raw_counts.entry(gidseg_io::semantic_id(l)).or_default() += 1;
        }
        info.raw_labels = raw_counts.into_iter().map(|(id, n)| (id, (schema.raw_name(id), n))).collect();
        let mut class_counts = vec![0usize; schema.num_classes()];
        for c in classes {
            if c == IGNORE {
                info.ignored += 1;
            } else {
                class_counts[c as usize] += 1;
            }
        }
        info.classes = schema.classes().iter().zip(class_counts).map(|(c, n)| (c.name.clone(), n)).collect();
        info.class_order = schema.class_names().iter().map(|s| s.to_string()).collect();
        info.labels = if schema.defines_categories() {
            info.classes.clone()
        } else {
            let mut by_name = BTreeMap::new();
            for (name, n) in info.raw_labels.values() {
                *by_name.entry(name.clone()).or_default() += n;
            }
            by_name
        };
        info.schema = Some(schema.name.clone());
    }
    if args.json {
        println!("{}", serde_json::to_string(&info)?);
    } else {
        print_text(&info);
    }
    Ok(())
}

fn print_text(info: &Info) {
    println!("file        {}", info.path);
    println!("format      {}", info.format);
    println!("points      {}", info.points);
    println!("non-finite  {}", info.non_finite);
    if let (Some(lo), Some(hi)) = (info.bbox_min, info.bbox_max) {
        println!("bbox min    {:.3} {:.3} {:.3}", lo[0], lo[1], lo[2]);
        println!("bbox max    {:.3} {:.3} {:.3}", hi[0], hi[1], hi[2]);
    }
    if let (Some(lo), Some(hi)) = (info.intensity_min, info.intensity_max) {
        println!("intensity   {lo:.4} .. {hi:.4}");
    }
    println!("rgb         {}", if info.has_rgb { "yes" } else { "no" });
    if let Some(las) = &info.las {
        let h = &las.header;
        println!(
            "las         version {}, point format {}{}",
            h.version,
            h.point_format,
            if h.compressed { ", LAZ" } else { "" }
        );
        println!("scale       {} {} {}", h.scale[0], h.scale[1], h.scale[2]);
        println!("offset      {} {} {}", h.offset[0], h.offset[1], h.offset[2]);
        println!("crs         {}", h.crs.as_deref().unwrap_or("none given"));
        println!("units       {}", h.units);
        if let (Some(lo), Some(hi)) = (las.intensity_raw_min, las.intensity_raw_max) {
            println!("intensity16 {lo} .. {hi} (as stored)");
        }
        println!(
            "extra dims  {}",
            if h.extra_dimensions.is_empty() { "none".to_string() } else { h.extra_dimensions.join(", ") }
        );
        for r in &h.records {
            println!("  record    {r}");
        }
    }
    if let Some(schema) = &info.schema {
        println!("labels      schema {schema}");
        println!("  {:>6}  {:<22} {:>10}", "raw id", "name", "points");
        for (id, (name, n)) in &info.raw_labels {
            println!("  {id:>6}  {name:<22} {n:>10}");
        }
        println!("  training classes:");
        for name in &info.class_order {
            let n = &info.classes[name];
            let pct = 100.0 * *n as f64 / info.points.max(1) as f64;
            println!("  {:<30} {n:>10}  {pct:5.1} %", name);
        }
        println!("  {:<30} {:>10}", "(ignored)", info.ignored);
    }
}
