//! The objects a street is furnished with, at real sizes, as sets of labelled shapes: vehicles,
//! people, trees, bushes, buildings, fences, poles and signs.
//!
//! Each builder works in the object's own frame (x forward, y left, z up from the ground under it)
//! and appends its shapes to a list.

use crate::primitives::{Shape, Vec3, Yaw, add};
use crate::street::raw;

/// What a shape is made of: its label and how it returns a laser pulse.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Surface {
    /// SemanticKITTI raw semantic id.
    pub semantic: u16,
    /// Instance id (things only; 0 for stuff). Assigned once the scene is complete.
    pub instance: u16,
    /// Near-infrared reflectivity in [0, 1].
    pub reflectivity: f32,
    /// Foliage: pulses enter it and return from some depth inside.
    pub porous: bool,
    /// The share of pulses that pass through (the gaps of a lattice fence).
    pub openness: f32,
}

impl Surface {
    pub fn solid(semantic: u16, reflectivity: f32) -> Self {
        Surface { semantic, instance: 0, reflectivity, porous: false, openness: 0.0 }
    }

    /// A lattice that most pulses pass through.
    pub fn lattice(semantic: u16, reflectivity: f32, openness: f32) -> Self {
        Surface { openness, ..Surface::solid(semantic, reflectivity) }
    }

