//! Exact ray intersection with the shapes scenes are built from: boxes and ellipsoids turned about
//! the vertical, and upright capped cylinders.
//!
//! Single precision is enough: the scene is centred near the route and a ray travels at most 80 m,
//! so positions are good to well under a millimetre. Quadratics are solved in the
//! closest-approach form, which stays accurate for a 5 cm pole seen from 80 m.

pub type Vec3 = [f32; 3];

#[inline]
pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline]
pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
pub fn scale(a: Vec3, s: f32) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

#[inline]
pub fn dot(a: Vec3, b: Vec3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub fn normalize(a: Vec3) -> Vec3 {
    let len = dot(a, a).sqrt();
    if len > 0.0 { scale(a, 1.0 / len) } else { a }
}

/// Hits closer than this to the ray origin are ignored (self-intersection guard).
pub const T_MIN: f32 = 1e-4;

/// A half-line from `origin` along the unit vector `dir`; `t` is the distance along it.
#[derive(Debug, Clone, Copy)]
pub struct Ray {
    pub origin: Vec3,
    pub dir: Vec3,
    /// 1 / dir per axis (infinite where dir is 0), for the slab tests.
    pub inv_dir: Vec3,
}

impl Ray {
    pub fn new(origin: Vec3, dir: Vec3) -> Self {
        Ray { origin, dir, inv_dir: [1.0 / dir[0], 1.0 / dir[1], 1.0 / dir[2]] }
    }

    #[inline]
    pub fn at(&self, t: f32) -> Vec3 {
        add(self.origin, scale(self.dir, t))
    }
}

/// An axis-aligned box, as the acceleration structure bounds shapes with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    pub min: Vec3,
    pub max: Vec3,
}

impl Aabb {
    /// Contains nothing; the identity of [`Aabb::union`].
    pub const EMPTY: Aabb = Aabb { min: [f32::INFINITY; 3], max: [f32::NEG_INFINITY; 3] };

    pub fn union(&self, other: &Aabb) -> Aabb {
        let mut b = *self;
        for a in 0..3 {
            b.min[a] = b.min[a].min(other.min[a]);
            b.max[a] = b.max[a].max(other.max[a]);
        }
        b
    }

    pub fn include(&mut self, p: Vec3) {
        for a in 0..3 {
            self.min[a] = self.min[a].min(p[a]);
            self.max[a] = self.max[a].max(p[a]);
        }
    }

    pub fn centre(&self) -> Vec3 {
        scale(add(self.min, self.max), 0.5)
    }

    /// Half the surface area: the surface-area heuristic only compares areas.
    pub fn half_area(&self) -> f32 {
        let d = sub(self.max, self.min);
        if d.iter().any(|v| *v < 0.0) {
            return 0.0;
        }
        d[0] * d[1] + d[1] * d[2] + d[2] * d[0]
    }

    /// Where the ray enters the box, if it does before `t_max` (0 when it starts inside).
    #[inline]
    pub fn entry(&self, ray: &Ray, t_max: f32) -> Option<f32> {
        let mut t0 = 0.0f32;
        let mut t1 = t_max;
        for a in 0..3 {
            let ta = (self.min[a] - ray.origin[a]) * ray.inv_dir[a];
            let tb = (self.max[a] - ray.origin[a]) * ray.inv_dir[a];
            // `max`/`min` skip a NaN (0 * inf for a ray in the slab's plane), which keeps the test conservative.
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
        (t0 <= t1).then_some(t0)
    }
}

/// A rotation about the vertical axis, kept as its cosine and sine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Yaw {
    pub cos: f32,
    pub sin: f32,
}

impl Yaw {
    pub fn from_angle(angle: f32) -> Self {
        let (sin, cos) = angle.sin_cos();
        Yaw { cos, sin }
    }

    /// Scene direction -> the shape's own axes.
    #[inline]
    pub fn to_local(&self, v: Vec3) -> Vec3 {
        [self.cos * v[0] + self.sin * v[1], -self.sin * v[0] + self.cos * v[1], v[2]]
    }

    /// The shape's own axes -> scene direction.
    #[inline]
    pub fn to_scene(&self, v: Vec3) -> Vec3 {
        [self.cos * v[0] - self.sin * v[1], self.sin * v[0] + self.cos * v[1], v[2]]
    }
}

/// A shape a ray can hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// A box with half extents `half` along its own axes, turned by `yaw` about its centre.
    Cuboid { centre: Vec3, half: Vec3, yaw: Yaw },
    /// An upright cylinder with caps, standing on `base`.
    Cylinder { base: Vec3, radius: f32, height: f32 },
    /// An ellipsoid with semi-axes `radii` along its own axes, turned by `yaw` about its centre.
    Ellipsoid { centre: Vec3, radii: Vec3, yaw: Yaw },
}

/// Where a ray meets a shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShapeHit {
    pub t: f32,
    /// Where the ray leaves the shape again: porous surfaces (foliage) return from inside.
    pub t_exit: f32,
    /// Unit outward normal at the entry point.
    pub normal: Vec3,
}

