//! Procedural, labelled LiDAR sequences written in the SemanticKITTI layout.
//!
//! [`simulate`] builds a street scene from a seed ([`scene`]), drives a simulated HDL-64E along it
//! ([`trajectory`], [`sensor`]) and writes `DIR/sequences/NN/{velodyne,labels}/NNNNNN.{bin,label}`,
//! `poses.txt`, `calib.txt` and `times.txt` with `gidseg_io`'s writers, so every loader runs on
//! the result exactly as on the real dataset. The same seed and options give the same bytes on
//! every run and for any number of threads.

pub mod bvh;
pub mod objects;
pub mod primitives;
pub mod random;
pub mod scene;
pub mod sensor;
pub mod street;
pub mod trajectory;

use gidseg_io::kitti::{self, Calibration, Sequence};
use gidseg_io::{PointCloud, Transform};
use scene::Scene;
pub use sensor::{Sensor, SensorConfig};
use std::collections::BTreeMap;
use std::path::PathBuf;
use trajectory::Trajectory;

/// The longest sequence one run makes: the whole street is held in memory.
pub const MAX_SCANS: usize = 10_000;
/// The scene reaches this far beyond the last scan's station (past the sensor's range).
const SCENE_MARGIN: f32 = 100.0;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// An option the simulator cannot work with.
    #[error("{0}")]
    InvalidOption(String),
    #[error(transparent)]
    Io(#[from] gidseg_io::Error),
}

/// What to simulate and where to write it.
#[derive(Debug, Clone, PartialEq)]
pub struct SimOptions {
    /// The dataset root: the sequence goes to `out/sequences/<sequence>/`.
    pub out: PathBuf,
    /// Two digits, as SemanticKITTI names sequences.
    pub sequence: String,
    pub scans: usize,
    pub seed: u64,
    pub sensor: SensorConfig,
}

impl SimOptions {
    /// Ten scans of sequence 00 with seed 0 and the HDL-64E.
    pub fn new(out: impl Into<PathBuf>) -> Self {
        SimOptions { out: out.into(), sequence: "00".into(), scans: 10, seed: 0, sensor: SensorConfig::hdl64e() }
    }
}

/// What a run wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct SimSummary {
    /// `out/sequences/NN`.
    pub sequence_dir: PathBuf,
    pub scans: usize,
    /// Points over all scans, and the fewest and most in one scan.
    pub points: usize,
    pub min_points: usize,
    pub max_points: usize,
    /// Raw semantic id -> points over all scans.
    pub class_counts: BTreeMap<u32, usize>,
    /// Shapes in the static scene (the ground excluded).
    pub static_shapes: usize,
}

/// A planned drive through a generated scene; scans are cast on demand.
pub struct Simulation {
    seed: u64,
    sensor: Sensor,
    trajectory: Trajectory,
    scene: Scene,
}

impl Simulation {
    /// Plans the street, the drive and the scene for `scans` scans.
    pub fn new(seed: u64, scans: usize, sensor: SensorConfig) -> Result<Simulation, SimError> {
        check_scan_count(scans)?;
        let sensor = Sensor::new(sensor).map_err(SimError::InvalidOption)?;
        let street = scene::plan_street(seed);
        let trajectory = Trajectory::drive(seed, &street, scans, sensor.config().mount_height as f64);
        let scene = Scene::generate(seed, street, trajectory.stations().end + SCENE_MARGIN);
        Ok(Simulation { seed, sensor, trajectory, scene })
    }

