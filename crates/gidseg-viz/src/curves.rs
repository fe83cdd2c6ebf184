//! Training curves from a run's `log.jsonl`: the loss terms of every step and the validation metrics
//! of every validated epoch, against the epoch.
//!
//! The log has one JSON object a line: `{"kind":"step","epoch":E,"step":S,"seg":..,"adv":..,"dis":..,
//! "total":..,"lr":..}` for each training step (E counts from 0 during the epoch, S from 1 over the
//! run) and `{"kind":"epoch","epoch":E,"step":S,"train_loss":..,"val":{"miou":..,"oa":..,"macc":..}}`
//! after each epoch (E counts finished epochs; `val` is null where the epoch was not validated).

use crate::canvas::{Align, Canvas, INK};
use crate::error::{Error, Result};
use crate::legend::{self, LegendEntry};
use plotters::prelude::*;
use serde::Deserialize;
use std::path::Path;

/// One training step's losses (a loss the run did not have, or that was not finite, is `None`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct StepRecord {
    pub epoch: u64,
    pub step: u64,
    #[serde(default)]
    pub seg: Option<f64>,
    #[serde(default)]
    pub adv: Option<f64>,
    #[serde(default)]
    pub dis: Option<f64>,
    #[serde(default)]
    pub total: Option<f64>,
    #[serde(default)]
    pub lr: Option<f64>,
}

/// Validation metrics of an epoch, fractions in [0, 1].
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct ValRecord {
    pub miou: f64,
    #[serde(default)]
    pub oa: Option<f64>,
    #[serde(default)]
    pub macc: Option<f64>,
}

/// One finished epoch.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct EpochRecord {
    pub epoch: u64,
    #[serde(default)]
    pub step: Option<u64>,
    #[serde(default)]
    pub train_loss: Option<f64>,
    #[serde(default)]
    pub val: Option<ValRecord>,
}

/// A run's log, in file order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TrainingLog {
    pub steps: Vec<StepRecord>,
    pub epochs: Vec<EpochRecord>,
}

impl TrainingLog {
    /// Reads `log.jsonl`, or the `log.jsonl` of a run folder. A line that is not a JSON object of a
    /// known shape is an error naming the file and the line; lines of other kinds are skipped.
    pub fn read(path: &Path) -> Result<TrainingLog> {
        let file = if path.is_dir() { path.join("log.jsonl") } else { path.to_path_buf() };
        let text = std::fs::read_to_string(&file).map_err(|e| gidseg_io::Error::io(&file, e))?;
        let log = TrainingLog::parse(&file, &text)?;
        if log.steps.is_empty() && log.epochs.is_empty() {
            return Err(Error::input(
                &file,
                "no step or epoch records: not a training log, or a run that has not begun",
            ));
        }
        Ok(log)
    }

    /// Parses the text of a log; `origin` names it in errors.
    pub fn parse(origin: &Path, text: &str) -> Result<TrainingLog> {
        let mut log = TrainingLog::default();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let bad = |e: serde_json::Error| Error::input(origin, format!("line {}: {e}", n + 1));
            let value: serde_json::Value = serde_json::from_str(line).map_err(bad)?;
            match value.get("kind").and_then(|k| k.as_str()) {
                Some("step") => log.steps.push(serde_json::from_value(value).map_err(bad)?),
                Some("epoch") => log.epochs.push(serde_json::from_value(value).map_err(bad)?),
                Some(_) => {}
                None => return Err(Error::input(origin, format!("line {}: no \"kind\" (step or epoch)", n + 1))),
            }
        }
        Ok(log)
    }

    /// Steps an epoch: from the first epoch record, else the steps of the first epoch.
    pub fn steps_per_epoch(&self) -> f64 {
        if let Some(e) = self.epochs.iter().find(|e| e.epoch > 0 && e.step.is_some_and(|s| s > 0)) {
            return e.step.unwrap_or(1) as f64 / e.epoch as f64;
        }
        let first = self.steps.iter().map(|s| s.epoch).min().unwrap_or(0);
        self.steps.iter().filter(|s| s.epoch == first).count().max(1) as f64
    }

    /// The epochs that were validated, as (epoch, metrics).
    pub fn validations(&self) -> Vec<(u64, &ValRecord)> {
        self.epochs.iter().filter_map(|e| e.val.as_ref().map(|v| (e.epoch, v))).collect()
    }
}

/// Colours of the series (the tab10 palette's first ones).
pub const SEG: [u8; 3] = [31, 119, 180];
pub const ADV: [u8; 3] = [255, 127, 14];
pub const DIS: [u8; 3] = [44, 160, 44];
pub const TOTAL: [u8; 3] = [23, 190, 207];
pub const MIOU: [u8; 3] = [214, 39, 40];
pub const OA: [u8; 3] = [148, 103, 189];
pub const MACC: [u8; 3] = [140, 86, 75];
const GRID: [u8; 3] = [225, 225, 225];

