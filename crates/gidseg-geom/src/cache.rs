//! The dataset cache: one safetensors file per scan or sub-map with everything the network reads,
//! and a JSON manifest that makes reruns incremental.
//!
//! Layout under the cache folder: `manifest.json`, `SEQ/SCAN.safetensors` for SemanticKITTI scans,
//! `STEM/X_Y_Z.safetensors` for the sub-map tiles of a Semantic3D / LAS / PLY file, and with
//! `sparse.export` the sampled annotations as `sparse/...` `.label` files. Tensors of an entry
//! ([`Entry`]), M global voxels, D dense voxels, K neighbours, J kernels, N points of the scan:
//!
//! | name | dtype | shape | what |
//! |---|---|---|---|
//! | `points` | F32 | [M, 4] | global voxel centroid x, y, z and mean intensity (scan or tile frame) |
//! | `voxel_count` | U32 | [M] | points of the local map in each voxel |
//! | `labels` | U16 | [M] | majority class of the voxel's labelled points, 65535 = ignore |
//! | `targets` | U16 | [M] | sparse training target (see [`crate::sparse`]), 65535 = none |
//! | `sparse_mask` | U8 | [M] | 1 where `targets` holds a class |
//! | `nbr_idx` | U32 | [M, K] | dense neighbours within R, nearest first, rows padded with the farthest |
//! | `nbr_d2` | F32 | [M, K] | their squared distances |
//! | `nbr_valid` | U8 | [M, K] | 1 for a neighbour within R that is no repeat |
//! | `pim` | F32 | [M, J*K] | point-identity features, kernel-major (`j * K + k`) |
//! | `gammas` | F32 | [J] | the kernels' gammas |
//! | `dense_points` | F32 | [D, 4] | dense voxel centroids and mean intensity |
//! | `point_voxel` | U32 | [N] | global voxel of each point of the scan / tile, 4294967295 = cropped away |
//! | `point_index` | U32 | [N] | tiles only: each tile point's index in its source file |
//!
//! Metadata (`__metadata__`): `format`, `config_hash`, `unit`, `sources` (JSON of [`SourceStamp`]s),
//! `schema`, `classes` (count), `points`, `voxels`, `offset` (JSON x, y, z: where the entry's origin
//! lies in the source file's frame; zero for scans, the tile's xy centre for tiles).
//!
//! Rules: an entry is current when the manifest records it under the same config hash with the
//! same sources (size and modification time of every file it was made from) and its files exist;
//! a current entry is skipped, anything else is redone. Every file is written atomically
//! ([`gidseg_io::write_atomic`]); the manifest is rewritten (atomically) every few seconds and at
//! the end, and an entry missing from it is adopted from its file's own metadata when that matches,
//! so a killed run resumes where it stopped. Leftover temporary files of a killed run are removed
//! at the start (one preprocessing run per cache folder at a time). Units run in parallel on the
//! current rayon pool; a unit whose source is unreadable or corrupt is reported and skipped, and
//! its old entry is dropped from the manifest.

use crate::accumulate::{Tile, accumulate_scans, tile_submaps};
use crate::config::{CACHE_FORMAT_VERSION, Config};
use crate::error::{Error, Result};
use crate::prepare::{LocalMap, PreparedScan, prepare};
use crate::sparse::{read_sparse_file, write_sparse_file};
use gidseg_io::kitti::Sequence;
use gidseg_io::schema::IGNORE;
use gidseg_io::{LabelSchema, PointCloud, Transform};
use rayon::prelude::*;
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, UNIX_EPOCH};

pub const MANIFEST: &str = "manifest.json";

/// The datasets `gidseg preprocess` reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Dataset {
    /// `ROOT/sequences/NN/velodyne/*.bin` with labels, poses and calibration.
    SemanticKitti,
    /// `ROOT/*.txt` clouds with `*.labels` beside them.
    Semantic3d,
    /// `ROOT/*.las`, `*.laz` (labels: the classification).
    Las,
    /// `ROOT/*.ply` (labels: a label vertex property).
    Ply,
}

impl Dataset {
    pub fn name(&self) -> &'static str {
        match self {
            Dataset::SemanticKitti => "semantic-kitti",
            Dataset::Semantic3d => "semantic3d",
            Dataset::Las => "las",
            Dataset::Ply => "ply",
        }
    }

    /// File extensions of a pose-less dataset's clouds.
    fn extensions(&self) -> &'static [&'static str] {
        match self {
            Dataset::SemanticKitti => &[],
            Dataset::Semantic3d => &["txt"],
            Dataset::Las => &["las", "laz"],
            Dataset::Ply => &["ply"],
        }
    }
}

/// Size and modification time of a source file: what "changed" means for the cache.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SourceStamp {
    pub path: PathBuf,
    pub size: u64,
    /// Nanoseconds since the Unix epoch.
    pub mtime_ns: u128,
}

impl SourceStamp {
    pub fn of(path: &Path) -> Result<SourceStamp> {
        let md = std::fs::metadata(path).map_err(|e| gidseg_io::Error::io(path, e))?;
        let mtime_ns = md.modified().ok().and_then(|t| t.duration_since(UNIX_EPOCH).ok()).map_or(0, |d| d.as_nanos());
        Ok(SourceStamp { path: path.to_path_buf(), size: md.len(), mtime_ns })
    }
}

