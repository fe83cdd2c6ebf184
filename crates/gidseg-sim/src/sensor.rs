//! The LiDAR model, after a Velodyne HDL-64E: 64 beams from +2.0 to -24.8 degrees, 2048 firings a
//! turn, 0.5-80 m, range noise, dropout, and an intensity from the surface's reflectivity with
//! range and incidence fall-off.
//!
//! Rows (beams) are cast in parallel; every per-ray random number is a hash of (seed, scan, beam,
//! azimuth step), so the points are the same bytes for any number of threads.

use crate::primitives::{Ray, dot};
use crate::random::{RayDice, RayStream};
use crate::scene::{Hit, Snapshot};
use crate::trajectory::EgoPose;
use gidseg_io::{PointCloud, pack_label};
use rayon::prelude::*;

/// How the LiDAR is built and mounted.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorConfig {
    /// Beam elevations, degrees, first beam first (points are written beam by beam).
    pub elevations_deg: Vec<f32>,
    /// Firings a turn.
    pub azimuth_steps: usize,
    pub min_range: f32,
    pub max_range: f32,
    /// Height of the optical centre above the road.
    pub mount_height: f32,
    /// Standard deviation of the range error, metres.
    pub range_noise_sigma: f32,
    /// Chance that a pulse returns nothing though it hit; it triples towards the maximum range.
    pub dropout: f32,
}

impl SensorConfig {
    /// The Velodyne HDL-64E as mounted on the KITTI car: an upper block of 32 lasers 1/3 degree
    /// apart from +2.0 degrees, and a lower block of 32 more widely spaced down to -24.8 degrees.
    pub fn hdl64e() -> Self {
        let upper = (0..32).map(|i| 2.0 - i as f32 / 3.0);
        let lower_top = -8.833_f32;
        let lower_step = (24.8 + lower_top) / 31.0;
        let lower = (0..32).map(move |i| lower_top - lower_step * i as f32);
        SensorConfig {
            elevations_deg: upper.chain(lower).collect(),
            azimuth_steps: 2048,
            min_range: 0.5,
            max_range: 80.0,
            mount_height: 1.73,
            range_noise_sigma: 0.02,
            dropout: 0.015,
        }
    }

    /// Every `beam_stride`-th beam and `azimuth_stride`-th firing: a coarser sensor for quick checks.
    pub fn thinned(&self, beam_stride: usize, azimuth_stride: usize) -> Self {
        let mut c = self.clone();
        c.elevations_deg = self.elevations_deg.iter().step_by(beam_stride.max(1)).copied().collect();
        c.azimuth_steps = self.azimuth_steps / azimuth_stride.max(1);
        c
    }

    /// A message for the first setting a sensor cannot have.
    pub fn check(&self) -> Result<(), String> {
        if self.elevations_deg.is_empty() || self.elevations_deg.len() > u16::MAX as usize {
            return Err(format!("the sensor needs 1..=65535 beams, not {}", self.elevations_deg.len()));
        }
        if let Some(e) = self.elevations_deg.iter().find(|e| !(e.is_finite() && e.abs() < 90.0)) {
            return Err(format!("beam elevation {e} degrees is not between -90 and 90"));
        }
        if !(1..=1 << 20).contains(&self.azimuth_steps) {
            return Err(format!("azimuth steps must be 1..=1048576, not {}", self.azimuth_steps));
        }
        if !(self.min_range >= 0.0 && self.min_range < self.max_range && self.max_range <= 1000.0) {
            return Err(format!(
                "range limits {}..{} m are not 0 <= min < max <= 1000",
                self.min_range, self.max_range
            ));
        }
        if !(self.mount_height > crate::street::CURB_HEIGHT && self.mount_height < 100.0) {
            return Err(format!("mount height {} m must be above the curbs and below 100 m", self.mount_height));
        }
        if !(self.range_noise_sigma >= 0.0 && self.range_noise_sigma < 1.0) {
            return Err(format!("range noise {} m must be in [0, 1)", self.range_noise_sigma));
        }
        if !(0.0..=0.3).contains(&self.dropout) {
            return Err(format!("dropout {} must be in [0, 0.3]", self.dropout));
        }
        Ok(())
    }
}

/// A configured sensor with its beam and firing directions precomputed.
#[derive(Debug, Clone)]
pub struct Sensor {
    config: SensorConfig,
    /// (cos, sin) of each beam's elevation.
    beams: Vec<(f32, f32)>,
    /// (cos, sin) of each firing's azimuth in the sensor frame: from behind, turning clockwise.
    firings: Vec<(f32, f32)>,
}

/// One return: point in the sensor frame, intensity, packed label.
type Return = ([f32; 3], f32, u32);

impl Sensor {
    pub fn new(config: SensorConfig) -> Result<Sensor, String> {
        config.check()?;
        let beams = config.elevations_deg.iter().map(|e| (e.to_radians().cos(), e.to_radians().sin())).collect();
        let steps = config.azimuth_steps;
        let firings = (0..steps)
            .map(|j| {
                let a = std::f64::consts::PI - std::f64::consts::TAU * j as f64 / steps as f64;
                (a.cos() as f32, a.sin() as f32)
            })
            .collect();
        Ok(Sensor { config, beams, firings })
    }

