//! The street: a gently bending main street with cross streets, its cross-section (lanes, parking
//! strips, curbs, verges, sidewalks) and what the ground is at every point.
//!
//! The ground is not made of shapes: a ray meets the plane of the raised ground (the curb top) or
//! the road plane, and [`Street::ground_at`] says what is there. Positions along the main street
//! are *stations*: the x coordinate of the foot point on the centreline (the street runs along +x).

use crate::primitives::{Ray, Vec3, normalize};

/// Height of curbs, sidewalks and everything beyond them above the road.
pub const CURB_HEIGHT: f32 = 0.12;
/// Width of painted lines (centre dashes, parking-strip edge, zebra stripes are wider).
const LINE_WIDTH: f32 = 0.12;
/// Centre line: a dash this long every `DASH_PERIOD` metres.
const DASH_LENGTH: f32 = 3.0;
const DASH_PERIOD: f32 = 9.0;

/// SemanticKITTI raw semantic ids used by the simulator.
pub mod raw {
    pub const CAR: u16 = 10;
    pub const BICYCLE: u16 = 11;
    pub const TRUCK: u16 = 18;
    pub const PERSON: u16 = 30;
    pub const ROAD: u16 = 40;
    pub const PARKING: u16 = 44;
    pub const SIDEWALK: u16 = 48;
    pub const OTHER_GROUND: u16 = 49;
    pub const BUILDING: u16 = 50;
    pub const FENCE: u16 = 51;
    pub const OTHER_STRUCTURE: u16 = 52;
    pub const LANE_MARKING: u16 = 60;
    pub const VEGETATION: u16 = 70;
    pub const TRUNK: u16 = 71;
    pub const TERRAIN: u16 = 72;
    pub const POLE: u16 = 80;
    pub const TRAFFIC_SIGN: u16 = 81;
    pub const OTHER_OBJECT: u16 = 99;
    pub const MOVING_CAR: u16 = 252;
    pub const MOVING_BICYCLIST: u16 = 253;
    pub const MOVING_PERSON: u16 = 254;
}

/// Near-infrared reflectivity of each ground material, in [0, 1].
pub fn ground_reflectivity(semantic: u16) -> f32 {
    match semantic {
        raw::ROAD => 0.33,
        raw::PARKING => 0.38,
        raw::SIDEWALK => 0.46,
        raw::OTHER_GROUND => 0.45,
        raw::LANE_MARKING => 0.72,
        raw::TERRAIN => 0.52,
        _ => 0.4,
    }
}

/// The main street's centreline y = A sin(k x + phase): bends both ways, never doubles back.
#[derive(Debug, Clone, Copy)]
pub struct Centreline {
    amplitude: f32,
    wavenumber: f32,
    phase: f32,
}

impl Centreline {
    pub fn new(amplitude: f32, wavelength: f32, phase: f32) -> Self {
        Centreline { amplitude, wavenumber: std::f32::consts::TAU / wavelength, phase }
    }

    #[inline]
    fn lateral(&self, x: f32) -> f32 {
        self.amplitude * (self.wavenumber * x + self.phase).sin()
    }

    #[inline]
    fn slope(&self, x: f32) -> f32 {
        self.amplitude * self.wavenumber * (self.wavenumber * x + self.phase).cos()
    }

    /// Unit tangent (towards +x) at a station.
    #[inline]
    pub fn tangent(&self, station: f32) -> [f32; 2] {
        let s = self.slope(station);
        let inv = 1.0 / (1.0 + s * s).sqrt();
        [inv, s * inv]
    }

    /// Heading of the street at a station (radians from +x, counter-clockwise).
    pub fn heading(&self, station: f32) -> f32 {
        self.slope(station).atan()
    }

    /// The scene point `offset` metres left of the centreline at `station`.
    #[inline]
    pub fn point(&self, station: f32, offset: f32) -> [f32; 2] {
        let t = self.tangent(station);
        [station - offset * t[1], self.lateral(station) + offset * t[0]]
    }

