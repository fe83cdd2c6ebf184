//! Renders of one cloud in a range view or a bird's-eye view: coloured by ground-truth class, by
//! predicted class, and by error (wrong violet, ignored grey), with a legend of the classes present.
//!
//! With ground truth and a prediction the picture has three panels (ground truth, prediction,
//! errors); with one of them one panel; with neither one panel of remission. Range-view panels are
//! stacked, bird's-eye panels stand side by side; the legend is a column on the right.

use crate::canvas::{Align, Canvas, INK, WHITE};
use crate::error::{Error, Result};
use crate::heatmap::thousands;
use crate::legend::{self, LegendEntry};
use crate::project::View;
use gidseg_io::schema::IGNORE;
use gidseg_io::{LabelSchema, PointCloud};

/// Points whose prediction differs from their ground truth: violet, far from every colour a
/// built-in schema gives a class (red is SemanticKITTI's person, the paper's human).
pub const WRONG: [u8; 3] = [170, 0, 255];
/// Points whose ground truth and prediction agree.
pub const CORRECT: [u8; 3] = [0, 190, 100];
/// Points of an ignored class (unlabelled, outlier) on either side.
pub const IGNORED: [u8; 3] = [128, 128, 128];
/// Where no point falls.
pub const BACKGROUND: [u8; 3] = [0, 0, 0];

const MARGIN: u32 = 16;
const HEADER: u32 = 40;
const PANEL_TITLE: u32 = 28;
const GAP: u32 = 14;
const LEGEND_MIN_WIDTH: u32 = 200;

/// What a panel colours its points by.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PanelKind {
    Remission,
    Truth,
    Prediction,
    Errors,
}

/// One panel of a render: where its projection lies in the picture.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    pub kind: PanelKind,
    pub title: String,
    /// Top-left corner of the projection (below the panel's title) and its size in pixels.
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

/// Counts of the errors panel, over the points shown or not.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ErrorCounts {
    /// Points with both a scored ground truth and a scored prediction.
    pub scored: usize,
    pub wrong: usize,
    /// Points ignored on either side.
    pub ignored: usize,
}

/// A drawn render with what it holds.
#[derive(Debug, Clone)]
pub struct Rendered {
    pub canvas: Canvas,
    pub panels: Vec<Panel>,
    /// The legend's lines (classes first, then the marks: ignored, correct, wrong).
    pub legend: Vec<LegendEntry>,
    /// The classes present in the ground truth or the prediction, in the schema's order: exactly those
    /// the legend names.
    pub classes: Vec<u16>,
    /// Pixels of the projection that hold a point.
    pub filled_pixels: usize,
    pub errors: Option<ErrorCounts>,
}

impl Rendered {
    /// The picture pixel at the middle of the projection pixel of position `p` (the file's frame) in
    /// panel `panel`, or `None` where the point lies outside the view.
    pub fn pixel_of(&self, panel: usize, view: &View, p: [f64; 3]) -> Option<(u32, u32)> {
        let panel = self.panels.get(panel)?;
        let (col, row, _) = view.pixel(p)?;
        let (sx, sy) = view.scale();
        Some((panel.x + col * sx + sx / 2, panel.y + row * sy + sy / 2))
    }
}

/// What to render: a cloud, its classes from the ground truth and from a prediction (each one class
/// a point, [`IGNORE`] for an ignored one), the schema that names and colours the classes.
pub struct Scene<'a> {
    pub cloud: &'a PointCloud,
    pub truth: Option<&'a [u16]>,
    pub pred: Option<&'a [u16]>,
    pub schema: &'a LabelSchema,
    /// The picture's title line.
    pub title: String,
}

fn check(name: &str, classes: Option<&[u16]>, points: usize, schema: &LabelSchema) -> Result<()> {
    if let Some(c) = classes {
        if c.len() != points {
            return Err(Error::Invalid(format!("{} {name} classes for a cloud of {points} points", c.len())));
        }
        if let Some((i, &bad)) = c.iter().enumerate().find(|&(_, &v)| v != IGNORE && v as usize >= schema.num_classes())
        {
            return Err(Error::Invalid(format!(
                "point {i}: {name} class {bad} is not one of the {} classes of schema {}",
                schema.num_classes(),
                schema.name
            )));
        }
    }
    Ok(())
}

/// Remission as a grey: dark for low, bright for high (the square root spreads the many low values).
fn remission_grey(v: f32, max: f32) -> [u8; 3] {
    let t = if max > 0.0 && v.is_finite() { (v / max).clamp(0.0, 1.0).sqrt() } else { 0.0 };
    let g = (50.0 + 205.0 * t) as u8;
    [g, g, g]
}

