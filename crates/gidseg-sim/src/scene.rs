//! The procedural street scene: from a seed, the street and everything along it over the stretch
//! the sensor will see; at any time, a snapshot with the moving objects in place that rays are cast
//! into.
//!
//! Every part draws from its own random stream named by its index (lot 12 on the left, parking
//! stretch 3 on the right, ...), so a longer route keeps the scene of a shorter one.

use crate::bvh::Bvh;
use crate::objects::{self, Dims, Frame, Primitive, Surface};
use crate::primitives::{Aabb, Ray, Vec3};
use crate::random::SceneRng;
use crate::street::{
    ArcTable, CURB_HEIGHT, Centreline, Crossing, Span, Street, Yard, ground_reflectivity, raw, side_sign,
};
use crate::trajectory::{EGO_SPEED_MAX, EGO_SPEED_MIN};
use std::f32::consts::{FRAC_PI_2, PI, TAU};

/// The scene starts this far behind the start of the route (station 0), beyond the sensor's reach.
pub const SCENE_START: f32 = -150.0;

/// Names of the random streams (the first word of every stream name).
#[repr(u64)]
enum Stream {
    Street = 1,
    Crossing,
    Block,
    Lot,
    Parking,
    ParkedCars,
    StreetTrees,
    Lights,
    Signs,
    Furniture,
    People,
    Traffic,
    Cyclists,
    CrossStreet,
}

/// The main street's plan from the seed: its bend and cross-section (no crossings or lots yet).
pub fn plan_street(seed: u64) -> Street {
    let mut rng = SceneRng::new(seed, &[Stream::Street as u64]);
    let centreline = Centreline::new(rng.range(4.0, 14.0), rng.range(280.0, 520.0), rng.range(0.0, TAU));
    let lane_width = rng.range(3.2, 3.6);
    let parking_width = rng.range(2.1, 2.5);
    let mut verge = [0.0; 2];
    let mut sidewalk = [0.0; 2];
    for side in 0..2 {
        verge[side] = if rng.chance(0.4) { rng.range(1.0, 2.0) } else { 0.0 };
        sidewalk[side] = rng.range(2.4, 4.2);
    }
    Street {
        centreline,
        lane_width,
        parking_width,
        verge,
        sidewalk,
        crossings: Vec::new(),
        parking: [Vec::new(), Vec::new()],
        yards: [Vec::new(), Vec::new()],
        arc: ArcTable::new(&centreline, SCENE_START as f64, 0.0),
    }
}

/// What moves, and how it is built.
#[derive(Debug, Clone, Copy)]
enum MoverKind {
    Car { dims: Dims, paint: f32 },
    Walker { height: f32, stride: f32, phase: f32 },
    Cyclist { phase: f32 },
}

/// An object moving along the main street at a constant speed and offset.
#[derive(Debug, Clone, Copy)]
struct Mover {
    kind: MoverKind,
    semantic: u16,
    instance: u16,
    /// Arc length along the centreline at time 0.
    arc0: f64,
    /// Metres a second along the centreline; negative towards -x.
    speed: f32,
    offset: f32,
}

/// The static scene and the moving objects' plans.
#[derive(Debug, Clone)]
pub struct Scene {
    pub street: Street,
    statics: Vec<Primitive>,
    static_bvh: Bvh,
    movers: Vec<Mover>,
    /// Stations the scene is built over.
    pub extent: Span,
}

/// Where a ray meets the scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    pub t: f32,
    pub normal: Vec3,
    pub surface: Surface,
    /// Length of the ray's path through the shape (foliage returns from inside).
    pub depth: f32,
}

/// The scene at one instant: the static part and the moving objects where they are then.
pub struct Snapshot<'a> {
    scene: &'a Scene,
    dynamic: Vec<Primitive>,
    dynamic_bvh: Bvh,
}

/// A labelled thing waiting for its instance id: its station orders the ids along the street.
struct Thing {
    station: f32,
    key: u64,
    target: ThingTarget,
}

enum ThingTarget {
    Statics(std::ops::Range<usize>),
    Mover(usize),
}

struct Builder {
    seed: u64,
    street: Street,
    extent: Span,
    prims: Vec<Primitive>,
    movers: Vec<Mover>,
    things: Vec<Thing>,
    /// Street-tree stations by side, so poles keep clear of trunks.
    tree_stations: [Vec<f32>; 2],
}