    /// Station and signed offset (positive to the left) of a scene point.
    #[inline]
    pub fn to_street(&self, p: [f32; 2]) -> (f32, f32) {
        // Two projection steps from x bring the station to the foot point: the curvature is small.
        let mut x = p[0];
        for _ in 0..2 {
            let t = self.tangent(x);
            let along = (p[0] - x) * t[0] + (p[1] - self.lateral(x)) * t[1];
            x += along * t[0];
        }
        let t = self.tangent(x);
        (x, -(p[0] - x) * t[1] + (p[1] - self.lateral(x)) * t[0])
    }

    /// Arc length of the centreline from station `a` to station `b` (Simpson's rule).
    fn arc_between(&self, a: f64, b: f64) -> f64 {
        let speed = |x: f64| {
            let s = self.slope(x as f32) as f64;
            (1.0 + s * s).sqrt()
        };
        (b - a) / 6.0 * (speed(a) + 4.0 * speed(0.5 * (a + b)) + speed(b))
    }
}

/// Arc length along the centreline at stations `start + i * step`, to move things at a speed.
#[derive(Debug, Clone)]
pub struct ArcTable {
    start: f64,
    step: f64,
    arc: Vec<f64>,
}

impl ArcTable {
    const STEP: f64 = 0.5;

    pub fn new(centreline: &Centreline, start: f64, end: f64) -> Self {
        let n = ((end - start) / Self::STEP).ceil().max(1.0) as usize + 1;
        let mut arc = Vec::with_capacity(n);
        let mut total = 0.0;
        arc.push(0.0);
        for i in 1..n {
            let a = start + (i - 1) as f64 * Self::STEP;
            total += centreline.arc_between(a, a + Self::STEP);
            arc.push(total);
        }
        ArcTable { start, step: Self::STEP, arc }
    }

    /// Arc length from the table's start to a station (extrapolated linearly outside).
    pub fn arc_at(&self, station: f64) -> f64 {
        let f = (station - self.start) / self.step;
        let i = (f.floor().max(0.0) as usize).min(self.arc.len() - 2);
        let frac = f - i as f64;
        self.arc[i] + frac * (self.arc[i + 1] - self.arc[i])
    }

    /// The station at an arc length (the inverse of [`ArcTable::arc_at`]).
    pub fn station_at(&self, arc: f64) -> f64 {
        let i = self.arc.partition_point(|&a| a <= arc).clamp(1, self.arc.len() - 1) - 1;
        let seg = self.arc[i + 1] - self.arc[i];
        let frac = if seg > 0.0 { (arc - self.arc[i]) / seg } else { 0.0 };
        self.start + (i as f64 + frac) * self.step
    }
}

/// A stretch of stations `[start, end)` along one side of the main street.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Span {
    pub start: f32,
    pub end: f32,
}

impl Span {
    pub fn contains(&self, station: f32) -> bool {
        station >= self.start && station < self.end
    }
    pub fn len(&self) -> f32 {
        self.end - self.start
    }
    pub fn is_empty(&self) -> bool {
        self.end <= self.start
    }
}

/// A stretch whose ground beyond the sidewalk has one material (a garden, a paved yard, a car park).
#[derive(Debug, Clone, Copy)]
pub struct Yard {
    pub span: Span,
    pub semantic: u16,
}

/// A straight cross street meeting the main street at right angles.
#[derive(Debug, Clone, Copy)]
pub struct Crossing {
    pub station: f32,
    pub centre: [f32; 2],
    /// Direction of the cross street (the main street's left normal at the crossing).
    pub along: [f32; 2],
    /// The main street's tangent at the crossing.
    pub across: [f32; 2],
    pub lane_width: f32,
    pub sidewalk: f32,
    /// How far the cross street runs on each side of the main street.
    pub reach: f32,
}

impl Crossing {
    pub fn new(centreline: &Centreline, station: f32, lane_width: f32, sidewalk: f32, reach: f32) -> Self {
        let t = centreline.tangent(station);
        Crossing {
            station,
            centre: centreline.point(station, 0.0),
            along: [-t[1], t[0]],
            across: t,
            lane_width,
            sidewalk,
            reach,
        }
    }

    /// Distance from the cross street's centreline to its curb.
    pub fn curb(&self) -> f32 {
        self.lane_width
    }