impl Shape {
    /// A box of full size `size` centred on `centre`, turned by `yaw` radians.
    pub fn cuboid(centre: Vec3, size: Vec3, yaw: f32) -> Shape {
        Shape::Cuboid { centre, half: scale(size, 0.5), yaw: Yaw::from_angle(yaw) }
    }

    pub fn cylinder(base: Vec3, radius: f32, height: f32) -> Shape {
        Shape::Cylinder { base, radius, height }
    }

    pub fn ellipsoid(centre: Vec3, radii: Vec3, yaw: f32) -> Shape {
        Shape::Ellipsoid { centre, radii, yaw: Yaw::from_angle(yaw) }
    }

    pub fn bounds(&self) -> Aabb {
        match *self {
            Shape::Cuboid { centre, half, yaw } | Shape::Ellipsoid { centre, radii: half, yaw } => {
                // The box of a turned box bounds the turned ellipsoid too (a little loosely).
                let ex = yaw.cos.abs() * half[0] + yaw.sin.abs() * half[1];
                let ey = yaw.sin.abs() * half[0] + yaw.cos.abs() * half[1];
                let e = [ex, ey, half[2]];
                Aabb { min: sub(centre, e), max: add(centre, e) }
            }
            Shape::Cylinder { base, radius, height } => Aabb {
                min: [base[0] - radius, base[1] - radius, base[2]],
                max: [base[0] + radius, base[1] + radius, base[2] + height],
            },
        }
    }

    /// The first hit in [`T_MIN`], `t_max`), if any. A ray starting inside a shape does not hit it.
    #[inline]
    pub fn intersect(&self, ray: &Ray, t_max: f32) -> Option<ShapeHit> {
        match *self {
            Shape::Cuboid { centre, half, yaw } => intersect_cuboid(ray, t_max, centre, half, yaw),
            Shape::Cylinder { base, radius, height } => intersect_cylinder(ray, t_max, base, radius, height),
            Shape::Ellipsoid { centre, radii, yaw } => intersect_ellipsoid(ray, t_max, centre, radii, yaw),
        }
    }
}

fn intersect_cuboid(ray: &Ray, t_max: f32, centre: Vec3, half: Vec3, yaw: Yaw) -> Option<ShapeHit> {
    let o = yaw.to_local(sub(ray.origin, centre));
    let d = yaw.to_local(ray.dir);
    let mut t_near = f32::NEG_INFINITY;
    let mut t_far = f32::INFINITY;
    let mut near_axis = 0;
    for a in 0..3 {
        let inv = 1.0 / d[a];
        let t1 = (-half[a] - o[a]) * inv;
        let t2 = (half[a] - o[a]) * inv;
        let (lo, hi) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
        if lo > t_near {
            t_near = lo;
            near_axis = a;
        }
        if hi < t_far {
            t_far = hi;
        }
    }
    if !(t_near <= t_far && t_near >= T_MIN && t_near < t_max) {
        return None;
    }
    let mut n = [0.0; 3];
    n[near_axis] = if d[near_axis] > 0.0 { -1.0 } else { 1.0 };
    Some(ShapeHit { t: t_near, t_exit: t_far, normal: yaw.to_scene(n) })
}

fn intersect_cylinder(ray: &Ray, t_max: f32, base: Vec3, radius: f32, height: f32) -> Option<ShapeHit> {
    let o = sub(ray.origin, base);
    let d = ray.dir;
    // The interval inside the slab base.z..base.z + height.
    let (z_lo, z_hi) = if d[2] != 0.0 {
        let t1 = -o[2] / d[2];
        let t2 = (height - o[2]) / d[2];
        if t1 < t2 { (t1, t2) } else { (t2, t1) }
    } else if (0.0..=height).contains(&o[2]) {
        (f32::NEG_INFINITY, f32::INFINITY)
    } else {
        return None;
    };
    // The interval inside the infinite cylinder, from the closest approach of the ray to the axis.
    let a = d[0] * d[0] + d[1] * d[1];
    let (side_lo, side_hi) = if a > 1e-12 {
        let t_c = -(o[0] * d[0] + o[1] * d[1]) / a;
        let cx = o[0] + t_c * d[0];
        let cy = o[1] + t_c * d[1];
        let gap = radius * radius - (cx * cx + cy * cy);
        if gap < 0.0 {
            return None;
        }
        let half_chord = (gap / a).sqrt();
        (t_c - half_chord, t_c + half_chord)
    } else if o[0] * o[0] + o[1] * o[1] <= radius * radius {
        (f32::NEG_INFINITY, f32::INFINITY)
    } else {
        return None;
    };
    let t = side_lo.max(z_lo);
    let t_exit = side_hi.min(z_hi);
    if !(t <= t_exit && t >= T_MIN && t < t_max) {
        return None;
    }
    let normal = if side_lo >= z_lo {
        let p = add(o, scale(d, t));
        normalize([p[0], p[1], 0.0])
    } else if d[2] > 0.0 {
        [0.0, 0.0, -1.0]
    } else {
        [0.0, 0.0, 1.0]
    };
    Some(ShapeHit { t, t_exit, normal })
}

