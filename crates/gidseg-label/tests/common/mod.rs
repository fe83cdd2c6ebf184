//! What the labelling server's tests share: the real fixtures and a server on one of them.

use gidseg_geom::config::Config;
use gidseg_io::LabelSchema;
use gidseg_label::{Options, Running, Scorer, Session};
use std::path::{Path, PathBuf};

/// A path under the shared data folder, or `None` (the test is skipped) where it is missing.
pub fn shared(rel: &str) -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data").join(rel);
    if p.exists() {
        Some(p)
    } else {
        println!("skipped: real fixture {} is missing", p.display());
        None
    }
}

/// A server on `input` (six SemanticKITTI classes) saving into `labels`, on a free localhost port.
pub fn start(input: &Path, labels: &Path, max_window: usize, scorer: Option<Box<dyn Scorer>>) -> Running {
    let opts = Options {
        input: input.to_path_buf(),
        sequences: None,
        schema: LabelSchema::load("semantic-kitti-6").unwrap(),
        labels: labels.to_path_buf(),
        predictions: None,
        config: Config::default(),
        max_window,
    };
    gidseg_label::spawn(Session::open(opts, scorer).unwrap(), "127.0.0.1:0".parse().unwrap(), 2).unwrap()
}