    pub fn config(&self) -> &SensorConfig {
        &self.config
    }

    /// Firings a scan (beams x azimuth steps).
    pub fn rays_per_scan(&self) -> usize {
        self.beams.len() * self.firings.len()
    }

    /// Scans the snapshot from the ego pose: points in the sensor frame, with intensities and
    /// packed labels, beam by beam.
    pub fn scan(&self, world: &Snapshot, pose: &EgoPose, seed: u64, scan: u64) -> PointCloud {
        let rows: Vec<Vec<Return>> =
            (0..self.beams.len()).into_par_iter().map(|b| self.scan_row(world, pose, seed, scan, b)).collect();
        let n = rows.iter().map(Vec::len).sum();
        let mut cloud = PointCloud::with_capacity(n);
        let mut labels = Vec::with_capacity(n);
        for (p, i, l) in rows.into_iter().flatten() {
            cloud.xyz.push(p);
            cloud.intensity.push(i);
            labels.push(l);
        }
        cloud.labels = Some(labels);
        cloud
    }

    fn scan_row(&self, world: &Snapshot, pose: &EgoPose, seed: u64, scan: u64, beam: usize) -> Vec<Return> {
        let c = &self.config;
        let origin = [pose.x as f32, pose.y as f32, c.mount_height];
        let (yaw_sin, yaw_cos) = (pose.yaw as f32).sin_cos();
        let (el_cos, el_sin) = self.beams[beam];
        let mut out = Vec::with_capacity(self.firings.len());
        for (j, &(az_cos, az_sin)) in self.firings.iter().enumerate() {
            let local = [el_cos * az_cos, el_cos * az_sin, el_sin];
            let dir = [
                el_cos * (az_cos * yaw_cos - az_sin * yaw_sin),
                el_cos * (az_sin * yaw_cos + az_cos * yaw_sin),
                el_sin,
            ];
            let dice = RayDice::new(seed, scan, beam as u64, j as u64);
            let Some(hit) = cast_through_lattices(world, origin, dir, c.max_range, &dice) else {
                continue;
            };
            let mut range = hit.t;
            if hit.surface.porous {
                // Foliage returns from leaves some way inside the crown, not from its hull.
                range += dice.unit(RayStream::FoliageDepth) * 0.4 * hit.depth.min(1.5);
            }
            range += c.range_noise_sigma * dice.gaussian(RayStream::RangeNoiseA, RayStream::RangeNoiseB);
            if range < c.min_range || range > c.max_range {
                continue;
            }
            let far = range / c.max_range;
            if dice.unit(RayStream::Dropout) < c.dropout * (1.0 + 2.0 * far * far) {
                continue;
            }
            let incidence_cos = dot(hit.normal, dir).abs().min(1.0);
            let noise = 0.02 * dice.gaussian(RayStream::IntensityNoiseA, RayStream::IntensityNoiseB);
            // KITTI's remission is partly calibrated: grazing road returns keep about half their strength.
            let intensity =
                (hit.surface.reflectivity * (0.55 + 0.45 * incidence_cos) * (1.0 - 0.3 * far) + noise).clamp(0.0, 1.0);
            let point = [local[0] * range, local[1] * range, local[2] * range];
            out.push((point, intensity, pack_label(hit.surface.semantic as u32, hit.surface.instance as u32)));
        }
        out
    }
}

/// The first surface along the ray that returns the pulse: a lattice lets it through by chance.
fn cast_through_lattices(
    world: &Snapshot,
    origin: [f32; 3],
    dir: [f32; 3],
    max_range: f32,
    dice: &RayDice,
) -> Option<Hit> {
    const MAX_PASSES: u32 = 3;
    let mut start = 0.0;
    for pass in 0..=MAX_PASSES {
        let ray = Ray::new(if pass == 0 { origin } else { Ray::new(origin, dir).at(start) }, dir);
        let mut hit = world.cast(&ray, max_range - start)?;
        hit.t += start;
        if pass == MAX_PASSES || dice.unit_nth(RayStream::PassThrough, pass) >= hit.surface.openness {
            return Some(hit);
        }
        // Resume just beyond the lattice.
        start = hit.t + 0.02;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hdl64e_geometry() {
        let c = SensorConfig::hdl64e();
        assert_eq!(c.elevations_deg.len(), 64);
        assert!((c.elevations_deg[0] - 2.0).abs() < 1e-6);
        assert!((c.elevations_deg[63] + 24.8).abs() < 1e-4);
        assert!(c.elevations_deg.windows(2).all(|w| w[0] > w[1]));
        assert!(c.check().is_ok());
        let thin = c.thinned(4, 4);
        assert_eq!((thin.elevations_deg.len(), thin.azimuth_steps), (16, 512));
    }

    #[test]
    fn bad_settings_are_refused_with_a_reason() {
        let mut c = SensorConfig::hdl64e();
        c.max_range = 0.1;
        assert!(Sensor::new(c).unwrap_err().contains("range"));
        let mut c = SensorConfig::hdl64e();
        c.elevations_deg.clear();
        assert!(Sensor::new(c).unwrap_err().contains("beams"));
        let mut c = SensorConfig::hdl64e();
        c.dropout = f32::NAN;
        assert!(Sensor::new(c).unwrap_err().contains("dropout"));
    }
}