/// The manifest's record of one unit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EntryRecord {
    /// Files written for the unit, relative to the cache folder.
    pub files: Vec<String>,
    pub sources: Vec<SourceStamp>,
    /// Points read (the whole local map or file) and global voxels written.
    pub points: usize,
    pub voxels: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: u32,
    pub config_hash: String,
    pub dataset: Dataset,
    /// The config the entries were made with, for reference.
    pub config: Config,
    pub entries: BTreeMap<String, EntryRecord>,
}

impl Manifest {
    /// Reads `dir/manifest.json`; `None` when there is none or it cannot be parsed (then every
    /// entry is checked against its own file).
    pub fn read(dir: &Path) -> Option<Manifest> {
        let text = std::fs::read_to_string(dir.join(MANIFEST)).ok()?;
        serde_json::from_str(&text).ok()
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        let json = serde_json::to_vec_pretty(self).expect("a manifest always serialises");
        gidseg_io::write_atomic(&dir.join(MANIFEST), |w| w.write_all(&json))?;
        Ok(())
    }
}

/// One unit of work: a scan with its window, or a pose-less cloud file (cut into tiles).
#[derive(Debug, Clone)]
pub struct Unit {
    /// `SEQ/SCAN` or the file's stem.
    pub id: String,
    /// Every file the unit's entries are made from.
    pub sources: Vec<PathBuf>,
    kind: UnitKind,
}

#[derive(Debug, Clone)]
enum UnitKind {
    Scan {
        seq: Sequence,
        names: Arc<Vec<String>>,
        t: usize,
        to_world: Option<Arc<Vec<Transform>>>,
    },
    File {
        path: PathBuf,
        labels: Option<PathBuf>,
    },
    /// A scan file outside a sequence layout: no poses, so no accumulation.
    LoneScan {
        path: PathBuf,
        labels: Option<PathBuf>,
    },
}

/// The sparse label file a user made for a scan or file, in `labels_dir` (same layout).
fn user_sparse_path(cfg: &Config, dataset: Dataset, id: &str) -> Option<PathBuf> {
    let dir = cfg.sparse.labels_dir.as_ref()?;
    Some(match dataset {
        Dataset::SemanticKitti => {
            let (seq, scan) = id.split_once('/').unwrap_or(("", id));
            Sequence::new(dir, seq).label_path(scan)
        }
        _ => dir.join(format!("{id}.label")),
    })
}

/// Where the sampled sparse annotation of a scan or file is exported (`sparse.export`).
fn export_path(dataset: Dataset, id: &str) -> String {
    match dataset {
        Dataset::SemanticKitti => {
            let (seq, scan) = id.split_once('/').unwrap_or(("", id));
            format!("sparse/sequences/{seq}/labels/{scan}.label")
        }
        _ => format!("sparse/{id}.label"),
    }
}

/// The units of a dataset under `root` (`sequences` selects SemanticKITTI sequences; all when
/// `None`), in a stable order.
pub fn discover(dataset: Dataset, root: &Path, sequences: Option<&[String]>, cfg: &Config) -> Result<Vec<Unit>> {
    let mut units = Vec::new();
    if dataset == Dataset::SemanticKitti {
        let ids: Vec<String> = match sequences {
            Some(s) => s.to_vec(),
            None => gidseg_io::kitti::sequence_ids(root, "velodyne")?,
        };
        for id in ids {
            let seq = Sequence::new(root, &id);
            let names = Arc::new(seq.scan_names()?);
            let w = cfg.accumulate.window;
            let to_world = if w > 0 && names.len() > 1 { Some(Arc::new(seq.scan_to_world()?)) } else { None };
            for t in 0..names.len() {
                let range = crate::accumulate::window(t, w, names.len());
                let mut sources = Vec::new();
                for k in range.clone() {
                    sources.push(seq.scan_path(&names[k]));
                    let lp = seq.label_path(&names[k]);
                    if lp.exists() {
                        sources.push(lp);
                    }
                    if let Some(sp) = user_sparse_path(cfg, dataset, &format!("{id}/{}", names[k])) {
                        sources.push(sp);
                    }
                }
                if range.len() > 1 {
                    sources.push(seq.poses_path());
                    sources.push(seq.calib_path());
                }
                units.push(Unit {
                    id: format!("{id}/{}", names[t]),
                    sources,
                    kind: UnitKind::Scan { seq: seq.clone(), names: names.clone(), t, to_world: to_world.clone() },
                });
            }
        }
    } else {
        let mut files: Vec<PathBuf> = std::fs::read_dir(root)
            .map_err(|e| gidseg_io::Error::io(root, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                let ext = p.extension().map(|e| e.to_string_lossy().to_lowercase()).unwrap_or_default();
                p.is_file() && dataset.extensions().contains(&ext.as_str())
            })
            .collect();
        files.sort();
        for path in files {
            let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            let labels = (dataset == Dataset::Semantic3d).then(|| path.with_extension("labels")).filter(|p| p.exists());
            let mut sources = vec![path.clone()];
            sources.extend(labels.iter().cloned());
            if let Some(sp) = user_sparse_path(cfg, dataset, &stem) {
                sources.push(sp);
            }
            units.push(Unit { id: stem, sources, kind: UnitKind::File { path, labels } });
        }
    }
    Ok(units)
}

impl Unit {
    /// The unit's source cloud file (a scan or a pose-less cloud).
    pub fn cloud_path(&self) -> PathBuf {
        match &self.kind {
            UnitKind::Scan { seq, names, t, .. } => seq.scan_path(&names[*t]),
            UnitKind::File { path, .. } | UnitKind::LoneScan { path, .. } => path.clone(),
        }
    }

