//! The ego vehicle's drive: about 8 m/s in the right-hand lane of the main street, turning gently
//! with its bends, a scan every 0.1 s; and the drive as KITTI poses.
//!
//! KITTI's world frame is the first scan's camera-0 frame. The simulator's is the first scan's
//! velodyne frame, and `poses.txt` holds `P_i = Tr * T_world_velo_i * inv(Tr)`, so that
//! `inv(Tr) * P_i * Tr` (what `gidseg_io::kitti::Sequence::scan_to_world` computes) gives the
//! velodyne -> world transform back, and `P_0` is the identity as in KITTI.

use crate::random::SceneRng;
use crate::street::{ArcTable, Span, Street};
use gidseg_io::Transform;
use std::f64::consts::TAU;

/// Seconds between scans (the HDL-64E turns at 10 Hz).
pub const SCAN_PERIOD: f64 = 0.1;
/// Bounds of the ego speed, m/s; traffic in the ego lane keeps out of this band.
pub const EGO_SPEED_MIN: f32 = 7.2;
pub const EGO_SPEED_MAX: f32 = 8.8;
/// Name of the ego's random stream (apart from the scene's streams).
const EGO_STREAM: u64 = 1 << 60;

/// The sensor's place on the ground plane of the scene and its heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoPose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

#[derive(Debug, Clone)]
pub struct Trajectory {
    poses: Vec<EgoPose>,
    stations: Vec<f64>,
    mount_height: f64,
}

impl Trajectory {
    /// Drives `scans` scans from station 0 along the right-hand lane of the street.
    pub fn drive(seed: u64, street: &Street, scans: usize, mount_height: f64) -> Trajectory {
        let mut rng = SceneRng::new(seed, &[EGO_STREAM]);
        // The speed swings gently around its mean: v(t) = v0 + dv sin(2 pi t / period + phase).
        let v0 = rng.range(7.6, 8.4) as f64;
        let dv = rng.range(0.0, 0.4) as f64;
        let period = rng.range(8.0, 20.0) as f64;
        let phase = rng.range(0.0, std::f32::consts::TAU) as f64;
        let arc_at = |t: f64| v0 * t - dv * period / TAU * ((TAU * t / period + phase).cos() - phase.cos());
        let duration = SCAN_PERIOD * scans.saturating_sub(1) as f64;
        let table = ArcTable::new(&street.centreline, 0.0, arc_at(duration) + 10.0);
        // A little left of the lane's middle, as drivers keep clear of parked cars.
        let lane = -0.5 * street.lane_width + 0.4;
        let mut poses = Vec::with_capacity(scans);
        let mut stations = Vec::with_capacity(scans);
        for i in 0..scans {
            let station = table.station_at(arc_at(SCAN_PERIOD * i as f64));
            let p = street.centreline.point(station as f32, lane);
            let yaw = street.centreline.heading(station as f32) as f64;
            poses.push(EgoPose { x: p[0] as f64, y: p[1] as f64, yaw });
            stations.push(station);
        }
        Trajectory { poses, stations, mount_height }
    }

    pub fn len(&self) -> usize {
        self.poses.len()
    }

    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    pub fn pose(&self, scan: usize) -> EgoPose {
        self.poses[scan]
    }

    /// The time of a scan, seconds from the first.
    pub fn time(&self, scan: usize) -> f64 {
        SCAN_PERIOD * scan as f64
    }

    /// The stations the drive covers.
    pub fn stations(&self) -> Span {
        let first = self.stations.first().copied().unwrap_or(0.0) as f32;
        let last = self.stations.last().copied().unwrap_or(0.0) as f32;
        Span { start: first, end: last }
    }

    /// The velodyne frame of a scan in the scene's frame (ground plane z = 0).
    pub fn scene_from_velo(&self, scan: usize) -> Transform {
        let p = self.poses[scan];
        Transform::from_yaw_translation(p.yaw, [p.x, p.y, self.mount_height])
    }

    /// The velodyne -> world transform of a scan (world: the first scan's velodyne frame).
    pub fn world_from_velo(&self, scan: usize) -> Transform {
        let first_inv = self.scene_from_velo(0).inverse().expect("a rigid transform is invertible");
        first_inv.compose(&self.scene_from_velo(scan))
    }

    /// The camera-0 pose KITTI's `poses.txt` holds for a scan, given the calibration's `Tr`.
    pub fn kitti_pose(&self, scan: usize, tr: &Transform, tr_inv: &Transform) -> Transform {
        tr.compose(&self.world_from_velo(scan)).compose(tr_inv)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::plan_street;
    use gidseg_io::kitti::Calibration;

    #[test]
    fn drives_at_about_8_m_s_with_gentle_turns() {
        for seed in 0..5 {
            let street = plan_street(seed);
            let traj = Trajectory::drive(seed, &street, 50, 1.73);
            for i in 1..traj.len() {
                let (a, b) = (traj.pose(i - 1), traj.pose(i));
                let speed = ((b.x - a.x).hypot(b.y - a.y)) / SCAN_PERIOD;
                assert!((EGO_SPEED_MIN as f64 - 0.2..EGO_SPEED_MAX as f64 + 0.2).contains(&speed), "{speed}");
                let turn_rate = (b.yaw - a.yaw).abs() / SCAN_PERIOD;
                assert!(turn_rate < 0.1, "{turn_rate} rad/s");
            }
        }
    }

    #[test]
    fn kitti_poses_give_back_the_velodyne_to_world_transform() {
        let street = plan_street(3);
        let traj = Trajectory::drive(3, &street, 20, 1.73);
        let tr = Calibration::kitti_default().tr().unwrap();
        let tr_inv = tr.inverse().unwrap();
        let p0 = traj.kitti_pose(0, &tr, &tr_inv);
        for (a, b) in p0.to_row_major().iter().zip(Transform::IDENTITY.to_row_major()) {
            assert!((a - b).abs() < 1e-9);
        }
        let i = 19;
        let back = tr_inv.compose(&traj.kitti_pose(i, &tr, &tr_inv)).compose(&tr);
        let direct = traj.world_from_velo(i);
        for (a, b) in back.to_row_major().iter().zip(direct.to_row_major()) {
            assert!((a - b).abs() < 1e-9);
        }
        // The world frame is the first scan's velodyne frame: the car has moved forward (+x).
        assert!(direct.translation()[0] > 14.0);
    }
}