impl Scene {
    /// Builds the scene over stations `SCENE_START..end` along the street planned from the seed.
    pub fn generate(seed: u64, mut street: Street, end: f32) -> Scene {
        let extent = Span { start: SCENE_START, end: end.max(SCENE_START + 1.0) };
        street.arc = ArcTable::new(&street.centreline, extent.start as f64 - 50.0, extent.end as f64 + 100.0);
        street.crossings = plan_crossings(seed, &street.centreline, extent);
        let mut b = Builder {
            seed,
            street,
            extent,
            prims: Vec::new(),
            movers: Vec::new(),
            things: Vec::new(),
            tree_stations: [Vec::new(), Vec::new()],
        };
        for side in 0..2 {
            b.parking_spans(side);
            b.lots(side);
            b.street_trees(side);
            b.lights_and_signs(side);
            b.furniture(side);
            b.parked_vehicles(side);
            b.people(side);
        }
        b.cross_streets();
        b.traffic();
        b.cyclists();
        b.assign_instances();
        let bounds: Vec<Aabb> = b.prims.iter().map(|p| p.shape.bounds()).collect();
        Scene { static_bvh: Bvh::build(&bounds), statics: b.prims, movers: b.movers, street: b.street, extent }
    }

    /// Number of static shapes.
    pub fn static_shapes(&self) -> usize {
        self.statics.len()
    }

    /// The scene at time `t` seconds.
    pub fn at_time(&self, t: f64) -> Snapshot<'_> {
        let mut dynamic = Vec::new();
        for m in &self.movers {
            let arc = m.arc0 + m.speed as f64 * t;
            let station = self.street.arc.station_at(arc) as f32;
            if !self.extent.contains(station) {
                continue;
            }
            let p = self.street.centreline.point(station, m.offset);
            let heading = self.street.centreline.heading(station) + if m.speed < 0.0 { PI } else { 0.0 };
            let travelled = (m.speed.abs() as f64 * t) as f32;
            let first = dynamic.len();
            match m.kind {
                MoverKind::Car { dims, paint } => {
                    objects::car(&mut dynamic, &Frame::new([p[0], p[1], 0.0], heading), dims, paint, m.semantic)
                }
                MoverKind::Walker { height, stride, phase } => {
                    let z = self.street.ground_height(p);
                    let gait = phase + PI * travelled / stride;
                    objects::person(&mut dynamic, &Frame::new([p[0], p[1], z], heading), height, Some(gait), m.semantic)
                }
                MoverKind::Cyclist { phase } => {
                    let pedal = phase + travelled / 0.7;
                    objects::cyclist(&mut dynamic, &Frame::new([p[0], p[1], 0.0], heading), pedal, m.semantic)
                }
            }
            for prim in &mut dynamic[first..] {
                prim.surface.instance = m.instance;
            }
        }
        let bounds: Vec<Aabb> = dynamic.iter().map(|p| p.shape.bounds()).collect();
        Snapshot { scene: self, dynamic_bvh: Bvh::build(&bounds), dynamic }
    }
}

impl Snapshot<'_> {
    /// The first surface the ray meets before `t_max`.
    pub fn cast(&self, ray: &Ray, t_max: f32) -> Option<Hit> {
        let mut best = self.scene.street.intersect_ground(ray, t_max).map(|(t, normal, g)| Hit {
            t,
            normal,
            surface: Surface::solid(g.semantic, ground_reflectivity(g.semantic)),
            depth: 0.0,
        });
        let mut t_best = best.map_or(t_max, |h| h.t);
        for (prims, bvh) in [(&self.scene.statics, &self.scene.static_bvh), (&self.dynamic, &self.dynamic_bvh)] {
            let mut nearest = None;
            let found = bvh.closest_hit(ray, t_best, |i, t_limit| {
                let h = prims[i as usize].shape.intersect(ray, t_limit)?;
                nearest = Some(h);
                Some(h.t)
            });
            if let (Some((i, t)), Some(h)) = (found, nearest) {
                t_best = t;
                best = Some(Hit { t, normal: h.normal, surface: prims[i as usize].surface, depth: h.t_exit - h.t });
            }
        }
        best
    }
}

/// Crossing stations: the first 25-45 m ahead of the route's start, then every 110-230 m both ways.
fn plan_crossings(seed: u64, centreline: &Centreline, extent: Span) -> Vec<Crossing> {
    let make = |index: i64, station: f32| {
        let mut rng = SceneRng::new(seed, &[Stream::Crossing as u64, index as u64, 1]);
        Crossing::new(centreline, station, rng.range(3.0, 3.4), rng.range(2.2, 3.5), 90.0)
    };
    let spacing = |index: i64| SceneRng::new(seed, &[Stream::Crossing as u64, index as u64, 0]).range(110.0, 230.0);
    let first = SceneRng::new(seed, &[Stream::Crossing as u64]).range(25.0, 45.0);
    let mut stations = vec![(0i64, first)];
    let mut s = first;
    let mut k = 0;
    while s > extent.start - 100.0 {
        k -= 1;
        s -= spacing(k);
        stations.push((k, s));
    }
    let (mut s, mut k) = (first, 0);
    while s < extent.end + 100.0 {
        k += 1;
        s += spacing(k);
        stations.push((k, s));
    }
    stations.sort_by(|a, b| a.1.total_cmp(&b.1));
    stations.into_iter().map(|(k, s)| make(k, s)).collect()
}