    /// The SemanticKITTI sequence and scan name of a scan unit inside a sequence layout.
    pub fn sequence_scan(&self) -> Option<(&Sequence, &str)> {
        match &self.kind {
            UnitKind::Scan { seq, names, t, .. } => Some((seq, names[*t].as_str())),
            _ => None,
        }
    }
}

/// `DIR/sequences/NN/velodyne` -> (DIR, NN): the scan folder of a SemanticKITTI layout.
fn kitti_layout(dir: &Path) -> Option<(PathBuf, String)> {
    let seq_dir = dir.parent()?;
    let sequences = seq_dir.parent()?;
    let seq = seq_dir.file_name()?.to_string_lossy().into_owned();
    (dir.file_name()? == "velodyne" && sequences.file_name()? == "sequences")
        .then(|| (sequences.parent().unwrap_or(Path::new("")).to_path_buf(), seq))
}

/// The dataset kind a cloud file belongs to, by its format; `None` for label files and unknown ones.
fn dataset_of(path: &Path) -> Option<Dataset> {
    match gidseg_io::Format::detect(path).ok()? {
        gidseg_io::Format::RawBin { .. } => Some(Dataset::SemanticKitti),
        gidseg_io::Format::Semantic3dTxt => Some(Dataset::Semantic3d),
        gidseg_io::Format::Las { .. } => Some(Dataset::Las),
        gidseg_io::Format::Ply => Some(Dataset::Ply),
        _ => None,
    }
}

/// The units of whatever a user points prediction at: a dataset root (`sequences/NN/...`, limited
/// to `sequences` when given), a sequence's `velodyne` folder, one scan of a sequence (accumulated
/// with its neighbours as `cfg` says), a lone scan file, a LAS / LAZ / PLY / Semantic3D file, or a
/// folder of such files. Each with the dataset kind it is read as.
pub fn units_for_input(path: &Path, sequences: Option<&[String]>, cfg: &Config) -> Result<Vec<(Dataset, Unit)>> {
    let kitti = |root: &Path, seqs: Option<&[String]>| -> Result<Vec<(Dataset, Unit)>> {
        Ok(discover(Dataset::SemanticKitti, root, seqs, cfg)?
            .into_iter()
            .map(|u| (Dataset::SemanticKitti, u))
            .collect())
    };
    if path.is_dir() {
        if path.join("sequences").is_dir() {
            return kitti(path, sequences);
        }
        if let Some((root, seq)) = kitti_layout(path) {
            return kitti(&root, Some(&[seq]));
        }
        let mut files: Vec<PathBuf> = std::fs::read_dir(path)
            .map_err(|e| gidseg_io::Error::io(path, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file() && dataset_of(p).is_some())
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(Error::input(path, format!("no point-cloud files here ({})", gidseg_io::Format::SUPPORTED)));
        }
        return files.iter().map(|f| single_file_unit(f, cfg)).collect();
    }
    if !path.exists() {
        return Err(gidseg_io::Error::io(path, std::io::Error::from(std::io::ErrorKind::NotFound)).into());
    }
    single_file_unit(path, cfg).map(|u| vec![u])
}

/// The unit of one cloud file (see [`units_for_input`]).
fn single_file_unit(path: &Path, cfg: &Config) -> Result<(Dataset, Unit)> {
    let dataset = dataset_of(path).ok_or_else(|| {
        Error::input(path, format!("not a point-cloud file to predict (supported: {})", gidseg_io::Format::SUPPORTED))
    })?;
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    if dataset == Dataset::SemanticKitti {
        if let Some((root, seq)) = path.parent().and_then(kitti_layout) {
            let id = format!("{seq}/{stem}");
            let unit = discover(Dataset::SemanticKitti, &root, Some(&[seq]), cfg)?
                .into_iter()
                .find(|u| u.id == id)
                .ok_or_else(|| Error::input(path, "scan not found in its sequence"))?;
            return Ok((dataset, unit));
        }
        let labels = path.parent().and_then(|d| d.parent()).map(|d| d.join("labels").join(format!("{stem}.label")));
        let labels = labels.filter(|p| p.exists());
        let mut sources = vec![path.to_path_buf()];
        sources.extend(labels.iter().cloned());
        return Ok((
            dataset,
            Unit { id: stem, sources, kind: UnitKind::LoneScan { path: path.to_path_buf(), labels } },
        ));
    }
    let labels = (dataset == Dataset::Semantic3d).then(|| path.with_extension("labels")).filter(|p| p.exists());
    let mut sources = vec![path.to_path_buf()];
    sources.extend(labels.iter().cloned());
    Ok((dataset, Unit { id: stem, sources, kind: UnitKind::File { path: path.to_path_buf(), labels } }))
}

/// The label schema of a run: the config's, else the paper's six classes for SemanticKITTI, else
/// the format's own.
pub fn schema_for(dataset: Dataset, cfg: &Config, units: &[Unit]) -> Result<LabelSchema> {
    let name = match (&cfg.labels.schema, dataset) {
        (Some(s), _) => s.clone(),
        (None, Dataset::SemanticKitti) => "semantic-kitti-6".to_string(),
        (None, _) => match units.iter().find_map(|u| match &u.kind {
            UnitKind::File { path, .. } | UnitKind::LoneScan { path, .. } => Some(path.clone()),
            _ => None,
        }) {
            Some(p) => gidseg_io::Format::detect(&p)?.default_schema().to_string(),
            None => "semantic-kitti".to_string(),
        },
    };
    Ok(LabelSchema::load(&name)?)
}