    /// Half the width of the cross street with its sidewalks.
    pub fn half_width(&self) -> f32 {
        self.curb() + self.sidewalk
    }

    /// (distance along the cross street, signed distance across it) of a scene point.
    #[inline]
    pub fn coords(&self, p: [f32; 2]) -> (f32, f32) {
        let d = [p[0] - self.centre[0], p[1] - self.centre[1]];
        (d[0] * self.along[0] + d[1] * self.along[1], d[0] * self.across[0] + d[1] * self.across[1])
    }

    /// The scene point at (along, across) in cross-street coordinates.
    pub fn point(&self, along: f32, across: f32) -> [f32; 2] {
        [
            self.centre[0] + along * self.along[0] + across * self.across[0],
            self.centre[1] + along * self.along[1] + across * self.across[1],
        ]
    }

    /// The heading of the cross street (direction `along`).
    pub fn heading(&self) -> f32 {
        self.along[1].atan2(self.along[0])
    }
}

/// The surface at a ground point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundPatch {
    /// On the raised level (curb height) rather than on the road plane.
    pub raised: bool,
    pub semantic: u16,
}

/// The main street, its cross streets, and the ground materials beside them.
#[derive(Debug, Clone)]
pub struct Street {
    pub centreline: Centreline,
    pub lane_width: f32,
    pub parking_width: f32,
    /// Grass strip between curb and sidewalk, by side (0: right of the direction of travel, 1: left).
    pub verge: [f32; 2],
    pub sidewalk: [f32; 2],
    /// Sorted by station.
    pub crossings: Vec<Crossing>,
    /// Stretches of the parking strip marked for parking (elsewhere it is road), by side, sorted.
    pub parking: [Vec<Span>; 2],
    /// Ground materials beyond the sidewalk, by side, sorted; terrain where none is given.
    pub yards: [Vec<Yard>; 2],
    pub arc: ArcTable,
}

/// Side index of a signed offset: 0 right (negative offsets), 1 left.
#[inline]
pub fn side_of(offset: f32) -> usize {
    (offset > 0.0) as usize
}

/// The sign of offsets on a side.
#[inline]
pub fn side_sign(side: usize) -> f32 {
    if side == 0 { -1.0 } else { 1.0 }
}

fn span_at<T>(items: &[T], station: f32, span: impl Fn(&T) -> Span) -> Option<&T> {
    let i = items.partition_point(|it| span(it).start <= station);
    let item = items.get(i.checked_sub(1)?)?;
    span(item).contains(station).then_some(item)
}

impl Street {
    /// Distance from the centreline to the curb (lane plus parking strip).
    pub fn curb(&self) -> f32 {
        self.lane_width + self.parking_width
    }

    /// Distance from the centreline to the outer edge of the sidewalk on a side.
    pub fn sidewalk_outer(&self, side: usize) -> f32 {
        self.curb() + self.verge[side] + self.sidewalk[side]
    }

    pub fn has_parking(&self, side: usize, station: f32) -> bool {
        span_at(&self.parking[side], station, |s| *s).is_some()
    }

    /// The crossing whose area a station may lie in.
    #[inline]
    pub fn crossing_near(&self, station: f32) -> Option<&Crossing> {
        let i = self.crossings.partition_point(|c| c.station < station);
        let mut best: Option<&Crossing> = None;
        for c in self.crossings[i.saturating_sub(1)..(i + 1).min(self.crossings.len())].iter() {
            if best.is_none_or(|b| (c.station - station).abs() < (b.station - station).abs()) {
                best = Some(c);
            }
        }
        best
    }

    /// True where the station lies in the area a crossing keeps free of buildings and parking.
    pub fn in_crossing_zone(&self, station: f32, margin: f32) -> bool {
        self.crossing_near(station).is_some_and(|c| (c.station - station).abs() < c.half_width() + margin)
    }

