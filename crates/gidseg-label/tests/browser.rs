//! The labelling page in a real browser: headless Chromium (Debian's `chromium`, or the one
//! `GIDSEG_CHROMIUM` names) driven over the DevTools protocol. It loads the real fixture scan, must
//! draw it, and a stroke of synthetic mouse events must save exactly the points under the brush;
//! on the range-view sequence one stroke over a window of scans labels each scan in its own file.
//! Skipped where no Chromium is installed, except under CI (`CI` set), where it fails.
//! `GIDSEG_SCREENSHOT=FILE` saves the page, painted, as a PNG (the README's picture).

mod common;

use chromiumoxide::browser::{Browser, BrowserConfig};
use chromiumoxide::cdp::browser_protocol::input::{DispatchMouseEventParams, DispatchMouseEventType, MouseButton};
use chromiumoxide::handler::viewport::Viewport;
use chromiumoxide::page::{Page, ScreenshotParams};
use common::{shared, start};
use futures::StreamExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

fn chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("GIDSEG_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    ["chromium", "chromium-browser", "google-chrome", "google-chrome-stable"]
        .iter()
        .flat_map(|name| std::env::split_paths(&path).map(move |d| d.join(name)))
        .find(|p| p.is_file())
}

/// The browser, or `None` (skip) where there is none outside CI.
fn browser_or_skip() -> Option<PathBuf> {
    match chromium() {
        Some(p) => Some(p),
        None if std::env::var_os("CI").is_some() => panic!("no chromium found (install Debian's `chromium`)"),
        None => {
            println!("skipped: no chromium found");
            None
        }
    }
}

const W: u32 = 1280;
const H: u32 = 800;

/// Starts the browser with a fresh profile in `profile` (kept by the caller until the browser closes).
async fn launch(exe: &Path, profile: &Path) -> (Browser, tokio::task::JoinHandle<()>) {
    let config = BrowserConfig::builder()
        .chrome_executable(exe)
        .new_headless_mode()
        .no_sandbox()
        .user_data_dir(profile)
        .viewport(Viewport { width: W, height: H, device_scale_factor: Some(1.0), ..Default::default() })
        .window_size(W, H)
        // WebGL2 in software where there is no GPU.
        .args(["--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--ignore-gpu-blocklist"])
        .launch_timeout(Duration::from_secs(60))
        .request_timeout(Duration::from_secs(60))
        .build()
        .unwrap();
    let (browser, mut handler) = Browser::launch(config).await.expect("chromium starts");
    let events = tokio::spawn(async move { while handler.next().await.is_some() {} });
    (browser, events)
}

async fn eval<T: serde::de::DeserializeOwned>(page: &Page, js: &str) -> T {
    page.evaluate(js).await.unwrap_or_else(|e| panic!("{js}: {e}")).into_value().unwrap()
}