/// One unit's result.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Done {
        points: usize,
        voxels: usize,
        entries: usize,
    },
    /// Current in the cache already.
    Skipped,
    /// The unit could not be made; the message names the file.
    Failed(String),
}

#[derive(Debug, Clone, PartialEq)]
pub struct UnitReport {
    pub id: String,
    pub outcome: Outcome,
    pub seconds: f64,
}

/// What a whole run did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Summary {
    pub units: usize,
    pub done: usize,
    pub skipped: usize,
    /// (unit, reason).
    pub failed: Vec<(String, String)>,
    pub points: usize,
    pub voxels: usize,
    pub entries: usize,
    pub seconds: f64,
}

/// Removes temporary files a killed run left in `dir` (recursively).
fn remove_temporaries(dir: &Path) {
    let Ok(rd) = std::fs::read_dir(dir) else { return };
    for e in rd.filter_map(|e| e.ok()) {
        let p = e.path();
        if p.is_dir() {
            remove_temporaries(&p);
        } else if p.extension().is_some_and(|x| x == "tmp") {
            let _ = std::fs::remove_file(&p);
        }
    }
}

/// Reads a safetensors file's `__metadata__` without reading its tensors; also checks that the
/// file is as long as its header says.
pub fn read_metadata(path: &Path) -> Result<HashMap<String, String>> {
    use std::io::Read;
    let bad = |msg: &str| Error::cache(path, msg.to_string());
    let mut f = std::fs::File::open(path).map_err(|e| gidseg_io::Error::io(path, e))?;
    let len = f.metadata().map_err(|e| gidseg_io::Error::io(path, e))?.len();
    let mut n = [0u8; 8];
    f.read_exact(&mut n).map_err(|_| bad("shorter than a safetensors header"))?;
    let n = u64::from_le_bytes(n);
    if n > 100 << 20 || 8 + n > len {
        return Err(bad("safetensors header length out of range"));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).map_err(|_| bad("safetensors header cut short"))?;
    let v: serde_json::Value = serde_json::from_slice(&header).map_err(|e| bad(&format!("header: {e}")))?;
    let end = v
        .as_object()
        .into_iter()
        .flatten()
        .filter(|(k, _)| *k != "__metadata__")
        .filter_map(|(_, t)| t.get("data_offsets")?.get(1)?.as_u64())
        .max()
        .unwrap_or(0);
    if 8 + n + end != len {
        return Err(bad(&format!("file holds {len} bytes, its header describes {}", 8 + n + end)));
    }
    let meta = v.get("__metadata__").and_then(|m| m.as_object()).ok_or_else(|| bad("no metadata"))?;
    Ok(meta.iter().filter_map(|(k, v)| Some((k.clone(), v.as_str()?.to_string()))).collect())
}

/// The files a scan unit writes (known before it runs); tiles of a file are known only afterwards.
fn predicted_files(unit: &Unit, dataset: Dataset, cfg: &Config) -> Option<Vec<String>> {
    match unit.kind {
        UnitKind::Scan { .. } => {
            let mut f = vec![format!("{}.safetensors", unit.id)];
            if cfg.sparse.export {
                f.push(export_path(dataset, &unit.id));
            }
            Some(f)
        }
        UnitKind::File { .. } | UnitKind::LoneScan { .. } => None,
    }
}

/// The unit's record when it is current: the manifest's when its sources match and its files
/// exist, else (a run killed before its manifest was written, a lost manifest) one rebuilt from
/// the files' own metadata when they carry this config and these sources.
fn current(
    unit: &Unit,
    dataset: Dataset,
    cfg: &Config,
    recorded: Option<&EntryRecord>,
    stamps: &[SourceStamp],
    out: &Path,
    hash: &str,
) -> Option<EntryRecord> {
    if let Some(r) = recorded
        && r.sources == stamps
        && r.files.iter().all(|f| out.join(f).exists())
    {
        return Some(r.clone());
    }
    let files = predicted_files(unit, dataset, cfg)?;
    if !files_current(out, &files, hash, stamps) {
        return None;
    }
    let meta = read_metadata(&out.join(&files[0])).ok()?;
    let num = |k: &str| meta.get(k).and_then(|v| v.parse().ok()).unwrap_or(0);
    Some(EntryRecord { points: num("points"), voxels: num("voxels"), files, sources: stamps.to_vec() })
}

/// Whether `files` (relative to `dir`) all exist and carry this config hash and these sources.
fn files_current(dir: &Path, files: &[String], hash: &str, stamps: &[SourceStamp]) -> bool {
    let want = serde_json::to_string(stamps).expect("stamps serialise");
    files.iter().all(|f| {
        let p = dir.join(f);
        if !f.ends_with(".safetensors") {
            return p.exists();
        }
        read_metadata(&p)
            .is_ok_and(|m| m.get("config_hash").map(String::as_str) == Some(hash) && m.get("sources") == Some(&want))
    })
}

