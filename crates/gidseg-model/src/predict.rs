//! Prediction: a checkpoint's network over prepared scans, voxel classes broadcast to every raw point.
//!
//! Per unit (a scan with its local map, or a pose-less file cut into tiles) the preprocessing is
//! the training's ([`gidseg_geom::prepare::prepare_unit`] with the checkpoint's config). With
//! [`Coverage::Full`] a tiling of samples covers every global voxel (votes summed over the samples
//! that hold a voxel); with [`Coverage::Single`] one sample of N_v voxels is predicted, the paper's
//! protocol. Then every raw point takes the class of its nearest predicted voxel point
//! ([`gidseg_geom::broadcast`]): within `broadcast.radius` that is the paper's radius-nearest-
//! neighbour rule; a point beyond it (cropped away, or far from every sampled voxel) takes the
//! nearest one's class all the same (`broadcast.fallback = "nearest"`, the default) or stays
//! unlabelled (`"ignore"`, written as raw id 0). Points with a non-finite coordinate stay unlabelled.

use crate::checkpoint::{self, CheckpointInfo};
use crate::error::ModelError;
use crate::infer::{network_from, predict_voxels_in_passes, sample_logits, voxel_order};
use crate::model::Network;
use crate::params::Params;
use crate::run::RunConfig;
use candle_core::Device;
use gidseg_geom::broadcast::VoxelIndex;
use gidseg_geom::prepare::PreparedScan;
use gidseg_geom::prepare::prepare_unit;
use gidseg_geom::sample::sample_uniform;
use gidseg_geom::units::{Dataset, Unit};
use gidseg_io::schema::IGNORE;
use gidseg_io::{LabelSchema, PointCloud};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

/// Which global voxels the network predicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Coverage {
    /// Samples that together hold every global voxel (the default: more accurate).
    #[default]
    Full,
    /// One sample of N_v voxels, as the paper's timing protocol.
    Single,
}

/// Milliseconds of one unit's steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct StepTimes {
    /// Reading the sources, accumulation, voxels, neighbours, PIM features.
    pub preprocess_ms: f64,
    pub network_ms: f64,
    pub broadcast_ms: f64,
}

/// One unit's prediction: its cloud and a class for each of its points.
#[derive(Debug, Clone)]
pub struct UnitPrediction {
    pub id: String,
    /// The centre scan or the file, as read (raw labels dropped).
    pub cloud: PointCloud,
    /// Class of each point of `cloud` ([`IGNORE`] for a point left unlabelled).
    pub classes: Vec<u16>,
    pub times: StepTimes,
    /// Global voxels of all parts, and how many of them the network predicted.
    pub voxels: usize,
    pub predicted_voxels: usize,
    /// Points whose nearest predicted voxel point lies beyond the broadcast radius.
    pub beyond_radius: usize,
}

/// A trained network ready to predict, with the configuration and schema it was trained with.
pub struct Predictor {
    pub net: Network,
    /// Holds the network's variables.
    _params: Params,
    pub info: CheckpointInfo,
    pub config: RunConfig,
    pub schema: LabelSchema,
    pub device: Device,
    /// Tilings that vote on each voxel with [`Coverage::Full`] (1: each voxel in one sample).
    pub passes: usize,
}

impl Predictor {
    /// Loads a checkpoint. `schema` overrides the label schema (by name or file), which otherwise is
    /// the config's, or the paper's six SemanticKITTI classes; its classes must be the checkpoint's.
    pub fn load(path: &Path, schema: Option<&str>, device: &Device) -> Result<Predictor, ModelError> {
        let (tensors, info) = checkpoint::load(path, device)?;
        let config = RunConfig::from_json(&info.config)
            .map_err(|m| ModelError::Config(format!("{}: stored config: {m}", path.display())))?;
        let name = schema
            .map(str::to_string)
            .or_else(|| config.preprocess.labels.schema.clone())
            .unwrap_or_else(|| guess_schema(&info.class_names));
        let schema = LabelSchema::load(&name)?;
        if schema.class_names() != info.class_names {
            return Err(ModelError::Config(format!(
                "{}: the checkpoint's classes ({}) are not those of schema {} ({}); pass the training schema with --schema",
                path.display(),
                info.class_names.join(", "),
                schema.name,
                schema.class_names().join(", ")
            )));
        }
        let (net, params) = network_from(path, &tensors, &info, &config.model, device)?;
        Ok(Predictor { net, _params: params, info, config, schema, device: device.clone(), passes: 1 })
    }