/// How a block (the stretch between two crossings, one side) is built up.
#[derive(Debug, Clone, Copy, PartialEq)]
enum BlockStyle {
    /// Closed rows of tall buildings at the sidewalk, paved.
    Urban,
    /// Detached houses with front gardens, hedges and fences.
    Residential,
}

impl Builder {
    fn rng(&self, name: &[u64]) -> SceneRng {
        SceneRng::new(self.seed, name)
    }

    /// The style and stations of the block a station lies in (from the crossing before it to the next).
    fn block(&self, side: usize, station: f32) -> (BlockStyle, Span) {
        let i = self.street.crossings.partition_point(|c| c.station <= station);
        let start = if i > 0 { self.street.crossings[i - 1].station } else { f32::NEG_INFINITY };
        let end = self.street.crossings.get(i).map_or(f32::INFINITY, |c| c.station);
        let mut rng = self.rng(&[Stream::Block as u64, side as u64, (start.round() as i64) as u64]);
        let style = if rng.chance(0.4) { BlockStyle::Urban } else { BlockStyle::Residential };
        (style, Span { start, end })
    }

    /// A frame at (station, offset) on the ground there, facing along the street (+ `turn`).
    fn frame_at(&self, station: f32, offset: f32, turn: f32) -> Frame {
        let p = self.street.centreline.point(station, offset);
        let z = self.street.ground_height(p);
        Frame::new([p[0], p[1], z], self.street.centreline.heading(station) + turn)
    }

    /// Records the shapes pushed since `first` as one labelled thing.
    fn thing(&mut self, first: usize, station: f32, key: u64) {
        self.things.push(Thing { station, key, target: ThingTarget::Statics(first..self.prims.len()) });
    }

    /// Consecutive stretches covering the scene, each with its own stream (`name` and the
    /// stretch's index) from which its length in `lengths` is drawn first.
    fn stretches(&self, name: &[u64], lengths: (f32, f32)) -> Vec<(u64, Span, SceneRng)> {
        let mut out = Vec::new();
        let mut station = self.extent.start;
        while station < self.extent.end {
            let index = out.len() as u64;
            let mut rng = self.rng(&[name, &[index]].concat());
            let len = rng.range(lengths.0, lengths.1);
            out.push((index, Span { start: station, end: station + len }, rng));
            station += len;
        }
        out
    }

    /// Slots of `period` metres covering the scene, each with its own stream (`name` and the slot
    /// number): (slot number, the slot's first station, its stream).
    fn slots(&self, name: &[u64], period: f32) -> Vec<(i64, f32, SceneRng)> {
        let first = (self.extent.start / period).floor() as i64;
        let last = (self.extent.end / period).ceil() as i64;
        (first..last).map(|slot| (slot, slot as f32 * period, self.rng(&[name, &[slot as u64]].concat()))).collect()
    }

    fn parking_spans(&mut self, side: usize) {
        for (_, span, mut rng) in self.stretches(&[Stream::Parking as u64, side as u64], (8.0, 30.0)) {
            // Less parking on the right: cars parked beside the sensor would fill a fifth of a scan.
            if !rng.chance(if side == 0 { 0.2 } else { 0.85 }) {
                continue;
            }
            for piece in self.clear_of_crossings(span, 6.0) {
                if piece.len() > 6.0 {
                    self.street.parking[side].push(piece);
                }
            }
        }
    }

    /// The parts of a span outside every crossing's area (widened by `margin`).
    fn clear_of_crossings(&self, span: Span, margin: f32) -> Vec<Span> {
        let mut pieces = vec![span];
        for c in &self.street.crossings {
            let zone = Span { start: c.station - c.half_width() - margin, end: c.station + c.half_width() + margin };
            pieces = pieces
                .into_iter()
                .flat_map(|p| {
                    if p.end <= zone.start || p.start >= zone.end {
                        vec![p]
                    } else {
                        [Span { start: p.start, end: zone.start }, Span { start: zone.end, end: p.end }]
                            .into_iter()
                            .filter(|q| !q.is_empty())
                            .collect()
                    }
                })
                .collect();
        }
        pieces
    }

