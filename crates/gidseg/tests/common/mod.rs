//! Helpers shared by the CLI integration tests: the binary, the real fixtures, output checks.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Command, Output};

/// The shared fixtures folder beside the repository (`../shared/data`), or `None` with a printed
/// reason where it is missing (it never is in CI).
pub fn fixtures() -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    if p.is_dir() {
        Some(p)
    } else {
        eprintln!("skipped: fixtures folder {} is missing", p.display());
        None
    }
}

pub fn gidseg(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_gidseg")).args(args).output().expect("run gidseg")
}

/// Runs gidseg, expects success, parses stdout as JSON.
pub fn gidseg_json(args: &[&str]) -> serde_json::Value {
    let out = gidseg(args);
    assert!(out.status.success(), "gidseg {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("stdout is one JSON object")
}

/// Runs gidseg, expects a clean failure: non-zero exit, `needle` in stderr, no panic.
pub fn expect_clean_error(args: &[&str], needle: &str) -> String {
    let out = gidseg(args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "gidseg {args:?} should fail");
    assert!(!stderr.contains("panicked"), "gidseg {args:?} panicked: {stderr}");
    assert!(stderr.contains(needle), "gidseg {args:?}: expected `{needle}` in: {stderr}");
    assert_eq!(stderr.trim_end().lines().filter(|l| l.starts_with("error:")).count(), 1, "{stderr}");
    stderr
}

/// `gidseg preprocess` of the SemanticKITTI root `root` with `config` into `out`; expects success.
pub fn preprocess_kitti(root: &std::path::Path, config: &str, out: &std::path::Path) {
    let o = gidseg(&[
        "preprocess",
        "--dataset",
        "semantic-kitti",
        "--root",
        root.to_str().unwrap(),
        "--config",
        config,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "preprocess {}: {}", root.display(), String::from_utf8_lossy(&o.stderr));
}
