//! Range-view and bird's-eye renders of a hand-made labelled scan: picture and panel sizes, the
//! colour of known points in every panel, the nearest point winning, the legend naming exactly the
//! classes present, PNG output, and clean errors for bad labels.

use gidseg_io::schema::IGNORE;
use gidseg_io::{LabelSchema, PointCloud};
use gidseg_viz::canvas::Canvas;
use gidseg_viz::labels;
use gidseg_viz::project::{BevView, RangeView, View};
use gidseg_viz::render::{BACKGROUND, CORRECT, IGNORED, PanelKind, Scene, WRONG, render};

/// Classes of semantic-kitti-6.
const GROUND: u16 = 0;
const VEHICLE: u16 = 2;
const NATURE: u16 = 3;
const HUMAN: u16 = 4;
const OBJECT: u16 = 5;

/// Named points of the scene: (position, truth, prediction).
const CAR: ([f32; 3], u16, u16) = ([10.0, 0.0, -0.5], VEHICLE, VEHICLE);
const PERSON: ([f32; 3], u16, u16) = ([6.0, 6.0, -0.3], HUMAN, OBJECT);
const UNLABELLED: ([f32; 3], u16, u16) = ([-8.0, 3.0, -0.5], IGNORE, GROUND);
/// Straight behind the car on the same ray, farther: hidden in the range view.
const BEHIND_CAR: ([f32; 3], u16, u16) = ([20.0, 0.0, -1.0], NATURE, NATURE);
/// Under the car seen from above: hidden in the bird's-eye view.
const UNDER_CAR: ([f32; 3], u16, u16) = ([10.0, 0.0, -1.7], GROUND, NATURE);

/// A ring of ground around the sensor plus the named points.
fn scene() -> (PointCloud, Vec<u16>, Vec<u16>) {
    let mut cloud = PointCloud::default();
    let (mut truth, mut pred) = (Vec::new(), Vec::new());
    for k in 0..720 {
        let a = k as f32 * std::f32::consts::TAU / 720.0;
        for r in [12.0f32, 14.0] {
            cloud.xyz.push([r * a.cos(), r * a.sin(), -1.73]);
            cloud.intensity.push(0.3);
            truth.push(GROUND);
            pred.push(GROUND);
        }
    }
    for (p, t, q) in [CAR, PERSON, UNLABELLED, BEHIND_CAR, UNDER_CAR] {
        cloud.xyz.push(p);
        cloud.intensity.push(0.9);
        truth.push(t);
        pred.push(q);
    }
    (cloud, truth, pred)
}

fn pos(p: [f32; 3]) -> [f64; 3] {
    p.map(|v| v as f64)
}

fn rgb(schema: &LabelSchema, class: u16) -> [u8; 3] {
    schema.classes()[class as usize].rgb
}