/// Runs every unit (in parallel on the current rayon pool), skipping what is current; calls
/// `progress` after each unit. Fails only for a cache folder that cannot be written at all.
pub fn run(
    units: &[Unit],
    dataset: Dataset,
    cfg: &Config,
    out: &Path,
    progress: &(dyn Fn(&UnitReport) + Sync),
) -> Result<Summary> {
    let start = Instant::now();
    std::fs::create_dir_all(out).map_err(|e| gidseg_io::Error::io(out, e))?;
    remove_temporaries(out);
    let hash = cfg.hash();
    let schema = schema_for(dataset, cfg, units)?;
    let old = Manifest::read(out)
        .filter(|m| m.config_hash == hash && m.format == CACHE_FORMAT_VERSION && m.dataset == dataset);
    let manifest = Mutex::new(Manifest {
        format: CACHE_FORMAT_VERSION,
        config_hash: hash.clone(),
        dataset,
        config: cfg.clone(),
        entries: old.as_ref().map(|m| m.entries.clone()).unwrap_or_default(),
    });
    let last_write = Mutex::new(Instant::now());
    let reports: Vec<UnitReport> = units
        .par_iter()
        .map(|unit| {
            let t0 = Instant::now();
            let outcome = match unit.sources.iter().map(|p| SourceStamp::of(p)).collect::<Result<Vec<_>>>() {
                Err(e) => Outcome::Failed(e.to_string()),
                Ok(stamps) => {
                    let recorded = manifest.lock().expect("manifest lock").entries.get(&unit.id).cloned();
                    match current(unit, dataset, cfg, recorded.as_ref(), &stamps, out, &hash) {
                        Some(rec) => {
                            manifest.lock().expect("manifest lock").entries.insert(unit.id.clone(), rec);
                            Outcome::Skipped
                        }
                        None => match process(unit, dataset, cfg, &schema, out, &hash, &stamps) {
                            Ok(rec) => {
                                let o =
                                    Outcome::Done { points: rec.points, voxels: rec.voxels, entries: rec.files.len() };
                                manifest.lock().expect("manifest lock").entries.insert(unit.id.clone(), rec);
                                o
                            }
                            Err(e) => {
                                manifest.lock().expect("manifest lock").entries.remove(&unit.id);
                                Outcome::Failed(e.to_string())
                            }
                        },
                    }
                }
            };
            let report = UnitReport { id: unit.id.clone(), outcome, seconds: t0.elapsed().as_secs_f64() };
            progress(&report);
            let mut lw = last_write.lock().expect("write lock");
            if lw.elapsed() > Duration::from_secs(2) {
                let m = manifest.lock().expect("manifest lock").clone();
                if let Err(e) = m.write(out) {
                    tracing::warn!("{e}");
                }
                *lw = Instant::now();
            }
            report
        })
        .collect();
    manifest.into_inner().expect("manifest lock").write(out)?;
    let mut s = Summary { units: units.len(), seconds: start.elapsed().as_secs_f64(), ..Default::default() };
    for r in reports {
        match r.outcome {
            Outcome::Done { points, voxels, entries } => {
                s.done += 1;
                s.points += points;
                s.voxels += voxels;
                s.entries += entries;
            }
            Outcome::Skipped => s.skipped += 1,
            Outcome::Failed(msg) => s.failed.push((r.id, msg)),
        }
    }
    Ok(s)
}

/// Maps a scan's raw labels to classes (errors name `label_path`) and picks its annotation: the
/// user's sparse file where configured, else the seeded ratio sample.
fn classes_and_sparse(
    raw: Option<&[u32]>,
    n: usize,
    label_path: &Path,
    schema: &LabelSchema,
    cfg: &Config,
    dataset: Dataset,
    id: &str,
) -> Result<(Vec<u16>, Vec<u16>)> {
    let classes = match raw {
        Some(raw) => schema.map_labels(label_path, raw)?,
        None => vec![IGNORE; n],
    };
    let sparse = match user_sparse_path(cfg, dataset, id) {
        Some(p) => read_sparse_file(&p, n, schema)?,
        None if raw.is_some() => crate::prepare::sparse_annotation(&classes, cfg, id),
        None => vec![IGNORE; n],
    };
    Ok((classes, sparse))
}

/// One prepared part of a unit: a scan's local map, or one sub-map tile of a file.
#[derive(Debug, Clone, PartialEq)]
pub struct PreparedPart {
    pub scan: PreparedScan,
    /// Tiles only: each tile point's index in the unit's cloud.
    pub point_index: Option<Vec<u32>>,
    /// Where the part's origin lies in the source's frame (zero for scans, the tile's xy centre).
    pub offset: [f64; 3],
    /// Points the part was made from (the whole local map for a scan, the tile's for a tile).
    pub points: usize,
    /// Tiles only: the tile's points in the tile's frame (a scan part's own points are its unit's
    /// cloud, see [`PreparedUnit::own_xyz`]).
    pub tile_xyz: Option<Vec<[f32; 3]>>,
}

/// A unit made ready for the network: its parts and the cloud its points came from.
#[derive(Debug, Clone, PartialEq)]
pub struct PreparedUnit {
    /// The centre scan (for a scan unit) or the whole file (for a file unit), raw labels included
    /// where the source has them.
    pub cloud: PointCloud,
    /// Points read in all (every scan of the local map, or the file).
    pub points_read: usize,
    pub parts: Vec<PreparedPart>,
    /// The centre scan's (or file's) raw labels and sparse annotation, for `sparse.export`.
    pub annotation: Option<(Vec<u32>, Vec<u16>)>,
}

impl PreparedUnit {
    /// The points of `part` in the part's frame, those prediction labels one by one: the centre
    /// scan's for a scan, the tile's for a tile.
    pub fn own_xyz<'a>(&'a self, part: &'a PreparedPart) -> &'a [[f32; 3]] {
        part.tile_xyz.as_deref().unwrap_or(&self.cloud.xyz)
    }
}