fn intersect_ellipsoid(ray: &Ray, t_max: f32, centre: Vec3, radii: Vec3, yaw: Yaw) -> Option<ShapeHit> {
    // In coordinates scaled by the radii the ellipsoid is the unit sphere and `t` is unchanged.
    let ol = yaw.to_local(sub(ray.origin, centre));
    let dl = yaw.to_local(ray.dir);
    let o = [ol[0] / radii[0], ol[1] / radii[1], ol[2] / radii[2]];
    let d = [dl[0] / radii[0], dl[1] / radii[1], dl[2] / radii[2]];
    let a = dot(d, d);
    let t_c = -dot(o, d) / a;
    let closest = add(o, scale(d, t_c));
    let gap = 1.0 - dot(closest, closest);
    if gap < 0.0 {
        return None;
    }
    let half_chord = (gap / a).sqrt();
    let t = t_c - half_chord;
    if !(t >= T_MIN && t < t_max) {
        return None;
    }
    let p = add(o, scale(d, t));
    let n_local = [p[0] / radii[0], p[1] / radii[1], p[2] / radii[2]];
    Some(ShapeHit { t, t_exit: t_c + half_chord, normal: normalize(yaw.to_scene(n_local)) })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f32, b: f32, tol: f32) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn turned_box_is_hit_on_the_expected_face() {
        // A 2 x 4 x 2 box turned 90 degrees: its long side now runs along x.
        let b = Shape::cuboid([10.0, 0.0, 1.0], [2.0, 4.0, 2.0], std::f32::consts::FRAC_PI_2);
        let h = b.intersect(&Ray::new([0.0, 0.0, 1.0], [1.0, 0.0, 0.0]), 100.0).unwrap();
        assert!(close(h.t, 8.0, 1e-4) && close(h.t_exit, 12.0, 1e-4), "{h:?}");
        assert!(close(h.normal[0], -1.0, 1e-5));
        assert!(b.intersect(&Ray::new([0.0, 1.5, 1.0], [1.0, 0.0, 0.0]), 100.0).is_none());
        assert!(b.intersect(&Ray::new([0.0, 0.0, 1.0], [1.0, 0.0, 0.0]), 7.9).is_none());
        let bb = b.bounds();
        assert!(close(bb.min[0], 8.0, 1e-5) && close(bb.max[1], 1.0, 1e-5));
    }

    #[test]
    fn thin_far_pole_is_hit_exactly() {
        let pole = Shape::cylinder([80.0, 0.0, 0.0], 0.05, 6.0);
        let dir = normalize([80.0, 0.049, 0.0]);
        let h = pole.intersect(&Ray::new([0.0, 0.0, 1.0], dir), 100.0).unwrap();
        // The ray grazes the side; the hit lies on the surface.
        let p = Ray::new([0.0, 0.0, 1.0], dir).at(h.t);
        let r = ((p[0] - 80.0).powi(2) + p[1].powi(2)).sqrt();
        assert!(close(r, 0.05, 2e-3), "{r}");
        let miss = normalize([80.0, 0.06, 0.0]);
        assert!(pole.intersect(&Ray::new([0.0, 0.0, 1.0], miss), 100.0).is_none());
        // From above, the top cap.
        let h = pole.intersect(&Ray::new([80.0, 0.0, 10.0], [0.0, 0.0, -1.0]), 100.0).unwrap();
        assert!(close(h.t, 4.0, 1e-5) && h.normal == [0.0, 0.0, 1.0]);
    }

    #[test]
    fn ellipsoid_entry_normal_and_exit() {
        let e = Shape::ellipsoid([0.0, 5.0, 3.0], [2.0, 1.0, 3.0], 0.0);
        let h = e.intersect(&Ray::new([0.0, 0.0, 3.0], [0.0, 1.0, 0.0]), 100.0).unwrap();
        assert!(close(h.t, 4.0, 1e-5) && close(h.t_exit, 6.0, 1e-5));
        assert!(close(h.normal[1], -1.0, 1e-5));
        let top = e.intersect(&Ray::new([0.0, 5.0, 10.0], [0.0, 0.0, -1.0]), 100.0).unwrap();
        assert!(close(top.t, 4.0, 1e-5));
    }

    #[test]
    fn aabb_entry_handles_axis_parallel_rays() {
        let b = Aabb { min: [1.0, -1.0, -1.0], max: [2.0, 1.0, 1.0] };
        assert_eq!(b.entry(&Ray::new([0.0, 0.0, 0.0], [1.0, 0.0, 0.0]), 10.0), Some(1.0));
        assert_eq!(b.entry(&Ray::new([0.0, 2.0, 0.0], [1.0, 0.0, 0.0]), 10.0), None);
        assert_eq!(b.entry(&Ray::new([0.0, 0.0, 0.0], [1.0, 0.0, 0.0]), 0.5), None);
    }
}