    pub fn foliage(reflectivity: f32) -> Self {
        Surface { porous: true, ..Surface::solid(raw::VEGETATION, reflectivity) }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Primitive {
    pub shape: Shape,
    pub surface: Surface,
}

/// Where an object stands: the ground point under its centre and its heading.
#[derive(Debug, Clone, Copy)]
pub struct Frame {
    pub origin: Vec3,
    pub heading: f32,
    yaw: Yaw,
}

impl Frame {
    pub fn new(origin: Vec3, heading: f32) -> Self {
        Frame { origin, heading, yaw: Yaw::from_angle(heading) }
    }

    /// An object's own coordinates -> scene coordinates.
    pub fn to_scene(&self, local: Vec3) -> Vec3 {
        add(self.origin, self.yaw.to_scene(local))
    }

    /// A box of full size `size` centred at `centre` in this frame.
    pub fn cuboid(&self, centre: Vec3, size: Vec3, surface: Surface) -> Primitive {
        Primitive { shape: Shape::cuboid(self.to_scene(centre), size, self.heading), surface }
    }

    /// An upright cylinder standing at `base` in this frame.
    pub fn cylinder(&self, base: Vec3, radius: f32, height: f32, surface: Surface) -> Primitive {
        Primitive { shape: Shape::cylinder(self.to_scene(base), radius, height), surface }
    }

    pub fn ellipsoid(&self, centre: Vec3, radii: Vec3, surface: Surface) -> Primitive {
        Primitive { shape: Shape::ellipsoid(self.to_scene(centre), radii, self.heading), surface }
    }
}

/// Size of a car or truck: length, width, height.
pub type Dims = [f32; 3];

/// A car: body, cabin (weak returns from glass) and four wheels under which pulses pass.
pub fn car(out: &mut Vec<Primitive>, at: &Frame, dims: Dims, paint: f32, semantic: u16) {
    let [l, w, h] = dims;
    let body = Surface::solid(semantic, paint);
    let glass = Surface::solid(semantic, 0.05);
    let tyre = Surface::solid(semantic, 0.05);
    let sill = 0.3;
    let belt = 0.62 * h;
    out.push(at.cuboid([0.0, 0.0, 0.5 * (sill + belt)], [l, w, belt - sill], body));
    let cabin_len = 0.52 * l;
    out.push(at.cuboid([-0.06 * l, 0.0, 0.5 * (belt + h)], [cabin_len, 0.92 * w, h - belt], glass));
    let wheel = 0.62;
    for (fx, fy) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
        out.push(at.cuboid([fx * 0.33 * l, fy * (0.5 * w - 0.12), 0.5 * wheel], [wheel, 0.22, wheel], tyre));
    }
}

/// A lorry: a cab at the front and a taller cargo box behind it.
pub fn truck(out: &mut Vec<Primitive>, at: &Frame, dims: Dims, paint: f32, semantic: u16) {
    let [l, w, h] = dims;
    let body = Surface::solid(semantic, paint);
    let tyre = Surface::solid(semantic, 0.05);
    let cab_len = 2.2;
    out.push(at.cuboid([0.5 * l - 0.5 * cab_len, 0.0, 0.5 * (0.6 + h - 0.4)], [cab_len, w, h - 1.0], body));
    let box_len = l - cab_len - 0.2;
    out.push(at.cuboid([-0.5 * l + 0.5 * box_len, 0.0, 0.5 * (1.0 + h)], [box_len, w, h - 1.0], body));
    for x in [0.5 * l - 1.2, -0.5 * l + 1.5, -0.5 * l + 2.6] {
        for fy in [1.0, -1.0] {
            out.push(at.cuboid([x, fy * (0.5 * w - 0.2), 0.5], [1.0, 0.35, 1.0], tyre));
        }
    }
}

/// A person `height` tall, facing forward. `gait` is the walking phase in radians (None: standing).
pub fn person(out: &mut Vec<Primitive>, at: &Frame, height: f32, gait: Option<f32>, semantic: u16) {
    let skin = Surface::solid(semantic, 0.4);
    let cloth = Surface::solid(semantic, 0.32);
    let hip = 0.5 * height;
    let shoulder = 0.82 * height;
    let swing = gait.map(|g| 0.22 * g.sin()).unwrap_or(0.0);
    for (fy, dir) in [(1.0, 1.0), (-1.0, -1.0)] {
        out.push(at.cylinder([dir * swing, fy * 0.1, 0.0], 0.075, hip, cloth));
        out.push(at.cylinder([-dir * 0.6 * swing, fy * 0.215, 0.52 * height], 0.045, shoulder - 0.52 * height, cloth));
    }
    out.push(at.cuboid([0.0, 0.0, 0.5 * (hip + shoulder)], [0.26, 0.42, shoulder - hip], cloth));
    out.push(at.ellipsoid([0.0, 0.0, height - 0.115], [0.1, 0.085, 0.115], skin));
}

/// A bicycle standing upright: two wheels, frame and handlebar.
pub fn bicycle(out: &mut Vec<Primitive>, at: &Frame, semantic: u16) {
    let metal = Surface::solid(semantic, 0.3);
    let tyre = Surface::solid(semantic, 0.08);
    for x in [-0.52, 0.52] {
        out.push(at.cuboid([x, 0.0, 0.34], [0.68, 0.05, 0.68], tyre));
    }
    out.push(at.cuboid([0.0, 0.0, 0.62], [0.75, 0.05, 0.3], metal));
    out.push(at.cuboid([0.45, 0.0, 0.98], [0.06, 0.56, 0.05], metal));
    out.push(at.cuboid([-0.22, 0.0, 0.9], [0.24, 0.12, 0.06], metal));
}

/// A cyclist: rider and bicycle under one label, as SemanticKITTI labels them.
pub fn cyclist(out: &mut Vec<Primitive>, at: &Frame, pedal: f32, semantic: u16) {
    bicycle(out, at, semantic);
    let cloth = Surface::solid(semantic, 0.3);
    let skin = Surface::solid(semantic, 0.35);
    for fy in [1.0, -1.0] {
        let knee = 0.12 * (pedal + if fy > 0.0 { 0.0 } else { std::f32::consts::PI }).sin();
        out.push(at.cylinder([-0.05 + knee, fy * 0.12, 0.3], 0.07, 0.65, cloth));
    }
    out.push(at.cuboid([-0.02, 0.0, 1.28], [0.34, 0.4, 0.55], cloth));
    out.push(at.cuboid([0.25, 0.0, 1.18], [0.4, 0.5, 0.08], cloth));
    out.push(at.ellipsoid([0.05, 0.0, 1.68], [0.11, 0.09, 0.12], skin));
}

/// A tree: a trunk up into a crown of foliage.
pub fn tree(out: &mut Vec<Primitive>, base: Vec3, trunk_radius: f32, crown_base: f32, crown_radii: Vec3) {
    let at = Frame::new(base, 0.0);
    let crown_centre = crown_base + crown_radii[2];
    out.push(at.cylinder([0.0; 3], trunk_radius, crown_centre, Surface::solid(raw::TRUNK, 0.34)));
    out.push(at.ellipsoid([0.0, 0.0, crown_centre], crown_radii, Surface::foliage(0.42)));
}

/// A bush: a foliage ellipsoid sunk a little into the ground.
pub fn bush(out: &mut Vec<Primitive>, base: Vec3, radii: Vec3) {
    let at = Frame::new(base, 0.0);
    out.push(at.ellipsoid([0.0, 0.0, 0.75 * radii[2]], radii, Surface::foliage(0.4)));
}

/// A straight run of hedge, fence or wall from `a` to `b` (ground points), `thickness` deep.
pub fn barrier(out: &mut Vec<Primitive>, a: Vec3, b: Vec3, thickness: f32, height: f32, surface: Surface) {
    let d = [b[0] - a[0], b[1] - a[1]];
    let len = (d[0] * d[0] + d[1] * d[1]).sqrt();
    if len < 0.1 {
        return;
    }
    let at = Frame::new([0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]), a[2].min(b[2])], d[1].atan2(d[0]));
    out.push(at.cuboid([0.0, 0.0, 0.5 * height], [len, thickness, height], surface));
}