    /// What the ground is at a scene point.
    pub fn ground_at(&self, p: [f32; 2]) -> GroundPatch {
        let (station, offset) = self.centreline.to_street(p);
        let side = side_of(offset);
        let dist = offset.abs();
        let crossing = self.crossing_near(station).map(|c| (c, c.coords(p)));
        let flat = |semantic| GroundPatch { raised: false, semantic };
        let raised = |semantic| GroundPatch { raised: true, semantic };
        if dist < self.curb() {
            if let Some((c, (_, across))) = crossing {
                // Zebra stripes run along the traffic, in line with the cross street's sidewalks.
                let from_curb = across.abs() - c.curb();
                if (0.4..3.4).contains(&from_curb) && dist.rem_euclid(1.0) < 0.5 {
                    return flat(raw::LANE_MARKING);
                }
            }
            if dist < self.lane_width {
                let dash = (station + DASH_PERIOD * 1000.0).rem_euclid(DASH_PERIOD) < DASH_LENGTH;
                let near_crossing = crossing.is_some_and(|(c, (_, across))| across.abs() < c.half_width() + 4.0);
                if dist < 0.5 * LINE_WIDTH && dash && !near_crossing {
                    return flat(raw::LANE_MARKING);
                }
                return flat(raw::ROAD);
            }
            if self.has_parking(side, station) {
                if dist < self.lane_width + LINE_WIDTH {
                    return flat(raw::LANE_MARKING);
                }
                return flat(raw::PARKING);
            }
            return flat(raw::ROAD);
        }
        if let Some((c, (along, across))) = crossing
            && along.abs() <= c.reach
        {
            let a = across.abs();
            if a < c.curb() {
                let dash = (along + DASH_PERIOD * 1000.0).rem_euclid(DASH_PERIOD) < DASH_LENGTH;
                if a < 0.5 * LINE_WIDTH && dash {
                    return flat(raw::LANE_MARKING);
                }
                return flat(raw::ROAD);
            }
            if a < c.half_width() {
                return raised(raw::SIDEWALK);
            }
        }
        let verge_end = self.curb() + self.verge[side];
        if dist < verge_end {
            return raised(raw::TERRAIN);
        }
        if dist < verge_end + self.sidewalk[side] {
            return raised(raw::SIDEWALK);
        }
        let yard = span_at(&self.yards[side], station, |y| y.span).map(|y| y.semantic);
        raised(yard.unwrap_or(raw::TERRAIN))
    }

    /// The height of the ground at a scene point.
    pub fn ground_height(&self, p: [f32; 2]) -> f32 {
        if self.ground_at(p).raised { CURB_HEIGHT } else { 0.0 }
    }