/// Picture size of [`plot`].
pub const WIDTH: u32 = 1800;
pub const HEIGHT: u32 = 540;

/// Where a chart's plot area lies in the picture.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlotRect {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

/// A drawn curves picture and where its three charts are.
#[derive(Debug, Clone)]
pub struct Curves {
    pub canvas: Canvas,
    /// The segmentation loss and the total (left), the adversarial terms (middle; their own scale,
    /// L_adv grows large while its weight keeps it small in the total), validation (right).
    pub losses: PlotRect,
    pub adversarial: PlotRect,
    pub validation: PlotRect,
    /// Legend lines of the charts, left to right.
    pub legend: Vec<LegendEntry>,
}

/// Round tick values 0, s, 2s, ... up to `max`, about `target` of them, s from 1, 2, 5 x 10^k.
pub fn ticks(max: f64, target: usize) -> Vec<f64> {
    if !max.is_finite() || max <= 0.0 {
        return vec![0.0];
    }
    let raw = max / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
    (0..).map(|i| i as f64 * step).take_while(|v| *v <= max * (1.0 + 1e-9)).collect()
}

/// A tick's label: no more decimals than its step needs.
fn tick_label(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 { 0 } else { (-step.log10().floor()) as usize };
    format!("{v:.decimals$}")
}