#[test]
fn range_view_has_three_panels_with_the_class_of_each_known_point() {
    let schema = LabelSchema::load("semantic-kitti-6").unwrap();
    let (cloud, truth, pred) = scene();
    let view = View::Range(RangeView::default());
    let scene = Scene { cloud: &cloud, truth: Some(&truth), pred: Some(&pred), schema: &schema, title: "test".into() };
    let r = render(&scene, &view).unwrap();

    // 64 x 2048 upscaled to 2048 x 256 a panel, three panels stacked, the legend beside them.
    let kinds: Vec<PanelKind> = r.panels.iter().map(|p| p.kind).collect();
    assert_eq!(kinds, vec![PanelKind::Truth, PanelKind::Prediction, PanelKind::Errors]);
    for p in &r.panels {
        assert_eq!((p.width, p.height), (2048, 256));
        assert_eq!(p.x, r.panels[0].x);
    }
    assert!(r.panels[1].y >= r.panels[0].y + 256 && r.panels[2].y >= r.panels[1].y + 256);
    assert!(r.canvas.width() > 2048 + 150 && r.canvas.height() >= r.panels[2].y + 256);

    let at = |panel: usize, p: [f32; 3]| {
        let (x, y) = r.pixel_of(panel, &view, pos(p)).expect("in view");
        r.canvas.pixel(x, y).unwrap()
    };
    // The car is correct: vehicle in truth and prediction, green among the errors; the farther point
    // on its ray is hidden behind it.
    assert_eq!(at(0, CAR.0), rgb(&schema, VEHICLE));
    assert_eq!(at(1, CAR.0), rgb(&schema, VEHICLE));
    assert_eq!(at(2, CAR.0), CORRECT);
    assert_eq!(at(0, BEHIND_CAR.0), rgb(&schema, VEHICLE));
    // The person is predicted as an object: wrong, red.
    assert_eq!(at(0, PERSON.0), rgb(&schema, HUMAN));
    assert_eq!(at(1, PERSON.0), rgb(&schema, OBJECT));
    assert_eq!(at(2, PERSON.0), WRONG);
    // An unlabelled point is grey in the ground truth and among the errors.
    assert_eq!(at(0, UNLABELLED.0), IGNORED);
    assert_eq!(at(1, UNLABELLED.0), rgb(&schema, GROUND));
    assert_eq!(at(2, UNLABELLED.0), IGNORED);
    // Straight up lies above the field of view's top row, where no point of this scene falls.
    let (x, y) = r.pixel_of(0, &view, [0.0, -10.0, 0.5]).unwrap();
    assert_eq!(r.canvas.pixel(x, y), Some(BACKGROUND));
    let e = r.errors.unwrap();
    assert_eq!((e.scored, e.wrong, e.ignored), (cloud.len() - 1, 2, 1));

    // The legend names exactly the classes present (ground, vehicle, nature, human, object; not
    // structure), then the marks, each swatch in its colour.
    assert_eq!(r.classes, vec![GROUND, VEHICLE, NATURE, HUMAN, OBJECT]);
    let labels: Vec<&str> = r.legend.iter().map(|e| e.label.as_str()).collect();
    assert_eq!(
        labels,
        vec!["ground", "vehicle", "nature", "human", "object", "ignored (unlabelled)", "correct", "wrong"]
    );
    for entry in &r.legend {
        let (x, y, w, h) = entry.swatch;
        assert_eq!(r.canvas.pixel(x + w / 2, y + h / 2), Some(entry.rgb), "{}", entry.label);
        assert_eq!(r.canvas.count_in(x, y, w, h, entry.rgb), (w * h) as usize, "{}", entry.label);
    }
    assert!(!labels.contains(&"structure"));
    assert_eq!(r.canvas.count(rgb(&schema, 1)), 0, "no structure colour anywhere");
}

#[test]
fn bev_panels_stand_side_by_side_and_show_the_highest_point() {
    let schema = LabelSchema::load("semantic-kitti-6").unwrap();
    let (cloud, truth, pred) = scene();
    let view = View::Bev(BevView::around(&cloud, None, Some(800)));
    let scene = Scene { cloud: &cloud, truth: Some(&truth), pred: Some(&pred), schema: &schema, title: "bev".into() };
    let r = render(&scene, &view).unwrap();
    assert_eq!(r.panels.len(), 3);
    for (k, p) in r.panels.iter().enumerate() {
        assert_eq!((p.width, p.height), (800, 800));
        assert_eq!(p.y, r.panels[0].y);
        if k > 0 {
            assert!(p.x >= r.panels[k - 1].x + 800);
        }
    }
    let at = |panel: usize, p: [f32; 3]| {
        let (x, y) = r.pixel_of(panel, &view, pos(p)).expect("in view");
        r.canvas.pixel(x, y).unwrap()
    };
    // Seen from above the car covers the ground point under it.
    assert_eq!(at(0, UNDER_CAR.0), rgb(&schema, VEHICLE));
    assert_eq!(at(2, UNDER_CAR.0), CORRECT);
    assert_eq!(at(1, PERSON.0), rgb(&schema, OBJECT));
    assert_eq!(at(2, PERSON.0), WRONG);
    // The sensor's own pixel holds no point.
    let (x, y) = r.pixel_of(0, &view, [0.0, 0.0, 0.0]).unwrap();
    assert_eq!(r.canvas.pixel(x, y), Some(BACKGROUND));
    // A ground point of the ring at +x, 12 m: 40 m + 12 m right of the left edge at 0.1 m a pixel.
    let (x, y) = r.pixel_of(0, &view, [12.0, 0.0, -1.73]).unwrap();
    assert_eq!((x - r.panels[0].x, y - r.panels[0].y), (520, 400));
    assert_eq!(r.canvas.pixel(x, y), Some(rgb(&schema, GROUND)));
}

