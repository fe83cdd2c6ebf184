//! Training curves from a fixed `log.jsonl`: parsing, the picture's size, each series drawn in its
//! chart and colour, the legend, a run without validation, and malformed logs as errors.

use gidseg_viz::canvas::Canvas;
use gidseg_viz::curves::{self, ADV, DIS, MACC, MIOU, OA, SEG, TOTAL, TrainingLog, ticks};
use std::path::Path;

/// Three epochs of four steps, validated after epochs 2 and 3 (as `gidseg train` writes it).
fn log_text(validated: bool) -> String {
    let mut s = String::new();
    let mut step = 0;
    for epoch in 0..3 {
        for _ in 0..4 {
            step += 1;
            let seg = 2.0 / step as f64;
            s += &format!(
                "{{\"adv\":0.7,\"dis\":1.3,\"epoch\":{epoch},\"kind\":\"step\",\"lr\":0.01,\"ms\":100.0,\"seg\":{seg},\"step\":{step},\"total\":{}}}\n",
                seg + 0.007
            );
        }
        let val = if validated && epoch > 0 {
            format!(
                "{{\"macc\":{m},\"miou\":{i},\"oa\":{o},\"per_class\":{{\"ground\":0.9}}}}",
                m = 0.3 + 0.1 * epoch as f64,
                i = 0.2 + 0.1 * epoch as f64,
                o = 0.6 + 0.1 * epoch as f64
            )
        } else {
            "null".into()
        };
        s += &format!(
            "{{\"epoch\":{},\"kind\":\"epoch\",\"step\":{step},\"train_loss\":1.0,\"val\":{val}}}\n",
            epoch + 1
        );
    }
    s
}

/// Pixels within a small distance of `c` (anti-aliased lines blend into the white) in a rectangle.
fn near(canvas: &Canvas, r: curves::PlotRect, c: [u8; 3]) -> usize {
    let mut n = 0;
    for y in r.y + 1..r.y + r.height - 1 {
        for x in r.x + 1..r.x + r.width - 1 {
            let p = canvas.pixel(x, y).unwrap();
            if (0..3).all(|i| (p[i] as i32 - c[i] as i32).abs() <= 12) {
                n += 1;
            }
        }
    }
    n
}

#[test]
fn a_log_parses_into_steps_and_epochs() {
    let log = TrainingLog::parse(Path::new("log.jsonl"), &log_text(true)).unwrap();
    assert_eq!((log.steps.len(), log.epochs.len()), (12, 3));
    assert_eq!(log.steps_per_epoch(), 4.0);
    assert_eq!(log.steps[4].epoch, 1);
    assert_eq!(log.steps[4].seg, Some(0.4));
    let vals = log.validations();
    assert_eq!(vals.len(), 2);
    assert_eq!(vals[0].0, 2);
    assert!((vals[1].1.miou - 0.4).abs() < 1e-12);
    assert_eq!(ticks(3.0, 10), vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]);
    assert_eq!(ticks(100.0, 6), vec![0.0, 20.0, 40.0, 60.0, 80.0, 100.0]);
}

#[test]
fn curves_draw_every_series_in_its_chart() {
    let log = TrainingLog::parse(Path::new("log.jsonl"), &log_text(true)).unwrap();
    let c = curves::plot(&log, "run").unwrap();
    assert_eq!((c.canvas.width(), c.canvas.height()), (curves::WIDTH, curves::HEIGHT));
    assert!(c.losses.x + c.losses.width <= c.adversarial.x && c.adversarial.x + c.adversarial.width <= c.validation.x);
    // Each series in its own chart and no other.
    let charts = [(c.losses, vec![SEG, TOTAL]), (c.adversarial, vec![ADV, DIS]), (c.validation, vec![MIOU, OA, MACC])];
    for (k, (rect, colours)) in charts.iter().enumerate() {
        for colour in colours {
            assert!(near(&c.canvas, *rect, *colour) > 30, "{colour:?} missing in chart {k}");
            for (other, _) in charts.iter().filter(|(r, _)| r != rect) {
                assert_eq!(near(&c.canvas, *other, *colour), 0, "{colour:?} outside chart {k}");
            }
        }
    }
    let labels: Vec<&str> = c.legend.iter().map(|e| e.label.as_str()).collect();
    assert_eq!(
        labels,
        ["seg (cross-entropy)", "total", "adv (generator)", "dis (discriminator)", "mIoU", "OA", "mAcc"]
    );
    for e in &c.legend {
        let (x, y, w, h) = e.swatch;
        assert_eq!(c.canvas.count_in(x, y, w, h, e.rgb), (w * h) as usize);
    }
    // The mIoU of epoch 3 (40 %) is drawn at 40 % of the chart's height from its bottom, at its right end.
    let r = c.validation;
    let y = r.y + r.height - 1 - ((r.height - 1) as f64 * 0.4).round() as u32;
    let x = r.x + r.width - 1;
    let hit = (y - 3..=y + 3).any(|yy| (x - 3..=x).any(|xx| c.canvas.pixel(xx, yy) == Some(MIOU)));
    assert!(hit, "no mIoU dot at ({x}, {y})");
    if let Some(keep) = std::env::var_os("GIDSEG_VIZ_SAMPLES") {
        c.canvas.save_png(&Path::new(&keep).join("curves.png")).unwrap();
    }
}

#[test]
fn a_run_without_validation_still_draws_its_losses() {
    let log = TrainingLog::parse(Path::new("log.jsonl"), &log_text(false)).unwrap();
    assert!(log.validations().is_empty());
    let c = curves::plot(&log, "no validation").unwrap();
    assert!(near(&c.canvas, c.losses, SEG) > 30);
    for colour in [MIOU, OA, MACC] {
        assert_eq!(c.canvas.count(colour), 0);
    }
    assert_eq!(c.legend.len(), 4);
}

#[test]
fn malformed_logs_are_errors_naming_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("log.jsonl");
    let mut text = log_text(true);
    text.push_str("{\"kind\":\"step\",\"epoch\":3,\"seg\":1.0\n");
    std::fs::write(&path, &text).unwrap();
    let err = TrainingLog::read(&path).unwrap_err().to_string();
    assert!(err.contains("log.jsonl") && err.contains("line 16"), "{err}");
    std::fs::write(&path, "{\"epoch\":1}\n").unwrap();
    let err = TrainingLog::read(dir.path()).unwrap_err().to_string();
    assert!(err.contains("log.jsonl") && err.contains("line 1") && err.contains("kind"), "{err}");
    std::fs::write(&path, "\n").unwrap();
    let err = TrainingLog::read(&path).unwrap_err().to_string();
    assert!(err.contains("no step or epoch records"), "{err}");
    let err = TrainingLog::read(&dir.path().join("none")).unwrap_err().to_string();
    assert!(err.contains("none"), "{err}");
}