fn rgb(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// A series: name, colour, points, and whether it is a few points (dots, thicker segments) or every step.
type Line = (String, [u8; 3], Vec<(f64, f64)>, bool);

/// One chart: the grid at round ticks, the lines (with dots where asked), drawn by plotters; the
/// frame, tick labels, captions and legend drawn here after it.
fn chart(
    canvas: &mut Canvas,
    rect: PlotRect,
    caption: &str,
    (x_max, y_max): (f64, f64),
    y_desc: &str,
    lines: &[Line],
    legend_at_bottom: bool,
) -> Result<Vec<LegendEntry>> {
    let err = |e: &dyn std::fmt::Display| Error::draw("training curves", e);
    let (xt, yt) = (ticks(x_max, 10), ticks(y_max, 6));
    let (x_step, y_step) = (xt.get(1).copied().unwrap_or(1.0), yt.get(1).copied().unwrap_or(1.0));
    let mut x_px = Vec::new();
    let mut y_px = Vec::new();
    {
        let area = canvas.area().shrink((rect.x, rect.y), (rect.width, rect.height));
        let mut chart = ChartBuilder::on(&area).build_cartesian_2d(0.0..x_max, 0.0..y_max).map_err(|e| err(&e))?;
        for &t in &xt {
            chart.draw_series(LineSeries::new([(t, 0.0), (t, y_max)], rgb(GRID))).map_err(|e| err(&e))?;
            x_px.push((t, chart.backend_coord(&(t, 0.0)).0));
        }
        for &t in &yt {
            chart.draw_series(LineSeries::new([(0.0, t), (x_max, t)], rgb(GRID))).map_err(|e| err(&e))?;
            y_px.push((t, chart.backend_coord(&(0.0, t)).1));
        }
        for (_, colour, points, dots) in lines {
            if *dots {
                // Few points: 2-pixel segments, each on its own (a thick polyline's mitred joins
                // spike at sharp turns).
                for w in points.windows(2) {
                    let style = rgb(*colour).stroke_width(2);
                    chart.draw_series(LineSeries::new(w.iter().copied(), style)).map_err(|e| err(&e))?;
                }
            } else {
                // Every step: a 1-pixel line.
                chart.draw_series(LineSeries::new(points.iter().copied(), rgb(*colour))).map_err(|e| err(&e))?;
            }
            if *dots {
                chart
                    .draw_series(points.iter().map(|&p| Circle::new(p, 4, rgb(*colour).filled())))
                    .map_err(|e| err(&e))?;
            }
        }
        area.present().map_err(|e| err(&e))?;
    }
    canvas.stroke_rect(rect.x as i64, rect.y as i64, rect.width, rect.height, INK);
    for (t, x) in x_px {
        canvas.fill_rect(x as i64, (rect.y + rect.height) as i64, 1, 5, INK);
        canvas.text(x, (rect.y + rect.height + 7) as i32, 13.0, INK, Align::Center, false, &tick_label(t, x_step))?;
    }
    for (t, y) in y_px {
        canvas.fill_rect(rect.x as i64 - 5, y as i64, 5, 1, INK);
        canvas.text(rect.x as i32 - 8, y - 8, 13.0, INK, Align::Right, false, &tick_label(t, y_step))?;
    }
    canvas.text(
        (rect.x + rect.width / 2) as i32,
        (rect.y + rect.height + 26) as i32,
        15.0,
        INK,
        Align::Center,
        false,
        "epoch",
    )?;
    canvas.text(rect.x as i32 - 62, (rect.y + rect.height / 2) as i32, 15.0, INK, Align::Center, true, y_desc)?;
    canvas.text(rect.x as i32, rect.y as i32 - 26, 17.0, INK, Align::Left, false, caption)?;
    if lines.is_empty() {
        return Ok(Vec::new());
    }
    let items: Vec<(String, [u8; 3])> = lines.iter().map(|l| (l.0.clone(), l.1)).collect();
    let w = legend::width("", &items, 0)? + 16;
    let h = legend::height("", items.len()) + 8;
    let lx = rect.x + rect.width - w - 10;
    let ly = if legend_at_bottom { rect.y + rect.height - h - 10 } else { rect.y + 10 };
    canvas.fill_rect(lx as i64, ly as i64, w, h, crate::canvas::WHITE);
    canvas.stroke_rect(lx as i64, ly as i64, w, h, INK);
    legend::draw(canvas, lx + 8, ly + 6, "", &items)
}

/// Draws the curves against the epoch: the segmentation loss and the total of every step (left),
/// the adversarial terms of every step (middle), validation mIoU, OA and mAcc in percent (right).
pub fn plot(log: &TrainingLog, title: &str) -> Result<Curves> {
    let mut canvas = Canvas::new(WIDTH, HEIGHT, crate::canvas::WHITE);
    canvas.text(16, 14, 22.0, INK, Align::Left, false, title)?;
    let spe = log.steps_per_epoch();
    let last_epoch = log.epochs.iter().map(|e| e.epoch).max().unwrap_or(0) as f64;
    let last_step = log.steps.iter().map(|s| s.step).max().unwrap_or(0) as f64 / spe;
    let x_max = last_epoch.max(last_step).max(1.0);

    type Pick = fn(&StepRecord) -> Option<f64>;
    let step_lines = |terms: &[(&str, [u8; 3], Pick)]| -> Vec<Line> {
        terms
            .iter()
            .map(|(name, colour, pick)| {
                let pts: Vec<(f64, f64)> = log
                    .steps
                    .iter()
                    .filter_map(|s| pick(s).filter(|v| v.is_finite()).map(|v| (s.step as f64 / spe, v)))
                    .collect();
                (name.to_string(), *colour, pts, false)
            })
            .filter(|l| !l.2.is_empty())
            .collect()
    };
    let losses = step_lines(&[("seg (cross-entropy)", SEG, |s| s.seg), ("total", TOTAL, |s| s.total)]);
    let adversarial = step_lines(&[("adv (generator)", ADV, |s| s.adv), ("dis (discriminator)", DIS, |s| s.dis)]);
    let top =
        |lines: &[Line]| lines.iter().flat_map(|l| l.2.iter().map(|p| p.1)).fold(0.0f64, f64::max).max(1e-3) * 1.05;

    let vals = log.validations();
    type PickVal = fn(&ValRecord) -> Option<f64>;
    let series: [(&str, [u8; 3], PickVal); 3] =
        [("mIoU", MIOU, |v| Some(v.miou)), ("OA", OA, |v| v.oa), ("mAcc", MACC, |v| v.macc)];
    let metrics: Vec<Line> = series
        .iter()
        .map(|(name, colour, pick)| {
            let pts: Vec<(f64, f64)> = vals
                .iter()
                .filter_map(|(e, v)| pick(v).filter(|x| x.is_finite()).map(|x| (*e as f64, 100.0 * x)))
                .collect();
            (name.to_string(), *colour, pts, true)
        })
        .filter(|l| !l.2.is_empty())
        .collect();

    let third = WIDTH / 3;
    let rect = |k: u32| PlotRect { x: k * third + 84, y: 96, width: third - 84 - 24, height: HEIGHT - 96 - 56 };
    let charts = [
        (rect(0), "training loss, every step", top(&losses), "loss", &losses, false, "no training step in this log"),
        (
            rect(1),
            "adversarial terms, every step",
            top(&adversarial),
            "loss",
            &adversarial,
            false,
            "no discriminator in this run",
        ),
        (
            rect(2),
            "validation (voxels), validated epochs",
            100.0,
            "percent",
            &metrics,
            true,
            "no validated epoch in this run",
        ),
    ];
    let mut legend = Vec::new();
    for (r, caption, y_max, y_desc, lines, bottom, empty) in charts {
        legend.extend(chart(&mut canvas, r, caption, (x_max, y_max), y_desc, lines, bottom)?);
        if lines.is_empty() {
            canvas.text(
                (r.x + r.width / 2) as i32,
                (r.y + r.height / 2) as i32,
                17.0,
                INK,
                Align::Center,
                false,
                empty,
            )?;
        }
    }
    Ok(Curves { canvas, losses: rect(0), adversarial: rect(1), validation: rect(2), legend })
}