    fn lots(&mut self, side: usize) {
        for (index, whole, mut rng) in self.stretches(&[Stream::Lot as u64, side as u64], (9.0, 26.0)) {
            let Some(span) = self.clear_of_crossings(whole, 1.0).into_iter().max_by(|a, b| a.len().total_cmp(&b.len()))
            else {
                continue;
            };
            if span.len() < 5.0 {
                continue;
            }
            let (style, _) = self.block(side, span.start);
            let roll = rng.unit();
            if roll < 0.13 {
                self.green_lot(side, span, &mut rng);
            } else if roll < 0.17 {
                self.car_park_lot(side, span, &mut rng, index);
            } else {
                self.building_lot(side, span, style, &mut rng);
            }
        }
    }

    /// Offset of a point `depth` metres behind the sidewalk on a side.
    fn behind_sidewalk(&self, side: usize, depth: f32) -> f32 {
        side_sign(side) * (self.street.sidewalk_outer(side) + depth)
    }

    fn building_lot(&mut self, side: usize, span: Span, style: BlockStyle, rng: &mut SceneRng) {
        let (setback, gap_before, gap_after, depth, height, yard) = match style {
            BlockStyle::Urban => {
                let setback = if rng.chance(0.5) { 0.0 } else { rng.range(0.3, 2.0) };
                let gap = |rng: &mut SceneRng| if rng.chance(0.65) { 0.0 } else { rng.range(1.0, 3.5) };
                (setback, gap(rng), gap(rng), rng.range(10.0, 16.0), rng.range(9.0, 20.0), raw::OTHER_GROUND)
            }
            BlockStyle::Residential => {
                let yard = if rng.chance(0.6) { raw::TERRAIN } else { raw::OTHER_GROUND };
                (
                    rng.range(2.0, 5.0),
                    rng.range(1.5, 4.0),
                    rng.range(1.5, 4.0),
                    rng.range(8.0, 12.0),
                    rng.range(5.0, 10.0),
                    yard,
                )
            }
        };
        self.street.yards[side].push(Yard { span, semantic: yard });
        let frontage = span.len() - gap_before - gap_after;
        if frontage < 4.0 {
            return;
        }
        let centre_station = span.start + gap_before + 0.5 * frontage;
        // The building's frame runs along the street; `away` is the sign of its y away from the street.
        let at = self.frame_at(centre_station, self.behind_sidewalk(side, setback + 0.5 * depth), 0.0);
        let base = Frame::new([at.origin[0], at.origin[1], 0.0], at.heading);
        let away = side_sign(side);
        let reflect = rng.range(0.4, 0.7);
        objects::building(&mut self.prims, &base, [0.0, 0.0], [frontage, depth, height], reflect);
        if setback > 1.0 && rng.chance(0.4) {
            // A bay or porch stands out of the facade towards the street.
            let bay_w = rng.range(2.5, 6.0).min(frontage - 1.0);
            let bay_d = rng.range(0.6, (setback - 0.3).min(2.2));
            let x = rng.range(-0.5 * (frontage - bay_w), 0.5 * (frontage - bay_w));
            let bay_h = if rng.chance(0.5) { height } else { rng.range(3.0, 4.5) };
            let y = -away * (0.5 * depth + 0.5 * bay_d);
            objects::building(&mut self.prims, &base, [x, y], [bay_w, bay_d, bay_h], reflect);
        }
        if rng.chance(0.3) {
            // A rear wing makes an L-shaped footprint.
            let wing_w = rng.range(4.0, 8.0).min(frontage);
            let wing_d = rng.range(5.0, 10.0);
            let x = if rng.chance(0.5) { 0.5 * (frontage - wing_w) } else { -0.5 * (frontage - wing_w) };
            let y = away * (0.5 * depth + 0.5 * wing_d);
            objects::building(&mut self.prims, &base, [x, y], [wing_w, wing_d, rng.range(4.0, height)], reflect);
        }
        if setback > 1.5 && rng.chance(0.5) {
            // A bed of shrubs along the foot of the facade.
            let d = setback - 0.6;
            let mut st = span.start + gap_before + 0.6;
            while st < span.start + gap_before + frontage - 0.6 {
                let base = self.frame_at(st, self.behind_sidewalk(side, d), 0.0).origin;
                let r = rng.range(0.5, 0.9);
                objects::bush(&mut self.prims, base, [r, r, rng.range(0.5, 1.0)]);
                st += rng.range(1.0, 1.8);
            }
        }
        if style == BlockStyle::Residential {
            self.front_garden(side, span, setback, rng);
        }
    }

