//! `gidseg render`, `gidseg plot curves|confusion` and `gidseg tsne` end to end on a simulated
//! sequence: the PNGs' sizes and contents, the same picture for the same seed, clean errors for bad
//! input.

mod common;
use common::*;
use gidseg_io::LabelSchema;
use gidseg_viz::canvas::Canvas;
use gidseg_viz::project::{BevView, RangeView, View};
use gidseg_viz::render::{Scene, WRONG, render};
use std::path::{Path, PathBuf};

/// Simulates two scans into `dir/data` and writes a "prediction" of scan 0: its ground truth with
/// every 10th point called a pole (raw 80). Returns (scan, labels, prediction).
fn simulated(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let data = dir.join("data");
    let o = gidseg(&["simulate", "--out", data.to_str().unwrap(), "--scans", "2", "--seed", "5"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let seq = data.join("sequences/00");
    let (scan, labels) = (seq.join("velodyne/000000.bin"), seq.join("labels/000000.label"));
    let mut pred = gidseg_io::kitti::read_label_file(&labels).unwrap();
    for l in pred.iter_mut().step_by(10) {
        *l = 80;
    }
    let pred_path = dir.join("pred/000000.label");
    gidseg_io::write_labels(&pred_path, &pred).unwrap();
    (scan, labels, pred_path)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn render_draws_the_three_panels_the_library_draws_and_refuses_bad_labels() {
    let dir = tempfile::tempdir().unwrap();
    let (scan, labels, pred) = simulated(dir.path());
    let out = dir.path().join("pics/range.png");
    let args =
        ["render", "--input", s(&scan), "--labels", s(&labels), "--pred", s(&pred), "--schema", "semantic-kitti-6"];
    let mut range = args.to_vec();
    range.extend(["--out", s(&out)]);
    let o = gidseg(&range);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains("panels: ground truth | prediction | errors:"), "{stdout}");
    assert!(stdout.contains("classes: ground, structure, vehicle, nature"), "{stdout}");

    // The file is the library's render of the same inputs, pixel for pixel.
    let schema = LabelSchema::load("semantic-kitti-6").unwrap();
    let cloud = gidseg_io::read_cloud(&scan).unwrap();
    let truth = gidseg_viz::labels::read_classes(&schema, &labels, cloud.len()).unwrap();
    let predicted = gidseg_viz::labels::read_classes(&schema, &pred, cloud.len()).unwrap();
    let view = View::Range(RangeView::default());
    let title = format!("000000.bin: {}, schema semantic-kitti-6", view.describe());
    let scene = Scene { cloud: &cloud, truth: Some(&truth), pred: Some(&predicted), schema: &schema, title };
    let want = render(&scene, &view).unwrap();
    let got = Canvas::read_png(&out).unwrap();
    assert_eq!((got.width(), got.height()), (want.canvas.width(), want.canvas.height()));
    assert_eq!(got, want.canvas);
    assert_eq!(want.panels.iter().map(|p| (p.width, p.height)).collect::<Vec<_>>(), vec![(2048, 256); 3]);
    // The first point whose pixel it wins is a pole in the prediction and wrong among the errors.
    let map = view.project(&cloud);
    let i = (0..cloud.len()).step_by(10).find(|&i| {
        let (x, y, _) = view.pixel(cloud.position(i)).unwrap();
        map.at(x, y) == Some(i) && truth[i] != 5
    });
    let i = i.expect("a relabelled point wins its pixel");
    let (x, y) = want.pixel_of(1, &view, cloud.position(i)).unwrap();
    assert_eq!(got.pixel(x, y), Some(schema.classes()[5].rgb));
    let (x, y) = want.pixel_of(2, &view, cloud.position(i)).unwrap();
    assert_eq!(got.pixel(x, y), Some(WRONG));

    // The bird's-eye view: 800-pixel panels side by side.
    let bev_out = dir.path().join("pics/bev.png");
    let mut bev = args.to_vec();
    bev.extend(["--view", "bev", "--out", s(&bev_out)]);
    assert!(gidseg(&bev).status.success());
    let view = View::Bev(BevView::around(&cloud, None, Some(800)));
    let title = format!("000000.bin: {}, schema semantic-kitti-6", view.describe());
    let scene = Scene { cloud: &cloud, truth: Some(&truth), pred: Some(&predicted), schema: &schema, title };
    assert_eq!(Canvas::read_png(&bev_out).unwrap(), render(&scene, &view).unwrap().canvas);

    // A scan alone: one remission panel.
    let raw = dir.path().join("pics/raw.png");
    let o = gidseg(&["render", "--input", s(&scan), "--out", s(&raw), "--row-scale", "2"]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("panels: remission"), "{o:?}");
    assert!(Canvas::read_png(&raw).unwrap().width() > 2048);

    // Bad input: a label file of the wrong length, an unknown label id, a bad field of view.
    let short = dir.path().join("short.label");
    gidseg_io::write_labels(&short, &[40; 100]).unwrap();
    let o = dir.path().join("x.png");
    expect_clean_error(&["render", "--input", s(&scan), "--labels", s(&short), "--out", s(&o)], "short.label");
    let mut ids = gidseg_io::kitti::read_label_file(&labels).unwrap();
    ids[7] = 7;
    let unknown = dir.path().join("unknown.label");
    gidseg_io::write_labels(&unknown, &ids).unwrap();
    let err = expect_clean_error(
        &["render", "--input", s(&scan), "--labels", s(&labels), "--pred", s(&unknown), "--out", s(&o)],
        "unknown.label",
    );
    assert!(err.contains("point 7") && err.contains("label id 7"), "{err}");
    expect_clean_error(&["render", "--input", s(&scan), "--fov-up", "-30", "--out", s(&o)], "--fov-up");
    expect_clean_error(&["render", "--input", s(&dir.path().join("none.bin")), "--out", s(&o)], "none.bin");
    assert!(!o.exists());
}

#[test]
fn curves_confusion_and_tsne_of_a_trained_run() {
    let dir = tempfile::tempdir().unwrap();
    let (scan, labels, pred) = simulated(dir.path());
    // The quick config, validating on one of the two scans.
    let quick = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/quick.toml")).unwrap();
    let text = quick.replace("[split]\nval_every = 0", "[split]\nval_every = 2");
    assert!(text.contains("val_every = 2"), "quick.toml's [split] changed");
    let config = dir.path().join("config.toml");
    std::fs::write(&config, text).unwrap();
    let (cache, run) = (dir.path().join("cache"), dir.path().join("run"));
    let root = dir.path().join("data");
    for args in [
        vec![
            "preprocess",
            "--dataset",
            "semantic-kitti",
            "--root",
            s(&root),
            "--config",
            s(&config),
            "--out",
            s(&cache),
        ],
        vec!["train", "--config", s(&config), "--cache", s(&cache), "--out", s(&run)],
    ] {
        let o = gidseg(&args);
        assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    }

    // Training curves: the picture's size; the validated epoch's mIoU dot in the right chart.
    let curves = dir.path().join("curves.png");
    let o = gidseg(&["plot", "curves", "--run", s(&run), "--out", s(&curves)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("4 epochs, 4 validated"), "{o:?}");
    let c = Canvas::read_png(&curves).unwrap();
    assert_eq!((c.width(), c.height()), (gidseg_viz::curves::WIDTH, gidseg_viz::curves::HEIGHT));
    assert!(c.count(gidseg_viz::curves::MIOU) > 20);
    expect_clean_error(&["plot", "curves", "--run", s(&cache), "--out", s(&curves)], "log.jsonl");

    // The confusion heatmap of `gidseg eval --json`.
    let eval = gidseg(&["eval", "--pred", s(&pred), "--gt", s(&labels), "--schema", "semantic-kitti-6", "--json"]);
    assert!(eval.status.success());
    let report_path = dir.path().join("eval.json");
    std::fs::write(&report_path, &eval.stdout).unwrap();
    let heat = dir.path().join("confusion.png");
    let o = gidseg(&["plot", "confusion", "--report", s(&report_path), "--out", s(&heat)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = gidseg_viz::heatmap::read_report(&report_path).unwrap();
    let want = gidseg_viz::heatmap::plot(&report, &cmd_title(&report)).unwrap();
    assert_eq!(Canvas::read_png(&heat).unwrap(), want.canvas);
    // Nine tenths of the ground points stay ground: the cell's corner has the colour of 0.9.
    let (x, y, _, _) = want.cells[0][0];
    let share = want.normalised[0].as_ref().unwrap()[0];
    assert!((share - 0.9).abs() < 0.01, "{share}");
    assert_eq!(want.canvas.pixel(x + 1, y + 1), Some(gidseg_viz::heatmap::heat_colour(share)));
    expect_clean_error(&["plot", "confusion", "--report", s(&labels), "--out", s(&heat)], "000000.label");

    // t-SNE: the same seed, the same file; another seed, another picture.
    let ckpt = run.join("best.safetensors");
    let tsne = |seed: &str, out: &Path| {
        let o = gidseg(&[
            "tsne",
            "--checkpoint",
            s(&ckpt),
            "--input",
            s(&scan),
            "--per-class",
            "40",
            "--iterations",
            "300",
            "--seed",
            seed,
            "--out",
            s(out),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let (a, b, c) = (dir.path().join("a.png"), dir.path().join("b.png"), dir.path().join("c.png"));
    let stdout = tsne("3", &a);
    assert!(stdout.contains("t-SNE of") && stdout.contains("16-d features"), "{stdout}");
    tsne("3", &b);
    tsne("4", &c);
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert_ne!(std::fs::read(&a).unwrap(), std::fs::read(&c).unwrap());
    let pic = Canvas::read_png(&a).unwrap();
    let schema = LabelSchema::load("semantic-kitti-6").unwrap();
    assert!(pic.count(schema.classes()[0].rgb) > 100, "ground dots");
    // A scan without labels has nothing to colour by.
    let lone = dir.path().join("lone/scan.bin");
    std::fs::create_dir_all(lone.parent().unwrap()).unwrap();
    std::fs::copy(&scan, &lone).unwrap();
    expect_clean_error(&["tsne", "--checkpoint", s(&ckpt), "--input", s(&lone), "--out", s(&a)], "no labelled voxel");
}

/// The title `gidseg plot confusion` gives a report.
fn cmd_title(report: &gidseg_eval::EvalReport) -> String {
    let schema = report.schema.as_deref().map(|s| format!(", schema {s}")).unwrap_or_default();
    format!("Confusion matrix, {} scan{}{schema}", report.scans, if report.scans == 1 { "" } else { "s" })
}

#[test]
fn an_airborne_tile_is_drawn_from_above_and_a_prediction_alone_is_titled_prediction() {
    let Some(data) = fixtures() else { return };
    let dir = tempfile::tempdir().unwrap();
    let tile = data.join("las/ign/test_data_77055_627760_LA93_IGN69.laz");
    // No sensor at the origin: the bird's-eye view by default, its grid following the point density.
    let png = dir.path().join("tile.png");
    let o = gidseg(&["render", "--input", s(&tile), "--out", s(&png)]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains("bird's-eye view of 60,653 points"), "{stdout}");
    let filled: f64 = stdout.split(" pixels filled (").nth(1).unwrap().split(' ').next().unwrap().parse().unwrap();
    assert!(filled > 40.0, "{stdout}");
    assert!(o.stderr.is_empty(), "no warning for a well filled picture");
    let img = Canvas::read_png(&png).unwrap();
    assert!(img.width() >= 512 && img.height() >= 512, "{} x {}", img.width(), img.height());
    // The range view, asked for, draws next to nothing and says so.
    let o = gidseg(&["render", "--input", s(&tile), "--view", "range", "--out", s(&dir.path().join("r.png"))]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && stderr.contains("warning:") && stderr.contains("--view bev"), "{stderr}");
    // A cloud that gidseg predict wrote (its report beside it) shown alone is the prediction.
    let pred = dir.path().join("pred");
    std::fs::create_dir_all(&pred).unwrap();
    std::fs::copy(data.join("las/sample_c.las"), pred.join("sample_c.las")).unwrap();
    std::fs::write(pred.join("predict_report.json"), r#"{"schema": "asprs"}"#).unwrap();
    let o = gidseg(&["render", "--input", s(&pred.join("sample_c.las")), "--out", s(&dir.path().join("p.png"))]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && stdout.contains("panels: prediction;"), "{stdout}");
    // The same file outside a prediction folder is ground truth.
    let o = gidseg(&["render", "--input", s(&data.join("las/sample_c.las")), "--out", s(&dir.path().join("g.png"))]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("panels: ground truth;"));
}

#[test]
fn wrong_points_have_a_colour_no_class_of_a_builtin_schema_has() {
    for name in LabelSchema::builtin_names() {
        let schema = LabelSchema::load(name).unwrap();
        for c in schema.classes() {
            let d: f64 = c.rgb.iter().zip(WRONG).map(|(&a, b)| (a as f64 - b as f64).powi(2)).sum::<f64>().sqrt();
            assert!(d > 60.0, "{name}: class {} ({:?}) looks like the errors' wrong ({WRONG:?})", c.name, c.rgb);
        }
    }
}
