//! What a labelling session holds: the scans of the input, their points (one scan or a window of a
//! sequence accumulated in the centre scan's frame), ground truth, predictions, and the painted
//! sparse labels, loaded from and saved to the `sparse.labels_dir` layout.

use gidseg_geom::accumulate::{accumulate_scans, window};
use gidseg_geom::config::Config;
use gidseg_geom::units::{Dataset, Unit, kitti_layout, output_path, sparse_label_path, units_for_input};
use gidseg_io::schema::IGNORE;
use gidseg_io::{LabelSchema, PointCloud, Transform, semantic_id};
use serde::Serialize;
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// A failed request or session step: what the client gets back (an HTTP status and a message).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Failure {
    /// The request is malformed or names no scan (400).
    BadRequest(String),
    /// The request would overwrite what must not be written (409).
    Conflict(String),
    /// Reading or writing a file failed (500; the message names the file).
    Internal(String),
}

impl Failure {
    pub fn message(&self) -> &str {
        match self {
            Failure::BadRequest(m) | Failure::Conflict(m) | Failure::Internal(m) => m,
        }
    }
}

impl std::fmt::Display for Failure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.message())
    }
}

impl From<gidseg_io::Error> for Failure {
    fn from(e: gidseg_io::Error) -> Self {
        Failure::Internal(e.to_string())
    }
}

impl From<gidseg_geom::Error> for Failure {
    fn from(e: gidseg_geom::Error) -> Self {
        Failure::Internal(e.to_string())
    }
}

/// A model that predicts a unit's points: each point's class (of the session's schema; [`IGNORE`]
/// for none) and margin (top probability less the runner-up's; low = unsure). The command line
/// implements it with a checkpoint, so this crate needs no deep-learning dependency.
pub trait Scorer: Send + Sync {
    fn score(&self, unit: &Unit, dataset: Dataset) -> Result<(Vec<u16>, Vec<f32>), String>;
}

/// A scorer's classes and margins of one scan's points.
type Scores = (Vec<u16>, Vec<f32>);

/// How a session is opened.
pub struct Options {
    /// Anything `gidseg predict` reads: a scan, a sequence's velodyne folder, a SemanticKITTI root,
    /// LAS / LAZ / PLY / Semantic3D files or a folder of them.
    pub input: PathBuf,
    /// SemanticKITTI sequences to open from a root (all when `None`).
    pub sequences: Option<Vec<String>>,
    /// The label schema (the classes a person paints, their raw ids and colours).
    pub schema: LabelSchema,
    /// Where the painted `.label` files go (the layout `sparse.labels_dir` reads).
    pub labels: PathBuf,
    /// A `gidseg predict` output folder whose predictions are shown.
    pub predictions: Option<PathBuf>,
    /// Settings the scans are found with (a checkpoint's, where one scores them).
    pub config: Config,
    /// The largest accumulation window a client may ask for (scans on each side).
    pub max_window: usize,
}

/// The file in a labels folder that lists the label files `gidseg label` wrote there.
pub const MANIFEST: &str = "gidseg-label-files.json";

/// The labelled share from which an existing file counts as dense labels (read, never written).
pub const DENSE_SHARE: f64 = 0.9;

/// One scan's painted labels as its `.label` file holds them (raw ids; 0 = unlabelled).
struct Painted {
    raw: Vec<u32>,
    /// Why the file may not be written, where it may not: it is the scan's own label file, or it
    /// labels most points (a dense file) and this tool did not write it.
    locked: Option<String>,
}

/// An open labelling session (shared by the server's requests).
pub struct Session {
    units: Vec<(Dataset, Unit)>,
    by_id: HashMap<String, usize>,
    /// The scan first shown.
    start: usize,
    schema: LabelSchema,
    labels: PathBuf,
    predictions: Option<PathBuf>,
    scorer: Option<Box<dyn Scorer>>,
    max_window: usize,
    painted: Mutex<HashMap<usize, Painted>>,
    scored: Mutex<HashMap<usize, Arc<Scores>>>,
    /// Each sequence's scan -> world transforms, by sequence folder; `None` where it has no poses.
    poses: Mutex<HashMap<PathBuf, Option<Arc<Vec<Transform>>>>>,
}

/// A class a person can paint.
#[derive(Debug, Serialize)]
pub struct ClassInfo {
    pub name: String,
    pub rgb: [u8; 3],
    /// The raw id written for it in a `.label` file.
    pub raw_id: u32,
}