    /// Fence or hedge along the sidewalk, bushes and perhaps a tree in the front garden.
    fn front_garden(&mut self, side: usize, span: Span, setback: f32, rng: &mut SceneRng) {
        let edge = self.behind_sidewalk(side, 0.3);
        let roll = rng.unit();
        let a = self.frame_at(span.start + 0.3, edge, 0.0).origin;
        let b = self.frame_at(span.end - 0.3, edge, 0.0).origin;
        if roll < 0.08 {
            let h = rng.range(0.9, 1.6);
            let fence = Surface::lattice(raw::FENCE, rng.range(0.2, 0.4), rng.range(0.5, 0.8));
            objects::barrier(&mut self.prims, a, b, 0.06, h, fence);
        } else if roll < 0.45 {
            let h = rng.range(1.0, 1.9);
            objects::barrier(&mut self.prims, a, b, rng.range(0.6, 1.2), h, Surface::foliage(0.4));
        }
        for _ in 0..1 + rng.below(4) {
            let st = rng.range(span.start + 1.0, span.end - 1.0);
            let d = rng.range(1.2, (setback - 0.6).max(1.3));
            let base = self.frame_at(st, self.behind_sidewalk(side, d), 0.0).origin;
            let r = rng.range(0.4, 1.2);
            objects::bush(&mut self.prims, base, [r, r * rng.range(0.8, 1.2), r * rng.range(0.7, 1.1)]);
        }
        if setback > 4.0 && rng.chance(0.4) {
            let st = rng.range(span.start + 2.0, span.end - 2.0);
            let base = self.frame_at(st, self.behind_sidewalk(side, 0.5 * setback), 0.0).origin;
            let r = rng.range(1.5, 2.8);
            objects::tree(&mut self.prims, base, rng.range(0.1, 0.2), rng.range(1.5, 2.5), [r, r, rng.range(1.5, 2.8)]);
        }
    }

    fn green_lot(&mut self, side: usize, span: Span, rng: &mut SceneRng) {
        self.street.yards[side].push(Yard { span, semantic: raw::TERRAIN });
        for _ in 0..3 + rng.below(4) {
            let st = rng.range(span.start + 1.5, span.end - 1.5);
            let base = self.frame_at(st, self.behind_sidewalk(side, rng.range(3.0, 20.0)), 0.0).origin;
            let r = rng.range(2.0, 3.8);
            objects::tree(
                &mut self.prims,
                base,
                rng.range(0.15, 0.3),
                rng.range(1.6, 3.0),
                [r, r, rng.range(2.0, 3.5)],
            );
        }
        for _ in 0..4 + rng.below(6) {
            let st = rng.range(span.start + 0.5, span.end - 0.5);
            let base = self.frame_at(st, self.behind_sidewalk(side, rng.range(1.0, 12.0)), 0.0).origin;
            let r = rng.range(0.5, 1.5);
            objects::bush(&mut self.prims, base, [r, r * rng.range(0.7, 1.3), r * rng.range(0.6, 1.0)]);
        }
    }

    fn car_park_lot(&mut self, side: usize, span: Span, rng: &mut SceneRng, key: u64) {
        self.street.yards[side].push(Yard { span, semantic: raw::PARKING });
        let mut st = span.start + 1.5;
        let mut bay = 0u64;
        while st + 2.5 < span.end {
            if rng.chance(0.5) {
                let at = self.frame_at(st + 1.2, self.behind_sidewalk(side, rng.range(3.2, 3.6)), FRAC_PI_2);
                let first = self.prims.len();
                objects::car(&mut self.prims, &at, car_dims(rng), rng.range(0.08, 0.35), raw::CAR);
                self.thing(first, st, key << 16 | bay);
            }
            st += 2.6;
            bay += 1;
        }
    }