/// A pose-less unit's cloud with its labels (from `labels` where given) or none (`with_labels`
/// false), checked for consistency, its non-finite points counted in a warning.
fn read_unit_cloud(path: &Path, labels: Option<&PathBuf>, with_labels: bool) -> Result<PointCloud> {
    let mut cloud = gidseg_io::read_cloud(path)?;
    match (labels, with_labels) {
        (Some(lp), true) => cloud.labels = Some(gidseg_io::read_labels(lp, cloud.len())?),
        (_, false) => cloud.labels = None,
        (None, true) => {}
    }
    cloud.check_consistent().map_err(|m| Error::input(path, m))?;
    let dropped = cloud.count_non_finite();
    if dropped > 0 {
        tracing::warn!("{}: {dropped} points with non-finite coordinates left out", path.display());
    }
    Ok(cloud)
}

/// Reads a unit's sources and prepares it as [`prepare`] does for the cache; `with_labels: false`
/// ignores whatever labels the sources hold (prediction of data labelled in another schema).
pub fn prepare_unit(
    unit: &Unit,
    dataset: Dataset,
    cfg: &Config,
    schema: &LabelSchema,
    with_labels: bool,
) -> Result<PreparedUnit> {
    match &unit.kind {
        UnitKind::Scan { seq, names, t, to_world } => {
            let mut map =
                accumulate_scans(seq, names, *t, cfg.accumulate.window, to_world.as_ref().map(|v| v.as_slice()))?;
            if !with_labels {
                map.cloud.labels = None;
            }
            // Classes and annotations scan by scan (each scan's annotation is its own, seeded by its name).
            let (mut classes, mut sparse) = (Vec::with_capacity(map.cloud.len()), Vec::with_capacity(map.cloud.len()));
            let mut annotation = None;
            let mut at = 0;
            for (name, &n) in map.scans.iter().zip(&map.scan_points) {
                let raw = map.cloud.labels.as_ref().map(|l| &l[at..at + n]);
                let scan_id = format!("{}/{name}", seq.id);
                let (c, s) = classes_and_sparse(raw, n, &seq.label_path(name), schema, cfg, dataset, &scan_id)?;
                if at == 0 {
                    annotation = Some((raw.map_or_else(|| vec![0; n], |r| r.to_vec()), s.clone()));
                }
                classes.extend(c);
                sparse.extend(s);
                at += n;
            }
            let labelled = map.cloud.labels.is_some();
            let local = LocalMap {
                cloud: &map.cloud,
                classes: labelled.then_some(&classes[..]),
                sparse: labelled.then_some(&sparse[..]),
                center_points: map.center_points,
            };
            let scan = prepare(&local, cfg, &unit.id)?;
            let points_read = map.cloud.len();
            let mut cloud = map.cloud;
            cloud.xyz.truncate(map.center_points);
            cloud.intensity.truncate(map.center_points);
            if let Some(l) = &mut cloud.labels {
                l.truncate(map.center_points);
            }
            let part = PreparedPart { scan, point_index: None, offset: [0.0; 3], points: points_read, tile_xyz: None };
            Ok(PreparedUnit { cloud, points_read, parts: vec![part], annotation })
        }
        UnitKind::LoneScan { path, labels } => {
            let cloud = read_unit_cloud(path, labels.as_ref(), with_labels)?;
            let label_path = labels.clone().unwrap_or_else(|| path.clone());
            let (classes, sparse) =
                classes_and_sparse(cloud.labels.as_deref(), cloud.len(), &label_path, schema, cfg, dataset, &unit.id)?;
            let labelled = cloud.labels.is_some();
            let local = LocalMap {
                cloud: &cloud,
                classes: labelled.then_some(&classes[..]),
                sparse: labelled.then_some(&sparse[..]),
                center_points: cloud.len(),
            };
            let scan = prepare(&local, cfg, &unit.id)?;
            let annotation = Some((cloud.labels.clone().unwrap_or_else(|| vec![0; cloud.len()]), sparse));
            let part = PreparedPart { scan, point_index: None, offset: [0.0; 3], points: cloud.len(), tile_xyz: None };
            Ok(PreparedUnit { points_read: cloud.len(), cloud, parts: vec![part], annotation })
        }
        UnitKind::File { path, labels } => {
            let cloud = read_unit_cloud(path, labels.as_ref(), with_labels)?;
            let label_path = labels.clone().unwrap_or_else(|| path.clone());
            let (classes, sparse) =
                classes_and_sparse(cloud.labels.as_deref(), cloud.len(), &label_path, schema, cfg, dataset, &unit.id)?;
            let annotation = Some((cloud.labels.clone().unwrap_or_else(|| vec![0; cloud.len()]), sparse.clone()));
            // Tiles are no crop: every point of a tile is kept.
            let mut tile_cfg = cfg.clone();
            tile_cfg.accumulate.crop_radius = f32::INFINITY;
            let labelled = cloud.labels.is_some();
            let mut parts = Vec::new();
            for tile in tile_submaps(&cloud.xyz, cfg.accumulate.submap) {
                let (sub, offset) = tile_cloud(&cloud, &tile, cfg.accumulate.submap);
                let pick = |v: &[u16]| -> Vec<u16> { tile.points.iter().map(|&i| v[i as usize]).collect() };
                let (c, s) = (pick(&classes), pick(&sparse));
                let local = LocalMap {
                    cloud: &sub,
                    classes: labelled.then_some(&c[..]),
                    sparse: labelled.then_some(&s[..]),
                    center_points: sub.len(),
                };
                let name = format!("{}/{}", unit.id, tile.id());
                let scan = prepare(&local, &tile_cfg, &name)?;
                parts.push(PreparedPart {
                    scan,
                    point_index: Some(tile.points),
                    offset,
                    points: sub.len(),
                    tile_xyz: Some(sub.xyz),
                });
            }
            Ok(PreparedUnit { points_read: cloud.len(), cloud, parts, annotation })
        }
    }
}