/// A scan of the session, as the page lists it.
#[derive(Debug, Serialize)]
pub struct ScanInfo {
    pub id: String,
    /// Whether it belongs to a sequence with poses (so a window of scans can be accumulated).
    pub sequence: bool,
    /// Where its painted labels are saved.
    pub labels: String,
}

/// What the page learns first (`GET /api/session`).
#[derive(Debug, Serialize)]
pub struct SessionInfo {
    pub schema: String,
    pub classes: Vec<ClassInfo>,
    pub scans: Vec<ScanInfo>,
    pub start: usize,
    pub max_window: usize,
    /// Whether a model scores the scans (predictions and margins shown).
    pub scorer: bool,
    /// Whether a predictions folder was given.
    pub predictions: bool,
    pub labels_dir: String,
}

/// One scan's part of a points response.
#[derive(Debug, Serialize)]
pub struct Segment {
    pub scan: usize,
    pub id: String,
    pub start: usize,
    pub count: usize,
    /// Why its labels cannot be saved (`None`: they can).
    pub locked: Option<String>,
}

impl Session {
    /// Finds the input's scans and checks that the labels folder is no dataset's own labels.
    pub fn open(opts: Options, scorer: Option<Box<dyn Scorer>>) -> Result<Session, String> {
        let input = &opts.input;
        // One scan of a sequence opens its whole sequence (a window reaches its neighbours).
        let layout = input.is_file().then(|| input.parent().and_then(kitti_layout)).flatten();
        let (units, start_id) = match layout {
            Some((root, seq)) => {
                let units = units_for_input(&root, Some(std::slice::from_ref(&seq)), &opts.config)
                    .map_err(|e| e.to_string())?;
                let stem = input.file_stem().unwrap_or_default().to_string_lossy();
                (units, Some(format!("{seq}/{stem}")))
            }
            None => (units_for_input(input, opts.sequences.as_deref(), &opts.config).map_err(|e| e.to_string())?, None),
        };
        if units.is_empty() {
            return Err(format!("{}: no scans or clouds to label", input.display()));
        }
        let by_id: HashMap<String, usize> = units.iter().enumerate().map(|(i, (_, u))| (u.id.clone(), i)).collect();
        let start = start_id.and_then(|id| by_id.get(&id).copied()).unwrap_or(0);
        if opts.labels.exists() && !opts.labels.is_dir() {
            return Err(format!("{}: --labels must be a folder", opts.labels.display()));
        }
        if let Some(p) = &opts.predictions
            && !p.is_dir()
        {
            return Err(format!("{}: --predictions must be a folder (a `gidseg predict` output)", p.display()));
        }
        Ok(Session {
            units,
            by_id,
            start,
            schema: opts.schema,
            labels: opts.labels,
            predictions: opts.predictions,
            scorer,
            max_window: opts.max_window,
            painted: Mutex::default(),
            scored: Mutex::default(),
            poses: Mutex::default(),
        })
    }

    pub fn info(&self) -> SessionInfo {
        SessionInfo {
            schema: self.schema.name.clone(),
            classes: self
                .schema
                .classes()
                .iter()
                .enumerate()
                .map(|(c, k)| ClassInfo {
                    name: k.name.clone(),
                    rgb: k.rgb,
                    raw_id: self.schema.raw_of_class(c as u16),
                })
                .collect(),
            scans: self
                .units
                .iter()
                .map(|(d, u)| ScanInfo {
                    id: u.id.clone(),
                    sequence: u.sequence_window().is_some(),
                    labels: self.label_file(*d, u).display().to_string(),
                })
                .collect(),
            start: self.start,
            max_window: self.max_window,
            scorer: self.scorer.is_some(),
            predictions: self.predictions.is_some(),
            labels_dir: self.labels.display().to_string(),
        }
    }

    pub fn scans(&self) -> usize {
        self.units.len()
    }

    fn unit(&self, i: usize) -> Result<&(Dataset, Unit), Failure> {
        self.units
            .get(i)
            .ok_or_else(|| Failure::BadRequest(format!("no scan {i}: the session has {} scans", self.units.len())))
    }

    /// Where scan `unit`'s painted labels are saved.
    fn label_file(&self, dataset: Dataset, unit: &Unit) -> PathBuf {
        sparse_label_path(&self.labels, dataset, &unit.id)
    }