    /// Rows of street trees (tall shade trees or small ornamental ones, by block), with shrubs
    /// between them where the verge is planted.
    fn street_trees(&mut self, side: usize) {
        let verge = self.street.verge[side];
        let offset =
            side_sign(side) * if verge > 0.0 { self.street.curb() + 0.5 * verge } else { self.street.curb() + 0.9 };
        let mut station = self.extent.start;
        while station < self.extent.end {
            let (style, block) = self.block(side, station);
            let block_end = block.end.min(self.extent.end);
            let mut rng = self.rng(&[Stream::StreetTrees as u64, side as u64, (block.start.round() as i64) as u64]);
            // Closed rows of buildings get trees in the sidewalk; gardens often make do without.
            let planted = style == BlockStyle::Urban || rng.chance(0.8);
            // 0: small ornamental trees, 1: medium, 2: tall shade trees.
            let kind = match rng.unit() {
                u if u < 0.35 => 0,
                u if u < 0.75 => 1,
                _ => 2,
            };
            let shrubs = verge > 0.0 && rng.chance(0.7);
            let spacing = [rng.range(5.0, 8.0), rng.range(6.0, 9.0), rng.range(7.0, 11.0)][kind];
            let mut st = station.max(block.start) + rng.range(2.0, spacing);
            while planted && st < block_end {
                let step = spacing * rng.range(0.9, 1.1);
                if self.street.in_crossing_zone(st, 2.0) {
                    st += step;
                    continue;
                }
                let base = self.frame_at(st, offset, 0.0).origin;
                if rng.chance(0.9) {
                    let (trunk, crown_base, r, rz) = match kind {
                        0 => (rng.range(0.08, 0.14), rng.range(0.8, 1.5), rng.range(1.2, 2.0), rng.range(1.2, 2.0)),
                        1 => (rng.range(0.12, 0.2), rng.range(1.3, 2.0), rng.range(1.8, 2.8), rng.range(1.8, 3.0)),
                        _ => (rng.range(0.15, 0.25), rng.range(2.0, 2.8), rng.range(2.5, 4.0), rng.range(2.5, 4.0)),
                    };
                    objects::tree(&mut self.prims, base, trunk, crown_base, [r, r * rng.range(0.85, 1.15), rz]);
                    self.tree_stations[side].push(st);
                }
                let mut s = st + 1.5;
                while shrubs && s < st + step - 1.5 {
                    let p = self.frame_at(s, offset + rng.range(-0.2, 0.2), 0.0).origin;
                    let r = (0.5 * verge).min(rng.range(0.4, 0.8));
                    objects::bush(&mut self.prims, p, [r, rng.range(0.5, 0.9), rng.range(0.4, 0.9)]);
                    s += rng.range(0.9, 1.6);
                }
                st += step;
            }
            station = block.end;
        }
    }

    fn lights_and_signs(&mut self, side: usize) {
        let offset = side_sign(side) * (self.street.curb() + 0.35);
        // The arm of a light reaches over the road; a sign faces the traffic on its side.
        let towards_road = if side == 0 { 0.0 } else { PI };
        let mut rng = self.rng(&[Stream::Lights as u64, side as u64]);
        let spacing = rng.range(26.0, 34.0);
        let phase = rng.range(0.0, spacing);
        let first_slot = ((self.extent.start - phase) / spacing).floor() as i64;
        let last_slot = ((self.extent.end - phase) / spacing).ceil() as i64;
        for slot in first_slot..=last_slot {
            let mut rng = self.rng(&[Stream::Lights as u64, side as u64, slot as u64]);
            let mut st = phase + slot as f32 * spacing;
            if self.tree_stations[side].iter().any(|t| (t - st).abs() < 1.2) {
                st += 2.0;
            }
            if self.street.in_crossing_zone(st, 0.5) || !self.extent.contains(st) {
                continue;
            }
            let at = self.frame_at(st, offset, towards_road);
            objects::street_light(&mut self.prims, &at, rng.range(6.0, 8.5), rng.range(0.06, 0.12));
        }
        let sign_offset = side_sign(side) * (self.street.curb() + 0.5);
        let crossings: Vec<Crossing> = self.street.crossings.clone();
        for c in &crossings {
            let mut rng = self.rng(&[Stream::Signs as u64, side as u64, c.station.round() as i64 as u64]);
            let st = if side == 0 { c.station - c.half_width() - 3.0 } else { c.station + c.half_width() + 3.0 };
            if self.extent.contains(st) {
                let at = self.frame_at(st, sign_offset, towards_road);
                objects::traffic_sign(&mut self.prims, &at, rng.range(2.4, 2.9), rng.range(0.6, 0.75));
            }
        }
        for (_, slot_start, mut rng) in self.slots(&[Stream::Signs as u64, side as u64, 1 << 40], 45.0) {
            let st = slot_start + rng.range(0.0, 45.0);
            if !rng.chance(0.45) || self.street.in_crossing_zone(st, 2.0) || !self.extent.contains(st) {
                continue;
            }
            let at = self.frame_at(st, sign_offset, towards_road);
            objects::traffic_sign(&mut self.prims, &at, rng.range(2.2, 2.8), rng.range(0.5, 0.7));
        }
    }

    /// Bins, bus shelters and parked bicycles at the back of the sidewalk.
    fn furniture(&mut self, side: usize) {
        let back = self.street.sidewalk_outer(side) - 0.6;
        let along = if side == 0 { 0.0 } else { PI };
        for (slot, slot_start, mut rng) in self.slots(&[Stream::Furniture as u64, side as u64], 20.0) {
            let st = slot_start + rng.range(0.0, 16.0);
            if self.street.in_crossing_zone(st, 1.0) || !self.extent.contains(st) {
                continue;
            }
            let roll = rng.unit();
            if roll < 0.2 {
                let at = self.frame_at(st, side_sign(side) * (back - 0.1), along);
                objects::bin(&mut self.prims, &at);
            } else if roll < 0.3 {
                let count = 1 + rng.below(3);
                for k in 0..count {
                    let at = self.frame_at(st + 0.7 * k as f32, side_sign(side) * (back - 0.3), along + FRAC_PI_2);
                    let first = self.prims.len();
                    objects::bicycle(&mut self.prims, &at, raw::BICYCLE);
                    self.thing(first, st, (slot as u64) << 8 | k as u64);
                }
            } else if roll < 0.32 {
                let at = self.frame_at(st, side_sign(side) * (back - 0.3), along);
                objects::bus_shelter(&mut self.prims, &at);
            }
        }
    }