async fn wait_for(page: &Page, js: &str, what: &str) {
    let t = Instant::now();
    while !eval::<bool>(page, js).await {
        let status: String = eval(page, "document.getElementById('status').textContent").await;
        let message: String = eval(page, "document.getElementById('message').textContent").await;
        assert!(t.elapsed() < Duration::from_secs(60), "{what}: timed out (status {status:?}, message {message:?})");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn mouse(page: &Page, kind: DispatchMouseEventType, x: f64, y: f64) {
    let mut b = DispatchMouseEventParams::builder().r#type(kind.clone()).x(x).y(y);
    if kind != DispatchMouseEventType::MouseMoved {
        b = b.button(MouseButton::Left).click_count(1);
    } else {
        b = b.button(MouseButton::Left).buttons(1);
    }
    page.execute(b.build().unwrap()).await.unwrap();
}

/// Drags the left button along `path` (page pixels).
async fn stroke(page: &Page, path: &[(f64, f64)]) {
    mouse(page, DispatchMouseEventType::MousePressed, path[0].0, path[0].1).await;
    for &(x, y) in &path[1..] {
        mouse(page, DispatchMouseEventType::MouseMoved, x, y).await;
    }
    let &(x, y) = path.last().unwrap();
    mouse(page, DispatchMouseEventType::MouseReleased, x, y).await;
}

/// How far each point lies from the stroke on screen (canvas pixels), as the page projects it;
/// infinite behind the camera.
fn distances(xyz: &[[f32; 3]], m: &[f64], size: [f64; 2], path: &[(f64, f64)]) -> Vec<f64> {
    xyz.iter()
        .map(|p| {
            let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
            let w = m[3] * x + m[7] * y + m[11] * z + m[15];
            if w <= 1e-6 || !w.is_finite() {
                return f64::INFINITY;
            }
            let sx = ((m[0] * x + m[4] * y + m[8] * z + m[12]) / w * 0.5 + 0.5) * size[0];
            let sy = (0.5 - (m[1] * x + m[5] * y + m[9] * z + m[13]) / w * 0.5) * size[1];
            path.windows(2)
                .map(|s| {
                    let ((x0, y0), (x1, y1)) = (s[0], s[1]);
                    let (dx, dy) = (x1 - x0, y1 - y0);
                    let l2 = dx * dx + dy * dy;
                    let t = if l2 > 0.0 { (((sx - x0) * dx + (sy - y0) * dy) / l2).clamp(0.0, 1.0) } else { 0.0 };
                    (sx - x0 - t * dx).hypot(sy - y0 - t * dy)
                })
                .fold(f64::INFINITY, f64::min)
        })
        .collect()
}

/// Checks that exactly the points within the brush radius of the stroke carry `raw` (up to half a
/// pixel at the rim) and that none else is labelled; returns how many are.
fn assert_brushed(labels: &[u32], dist: &[f64], radius: f64, raw: u32) -> usize {
    assert_eq!(labels.len(), dist.len());
    let mut n = 0;
    for (i, (&l, &d)) in labels.iter().zip(dist).enumerate() {
        if d < radius - 0.5 {
            assert_eq!(l, raw, "point {i} at {d:.2} px of the stroke is not labelled");
        } else if d > radius + 0.5 {
            assert_eq!(l, 0, "point {i} at {d:.2} px of the stroke is labelled");
        }
        n += (l != 0) as usize;
    }
    n
}

/// A horizontal stroke across the middle of the canvas, in steps of 6 px.
fn across(left: f64, top: f64, cw: f64, ch: f64) -> Vec<(f64, f64)> {
    let y = (top + ch * 0.55).round();
    (0..=40).map(|k| ((left + cw * 0.3 + k as f64 * 6.0).round(), y)).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_draws_a_real_scan_and_a_stroke_saves_exactly_the_brushed_points() {
    let (Some(scan), Some(exe)) = (shared("semantickitti/sequences/00/velodyne/000000.bin"), browser_or_skip()) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let server = start(&scan, dir.path(), 4, None);
    let profile = tempfile::tempdir().unwrap();
    let (mut browser, events) = launch(&exe, profile.path()).await;
    let t = Instant::now();
    let page = browser.new_page(server.url()).await.unwrap();
    wait_for(&page, "!!(window.gidseg && window.gidseg.ready)", "the scan loads").await;
    println!(
        "124,668 points: page ready {} ms after navigation ({:.0} ms in the page's load)",
        t.elapsed().as_millis(),
        eval::<f64>(&page, "gidseg.loadMs").await
    );

    // Something is drawn: the canvas is not all background.
    let png = page.screenshot(ScreenshotParams::builder().build()).await.unwrap();
    let img = image::load_from_memory(&png).unwrap().to_rgb8();
    let rect: Vec<f64> = eval(&page, "gidseg.canvasRect()").await;
    let (left, top, cw, ch) = (rect[0], rect[1], rect[2], rect[3]);
    let bg = img.get_pixel((left + 2.0) as u32, (top + 2.0) as u32).0;
    let drawn = (top as u32..(top + ch) as u32)
        .flat_map(|y| (left as u32..(left + cw) as u32).map(move |x| (x, y)))
        .filter(|&(x, y)| img.get_pixel(x, y).0.iter().zip(&bg).any(|(a, b)| a.abs_diff(*b) > 24))
        .count();
    assert!(drawn > 5000, "only {drawn} pixels differ from the background");

    // A stroke of "ground" from above, through (every point under the brush, hidden or not).
    let _: bool = eval(&page, "gidseg.topView(); gidseg.setTool('brush'); gidseg.selectClass(0); gidseg.setThrough(true); gidseg.setBrush(30); true").await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let m: Vec<f64> = eval(&page, "gidseg.mvp()").await;
    let size: Vec<f64> = eval(&page, "gidseg.size()").await;
    let path = across(left, top, cw, ch);
    stroke(&page, &path).await;
    let _: bool = eval(&page, "gidseg.flush().then(() => true)").await;
    wait_for(&page, "gidseg.pending === 0", "the stroke is saved").await;

    let file = dir.path().join("sequences/00/labels/000000.label");
    let labels = gidseg_io::kitti::read_label_file(&file).unwrap();
    let cloud = gidseg_io::read_cloud(&scan).unwrap();
    let local: Vec<(f64, f64)> = path.iter().map(|&(x, y)| (x - left, y - top)).collect();
    let dist = distances(&cloud.xyz, &m, [size[0], size[1]], &local);
    let n = assert_brushed(&labels, &dist, 15.0, 40);
    assert!(n > 200, "the stroke labelled {n} points");
    let counts: Vec<u64> = eval(&page, "gidseg.state.counts").await;
    assert_eq!(counts[0] as usize, n, "the legend counts what was saved");

    // The same stroke painting only the visible points labels fewer, all of them under the brush.
    let _: bool = eval(&page, "gidseg.undo(); gidseg.setThrough(false); gidseg.selectClass(2); true").await;
    stroke(&page, &path).await;
    let _: bool = eval(&page, "gidseg.flush().then(() => true)").await;
    wait_for(&page, "gidseg.pending === 0", "the second stroke is saved").await;
    let labels = gidseg_io::kitti::read_label_file(&file).unwrap();
    let visible = labels.iter().filter(|&&l| l == 10).count();
    assert_eq!(labels.iter().filter(|&&l| l != 0 && l != 10).count(), 0, "the undone stroke is gone");
    assert!(visible > 0 && visible < n, "visible-only stroke labelled {visible} of {n}");
    for (i, &l) in labels.iter().enumerate() {
        assert!(l == 0 || dist[i] <= 15.5, "point {i} labelled at {:.1} px", dist[i]);
    }

    if let Some(out) = std::env::var_os("GIDSEG_SCREENSHOT") {
        // A ground stroke beside the vehicle one, then the whole scan.
        let _: bool = eval(&page, "gidseg.selectClass(0); gidseg.setThrough(true); true").await;
        let lower: Vec<(f64, f64)> = path.iter().map(|&(x, y)| (x, y + 45.0)).collect();
        stroke(&page, &lower).await;
        let _: bool = eval(&page, "gidseg.flush().then(() => true)").await;
        let _: bool = eval(&page, "gidseg.fitView(); true").await;
        tokio::time::sleep(Duration::from_millis(300)).await;
        std::fs::write(out, page.screenshot(ScreenshotParams::builder().build()).await.unwrap()).unwrap();
    }
    browser.close().await.unwrap();
    events.abort();
    server.stop().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_stroke_on_a_window_of_scans_labels_each_scan_in_its_own_file() {
    let (Some(root), Some(exe)) = (shared("semantickitti-rangeview"), browser_or_skip()) else { return };
    let dir = tempfile::tempdir().unwrap();
    let server = start(&root, dir.path(), 4, None);
    let profile = tempfile::tempdir().unwrap();
    let (mut browser, events) = launch(&exe, profile.path()).await;
    let page = browser.new_page(server.url()).await.unwrap();
    wait_for(&page, "!!(window.gidseg && window.gidseg.ready)", "the first scan loads").await;
    // Scan 5 with two scans each side, seen from above.
    let _: bool = eval(&page, "gidseg.load(5, 2).then(() => true)").await;
    let _: bool =
        eval(&page, "gidseg.topView(); gidseg.selectClass(0); gidseg.setThrough(true); gidseg.setBrush(30); true")
            .await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let m: Vec<f64> = eval(&page, "gidseg.mvp()").await;
    let size: Vec<f64> = eval(&page, "gidseg.size()").await;
    let rect: Vec<f64> = eval(&page, "gidseg.canvasRect()").await;
    let path = across(rect[0], rect[1], rect[2], rect[3]);
    stroke(&page, &path).await;
    let _: bool = eval(&page, "gidseg.flush().then(() => true)").await;
    wait_for(&page, "gidseg.pending === 0", "the stroke is saved").await;

    // The map as the server accumulates it; each scan's file holds its own points' labels.
    let seq = gidseg_io::kitti::Sequence::new(&root, "00");
    let names = seq.scan_names().unwrap();
    let map =
        gidseg_geom::accumulate::accumulate_scans(&seq, &names, 5, 2, Some(&seq.scan_to_world().unwrap())).unwrap();
    let local: Vec<(f64, f64)> = path.iter().map(|&(x, y)| (x - rect[0], y - rect[1])).collect();
    let dist = distances(&map.cloud.xyz, &m, [size[0], size[1]], &local);
    let (mut at, mut files) = (0, 0);
    for (name, &n) in map.scans.iter().zip(&map.scan_points) {
        let f = dir.path().join(format!("sequences/00/labels/{name}.label"));
        // A scan the stroke missed has no file.
        let labels = if f.exists() { gidseg_io::kitti::read_label_file(&f).unwrap() } else { vec![0; n] };
        assert_eq!(labels.len(), n, "{}", f.display());
        if assert_brushed(&labels, &dist[at..at + n], 15.0, 40) > 0 {
            files += 1;
        }
        at += n;
    }
    assert!(files >= 3, "one stroke labelled points of {files} scans");
    // Scans outside the window are untouched.
    assert!(!dir.path().join("sequences/00/labels/000002.label").exists());
    browser.close().await.unwrap();
    events.abort();
    server.stop().unwrap();
}