#[test]
fn one_side_gives_one_panel_and_no_labels_a_remission_panel() {
    let schema = LabelSchema::load("semantic-kitti-6").unwrap();
    let (cloud, truth, _) = scene();
    let view = View::Range(RangeView::default());
    let r =
        render(&Scene { cloud: &cloud, truth: Some(&truth), pred: None, schema: &schema, title: "gt".into() }, &view)
            .unwrap();
    assert_eq!(r.panels.len(), 1);
    assert_eq!(r.panels[0].kind, PanelKind::Truth);
    // Truth alone: ground, vehicle, nature, human (the unlabelled point is ignored, its prediction unknown).
    assert_eq!(r.classes, vec![GROUND, VEHICLE, NATURE, HUMAN]);
    assert!(r.legend.iter().all(|e| e.label != "wrong" && e.label != "object"));
    assert!(r.errors.is_none());

    let r =
        render(&Scene { cloud: &cloud, truth: None, pred: None, schema: &schema, title: "raw".into() }, &view).unwrap();
    assert_eq!(r.panels.len(), 1);
    assert_eq!(r.panels[0].kind, PanelKind::Remission);
    assert!(r.classes.is_empty());
    let (x, y) = r.pixel_of(0, &view, pos(CAR.0)).unwrap();
    let p = r.canvas.pixel(x, y).unwrap();
    assert!(p[0] == p[1] && p[1] == p[2] && p[0] > 200, "bright grey for high remission: {p:?}");
}

#[test]
fn a_render_saves_as_a_png_of_its_size() {
    let schema = LabelSchema::load("semantic-kitti-6").unwrap();
    let (cloud, truth, pred) = scene();
    let view = View::Range(RangeView { row_scale: 2, ..Default::default() });
    let r = render(
        &Scene { cloud: &cloud, truth: Some(&truth), pred: Some(&pred), schema: &schema, title: "t".into() },
        &view,
    )
    .unwrap();
    assert_eq!(r.panels[0].height, 128);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sub/render.png");
    r.canvas.save_png(&path).unwrap();
    let back = Canvas::read_png(&path).unwrap();
    assert_eq!((back.width(), back.height()), (r.canvas.width(), r.canvas.height()));
    assert_eq!(back, r.canvas);
    // Only the picture is left: the temporary file was renamed over it.
    assert_eq!(std::fs::read_dir(path.parent().unwrap()).unwrap().count(), 1);
    if let Some(keep) = std::env::var_os("GIDSEG_VIZ_SAMPLES") {
        r.canvas.save_png(&std::path::Path::new(&keep).join("render-range.png")).unwrap();
        let bev = View::Bev(BevView::around(&cloud, Some(20.0), Some(400)));
        let s = Scene { cloud: &cloud, truth: Some(&truth), pred: Some(&pred), schema: &schema, title: "bev".into() };
        render(&s, &bev).unwrap().canvas.save_png(&std::path::Path::new(&keep).join("render-bev.png")).unwrap();
    }
}

#[test]
fn bad_labels_are_errors_that_name_the_file() {
    let schema = LabelSchema::load("semantic-kitti-6").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let short = dir.path().join("short.label");
    gidseg_io::write_labels(&short, &[40, 40, 10]).unwrap();
    let err = labels::read_raw(&short, 5).unwrap_err().to_string();
    assert!(err.contains("short.label") && err.contains("3 labels") && err.contains("5 points"), "{err}");
    let unknown = dir.path().join("unknown.label");
    gidseg_io::write_labels(&unknown, &[40, 7, 10]).unwrap();
    let err = labels::read_classes(&schema, &unknown, 3).unwrap_err().to_string();
    assert!(err.contains("unknown.label") && err.contains("point 1") && err.contains("label id 7"), "{err}");
    assert_eq!(labels::read_classes(&schema, &short, 3).unwrap(), vec![GROUND, GROUND, VEHICLE]);
    let err = labels::read_raw(&dir.path().join("missing.label"), 3).unwrap_err().to_string();
    assert!(err.contains("missing.label"), "{err}");

    // Classes that do not fit the cloud or the schema are refused, not drawn.
    let (cloud, truth, _) = scene();
    let view = View::Range(RangeView::default());
    let bad = vec![9u16; cloud.len()];
    let err = render(
        &Scene { cloud: &cloud, truth: Some(&truth), pred: Some(&bad), schema: &schema, title: "".into() },
        &view,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("point 0") && err.contains("class 9"), "{err}");
    let err = render(
        &Scene { cloud: &cloud, truth: Some(&truth[1..]), pred: None, schema: &schema, title: "".into() },
        &view,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains(&format!("{} ground-truth classes", cloud.len() - 1)), "{err}");
}