    fn parked_vehicles(&mut self, side: usize) {
        let facing = if side == 0 { 0.0 } else { PI };
        let spans = self.street.parking[side].clone();
        for (i, span) in spans.iter().enumerate() {
            let mut rng = self.rng(&[Stream::ParkedCars as u64, side as u64, span.start.round() as i64 as u64]);
            let mut st = span.start + rng.range(0.3, 2.0);
            let mut spot = 0u64;
            loop {
                let is_truck = rng.chance(0.015);
                let dims = if is_truck { [rng.range(6.5, 8.5), 2.4, rng.range(2.9, 3.5)] } else { car_dims(&mut rng) };
                if st + dims[0] > span.end {
                    break;
                }
                if rng.chance(0.32) {
                    let centre = st + 0.5 * dims[0];
                    // Parked close to the curb.
                    let off = side_sign(side) * (self.street.curb() - 0.5 * dims[1] - rng.range(0.15, 0.4));
                    let at = self.frame_at(centre, off, facing + rng.range(-0.03, 0.03));
                    let at = Frame::new([at.origin[0], at.origin[1], 0.0], at.heading);
                    let first = self.prims.len();
                    if is_truck {
                        objects::truck(&mut self.prims, &at, dims, rng.range(0.2, 0.6), raw::TRUCK);
                    } else {
                        objects::car(&mut self.prims, &at, dims, rng.range(0.08, 0.35), raw::CAR);
                    }
                    self.thing(first, centre, (side as u64) << 40 | (i as u64) << 16 | spot);
                }
                st += dims[0] + rng.range(0.6, 2.5);
                spot += 1;
            }
        }
    }

    /// People standing or walking on the sidewalk (and a few in front gardens).
    fn people(&mut self, side: usize) {
        let inner = self.street.curb() + self.street.verge[side] + 0.4;
        let outer = self.street.sidewalk_outer(side) - 0.4;
        for (slot, slot_start, mut rng) in self.slots(&[Stream::People as u64, side as u64], 12.0) {
            let st = slot_start + rng.range(0.0, 12.0);
            if !rng.chance(0.5) || !self.extent.contains(st) {
                continue;
            }
            let height = rng.range(1.55, 1.9);
            let offset = side_sign(side) * rng.range(inner, outer.max(inner + 0.1));
            let key = (side as u64) << 40 | slot as u64;
            if rng.chance(0.45) {
                let speed = rng.range(1.0, 1.7) * rng.sign();
                let kind = MoverKind::Walker { height, stride: 0.75 * height / 1.75, phase: rng.range(0.0, TAU) };
                self.mover(kind, raw::MOVING_PERSON, st, speed, offset, key);
                continue;
            }
            let companions = if rng.chance(0.3) { 2 } else { 1 };
            let facing = rng.range(0.0, TAU);
            for k in 0..companions {
                let at = self.frame_at(st + 0.75 * k as f32, offset, facing);
                let first = self.prims.len();
                objects::person(&mut self.prims, &at, height - 0.08 * k as f32, None, raw::PERSON);
                self.thing(first, st, key << 2 | k);
            }
        }
    }

    fn mover(&mut self, kind: MoverKind, semantic: u16, station: f32, speed: f32, offset: f32, key: u64) {
        let arc0 = self.street.arc.arc_at(station as f64);
        self.movers.push(Mover { kind, semantic, instance: 0, arc0, speed, offset });
        self.things.push(Thing { station, key, target: ThingTarget::Mover(self.movers.len() - 1) });
    }

    /// Cars driving both ways. Cars in the sensor's lane never close in on it: those ahead are
    /// faster than the ego vehicle can be, those behind slower.
    fn traffic(&mut self) {
        let lane = 0.5 * self.street.lane_width;
        for (slot, slot_start, mut rng) in self.slots(&[Stream::Traffic as u64], 30.0) {
            let st = slot_start + rng.range(0.0, 30.0);
            if !rng.chance(0.65) {
                continue;
            }
            let kind = MoverKind::Car { dims: car_dims(&mut rng), paint: rng.range(0.08, 0.35) };
            let (speed, offset) = if rng.chance(0.6) {
                (-rng.range(7.0, 12.0), lane + rng.range(-0.2, 0.2))
            } else if st > 15.0 {
                (rng.range(EGO_SPEED_MAX + 1.0, EGO_SPEED_MAX + 4.0), -lane)
            } else if st < -15.0 {
                (rng.range(EGO_SPEED_MIN - 3.5, EGO_SPEED_MIN - 0.5), -lane)
            } else {
                continue;
            };
            self.mover(kind, raw::MOVING_CAR, st, speed, offset, 1 << 50 | slot as u64);
        }
    }

