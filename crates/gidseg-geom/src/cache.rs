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
//! | `feature_rgb` | F32 | [M, 3] | where the source has colour: the voxel's mean R, G, B / 255 |
//! | `feature_nir` | F32 | [M, 1] | where it has near infrared: the mean / 255 |
//! | `feature_returns` | F32 | [M, 2] | where it has return numbers: see [`crate::features::Feature::Returns`] |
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

use crate::config::{CACHE_FORMAT_VERSION, Config};
use crate::error::{Error, Result};
use crate::features::Feature;
use crate::prepare::{PreparedScan, Tiling, prepare_unit};
use crate::sparse::write_sparse_file;
use crate::units::{Dataset, Unit, UnitKind, schema_for};
use gidseg_io::LabelSchema;
use gidseg_io::schema::IGNORE;
use rayon::prelude::*;
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant, UNIX_EPOCH};

pub const MANIFEST: &str = "manifest.json";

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
    /// The unit's cache entries (`.safetensors`), relative to the cache folder.
    pub files: Vec<String>,
    /// Other files written for the unit (the `sparse.export` label files), relative to the cache
    /// folder: outputs for other tools, not entries.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub exports: Vec<String>,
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

/// The entries and exports a scan unit writes (known before it runs); tiles of a file are known
/// only afterwards.
fn predicted_files(unit: &Unit, dataset: Dataset, cfg: &Config) -> Option<(Vec<String>, Vec<String>)> {
    match unit.kind {
        UnitKind::Scan { .. } => {
            let exports = if cfg.sparse.export { vec![export_path(dataset, &unit.id)] } else { Vec::new() };
            Some((vec![format!("{}.safetensors", unit.id)], exports))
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
        && r.files.iter().chain(&r.exports).all(|f| out.join(f).exists())
        // A record of an older version listed exported labels among its entries: redo it.
        && r.files.iter().all(|f| f.ends_with(".safetensors"))
    {
        return Some(r.clone());
    }
    let (files, exports) = predicted_files(unit, dataset, cfg)?;
    if !files_current(out, &files, hash, stamps) || !exports.iter().all(|f| out.join(f).exists()) {
        return None;
    }
    let meta = read_metadata(&out.join(&files[0])).ok()?;
    let num = |k: &str| meta.get(k).and_then(|v| v.parse().ok()).unwrap_or(0);
    Some(EntryRecord { points: num("points"), voxels: num("voxels"), files, exports, sources: stamps.to_vec() })
}

/// Whether the entries `files` (relative to `dir`) all exist and carry this config hash and these
/// sources.
fn files_current(dir: &Path, files: &[String], hash: &str, stamps: &[SourceStamp]) -> bool {
    let want = serde_json::to_string(stamps).expect("stamps serialise");
    files.iter().all(|f| {
        read_metadata(&dir.join(f))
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
    let prepared = prepare_unit(unit, dataset, cfg, schema, true, Tiling::Tiles)?;
    let mut rec = EntryRecord {
        files: Vec::new(),
        exports: Vec::new(),
        sources: stamps.to_vec(),
        points: prepared.points_read,
        voxels: 0,
    };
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
        rec.exports.push(rel);
    }
    Ok(rec)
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
    for f in Feature::ALL {
        if let Some(v) = p.features.get(f) {
            tensors.push((f.cache_tensor(), Dtype::F32, vec![m, f.width()], bytes(v)));
        }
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
        let mut scan = PreparedScan {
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
            features: Default::default(),
        };
        for f in Feature::ALL {
            if let Ok(t) = st.tensor(f.cache_tensor()) {
                if t.dtype() != Dtype::F32 || t.shape() != [m, f.width()] {
                    return Err(bad(format!("tensor {} is not F32 [{m}, {}]", f.cache_tensor(), f.width())));
                }
                scan.features.set(f, Some(f32s(t.data())));
            }
        }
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
