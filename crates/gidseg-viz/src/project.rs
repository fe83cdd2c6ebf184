//! Projections of a cloud onto a pixel grid: the spherical range view of a spinning LiDAR and the
//! top-down bird's-eye view, each keeping the nearest point of every pixel.

use gidseg_io::PointCloud;

/// Marks a pixel that no point falls in.
pub const NO_POINT: u32 = u32::MAX;

/// The spherical projection of SemanticKITTI's tools (`laserscan.py`): row from the elevation over
/// the vertical field of view, column from the azimuth (forward, +x, in the middle; left, +y, left
/// of it). Points above or below the field of view go to the top or bottom row, as there.
#[derive(Debug, Clone, PartialEq)]
pub struct RangeView {
    /// Beams (rows of the projection).
    pub rows: u32,
    /// Azimuth steps (columns).
    pub columns: u32,
    /// Upper and lower edge of the vertical field of view, degrees.
    pub fov_up: f64,
    pub fov_down: f64,
    /// Each projection row is drawn this many pixels high, each column this many wide.
    pub row_scale: u32,
    pub column_scale: u32,
}

impl Default for RangeView {
    /// An HDL-64E as SemanticKITTI projects it: 64 x 2048, +3 to -25 degrees; rows drawn 4 pixels high.
    fn default() -> Self {
        RangeView { rows: 64, columns: 2048, fov_up: 3.0, fov_down: -25.0, row_scale: 4, column_scale: 1 }
    }
}

impl RangeView {
    /// The (column, row) of a point in the sensor frame and its range, or `None` for a point at the
    /// sensor or with a non-finite coordinate.
    pub fn pixel(&self, p: [f64; 3]) -> Option<(u32, u32, f64)> {
        let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        if !r.is_finite() || r < 1e-6 {
            return None;
        }
        let pitch = (p[2] / r).clamp(-1.0, 1.0).asin();
        let yaw = -p[1].atan2(p[0]);
        let (up, down) = (self.fov_up.to_radians(), self.fov_down.to_radians());
        let fov = up - down;
        let u = 0.5 * (yaw / std::f64::consts::PI + 1.0) * self.columns as f64;
        let v = (1.0 - (pitch - down) / fov) * self.rows as f64;
        let col = (u.floor().max(0.0) as u32).min(self.columns - 1);
        let row = (v.floor().max(0.0) as u32).min(self.rows - 1);
        Some((col, row, r))
    }
}

/// A square seen from above: +x to the right, +y up, the highest point of a pixel on top.
#[derive(Debug, Clone, PartialEq)]
pub struct BevView {
    /// Centre in the file's frame (origin + xyz), metres.
    pub center: [f64; 2],
    /// Half the side of the square, metres.
    pub half_extent: f64,
    /// Pixels along a side.
    pub pixels: u32,
    /// Picture pixels a side of each projection pixel (a coarse grid of a sparse tile drawn large).
    pub scale: u32,
}

/// The xy bounds of a cloud's finite points in the file's frame; `None` where it has none.
fn xy_bounds(cloud: &PointCloud) -> Option<([f64; 2], [f64; 2])> {
    let (mut min, mut max) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for i in (0..cloud.len()).filter(|&i| cloud.is_finite(i)) {
        let p = cloud.position(i);
        for a in 0..2 {
            min[a] = min[a].min(p[a]);
            max[a] = max[a].max(p[a]);
        }
    }
    (min[0] <= max[0]).then_some((min, max))
}

/// Whether xy bounds hold the frame's origin, where a scan's sensor stands.
fn holds_origin((min, max): &([f64; 2], [f64; 2])) -> bool {
    (0..2).all(|a| min[a] <= 0.0 && max[a] >= 0.0)
}

/// Whether the sensor (the frame's origin) lies within a cloud's xy bounds: a scan seen from its
/// sensor, not an airborne tile or a map in world coordinates.
pub fn holds_sensor(cloud: &PointCloud) -> bool {
    xy_bounds(cloud).is_some_and(|b| holds_origin(&b))
}

impl BevView {
    /// Default half side around a sensor, metres.
    pub const SENSOR_HALF_EXTENT: f64 = 40.0;