    /// Scan `i`'s points with their raw ground-truth labels where it has them.
    fn read_scan(&self, i: usize) -> Result<PointCloud, Failure> {
        let (_, unit) = self.unit(i)?;
        let mut cloud = gidseg_io::read_cloud(&unit.cloud_path())?;
        if let Some(lp) = unit.label_path() {
            cloud.labels = Some(gidseg_io::read_labels(&lp, cloud.len())?);
        }
        Ok(cloud)
    }

    /// Runs `f` on scan `i`'s painted labels (loaded from its file, or none yet, for `points`
    /// points), under the session's lock.
    fn with_painted<T>(&self, i: usize, points: usize, f: impl FnOnce(&mut Painted) -> T) -> Result<T, Failure> {
        let mut all = self.painted.lock().map_err(|_| Failure::Internal("a request failed mid-save".into()))?;
        let p = match all.entry(i) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => e.insert(self.load_painted(i, points)?),
        };
        if p.raw.len() != points {
            return Err(Failure::Internal(format!(
                "scan {}: {} painted labels for {points} points",
                self.units[i].1.id,
                p.raw.len()
            )));
        }
        Ok(f(p))
    }

    fn load_painted(&self, i: usize, points: usize) -> Result<Painted, Failure> {
        let (dataset, unit) = self.unit(i)?;
        let path = self.label_file(*dataset, unit);
        let dense = unit.label_path();
        if let Some(d) = &dense
            && same_file(d, &path)
        {
            let msg = format!(
                "{}: this is the scan's own (dense) label file; give `--labels` another folder",
                path.display()
            );
            let raw = gidseg_io::read_labels(d, points)?;
            return Ok(Painted { raw, locked: Some(msg) });
        }
        if !path.exists() {
            return Ok(Painted { raw: vec![0; points], locked: None });
        }
        let raw = gidseg_io::read_labels(&path, points)?;
        if self.written_here(&path)? {
            return Ok(Painted { raw, locked: None });
        }
        // SemanticKITTI's dense files leave about 2 % unlabelled; sparse labels are a few percent.
        let labelled = raw.iter().filter(|&&r| semantic_id(r) != 0).count();
        let locked = (points > 0 && labelled as f64 >= DENSE_SHARE * points as f64).then(|| {
            format!(
                "{}: {labelled} of its {points} points have a label (a dense label file), so it is never overwritten",
                path.display()
            )
        });
        Ok(Painted { raw, locked })
    }

    /// Scan `i`'s point count: its painted labels' where they are loaded, else its file's.
    fn point_count(&self, i: usize) -> Result<usize, Failure> {
        let loaded = self.painted.lock().ok().and_then(|all| all.get(&i).map(|p| p.raw.len()));
        match loaded {
            Some(n) => Ok(n),
            None => Ok(self.read_scan(i)?.len()),
        }
    }

    /// Scan `i`'s painted labels (raw ids, one a point).
    pub fn labels(&self, i: usize) -> Result<Vec<u32>, Failure> {
        let n = self.point_count(i)?;
        self.with_painted(i, n, |p| p.raw.clone())
    }

    /// Saves scan `i`'s painted labels (`raw`, one a point; 0 = unlabelled) atomically, after
    /// checking their count and ids. Returns the file written and how many points are labelled.
    pub fn save_labels(&self, i: usize, raw: Vec<u32>) -> Result<(PathBuf, usize), Failure> {
        let (dataset, unit) = self.unit(i)?;
        let n = self.point_count(i)?;
        if raw.len() != n {
            return Err(Failure::BadRequest(format!("scan {}: {} labels sent for its {n} points", unit.id, raw.len())));
        }
        if let Some((at, &r)) =
            raw.iter().enumerate().find(|(_, r)| **r != 0 && self.schema.class_of(**r).is_none_or(|c| c == IGNORE))
        {
            return Err(Failure::BadRequest(format!(
                "scan {}: label {r} of point {at} is no class of schema {} (raw ids: 0 = unlabelled, {})",
                unit.id,
                self.schema.name,
                self.raw_id_list()
            )));
        }
        let path = self.label_file(*dataset, unit);
        let labelled = raw.iter().filter(|&&r| r != 0).count();
        self.with_painted(i, n, |p| -> Result<(), Failure> {
            if let Some(why) = &p.locked {
                return Err(Failure::Conflict(why.clone()));
            }
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir)
                    .map_err(|e| Failure::Internal(format!("{}: cannot create the folder: {e}", dir.display())))?;
            }
            gidseg_io::kitti::write_label_file(&path, &raw)?;
            self.note_written(&path)?;
            p.raw = raw;
            Ok(())
        })??;
        Ok((path, labelled))
    }

    /// The labels folder's record of the files this tool wrote (which it may write again,
    /// however many points they label).
    fn manifest(&self) -> PathBuf {
        self.labels.join(MANIFEST)
    }

    fn written(&self) -> Result<Vec<String>, Failure> {
        let m = self.manifest();
        if !m.exists() {
            return Ok(Vec::new());
        }
        let text = std::fs::read(&m).map_err(|e| Failure::Internal(format!("{}: {e}", m.display())))?;
        serde_json::from_slice(&text)
            .map_err(|e| Failure::Internal(format!("{}: not a list of files: {e}", m.display())))
    }

    fn relative(&self, path: &Path) -> String {
        path.strip_prefix(&self.labels).unwrap_or(path).to_string_lossy().into_owned()
    }

    fn written_here(&self, path: &Path) -> Result<bool, Failure> {
        let rel = self.relative(path);
        Ok(self.written()?.contains(&rel))
    }

    fn note_written(&self, path: &Path) -> Result<(), Failure> {
        let mut list = self.written()?;
        let rel = self.relative(path);
        if list.contains(&rel) {
            return Ok(());
        }
        list.push(rel);
        list.sort();
        let bytes = serde_json::to_vec_pretty(&list).expect("a list of strings serialises");
        gidseg_io::write_atomic(&self.manifest(), |w| w.write_all(&bytes))?;
        Ok(())
    }

    fn raw_id_list(&self) -> String {
        let ids: Vec<String> =
            (0..self.schema.num_classes()).map(|c| self.schema.raw_of_class(c as u16).to_string()).collect();
        ids.join(", ")
    }

    /// The class index of each raw label ([`IGNORE`] for 0 and unknown ids).
    fn classes_of(&self, raw: &[u32]) -> Vec<u16> {
        raw.iter()
            .map(|&r| if semantic_id(r) == 0 { IGNORE } else { self.schema.class_of(r).unwrap_or(IGNORE) })
            .collect()
    }

    fn sequence_poses(&self, i: usize) -> Result<Option<Arc<Vec<Transform>>>, Failure> {
        let Some((seq, _, _)) = self.units[i].1.sequence_window() else { return Ok(None) };
        let mut cache = self.poses.lock().map_err(|_| Failure::Internal("a request failed reading poses".into()))?;
        let dir = seq.dir();
        if let Some(p) = cache.get(&dir) {
            return Ok(p.clone());
        }
        let poses = if seq.poses_path().exists() && seq.calib_path().exists() {
            Some(Arc::new(seq.scan_to_world()?))
        } else {
            None
        };
        cache.insert(dir, poses.clone());
        Ok(poses)
    }

    /// The model's classes and margins of scan `i` (computed once).
    fn scored(&self, i: usize) -> Result<Option<Arc<Scores>>, Failure> {
        let Some(scorer) = &self.scorer else { return Ok(None) };
        if let Some(s) = self.scored.lock().map_err(|_| Failure::Internal("scoring failed".into()))?.get(&i) {
            return Ok(Some(s.clone()));
        }
        let (dataset, unit) = &self.units[i];
        let s = Arc::new(scorer.score(unit, *dataset).map_err(|m| Failure::Internal(format!("{}: {m}", unit.id)))?);
        self.scored.lock().map_err(|_| Failure::Internal("scoring failed".into()))?.insert(i, s.clone());
        Ok(Some(s))
    }

    /// Scan `i`'s predicted classes from the predictions folder, where it holds them.
    fn predicted(&self, i: usize, points: usize) -> Result<Option<Vec<u16>>, Failure> {
        let Some(dir) = &self.predictions else { return Ok(None) };
        let (_, unit) = &self.units[i];
        let ext = unit.cloud_path().extension().map(|e| e.to_string_lossy().to_lowercase()).unwrap_or_default();
        for e in ["label", "labels", ext.as_str()] {
            let p = output_path(dir, unit, e);
            if !p.is_file() {
                continue;
            }
            let raw = match gidseg_io::Format::detect(&p)? {
                gidseg_io::Format::KittiLabel | gidseg_io::Format::Semantic3dLabels => {
                    gidseg_io::read_labels(&p, points)?
                }
                _ => {
                    let c = gidseg_io::read_cloud(&p)?;
                    let raw = c.labels.ok_or_else(|| Failure::Internal(format!("{}: holds no labels", p.display())))?;
                    gidseg_io::kitti::check_label_count(&p, raw.len(), points)?;
                    raw
                }
            };
            return Ok(Some(self.classes_of(&raw)));
        }
        Ok(None)
    }

    /// The points of scan `i`, alone (`window` 0) or with the scans within `window` of it in its
    /// sequence moved into its frame, as the page draws them: see [`crate::points`].
    pub fn points(&self, i: usize, window_size: usize) -> Result<Vec<u8>, Failure> {
        let (_, unit) = self.unit(i)?;
        if window_size > self.max_window {
            return Err(Failure::BadRequest(format!(
                "window {window_size} is above the session's {}",
                self.max_window
            )));
        }
        let poses = if window_size > 0 { self.sequence_poses(i)? } else { None };
        // (scan index, its cloud) in drawing order, the centre scan first.
        let (cloud, parts): (PointCloud, Vec<(usize, usize)>) = match (unit.sequence_window(), poses) {
            (Some((seq, names, t)), Some(poses)) if window(t, window_size, names.len()).len() > 1 => {
                let map = accumulate_scans(seq, names, t, window_size, Some(&poses))?;
                let mut parts = Vec::new();
                for (name, &n) in map.scans.iter().zip(&map.scan_points) {
                    let id = format!("{}/{name}", seq.id);
                    let k = *self
                        .by_id
                        .get(&id)
                        .ok_or_else(|| Failure::Internal(format!("scan {id} is not in the session")))?;
                    parts.push((k, n));
                }
                (map.cloud, parts)
            }
            (_, None) if window_size > 0 && unit.sequence_window().is_some() => {
                return Err(Failure::BadRequest(format!(
                    "scan {}: its sequence has no poses.txt and calib.txt, so no window can be accumulated",
                    unit.id
                )));
            }
            (None, _) if window_size > 0 => {
                return Err(Failure::BadRequest(format!("{}: not a scan of a sequence: no window", unit.id)));
            }
            _ => {
                let c = self.read_scan(i)?;
                let n = c.len();
                (c, vec![(i, n)])
            }
        };
        let n = cloud.len();
        let gt = cloud.labels.as_ref().map(|l| self.classes_of(l));
        let (mut painted, mut pred, mut margin) = (Vec::with_capacity(n), Vec::new(), Vec::new());
        let (mut have_pred, mut have_margin) = (true, true);
        let mut segments = Vec::new();
        let mut at = 0;
        for &(k, count) in &parts {
            let (raw, locked) = self.with_painted(k, count, |p| (p.raw.clone(), p.locked.clone()))?;
            painted.extend(self.classes_of(&raw));
            match self.scored(k)? {
                Some(s) if s.0.len() == count && s.1.len() == count => {
                    pred.extend_from_slice(&s.0);
                    margin.extend_from_slice(&s.1);
                }
                Some(s) => {
                    return Err(Failure::Internal(format!(
                        "scan {}: the model scored {} points of {count}",
                        self.units[k].1.id,
                        s.0.len()
                    )));
                }
                None => {
                    have_margin = false;
                    match self.predicted(k, count)? {
                        Some(p) => pred.extend(p),
                        None => have_pred = false,
                    }
                }
            }
            segments.push(Segment { scan: k, id: self.units[k].1.id.clone(), start: at, count, locked });
            at += count;
        }
        let mut out = crate::points::Writer::new(n, cloud.origin, segments);
        out.f32s("xyz", cloud.xyz.iter().flatten().copied());
        out.f32s("intensity", cloud.intensity.iter().copied());
        if let Some(g) = &gt {
            out.u16s("gt", g);
        }
        if have_pred {
            out.u16s("pred", &pred);
        }
        if have_margin {
            out.f32s("margin", margin.iter().copied());
        }
        out.u16s("painted", &painted);
        if let Some(rgb) = &cloud.rgb {
            out.u8s("rgb", rgb.iter().flatten().copied());
        }
        Ok(out.finish())
    }
}

/// Whether two paths name the same existing file.
fn same_file(a: &Path, b: &Path) -> bool {
    matches!((a.canonicalize(), b.canonicalize()), (Ok(x), Ok(y)) if x == y)
}