    /// Predicts with crop radius `r` where given instead of the training's.
    pub fn set_crop_radius(&mut self, r: Option<f32>) {
        if let Some(r) = r {
            self.config.preprocess.accumulate.crop_radius = r;
        }
    }

    /// Predicted voxels of one prepared scan and their classes (voxel indices ascending).
    pub fn voxel_classes(
        &self,
        scan: &PreparedScan,
        coverage: Coverage,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<(Vec<u32>, Vec<u16>)> {
        let n_v = self.config.preprocess.sample.n_v;
        if scan.is_empty() {
            return Ok((Vec::new(), Vec::new()));
        }
        match coverage {
            Coverage::Full => {
                let classes = predict_voxels_in_passes(&self.net, scan, n_v, self.passes, rng, &self.device)?;
                Ok(((0..scan.len() as u32).collect(), classes))
            }
            Coverage::Single => {
                let sample = sample_uniform(scan.len(), n_v, rng);
                let voxel = voxel_order(sample.voxel);
                let pred = sample_logits(&self.net, scan, &voxel, &self.device)?.argmax(1)?.to_vec1::<u32>()?;
                // Drawn with replacement where the scan has fewer voxels than N_v: keep each once.
                let (mut v, mut c) = (Vec::with_capacity(voxel.len()), Vec::with_capacity(voxel.len()));
                for (&vx, &p) in voxel.iter().zip(&pred) {
                    if v.last() != Some(&vx) {
                        v.push(vx);
                        c.push(p as u16);
                    }
                }
                Ok((v, c))
            }
        }
    }

    /// Predicts every point of a unit. `seed` seeds the samples (the same seed, the same labels).
    pub fn predict_unit(
        &self,
        unit: &Unit,
        dataset: Dataset,
        coverage: Coverage,
        seed: u64,
    ) -> Result<UnitPrediction, ModelError> {
        let cfg = &self.config.preprocess;
        let t0 = Instant::now();
        let prepared = prepare_unit(unit, dataset, cfg, &self.schema, false)?;
        let mut times = StepTimes { preprocess_ms: ms(t0), ..Default::default() };
        let mut classes = vec![IGNORE; prepared.cloud.len()];
        let (mut voxels, mut predicted_voxels, mut beyond_radius) = (0, 0, 0);
        for (i, part) in prepared.parts.iter().enumerate() {
            let t = Instant::now();
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(i as u64);
            let (vox, cls) = self.voxel_classes(&part.scan, coverage, &mut rng)?;
            times.network_ms += ms(t);
            let t = Instant::now();
            voxels += part.scan.len();
            predicted_voxels += vox.len();
            let points: Vec<[f32; 3]> = vox.iter().map(|&v| part.scan.xyz[v as usize]).collect();
            let index = VoxelIndex::new(&points)?;
            // Non-finite points have no nearest voxel: they stay unlabelled.
            let own = prepared.own_xyz(part);
            let finite: Vec<u32> =
                (0..own.len() as u32).filter(|&j| own[j as usize].iter().all(|c| c.is_finite())).collect();
            let queries: Vec<[f32; 3]> = finite.iter().map(|&j| own[j as usize]).collect();
            let (labels, stats) = index.broadcast(&cls, &queries, cfg.broadcast.radius, cfg.broadcast.fallback);
            beyond_radius += stats.beyond_radius;
            for (&j, &l) in finite.iter().zip(&labels) {
                let at = part.point_index.as_ref().map_or(j as usize, |pi| pi[j as usize] as usize);
                classes[at] = l;
            }
            times.broadcast_ms += ms(t);
        }
        let mut cloud = prepared.cloud;
        cloud.labels = None;
        Ok(UnitPrediction { id: unit.id.clone(), cloud, classes, times, voxels, predicted_voxels, beyond_radius })
    }

    /// Raw label ids of predicted classes (through the schema's `learning_map_inv`); an unlabelled
    /// point is written as 0.
    pub fn raw_labels(&self, classes: &[u16]) -> Vec<u32> {
        classes.iter().map(|&c| if c == IGNORE { 0 } else { self.schema.raw_of_class(c) }).collect()
    }
}

/// The built-in schema whose classes are `names` (a checkpoint from a config without a schema).
fn guess_schema(names: &[String]) -> String {
    LabelSchema::builtin_names()
        .into_iter()
        .find(|n| LabelSchema::load(n).is_ok_and(|s| s.class_names() == names))
        .unwrap_or("semantic-kitti-6")
        .to_string()
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