/// Makes a unit's entries.
fn process(
    unit: &Unit,
    dataset: Dataset,
    cfg: &Config,
    schema: &LabelSchema,
    out: &Path,
    hash: &str,
    stamps: &[SourceStamp],
) -> Result<EntryRecord> {
    let sources_json = serde_json::to_string(stamps).expect("stamps serialise");
    let meta = |points: usize, prepared: &PreparedScan, offset: [f64; 3]| -> HashMap<String, String> {
        HashMap::from([
            ("format".to_string(), CACHE_FORMAT_VERSION.to_string()),
            ("config_hash".to_string(), hash.to_string()),
            ("unit".to_string(), unit.id.clone()),
            ("sources".to_string(), sources_json.clone()),
            ("schema".to_string(), schema.name.clone()),
            ("classes".to_string(), schema.num_classes().to_string()),
            ("points".to_string(), points.to_string()),
            ("voxels".to_string(), prepared.len().to_string()),
            ("offset".to_string(), serde_json::to_string(&offset).expect("floats serialise")),
        ])
    };
    let prepared = prepare_unit(unit, dataset, cfg, schema, true)?;
    let mut rec = EntryRecord { files: Vec::new(), sources: stamps.to_vec(), points: prepared.points_read, voxels: 0 };
    for part in &prepared.parts {
        let rel = format!("{}.safetensors", part.scan.name);
        write_entry(
            &out.join(&rel),
            &part.scan,
            part.point_index.as_deref(),
            cfg,
            meta(part.points, &part.scan, part.offset),
        )?;
        rec.files.push(rel);
        rec.voxels += part.scan.len();
    }
    if cfg.sparse.export
        && let Some((raw, sparse)) = &prepared.annotation
    {
        let rel = export_path(dataset, &unit.id);
        write_sparse_file(&out.join(&rel), raw, sparse)?;
        rec.files.push(rel);
    }
    Ok(rec)
}

/// A tile's points moved by minus its xy centre, and where the tile's origin lies in the file's
/// frame (the cloud's own origin plus that centre).
fn tile_cloud(cloud: &PointCloud, tile: &Tile, size: [f32; 3]) -> (PointCloud, [f64; 3]) {
    let c = tile.center(size);
    let sub = PointCloud {
        xyz: tile
            .points
            .iter()
            .map(|&i| {
                let p = cloud.xyz[i as usize];
                [p[0] - c[0], p[1] - c[1], p[2] - c[2]]
            })
            .collect(),
        intensity: tile.points.iter().map(|&i| cloud.intensity[i as usize]).collect(),
        ..Default::default()
    };
    (sub, std::array::from_fn(|a| cloud.origin[a] + c[a] as f64))
}

fn bytes<T: Copy>(v: &[T]) -> Vec<u8> {
    // Little-endian hosts only (x86-64, aarch64): the safetensors byte order.
    let n = std::mem::size_of_val(v);
    // SAFETY: T is a plain number type (f32, u32, u16, u8); its bytes are initialised.
    unsafe { std::slice::from_raw_parts(v.as_ptr() as *const u8, n) }.to_vec()
}

/// Writes one entry atomically.
fn write_entry(
    path: &Path,
    p: &PreparedScan,
    point_index: Option<&[u32]>,
    cfg: &Config,
    meta: HashMap<String, String>,
) -> Result<()> {
    let (m, k) = (p.len(), p.k);
    let points: Vec<f32> = p.xyz.iter().zip(&p.intensity).flat_map(|(x, &i)| [x[0], x[1], x[2], i]).collect();
    let dense: Vec<f32> =
        p.dense_xyz.iter().zip(&p.dense_intensity).flat_map(|(x, &i)| [x[0], x[1], x[2], i]).collect();
    let mask: Vec<u8> = p.targets.iter().map(|&t| (t != IGNORE) as u8).collect();
    let valid: Vec<u8> = p.nbr_valid.iter().map(|&v| v as u8).collect();
    let mut tensors: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = vec![
        ("points", Dtype::F32, vec![m, 4], bytes(&points)),
        ("voxel_count", Dtype::U32, vec![m], bytes(&p.counts)),
        ("labels", Dtype::U16, vec![m], bytes(&p.labels)),
        ("targets", Dtype::U16, vec![m], bytes(&p.targets)),
        ("sparse_mask", Dtype::U8, vec![m], mask),
        ("nbr_idx", Dtype::U32, vec![m, k], bytes(&p.nbr_idx)),
        ("nbr_d2", Dtype::F32, vec![m, k], bytes(&p.dist2)),
        ("nbr_valid", Dtype::U8, vec![m, k], valid),
        ("pim", Dtype::F32, vec![m, p.pim_dim()], bytes(&p.pim)),
        ("gammas", Dtype::F32, vec![cfg.pim.gammas.len()], bytes(&cfg.pim.gammas)),
        ("dense_points", Dtype::F32, vec![p.dense_xyz.len(), 4], bytes(&dense)),
        ("point_voxel", Dtype::U32, vec![p.point_voxel.len()], bytes(&p.point_voxel)),
    ];
    if let Some(idx) = point_index {
        tensors.push(("point_index", Dtype::U32, vec![idx.len()], bytes(idx)));
    }
    let views: Vec<(&str, TensorView)> = tensors
        .iter()
        .map(|(n, d, s, b)| Ok((*n, TensorView::new(*d, s.clone(), b).map_err(|e| Error::cache(path, e.to_string()))?)))
        .collect::<Result<_>>()?;
    let data = safetensors::serialize(views, Some(meta)).map_err(|e| Error::cache(path, e.to_string()))?;
    gidseg_io::write_atomic(path, |w| w.write_all(&data))?;
    Ok(())
}