    /// A cyclist at the right edge of the sensor's lane ahead of it, and another every 150-250 m.
    fn cyclists(&mut self) {
        let offset = -(self.street.lane_width - 0.35);
        let mut st = SceneRng::new(self.seed, &[Stream::Cyclists as u64]).range(18.0, 40.0);
        let mut index = 0u64;
        while st < self.extent.end {
            let mut rng = self.rng(&[Stream::Cyclists as u64, index]);
            let kind = MoverKind::Cyclist { phase: rng.range(0.0, TAU) };
            self.mover(kind, raw::MOVING_BICYCLIST, st, rng.range(4.0, 6.0), offset, 1 << 51 | index);
            st += rng.range(150.0, 250.0);
            index += 1;
        }
    }

    /// Each cross street: buildings on both sides of it, trees, and a light at each corner.
    fn cross_streets(&mut self) {
        let crossings: Vec<Crossing> = self.street.crossings.clone();
        for c in &crossings {
            if !self.extent.contains(c.station) {
                continue;
            }
            let key = c.station.round() as i64 as u64;
            for dir in [-1.0f32, 1.0] {
                let main_side = if dir < 0.0 { 0 } else { 1 };
                let start = self.street.sidewalk_outer(main_side) + 2.0;
                for across in [-1.0f32, 1.0] {
                    let mut rng =
                        self.rng(&[Stream::CrossStreet as u64, key, (dir > 0.0) as u64, (across > 0.0) as u64]);
                    let mut a = start + rng.range(4.0, 12.0);
                    while a < c.reach - 8.0 {
                        let frontage = rng.range(9.0, 20.0);
                        let setback = if rng.chance(0.5) { rng.range(0.0, 1.5) } else { rng.range(2.0, 6.0) };
                        let depth = rng.range(9.0, 14.0);
                        let m = across * (c.half_width() + setback + 0.5 * depth);
                        let p = c.point(dir * (a + 0.5 * frontage), m);
                        let at = Frame::new([p[0], p[1], 0.0], c.heading());
                        objects::building(
                            &mut self.prims,
                            &at,
                            [0.0, 0.0],
                            [frontage, depth, rng.range(6.0, 18.0)],
                            rng.range(0.4, 0.7),
                        );
                        if rng.chance(0.6) {
                            let t = c.point(dir * (a + rng.range(0.0, frontage)), across * (c.curb() + 0.8));
                            let r = rng.range(1.6, 3.0);
                            objects::tree(
                                &mut self.prims,
                                [t[0], t[1], CURB_HEIGHT],
                                rng.range(0.12, 0.22),
                                rng.range(1.8, 3.0),
                                [r, r, rng.range(1.6, 2.8)],
                            );
                        }
                        a += frontage + rng.range(0.0, 4.0);
                    }
                    let corner = c.point(dir * (start - 1.0), across * (c.curb() + 0.35));
                    // The arm reaches over the cross street.
                    let turn = if across > 0.0 { 0.0 } else { PI };
                    let at = Frame::new([corner[0], corner[1], CURB_HEIGHT], c.heading() + turn);
                    objects::street_light(&mut self.prims, &at, rng.range(6.0, 8.0), rng.range(0.07, 0.12));
                }
            }
        }
    }

    /// Numbers the things along the street (instance ids 1..=65535, reused only kilometres apart).
    fn assign_instances(&mut self) {
        self.things.sort_by(|a, b| a.station.total_cmp(&b.station).then(a.key.cmp(&b.key)));
        for (rank, thing) in self.things.iter().enumerate() {
            let id = (rank % 65535) as u16 + 1;
            match &thing.target {
                ThingTarget::Statics(range) => {
                    for p in &mut self.prims[range.clone()] {
                        p.surface.instance = id;
                    }
                }
                ThingTarget::Mover(i) => self.movers[*i].instance = id,
            }
        }
    }
}

/// Length, width and height of a passenger car: about 4.5 x 1.8 x 1.5 m.
fn car_dims(rng: &mut SceneRng) -> Dims {
    let length = rng.range(3.9, 4.9);
    let tall = rng.chance(0.2);
    [length, rng.range(1.72, 1.9), if tall { rng.range(1.6, 1.8) } else { rng.range(1.4, 1.55) }]
}