/// A street light: a mast, an arm over the road (towards +y of the frame) and the lamp.
pub fn street_light(out: &mut Vec<Primitive>, at: &Frame, height: f32, radius: f32) {
    let steel = Surface::solid(raw::POLE, 0.42);
    out.push(at.cylinder([0.0; 3], radius, height, steel));
    out.push(at.cuboid([0.0, 0.8, height - 0.1], [0.12, 1.6, 0.1], steel));
    out.push(at.cuboid([0.0, 1.5, height - 0.25], [0.35, 0.5, 0.18], Surface::solid(raw::POLE, 0.5)));
}

/// A traffic sign: a post and a plate facing along -x of the frame.
pub fn traffic_sign(out: &mut Vec<Primitive>, at: &Frame, post_height: f32, plate: f32) {
    out.push(at.cylinder([0.0; 3], 0.05, post_height, Surface::solid(raw::POLE, 0.42)));
    let plate_surface = Surface::solid(raw::TRAFFIC_SIGN, 0.55);
    out.push(at.cuboid([-0.06, 0.0, post_height - 0.5 * plate], [0.04, plate, plate], plate_surface));
}

/// A building block: its footprint `size[0]` along the frame's x, `size[1]` deep, `size[2]` high.
pub fn building(out: &mut Vec<Primitive>, at: &Frame, centre: [f32; 2], size: Vec3, reflectivity: f32) {
    let wall = Surface::solid(raw::BUILDING, reflectivity);
    out.push(at.cuboid([centre[0], centre[1], 0.5 * size[2]], size, wall));
}

/// A waste bin on the sidewalk.
pub fn bin(out: &mut Vec<Primitive>, at: &Frame) {
    out.push(at.cuboid([0.0, 0.0, 0.52], [0.6, 0.7, 1.04], Surface::solid(raw::OTHER_OBJECT, 0.25)));
}

/// A bus shelter: roof, back wall and one side wall (open towards -y of the frame, the road).
pub fn bus_shelter(out: &mut Vec<Primitive>, at: &Frame) {
    let s = Surface::solid(raw::OTHER_STRUCTURE, 0.3);
    out.push(at.cuboid([0.0, 0.0, 2.45], [4.0, 1.6, 0.1], s));
    out.push(at.cuboid([0.0, 0.75, 1.25], [4.0, 0.06, 2.3], s));
    out.push(at.cuboid([-1.97, 0.0, 1.25], [0.06, 1.5, 2.3], s));
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::primitives::Aabb;

    fn extent(prims: &[Primitive]) -> Vec3 {
        let b = prims.iter().fold(Aabb::EMPTY, |b, p| b.union(&p.shape.bounds()));
        [b.max[0] - b.min[0], b.max[1] - b.min[1], b.max[2] - b.min[2]]
    }

    #[test]
    fn objects_have_real_sizes() {
        let at = Frame::new([0.0; 3], 0.0);
        let mut v = Vec::new();
        car(&mut v, &at, [4.5, 1.8, 1.5], 0.4, raw::CAR);
        let e = extent(&v);
        assert!((e[0] - 4.5).abs() < 0.01 && (e[1] - 1.8).abs() < 0.01 && (e[2] - 1.5).abs() < 0.01, "{e:?}");
        v.clear();
        person(&mut v, &at, 1.75, None, raw::PERSON);
        let e = extent(&v);
        assert!(e[0] <= 0.5 && e[1] <= 0.55 && (e[2] - 1.75).abs() < 0.01, "{e:?}");
        v.clear();
        cyclist(&mut v, &at, 0.3, raw::MOVING_BICYCLIST);
        let e = extent(&v);
        assert!((1.6..1.9).contains(&e[0]) && (1.7..1.85).contains(&e[2]), "{e:?}");
        assert!(v.iter().all(|p| p.surface.semantic == raw::MOVING_BICYCLIST));
    }
}
