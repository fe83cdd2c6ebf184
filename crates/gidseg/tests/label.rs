//! `gidseg label` as a user starts it: it prints the URL with its token, serves the session, and
//! stops cleanly on Ctrl-C (SIGINT).

use std::io::{BufRead, BufReader, Read};
use std::path::PathBuf;
use std::process::{Command, Stdio};

#[test]
fn label_serves_the_scan_and_stops_on_ctrl_c() {
    let scan = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/semantickitti/sequences/00/velodyne/000000.bin");
    if !scan.exists() {
        println!("skipped: real fixture {} is missing", scan.display());
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_gidseg"))
        .args(["label", "--input"])
        .arg(&scan)
        .arg("--labels")
        .arg(dir.path().join("mine"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut url = None;
    for _ in 0..5 {
        let mut line = String::new();
        out.read_line(&mut line).unwrap();
        if let Some(u) = line.strip_prefix("open ") {
            url = Some(u.trim().to_string());
            break;
        }
    }
    let url = url.expect("the URL is printed");
    assert!(url.starts_with("http://127.0.0.1:"), "binds to localhost by default: {url}");
    let (base, token) = url.split_once("/?token=").unwrap();
    assert_eq!(token.len(), 32);
    let info: serde_json::Value = serde_json::from_reader(
        ureq::get(&format!("{base}/api/session")).set("x-gidseg-token", token).call().unwrap().into_reader(),
    )
    .unwrap();
    assert_eq!(info["scans"].as_array().unwrap().len(), 3);
    assert!(ureq::get(&format!("{base}/api/session")).call().is_err(), "no token, no answer");

    // SAFETY: sends SIGINT (what Ctrl-C sends) to our own child process.
    let rc = unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    assert_eq!(rc, 0);
    let status = child.wait().unwrap();
    let mut rest = String::new();
    out.read_to_string(&mut rest).unwrap();
    assert!(status.success(), "exit {status:?}: {rest}");
    assert!(rest.contains("stopped"), "{rest}");
}
