//! `gidseg label`: a local web app that shows scans, ground truth and predictions in 3D and saves the
//! sparse labels a person paints, as `.label` files in the layout `sparse.labels_dir` reads.
//!
//! [`session`] holds the scans and labels (no deep-learning dependency: a model comes in as a
//! [`session::Scorer`]), [`points`] is the binary form points travel in, [`server`] the HTTP API and
//! the page (`web/`, embedded in the binary: WebGL2, no CDN).

pub mod points;
pub mod server;
pub mod session;

pub use server::{Running, spawn};
pub use session::{Failure, Options, Scorer, Session};
