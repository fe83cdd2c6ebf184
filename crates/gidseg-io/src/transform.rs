//! `Transform`: a rigid (or general affine) 3D transform as a 3x4 row-major matrix in f64.
//!
//! KITTI poses and calibration are stored this way; f64 keeps kilometre-long trajectories exact
//! to well under a millimetre before points are cast back to f32.

/// `[R | t]` as three rows of four: a point p maps to R p + t.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transform {
    pub m: [[f64; 4]; 3],
}

impl Transform {
    pub const IDENTITY: Transform = Transform { m: [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]] };

    /// From twelve row-major values, as one line of `poses.txt`.
    pub fn from_row_major(v: &[f64; 12]) -> Self {
        let mut m = [[0.0; 4]; 3];
        for r in 0..3 {
            m[r].copy_from_slice(&v[4 * r..4 * r + 4]);
        }
        Transform { m }
    }

    pub fn to_row_major(&self) -> [f64; 12] {
        let mut v = [0.0; 12];
        for r in 0..3 {
            v[4 * r..4 * r + 4].copy_from_slice(&self.m[r]);
        }
        v
    }

    /// A rotation of `yaw` radians about z followed by a translation.
    pub fn from_yaw_translation(yaw: f64, t: [f64; 3]) -> Self {
        let (s, c) = yaw.sin_cos();
        Transform { m: [[c, -s, 0.0, t[0]], [s, c, 0.0, t[1]], [0.0, 0.0, 1.0, t[2]]] }
    }

    pub fn translation(&self) -> [f64; 3] {
        [self.m[0][3], self.m[1][3], self.m[2][3]]
    }

    /// `self * other`: apply `other` first, then `self`.
    pub fn compose(&self, other: &Transform) -> Transform {
        let a = &self.m;
        let b = &other.m;
        let mut m = [[0.0; 4]; 3];
        for r in 0..3 {
            for c in 0..4 {
                let mut s = if c == 3 { a[r][3] } else { 0.0 };
                for k in 0..3 {
                    s += a[r][k] * b[k][c];
                }
                m[r][c] = s;
            }
        }
        Transform { m }
    }

    /// General affine inverse (the 3x3 part is inverted by cofactors, so a slightly non-orthogonal
    /// calibration matrix is still inverted exactly).
    pub fn inverse(&self) -> Option<Transform> {
        let a = &self.m;
        let det = a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1]) - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0]);
        if det.abs() < 1e-12 || !det.is_finite() {
            return None;
        }
        let inv_det = 1.0 / det;
        let mut r = [[0.0; 3]; 3];
        r[0][0] = (a[1][1] * a[2][2] - a[1][2] * a[2][1]) * inv_det;
        r[0][1] = (a[0][2] * a[2][1] - a[0][1] * a[2][2]) * inv_det;
        r[0][2] = (a[0][1] * a[1][2] - a[0][2] * a[1][1]) * inv_det;
        r[1][0] = (a[1][2] * a[2][0] - a[1][0] * a[2][2]) * inv_det;
        r[1][1] = (a[0][0] * a[2][2] - a[0][2] * a[2][0]) * inv_det;
        r[1][2] = (a[0][2] * a[1][0] - a[0][0] * a[1][2]) * inv_det;
        r[2][0] = (a[1][0] * a[2][1] - a[1][1] * a[2][0]) * inv_det;
        r[2][1] = (a[0][1] * a[2][0] - a[0][0] * a[2][1]) * inv_det;
        r[2][2] = (a[0][0] * a[1][1] - a[0][1] * a[1][0]) * inv_det;
        let mut m = [[0.0; 4]; 3];
        for i in 0..3 {
            m[i][..3].copy_from_slice(&r[i]);
            m[i][3] = -(r[i][0] * a[0][3] + r[i][1] * a[1][3] + r[i][2] * a[2][3]);
        }
        Some(Transform { m })
    }

    #[inline]
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let m = &self.m;
        [
            m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2] + m[0][3],
            m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2] + m[1][3],
            m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2] + m[2][3],
        ]
    }

    #[inline]
    pub fn apply_f32(&self, p: [f32; 3]) -> [f32; 3] {
        let q = self.apply([p[0] as f64, p[1] as f64, p[2] as f64]);
        [q[0] as f32, q[1] as f32, q[2] as f32]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_undoes_transform() {
        let t = Transform::from_yaw_translation(0.7, [3.0, -2.0, 1.5]);
        let p = [1.0, 2.0, 3.0];
        let back = t.inverse().unwrap().apply(t.apply(p));
        for a in 0..3 {
            assert!((back[a] - p[a]).abs() < 1e-12);
        }
        let id = t.compose(&t.inverse().unwrap());
        for r in 0..3 {
            for c in 0..4 {
                assert!((id.m[r][c] - Transform::IDENTITY.m[r][c]).abs() < 1e-12);
            }
        }
    }
}