/// Draws `scene` in `view`.
pub fn render(scene: &Scene, view: &View) -> Result<Rendered> {
    let (cloud, schema) = (scene.cloud, scene.schema);
    if cloud.is_empty() {
        return Err(Error::Invalid("no points to render".into()));
    }
    check("ground-truth", scene.truth, cloud.len(), schema)?;
    check("predicted", scene.pred, cloud.len(), schema)?;
    let map = view.project(cloud);

    // Classes present on either side, in the schema's order.
    let mut present = vec![false; schema.num_classes()];
    let mut any_ignored = false;
    for side in [scene.truth, scene.pred].into_iter().flatten() {
        for &c in side {
            if c == IGNORE {
                any_ignored = true;
            } else {
                present[c as usize] = true;
            }
        }
    }
    let classes: Vec<u16> = (0..schema.num_classes() as u16).filter(|&c| present[c as usize]).collect();

    let mut kinds = Vec::new();
    match (scene.truth, scene.pred) {
        (None, None) => kinds.push(PanelKind::Remission),
        (Some(_), None) => kinds.push(PanelKind::Truth),
        (None, Some(_)) => kinds.push(PanelKind::Prediction),
        (Some(_), Some(_)) => kinds.extend([PanelKind::Truth, PanelKind::Prediction, PanelKind::Errors]),
    }
    let errors = match (scene.truth, scene.pred) {
        (Some(t), Some(p)) => {
            let mut e = ErrorCounts::default();
            for (&a, &b) in t.iter().zip(p) {
                if a == IGNORE || b == IGNORE {
                    e.ignored += 1;
                } else {
                    e.scored += 1;
                    e.wrong += usize::from(a != b);
                }
            }
            Some(e)
        }
        _ => None,
    };

    // Legend lines: the classes present, then the marks the panels use.
    let mut items: Vec<(String, [u8; 3])> = classes
        .iter()
        .map(|&c| (schema.classes()[c as usize].name.clone(), schema.classes()[c as usize].rgb))
        .collect();
    if kinds.contains(&PanelKind::Remission) {
        let max = cloud.intensity.iter().copied().filter(|v| v.is_finite()).fold(0.0f32, f32::max);
        items.push(("low remission".into(), remission_grey(0.0, max)));
        items.push(("high remission".into(), remission_grey(max, max)));
    }
    if any_ignored {
        items.push(("ignored (unlabelled)".into(), IGNORED));
    }
    if kinds.contains(&PanelKind::Errors) {
        items.push(("correct".into(), CORRECT));
        items.push(("wrong".into(), WRONG));
    }
    let legend_title =
        if classes.is_empty() && scene.truth.is_none() && scene.pred.is_none() { "remission" } else { "classes" };
    let legend_w = legend::width(legend_title, &items, LEGEND_MIN_WIDTH)?;

    // Layout: range panels stacked, bird's-eye panels side by side.
    let (pw, ph) = view.panel_size();
    let n = kinds.len() as u32;
    let stacked = matches!(view, View::Range(_));
    let (panels_w, panels_h) =
        if stacked { (pw, n * (PANEL_TITLE + ph) + (n - 1) * GAP) } else { (n * pw + (n - 1) * GAP, PANEL_TITLE + ph) };
    let (title_w, _) = Canvas::text_size(22.0, &scene.title)?;
    let width = (MARGIN + panels_w + GAP + legend_w + MARGIN).max(MARGIN + title_w + MARGIN);
    let height = MARGIN + HEADER + panels_h.max(legend::height(legend_title, items.len())) + MARGIN;
    let mut canvas = Canvas::new(width, height, WHITE);
    canvas.text(MARGIN as i32, MARGIN as i32, 22.0, INK, Align::Left, false, &scene.title)?;

    let max_remission = cloud.intensity.iter().copied().filter(|v| v.is_finite()).fold(0.0f32, f32::max);
    let colour = |kind: PanelKind, i: usize| -> [u8; 3] {
        let class_rgb = |c: u16| if c == IGNORE { IGNORED } else { schema.classes()[c as usize].rgb };
        match kind {
            PanelKind::Remission => remission_grey(cloud.intensity.get(i).copied().unwrap_or(0.0), max_remission),
            PanelKind::Truth => class_rgb(scene.truth.map_or(IGNORE, |t| t[i])),
            PanelKind::Prediction => class_rgb(scene.pred.map_or(IGNORE, |p| p[i])),
            PanelKind::Errors => {
                let (t, p) = (scene.truth.map_or(IGNORE, |t| t[i]), scene.pred.map_or(IGNORE, |p| p[i]));
                if t == IGNORE || p == IGNORE {
                    IGNORED
                } else if t == p {
                    CORRECT
                } else {
                    WRONG
                }
            }
        }
    };

    let (sx, sy) = view.scale();
    let mut panels = Vec::with_capacity(kinds.len());
    for (k, &kind) in kinds.iter().enumerate() {
        let k = k as u32;
        let (x0, y0) = if stacked {
            (MARGIN, MARGIN + HEADER + k * (PANEL_TITLE + ph + GAP))
        } else {
            (MARGIN + k * (pw + GAP), MARGIN + HEADER)
        };
        let title = match kind {
            PanelKind::Remission => "remission".to_string(),
            PanelKind::Truth => "ground truth".to_string(),
            PanelKind::Prediction => "prediction".to_string(),
            PanelKind::Errors => {
                let e = errors.unwrap_or_default();
                let pct = if e.scored > 0 { 100.0 * e.wrong as f64 / e.scored as f64 } else { 0.0 };
                format!("errors: {} of {} wrong ({pct:.1} %)", thousands(e.wrong as u64), thousands(e.scored as u64))
            }
        };
        canvas.text(x0 as i32, (y0 + 4) as i32, 18.0, INK, Align::Left, false, &title)?;
        let (px, py) = (x0, y0 + PANEL_TITLE);
        canvas.fill_rect(px as i64, py as i64, pw, ph, BACKGROUND);
        for row in 0..map.height {
            for col in 0..map.width {
                if let Some(i) = map.at(col, row) {
                    let rgb = colour(kind, i);
                    canvas.fill_rect((px + col * sx) as i64, (py + row * sy) as i64, sx, sy, rgb);
                }
            }
        }
        panels.push(Panel { kind, title, x: px, y: py, width: pw, height: ph });
    }

    let legend_x = MARGIN + panels_w + GAP;
    let legend = legend::draw(&mut canvas, legend_x, MARGIN + HEADER, legend_title, &items)?;
    Ok(Rendered { canvas, panels, legend, classes, filled_pixels: map.filled(), errors })
}