    /// A view of `cloud`: around the sensor (the frame's origin) where the cloud's bounds hold it,
    /// `half_extent` (default 40 m) to each side, else around the centre of its bounds, the whole
    /// cloud in view unless `half_extent` says otherwise. `pixels` a side where given; else 800
    /// around a sensor, and for a tile as many as put about one point in each pixel of the cloud's
    /// area (an airborne tile of 10 points a square metre at 0.3 m a pixel), 64 to 2048, each drawn
    /// as a block large enough for a panel of [`Self::TILE_PANEL`] picture pixels.
    pub fn around(cloud: &PointCloud, half_extent: Option<f64>, pixels: Option<u32>) -> BevView {
        let Some((min, max)) = xy_bounds(cloud).filter(|b| !holds_origin(b)) else {
            let half_extent = half_extent.unwrap_or(Self::SENSOR_HALF_EXTENT);
            return BevView { center: [0.0; 2], half_extent, pixels: pixels.unwrap_or(Self::SENSOR_PIXELS), scale: 1 };
        };
        let center = [(min[0] + max[0]) / 2.0, (min[1] + max[1]) / 2.0];
        let half = half_extent.unwrap_or(((max[0] - min[0]).max(max[1] - min[1]) / 2.0 * 1.02).max(1.0));
        let Some(pixels) = pixels else {
            let area = ((max[0] - min[0]) * (max[1] - min[1])).max(1.0);
            let spacing = (area / cloud.len().max(1) as f64).sqrt();
            let pixels = (2.0 * half / spacing).round().clamp(64.0, 2048.0) as u32;
            // Drawn at least TILE_PANEL picture pixels a side.
            return BevView { center, half_extent: half, pixels, scale: Self::TILE_PANEL.div_ceil(pixels) };
        };
        BevView { center, half_extent: half, pixels, scale: 1 }
    }

    /// Default pixels a side around a sensor.
    pub const SENSOR_PIXELS: u32 = 800;
    /// The least picture pixels a side of a tile's panel where the grid follows the point density.
    pub const TILE_PANEL: u32 = 512;

    /// Metres a pixel.
    pub fn resolution(&self) -> f64 {
        2.0 * self.half_extent / self.pixels as f64
    }

    /// The (column, row) of a point and its depth (minus its height: the highest wins), or `None`
    /// outside the square.
    pub fn pixel(&self, p: [f64; 3]) -> Option<(u32, u32, f64)> {
        if !p.iter().all(|c| c.is_finite()) {
            return None;
        }
        let res = self.resolution();
        let u = (p[0] - self.center[0] + self.half_extent) / res;
        let v = (self.center[1] + self.half_extent - p[1]) / res;
        let n = self.pixels as f64;
        ((0.0..n).contains(&u) && (0.0..n).contains(&v)).then(|| (u as u32, v as u32, -p[2]))
    }
}

/// Which projection a render uses.
#[derive(Debug, Clone, PartialEq)]
pub enum View {
    Range(RangeView),
    Bev(BevView),
}

/// The point that wins each pixel of a projection, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct PixelMap {
    pub width: u32,
    pub height: u32,
    /// Point index of each pixel, or [`NO_POINT`].
    pub point: Vec<u32>,
}

impl PixelMap {
    /// The point in pixel (x, y).
    pub fn at(&self, x: u32, y: u32) -> Option<usize> {
        let p = *self.point.get(y as usize * self.width as usize + x as usize)?;
        (p != NO_POINT).then_some(p as usize)
    }

    /// Pixels that hold a point.
    pub fn filled(&self) -> usize {
        self.point.iter().filter(|&&p| p != NO_POINT).count()
    }
}

impl View {
    /// Pixels of the projection itself (before upscaling), width x height.
    pub fn grid(&self) -> (u32, u32) {
        match self {
            View::Range(r) => (r.columns, r.rows),
            View::Bev(b) => (b.pixels, b.pixels),
        }
    }

    /// Picture pixels of one projection pixel, across x down.
    pub fn scale(&self) -> (u32, u32) {
        match self {
            View::Range(r) => (r.column_scale.max(1), r.row_scale.max(1)),
            View::Bev(b) => (b.scale.max(1), b.scale.max(1)),
        }
    }

    /// Picture pixels of a panel, width x height.
    pub fn panel_size(&self) -> (u32, u32) {
        let ((w, h), (sx, sy)) = (self.grid(), self.scale());
        (w * sx, h * sy)
    }

    /// The projection pixel of a position in the file's frame, and its depth (smaller wins).
    pub fn pixel(&self, p: [f64; 3]) -> Option<(u32, u32, f64)> {
        match self {
            View::Range(r) => r.pixel(p),
            View::Bev(b) => b.pixel(p),
        }
    }

