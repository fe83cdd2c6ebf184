//! The labelling server's HTTP API against a server started here, on the real SemanticKITTI
//! fixture: load, save, reload, the map of a window of scans, and every kind of bad request.

mod common;

use common::{shared, start};
use gidseg_io::LabelSchema;
use gidseg_label::Running;
use std::io::Read;

/// A response's status and body (4xx and 5xx included).
fn call(req: ureq::Request, body: Option<&[u8]>) -> (u16, Vec<u8>) {
    let r = match body {
        Some(b) => req.send_bytes(b),
        None => req.call(),
    };
    let resp = match r {
        Ok(r) => r,
        Err(ureq::Error::Status(_, r)) => r,
        Err(e) => panic!("request failed: {e}"),
    };
    let status = resp.status();
    let mut bytes = Vec::new();
    resp.into_reader().read_to_end(&mut bytes).unwrap();
    (status, bytes)
}

fn get(s: &Running, path: &str) -> (u16, Vec<u8>) {
    call(ureq::get(&format!("http://{}{path}", s.addr)).set("x-gidseg-token", &s.token), None)
}

fn put(s: &Running, path: &str, body: &[u8]) -> (u16, Vec<u8>) {
    call(ureq::put(&format!("http://{}{path}", s.addr)).set("x-gidseg-token", &s.token), Some(body))
}

fn json(bytes: &[u8]) -> serde_json::Value {
    serde_json::from_slice(bytes).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(bytes)))
}

fn as_bytes(labels: &[u32]) -> Vec<u8> {
    labels.iter().flat_map(|l| l.to_le_bytes()).collect()
}

/// The header and the `painted` array of a points response.
fn points(bytes: &[u8]) -> (serde_json::Value, Vec<u16>) {
    assert_eq!(&bytes[..4], b"GSL1");
    let h = u32::from_le_bytes(bytes[4..8].try_into().unwrap()) as usize;
    let header = json(&bytes[8..8 + h]);
    let a = &header["arrays"]["painted"];
    let (at, n) = (a["offset"].as_u64().unwrap() as usize, a["length"].as_u64().unwrap() as usize);
    let painted = bytes[at..at + 2 * n].chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
    (header, painted)
}

const SCAN0: &str = "semantickitti/sequences/00/velodyne/000000.bin";
const POINTS0: usize = 124668;

#[test]
fn painted_labels_are_saved_where_preprocess_reads_them_and_reload() {
    let Some(scan) = shared(SCAN0) else { return };
    let dir = tempfile::tempdir().unwrap();
    let labels = dir.path().join("mine");
    let s = start(&scan, &labels, 2, None);
    let (status, body) = get(&s, "/api/session");
    assert_eq!(status, 200);
    let info = json(&body);
    assert_eq!(info["schema"], "semantic-kitti-6");
    assert_eq!(info["classes"].as_array().unwrap().len(), 6);
    let ids: Vec<&str> = info["scans"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["00/000000", "00/000001", "00/000002"]);
    assert_eq!(info["start"], 0);

    // The scan, its ground truth, nothing painted yet.
    let (status, body) = get(&s, "/api/scans/0/points");
    assert_eq!(status, 200);
    let (header, painted) = points(&body);
    assert_eq!(header["points"], POINTS0);
    assert!(header["arrays"]["gt"].is_object() && header["arrays"]["xyz"]["length"] == 3 * POINTS0);
    assert!(painted.iter().all(|&p| p == u16::MAX));

    // Road (raw 40) on points 0..100, car (raw 10) on 500..550.
    let mut raw = vec![0u32; POINTS0];
    raw[..100].fill(40);
    raw[500..550].fill(10);
    let (status, body) = put(&s, "/api/scans/0/labels", &as_bytes(&raw));
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
    assert_eq!(json(&body)["labelled"], 150);
    let file = labels.join("sequences/00/labels/000000.label");
    assert_eq!(gidseg_io::kitti::read_label_file(&file).unwrap(), raw);
    // preprocess reads it as the scan's sparse annotation.
    let sparse =
        gidseg_geom::sparse::read_sparse_file(&file, POINTS0, &LabelSchema::load("semantic-kitti-6").unwrap()).unwrap();
    assert_eq!(sparse.iter().filter(|&&c| c == 0).count(), 100);
    assert_eq!(sparse.iter().filter(|&&c| c == 2).count(), 50);
    assert_eq!(sparse.iter().filter(|&&c| c != gidseg_io::schema::IGNORE).count(), 150);
    assert_eq!(get(&s, "/api/scans/0/labels").1, as_bytes(&raw));
    s.stop().unwrap();

    // A new session on the same folder resumes.
    let s = start(&scan, &labels, 2, None);
    assert_eq!(get(&s, "/api/scans/0/labels").1, as_bytes(&raw));
    let (_, painted) = points(&get(&s, "/api/scans/0/points").1);
    assert!(painted[..100].iter().all(|&p| p == 0) && painted[500..550].iter().all(|&p| p == 2));
    assert_eq!(painted.iter().filter(|&&p| p != u16::MAX).count(), 150);
    // The other scans have no file until painted.
    assert!(!labels.join("sequences/00/labels/000001.label").exists());
}