    /// Where a ray from above the raised level first meets the ground before `t_max`: the raised
    /// level, the road plane, or the face of a curb between them.
    pub fn intersect_ground(&self, ray: &Ray, t_max: f32) -> Option<(f32, Vec3, GroundPatch)> {
        if ray.dir[2] >= 0.0 || ray.origin[2] <= CURB_HEIGHT {
            return None;
        }
        let t_top = (CURB_HEIGHT - ray.origin[2]) / ray.dir[2];
        if t_top >= t_max {
            return None;
        }
        let xy = |t: f32| {
            let q = ray.at(t);
            [q[0], q[1]]
        };
        let up = [0.0, 0.0, 1.0];
        let top = self.ground_at(xy(t_top));
        if top.raised {
            return Some((t_top, up, top));
        }
        let t_low = -ray.origin[2] / ray.dir[2];
        let low = self.ground_at(xy(t_low));
        if !low.raised {
            return (t_low < t_max).then_some((t_low, up, low));
        }
        // The ray went down over the road and under the raised level's edge: it hit a curb face.
        let (mut a, mut b) = (t_top, t_low);
        for _ in 0..10 {
            let m = 0.5 * (a + b);
            if self.ground_at(xy(m)).raised {
                b = m;
            } else {
                a = m;
            }
        }
        let t = 0.5 * (a + b);
        let facing = normalize([-ray.dir[0], -ray.dir[1], 0.0]);
        (t < t_max).then_some((t, facing, GroundPatch { raised: true, semantic: raw::SIDEWALK }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn straight_street() -> Street {
        let centreline = Centreline::new(0.0, 400.0, 0.0);
        Street {
            centreline,
            lane_width: 3.5,
            parking_width: 2.3,
            verge: [0.0, 1.5],
            sidewalk: [3.0, 3.0],
            crossings: vec![Crossing::new(&centreline, 50.0, 3.2, 2.5, 60.0)],
            parking: [vec![Span { start: -100.0, end: 20.0 }], vec![]],
            yards: [vec![Yard { span: Span { start: 0.0, end: 10.0 }, semantic: raw::OTHER_GROUND }], vec![]],
            arc: ArcTable::new(&centreline, -100.0, 200.0),
        }
    }

    #[test]
    fn street_coordinates_round_trip_on_a_bend() {
        let c = Centreline::new(12.0, 300.0, 0.4);
        for &(s, o) in &[(0.0, 0.0), (17.0, -9.5), (140.0, 14.0), (-60.0, 25.0)] {
            let p = c.point(s, o);
            let (s2, o2) = c.to_street(p);
            // Two projection steps leave a few centimetres along the street at 25 m from it.
            assert!((s - s2).abs() < 0.05 && (o - o2).abs() < 0.01, "{s} {o} -> {s2} {o2}");
        }
        let table = ArcTable::new(&c, -100.0, 300.0);
        let arc = table.arc_at(120.0);
        assert!(arc > 220.0 && arc < 240.0, "{arc}");
        assert!((table.station_at(arc) - 120.0).abs() < 1e-6);
    }

    #[test]
    fn cross_section_materials() {
        let st = straight_street();
        let at = |x: f32, y: f32| st.ground_at([x, y]);
        assert_eq!(at(1.0, 0.0).semantic, raw::LANE_MARKING); // centre dash
        assert_eq!(at(4.0, 0.0).semantic, raw::ROAD); // gap between dashes
        assert_eq!(at(4.0, -2.0), GroundPatch { raised: false, semantic: raw::ROAD });
        assert_eq!(at(4.0, -3.55).semantic, raw::LANE_MARKING); // parking strip edge line
        assert_eq!(at(4.0, -5.0).semantic, raw::PARKING);
        assert_eq!(at(30.0, -5.0).semantic, raw::ROAD); // no parking marked there
        assert_eq!(at(4.0, 6.5), GroundPatch { raised: true, semantic: raw::TERRAIN }); // verge
        assert_eq!(at(4.0, 8.0).semantic, raw::SIDEWALK);
        assert_eq!(at(4.0, -8.0).semantic, raw::SIDEWALK);
        assert_eq!(at(4.0, -12.0).semantic, raw::OTHER_GROUND); // paved yard
        assert_eq!(at(14.0, -12.0).semantic, raw::TERRAIN);
        assert_eq!(at(50.0, 30.0), GroundPatch { raised: false, semantic: raw::ROAD }); // cross street
        assert_eq!(at(54.0, 30.0).semantic, raw::SIDEWALK);
        assert_eq!(at(55.0, 0.25).semantic, raw::LANE_MARKING); // zebra stripe
        assert_eq!(at(55.0, 0.75).semantic, raw::ROAD);
    }

    #[test]
    fn ground_rays_meet_road_sidewalk_and_curb() {
        let st = straight_street();
        let o = [0.0, -1.75, 1.73];
        let down = |x: f32, y: f32| Ray::new(o, normalize([x - o[0], y - o[1], -o[2]]));
        let (t, n, g) = st.intersect_ground(&down(10.0, -1.75), 80.0).unwrap();
        assert!(!g.raised && n == [0.0, 0.0, 1.0] && (t - (100.0f32 + 1.73 * 1.73).sqrt()).abs() < 1e-3);
        let (_, _, g) = st.intersect_ground(&down(3.0, -9.0), 80.0).unwrap();
        assert_eq!(g, GroundPatch { raised: true, semantic: raw::SIDEWALK });
        // Aimed at the road just beyond the curb line from the road side: the curb face is hit.
        let (t, n, g) = st.intersect_ground(&down(0.0, -5.85), 80.0).unwrap();
        let p = Ray::new(o, normalize([0.0, -4.1, -1.73])).at(t);
        assert!(g.semantic == raw::SIDEWALK && n[1] > 0.9 && (p[1] + 5.8).abs() < 0.01, "{p:?}");
        assert!(st.intersect_ground(&Ray::new(o, [1.0, 0.0, 0.0]), 80.0).is_none());
    }
}