/// A cache entry read back: one scan's or tile's prepared voxel cloud with what was stored beside.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    /// The tensors, as [`prepare`] made them (`name` is the entry's unit and tile).
    pub scan: PreparedScan,
    /// The kernels' gammas.
    pub gammas: Vec<f32>,
    /// Tiles only: each tile point's index in its source file.
    pub point_index: Option<Vec<u32>>,
    pub metadata: HashMap<String, String>,
}

impl Entry {
    pub fn read(path: &Path) -> Result<Entry> {
        let data = std::fs::read(path).map_err(|e| gidseg_io::Error::io(path, e))?;
        let bad = |msg: String| Error::cache(path, msg);
        let st = safetensors::SafeTensors::deserialize(&data).map_err(|e| bad(e.to_string()))?;
        let (_, md) = safetensors::SafeTensors::read_metadata(&data).map_err(|e| bad(e.to_string()))?;
        let get = |name: &str, dtype: Dtype| -> Result<(Vec<usize>, &[u8])> {
            let t = st.tensor(name).map_err(|e| bad(format!("tensor {name}: {e}")))?;
            if t.dtype() != dtype {
                return Err(bad(format!("tensor {name} is {:?}, expected {dtype:?}", t.dtype())));
            }
            Ok((t.shape().to_vec(), t.data()))
        };
        fn f32s(b: &[u8]) -> Vec<f32> {
            b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect()
        }
        fn u32s(b: &[u8]) -> Vec<u32> {
            b.chunks_exact(4).map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes"))).collect()
        }
        fn u16s(b: &[u8]) -> Vec<u16> {
            b.chunks_exact(2).map(|c| u16::from_le_bytes(c.try_into().expect("2 bytes"))).collect()
        }
        let xyzi = |v: Vec<f32>| -> (Vec<[f32; 3]>, Vec<f32>) {
            v.chunks_exact(4).map(|c| ([c[0], c[1], c[2]], c[3])).unzip()
        };
        let (shape, b) = get("points", Dtype::F32)?;
        let m = shape[0];
        let (xyz, intensity) = xyzi(f32s(b));
        let (shape, b) = get("nbr_idx", Dtype::U32)?;
        let k = *shape.get(1).ok_or_else(|| bad("nbr_idx is not [M, K]".into()))?;
        let nbr_idx = u32s(b);
        let (dense_xyz, dense_intensity) = xyzi(f32s(get("dense_points", Dtype::F32)?.1));
        let metadata = md.metadata().clone().unwrap_or_default();
        let gammas = f32s(get("gammas", Dtype::F32)?.1);
        let scan = PreparedScan {
            name: metadata.get("unit").cloned().unwrap_or_default(),
            xyz,
            intensity,
            counts: u32s(get("voxel_count", Dtype::U32)?.1),
            labels: u16s(get("labels", Dtype::U16)?.1),
            targets: u16s(get("targets", Dtype::U16)?.1),
            nbr_idx,
            nbr_valid: get("nbr_valid", Dtype::U8)?.1.iter().map(|&v| v != 0).collect(),
            dist2: f32s(get("nbr_d2", Dtype::F32)?.1),
            pim: f32s(get("pim", Dtype::F32)?.1),
            k,
            j: gammas.len(),
            point_voxel: u32s(get("point_voxel", Dtype::U32)?.1),
            dense_xyz,
            dense_intensity,
        };
        if scan.labels.len() != m || scan.dist2.len() != m * k || scan.pim.len() != m * scan.pim_dim() {
            return Err(bad("tensor shapes disagree".into()));
        }
        if scan.nbr_idx.iter().any(|&i| i as usize >= scan.dense_xyz.len().max(1)) {
            return Err(bad("a neighbour index points past the dense cloud".into()));
        }
        let point_index = st.tensor("point_index").ok().map(|t| u32s(t.data()));
        Ok(Entry { scan, gammas, point_index, metadata })
    }

    pub fn len(&self) -> usize {
        self.scan.len()
    }

    pub fn is_empty(&self) -> bool {
        self.scan.is_empty()
    }

    /// The rows of `voxels` as one network sample.
    pub fn sample(&self, s: &crate::sample::SampleIndices) -> crate::sample::Sample {
        let p = &self.scan;
        let (k, jk) = (p.k, p.pim_dim());
        let mut out = crate::sample::Sample {
            voxel: s.voxel.clone(),
            duplicate: s.duplicate.clone(),
            k,
            j: p.j,
            ..Default::default()
        };
        for &v in &s.voxel {
            let v = v as usize;
            let x = p.xyz[v];
            out.points.extend_from_slice(&[x[0], x[1], x[2], p.intensity[v]]);
            out.nbr_d2.extend_from_slice(&p.dist2[v * k..(v + 1) * k]);
            out.nbr_valid.extend_from_slice(&p.nbr_valid[v * k..(v + 1) * k]);
            out.pim.extend_from_slice(&p.pim[v * jk..(v + 1) * jk]);
            out.labels.push(p.labels[v]);
            out.targets.push(p.targets[v]);
        }
        out
    }
}