#[test]
fn a_window_is_the_scans_around_one_in_its_frame_each_saved_on_its_own() {
    let Some(root) = shared("semantickitti-rangeview") else { return };
    let dir = tempfile::tempdir().unwrap();
    let s = start(&root, dir.path(), 2, None);
    let (status, body) = get(&s, "/api/scans/5/points?window=2");
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
    let (header, _) = points(&body);
    let segs = header["segments"].as_array().unwrap();
    let seq = gidseg_io::kitti::Sequence::new(&root, "00");
    let names = seq.scan_names().unwrap();
    let map =
        gidseg_geom::accumulate::accumulate_scans(&seq, &names, 5, 2, Some(&seq.scan_to_world().unwrap())).unwrap();
    let ids: Vec<&str> = segs.iter().map(|s| s["id"].as_str().unwrap()).collect();
    let want: Vec<String> = map.scans.iter().map(|n| format!("00/{n}")).collect();
    assert_eq!(ids, want, "the centre scan first, then its neighbours");
    assert_eq!(segs.len(), 5);
    let mut at = 0;
    for (seg, &n) in segs.iter().zip(&map.scan_points) {
        assert_eq!(seg["start"], at);
        assert_eq!(seg["count"], n);
        at += n;
    }
    assert_eq!(header["points"], map.cloud.len());
    // The points are the accumulated map's, in the centre scan's frame.
    let xyz = &header["arrays"]["xyz"];
    let off = xyz["offset"].as_u64().unwrap() as usize;
    let last = map.cloud.len() - 1;
    let got: Vec<f32> =
        (0..3).map(|c| f32::from_le_bytes(body[off + 4 * (3 * last + c)..][..4].try_into().unwrap())).collect();
    assert_eq!(got, map.cloud.xyz[last]);

    // Each scan of the window saves to its own file.
    for seg in segs.iter().take(2) {
        let (k, n) = (seg["scan"].as_u64().unwrap(), seg["count"].as_u64().unwrap() as usize);
        let mut raw = vec![0u32; n];
        raw[0] = 70;
        assert_eq!(put(&s, &format!("/api/scans/{k}/labels"), &as_bytes(&raw)).0, 200);
    }
    for id in &ids[..2] {
        let name = id.split_once('/').unwrap().1;
        let f = dir.path().join(format!("sequences/00/labels/{name}.label"));
        assert_eq!(gidseg_io::kitti::read_label_file(&f).unwrap()[0], 70, "{}", f.display());
    }
    // A window beyond the session's limit is refused.
    assert_eq!(get(&s, "/api/scans/5/points?window=3").0, 400);
}

#[test]
fn bad_requests_get_a_4xx_with_a_message_and_write_nothing() {
    let Some(scan) = shared(SCAN0) else { return };
    let dir = tempfile::tempdir().unwrap();
    let s = start(&scan, dir.path(), 2, None);
    let base = format!("http://{}", s.addr);
    let message = |(status, body): (u16, Vec<u8>)| -> (u16, String) {
        (status, json(&body)["error"].as_str().unwrap_or_default().to_string())
    };

    // No token, a wrong token: nothing is read or written. (A short body: the server answers
    // before reading it, so a long one would still be in flight when it closes.)
    let full = as_bytes(&[40u32; 4]);
    let (st, msg) = message(call(ureq::put(&format!("{base}/api/scans/0/labels")), Some(&full)));
    assert_eq!(st, 401, "{msg}");
    assert!(msg.contains("token"));
    assert_eq!(call(ureq::get(&format!("{base}/api/session")), None).0, 401);
    let wrong = ureq::put(&format!("{base}/api/scans/0/labels")).set("x-gidseg-token", "0123");
    assert_eq!(call(wrong, Some(&full)).0, 403);
    // The token as a query parameter works as the header does.
    assert_eq!(call(ureq::get(&format!("{base}/api/session?token={}", s.token)), None).0, 200);

    // Wrong lengths, unknown ids, a cut-off label.
    let (st, msg) = message(put(&s, "/api/scans/0/labels", &as_bytes(&vec![40u32; POINTS0 - 1])));
    assert_eq!(st, 400);
    assert!(msg.contains("124667 labels sent for its 124668 points"), "{msg}");
    let mut raw = vec![0u32; POINTS0];
    raw[7] = 9999;
    let (st, msg) = message(put(&s, "/api/scans/0/labels", &as_bytes(&raw)));
    assert_eq!(st, 400);
    assert!(msg.contains("label 9999 of point 7") && msg.contains("40"), "{msg}");
    raw[7] = 1; // "outlier": a raw id the schema ignores is no class to paint
    assert_eq!(put(&s, "/api/scans/0/labels", &as_bytes(&raw)).0, 400);
    let (st, msg) = message(put(&s, "/api/scans/0/labels", &[1, 2, 3, 4, 5]));
    assert_eq!(st, 400);
    assert!(msg.contains("5 bytes"), "{msg}");

    // Scans that are not there, traversal attempts, unknown calls.
    for path in [
        "/api/scans/3/labels",
        "/api/scans/abc/labels",
        "/api/scans/-1/points",
        "/api/scans/..%2F..%2F..%2Fetc%2Fpasswd/labels",
        "/api/scans/0/points?window=x",
    ] {
        assert_eq!(get(&s, path).0, 400, "{path}");
    }
    for path in
        ["/api/scans/../../etc/passwd", "/../../../etc/passwd", "/api/nothing", "/web/app.js", "/%2e%2e/Cargo.toml"]
    {
        let (st, body) = get(&s, path);
        assert!(st == 404 || st == 400, "{path}: {st}");
        assert!(!String::from_utf8_lossy(&body).contains("root:"), "{path}");
    }
    // A scan of one file has no window.
    assert_eq!(get(&s, "/api/scans/0/points?window=9").0, 400);
    // Nothing was written.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    // The page itself needs no token, and loads nothing from elsewhere.
    let (st, body) = call(ureq::get(&format!("{base}/")), None);
    assert_eq!(st, 200);
    let html = String::from_utf8(body).unwrap();
    assert!(html.contains("app.js") && !html.contains("http://") && !html.contains("https://"));
}