    pub fn scans(&self) -> usize {
        self.trajectory.len()
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    pub fn trajectory(&self) -> &Trajectory {
        &self.trajectory
    }

    pub fn sensor(&self) -> &Sensor {
        &self.sensor
    }

    /// Casts scan `index` (0-based; must be below [`Simulation::scans`]): points in the sensor
    /// frame with intensities and packed labels.
    pub fn scan(&self, index: usize) -> PointCloud {
        let time = self.trajectory.time(index);
        let world = self.scene.at_time(time);
        self.sensor.scan(&world, &self.trajectory.pose(index), self.seed, index as u64)
    }

    /// The velodyne -> world transform of every scan (world: the first scan's velodyne frame).
    pub fn velo_to_world(&self) -> Vec<Transform> {
        (0..self.scans()).map(|i| self.trajectory.world_from_velo(i)).collect()
    }

    /// The camera-0 poses as `poses.txt` holds them for the calibration's `Tr`.
    pub fn kitti_poses(&self, calib: &Calibration) -> Result<Vec<Transform>, SimError> {
        let bad = || SimError::InvalidOption("the calibration has no invertible Tr".into());
        let tr = calib.tr().ok_or_else(bad)?;
        let tr_inv = tr.inverse().ok_or_else(bad)?;
        Ok((0..self.scans()).map(|i| self.trajectory.kitti_pose(i, &tr, &tr_inv)).collect())
    }

    pub fn times(&self) -> Vec<f64> {
        (0..self.scans()).map(|i| self.trajectory.time(i)).collect()
    }
}

/// The file name of a scan, without extension: `000042`.
pub fn scan_name(index: usize) -> String {
    format!("{index:06}")
}

/// Simulates and writes a sequence (see the crate documentation).
pub fn simulate(opts: &SimOptions) -> Result<SimSummary, SimError> {
    simulate_with_progress(opts, |_| {})
}

/// As [`simulate`], calling `progress(scans_written)` after each scan.
pub fn simulate_with_progress(opts: &SimOptions, mut progress: impl FnMut(usize)) -> Result<SimSummary, SimError> {
    check_scan_count(opts.scans)?;
    check_sequence_id(&opts.sequence)?;
    let seq = Sequence::new(&opts.out, &opts.sequence);
    check_output(&seq, opts.scans)?;
    let sim = Simulation::new(opts.seed, opts.scans, opts.sensor.clone())?;
    let mut summary = SimSummary {
        sequence_dir: seq.dir(),
        scans: opts.scans,
        points: 0,
        min_points: usize::MAX,
        max_points: 0,
        class_counts: BTreeMap::new(),
        static_shapes: sim.scene.static_shapes(),
    };
    for i in 0..opts.scans {
        let cloud = sim.scan(i);
        let name = scan_name(i);
        kitti::write_scan(&seq.scan_path(&name), &cloud)?;
        let labels = cloud.labels.as_deref().unwrap_or_default();
        kitti::write_label_file(&seq.label_path(&name), labels)?;
        for &l in labels {
            *summary.class_counts.entry(gidseg_io::semantic_id(l)).or_default() += 1;
        }
        summary.points += cloud.len();
        summary.min_points = summary.min_points.min(cloud.len());
        summary.max_points = summary.max_points.max(cloud.len());
        progress(i + 1);
    }
    let calib = Calibration::kitti_default();
    kitti::write_poses(&seq.poses_path(), &sim.kitti_poses(&calib)?)?;
    kitti::write_calib(&seq.calib_path(), &calib)?;
    kitti::write_times(&seq.times_path(), &sim.times())?;
    Ok(summary)
}

fn check_scan_count(scans: usize) -> Result<(), SimError> {
    if scans == 0 || scans > MAX_SCANS {
        return Err(SimError::InvalidOption(format!("the number of scans must be 1..={MAX_SCANS}, not {scans}")));
    }
    Ok(())
}

fn check_sequence_id(id: &str) -> Result<(), SimError> {
    if id.len() == 2 && id.bytes().all(|b| b.is_ascii_digit()) {
        return Ok(());
    }
    Err(SimError::InvalidOption(format!(
        "sequence `{id}` must be two digits, like 00 or 08 (SemanticKITTI's sequences/NN)"
    )))
}

/// Refuses an output that is not a folder, or that holds scans a shorter run would leave behind
/// unmatched by its poses.
fn check_output(seq: &Sequence, scans: usize) -> Result<(), SimError> {
    if seq.root.exists() && !seq.root.is_dir() {
        return Err(SimError::InvalidOption(format!("output {} exists and is not a folder", seq.root.display())));
    }
    let velodyne = seq.dir().join("velodyne");
    if !velodyne.is_dir() {
        return Ok(());
    }
    let stale = seq.scan_names()?.into_iter().filter(|n| n.parse::<usize>().map_or(true, |i| i >= scans)).count();
    if stale > 0 {
        return Err(SimError::InvalidOption(format!(
            "{} already holds {stale} scan(s) that this run of {scans} would not replace; \
             write to an empty folder or remove them first",
            velodyne.display()
        )));
    }
    Ok(())
}