    /// Projects every point; in each pixel the nearest (range view) or highest (bird's-eye) wins,
    /// on a tie the first.
    pub fn project(&self, cloud: &PointCloud) -> PixelMap {
        let (w, h) = self.grid();
        let mut point = vec![NO_POINT; w as usize * h as usize];
        let mut depth = vec![f64::INFINITY; point.len()];
        for i in 0..cloud.len() {
            if let Some((x, y, d)) = self.pixel(cloud.position(i)) {
                let at = y as usize * w as usize + x as usize;
                if d < depth[at] {
                    depth[at] = d;
                    point[at] = i as u32;
                }
            }
        }
        PixelMap { width: w, height: h, point }
    }

    /// A one-line description for a picture's title.
    pub fn describe(&self) -> String {
        match self {
            View::Range(r) => {
                format!("range view {} x {}, {:+} to {:+} degrees", r.rows, r.columns, r.fov_up, r.fov_down)
            }
            View::Bev(b) => format!(
                "bird's-eye view, {:.0} x {:.0} m at {:.2} m a pixel",
                2.0 * b.half_extent,
                2.0 * b.half_extent,
                b.resolution()
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_view_puts_forward_in_the_middle_and_the_horizon_near_the_top() {
        let r = RangeView::default();
        // Straight ahead at the horizon: column 1024, row 64 * 3 / 28 = 6.86 -> 6.
        assert_eq!(r.pixel([10.0, 0.0, 0.0]), Some((1024, 6, 10.0)));
        // To the left (+y) is left of the middle: yaw -90 degrees -> column 512.
        assert_eq!(r.pixel([0.0, 5.0, 0.0]).map(|p| p.0), Some(512));
        // Behind: the edges; far above the field of view: row 0; far below: row 63.
        assert_eq!(r.pixel([-5.0, -1e-9, 0.0]).map(|p| p.0), Some(2047));
        assert_eq!(r.pixel([1.0, 0.0, 10.0]).map(|p| p.1), Some(0));
        assert_eq!(r.pixel([1.0, 0.0, -10.0]).map(|p| p.1), Some(63));
        assert_eq!(r.pixel([0.0, 0.0, 0.0]), None);
        assert_eq!(r.pixel([f64::NAN, 0.0, 0.0]), None);
    }

    #[test]
    fn nearest_point_wins_a_pixel() {
        let cloud = PointCloud {
            xyz: vec![[20.0, 0.0, 0.0], [10.0, 0.0, 0.0], [30.0, 0.0, 0.0]],
            intensity: vec![0.0; 3],
            ..Default::default()
        };
        let view = View::Range(RangeView::default());
        let map = view.project(&cloud);
        assert_eq!(map.at(1024, 6), Some(1));
        assert_eq!(map.filled(), 1);
        // From above the highest point wins.
        let cloud = PointCloud {
            xyz: vec![[1.0, 1.0, 0.0], [1.0, 1.0, 2.0], [1.0, 1.0, 1.0]],
            intensity: vec![0.0; 3],
            ..Default::default()
        };
        let bev = BevView { center: [0.0; 2], half_extent: 10.0, pixels: 100, scale: 1 };
        assert_eq!(bev.pixel([1.0, 1.0, 0.0]).map(|p| (p.0, p.1)), Some((55, 45)));
        assert_eq!(View::Bev(bev).project(&cloud).at(55, 45), Some(1));
    }

    #[test]
    fn bev_centres_on_the_sensor_or_on_a_tile() {
        let scan = PointCloud {
            xyz: vec![[-5.0, -5.0, 0.0], [50.0, 3.0, 0.0]],
            intensity: vec![0.0; 2],
            ..Default::default()
        };
        assert_eq!(BevView::around(&scan, None, Some(800)).center, [0.0, 0.0]);
        assert_eq!(BevView::around(&scan, None, Some(800)).half_extent, 40.0);
        let tile = PointCloud {
            origin: [1000.0, 2000.0, 0.0],
            xyz: vec![[0.0, 0.0, 0.0], [40.0, 20.0, 5.0]],
            intensity: vec![0.0; 2],
            ..Default::default()
        };
        let v = BevView::around(&tile, None, Some(800));
        assert_eq!(v.center, [1020.0, 2010.0]);
        assert!(v.pixel(tile.position(0)).is_some() && v.pixel(tile.position(1)).is_some());
    }
}