#[test]
fn dense_label_files_are_never_overwritten() {
    let Some(scan) = shared(SCAN0) else { return };
    let dense = shared("semantickitti/sequences/00/labels/000000.label").unwrap();
    // A copy of the fixture's layout whose labels folder is also given as --labels.
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("sequences/00");
    std::fs::create_dir_all(seq.join("velodyne")).unwrap();
    std::fs::create_dir_all(seq.join("labels")).unwrap();
    std::fs::copy(&scan, seq.join("velodyne/000000.bin")).unwrap();
    std::fs::copy(&dense, seq.join("labels/000000.label")).unwrap();
    let before = std::fs::read(seq.join("labels/000000.label")).unwrap();
    let s = start(&seq.join("velodyne/000000.bin"), dir.path(), 0, None);
    let (_, body) = get(&s, "/api/scans/0/points");
    let (header, _) = points(&body);
    assert!(header["segments"][0]["locked"].as_str().unwrap().contains("own (dense) label file"));
    let (st, body) = put(&s, "/api/scans/0/labels", &as_bytes(&vec![0u32; POINTS0]));
    assert_eq!(st, 409, "{}", String::from_utf8_lossy(&body));
    assert_eq!(std::fs::read(seq.join("labels/000000.label")).unwrap(), before);
    s.stop().unwrap();

    // A labels folder holding a fully labelled file: read, shown, never overwritten.
    let other = tempfile::tempdir().unwrap();
    let f = other.path().join("sequences/00/labels/000000.label");
    std::fs::create_dir_all(f.parent().unwrap()).unwrap();
    std::fs::copy(&dense, &f).unwrap();
    let s = start(&scan, other.path(), 0, None);
    let (st, body) = put(&s, "/api/scans/0/labels", &as_bytes(&vec![0u32; POINTS0]));
    assert_eq!(st, 409);
    assert!(json(&body)["error"].as_str().unwrap().contains("never overwritten"));
    assert_eq!(std::fs::read(&f).unwrap(), before);
}

/// A model stand-in: class `i % 6` and margin `i / n` for point `i`.
struct Stub;

impl gidseg_label::Scorer for Stub {
    fn score(
        &self,
        unit: &gidseg_geom::units::Unit,
        _: gidseg_geom::units::Dataset,
    ) -> Result<(Vec<u16>, Vec<f32>), String> {
        let n = gidseg_io::read_cloud(&unit.cloud_path()).map_err(|e| e.to_string())?.len();
        Ok(((0..n).map(|i| (i % 6) as u16).collect(), (0..n).map(|i| i as f32 / n as f32).collect()))
    }
}

#[test]
fn a_scorer_adds_predictions_and_margins_to_every_scan_of_a_window() {
    let Some(scan) = shared(SCAN0) else { return };
    let dir = tempfile::tempdir().unwrap();
    let s = start(&scan, dir.path(), 1, Some(Box::new(Stub)));
    assert_eq!(json(&get(&s, "/api/session").1)["scorer"], true);
    let (_, body) = get(&s, "/api/scans/1/points?window=1");
    let (header, _) = points(&body);
    let read = |name: &str, at: usize| -> f32 {
        let a = &header["arrays"][name];
        let off = a["offset"].as_u64().unwrap() as usize;
        match a["type"].as_str().unwrap() {
            "u16" => u16::from_le_bytes(body[off + 2 * at..][..2].try_into().unwrap()) as f32,
            _ => f32::from_le_bytes(body[off + 4 * at..][..4].try_into().unwrap()),
        }
    };
    // Each scan's own points carry its own scores: point k of the second segment is its point k.
    let seg = &header["segments"][1];
    let (start, count) = (seg["start"].as_u64().unwrap() as usize, seg["count"].as_u64().unwrap() as usize);
    for k in [0, 7, count - 1] {
        assert_eq!(read("pred", start + k), (k % 6) as f32);
        assert_eq!(read("margin", start + k), k as f32 / count as f32);
    }
}
