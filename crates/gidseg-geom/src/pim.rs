//! `PointIdentity`: the Point Identity descriptor of paper eq. 3, radial kernels over the dense neighbours.
//!
//! For a voxel point p_i and its K dense neighbours q_ik (squared distances d2_ik from
//! [`crate::neighbors::radius_knn`]), `F_PID[i, j*K + k] = exp(-gamma_j * d2_ik)` for j = 1..J: a
//! `[N_v, J*K]` array, kernel-major within a row (the reference's layout). The paper takes J = 4,
//! K = 16 and tunes the gammas by gradient descent; the defaults here are `gamma_j = 1 / r_j^2` for
//! the radii of influence r = 0.05, 0.1, 0.2, 0.4 m (gammas 400, 100, 25, 6.25 per m^2), which spread
//! the four bells over the 0.1 m dense spacing up to the 0.5 m search radius. The squared distances
//! are cached next to the features so that a network can learn the gammas itself.
//!
//! The exponential is a vectorisable single-precision one (Cody-Waite range reduction and a degree-6
//! polynomial, within 2 ulp of the true value). Values under 1e-38 (arguments below -87.3: with the
//! default gammas only the 0.05 m kernel past 0.467 m) flush to 0 instead of becoming subnormal.

use rayon::prelude::*;
use std::mem::MaybeUninit;

/// The default radii of influence of the four kernels, metres.
pub const DEFAULT_RADII: [f32; 4] = [0.05, 0.1, 0.2, 0.4];

/// `gamma = 1 / r^2` for each radius of influence r.
pub fn gammas_from_radii(radii: &[f32]) -> Vec<f32> {
    radii.iter().map(|&r| (1.0 / (r as f64 * r as f64)) as f32).collect()
}

/// The descriptor's kernel widths.
#[derive(Debug, Clone, PartialEq)]
pub struct PointIdentity {
    pub gammas: Vec<f32>,
}

impl Default for PointIdentity {
    fn default() -> Self {
        PointIdentity { gammas: gammas_from_radii(&DEFAULT_RADII) }
    }
}

impl PointIdentity {
    pub fn new(gammas: Vec<f32>) -> Self {
        PointIdentity { gammas }
    }

    /// J, the number of kernels.
    pub fn kernels(&self) -> usize {
        self.gammas.len()
    }

    /// Features of `d2` (`[n, k]`, row-major) as `[n, J*k]`, in parallel over rows.
    pub fn features(&self, d2: &[f32], k: usize) -> Vec<f32> {
        let j = self.gammas.len();
        if k == 0 || j == 0 {
            return Vec::new();
        }
        assert_eq!(d2.len() % k, 0, "d2 holds whole rows of k");
        let n = d2.len() / k;
        // Written in place, not zeroed first (1 MB for the benchmark's 4096 rows).
        let mut out: Vec<f32> = Vec::with_capacity(n * j * k);
        const ROWS: usize = 512;
        out.spare_capacity_mut()[..n * j * k]
            .par_chunks_mut(ROWS * j * k)
            .zip(d2.par_chunks(ROWS * k))
            .for_each(|(o, d)| rows(&self.gammas, k, d, o));
        // SAFETY: rows wrote every one of the n * j * k slots (whole rows of j * k each).
        unsafe { out.set_len(n * j * k) };
        out
    }
}

/// Features of whole rows of `d2` into `out`; compiled for AVX2 where the CPU has it (eight
/// exponentials a step) and for the baseline otherwise, with the same results. Not `widest!`: its
/// AVX-512 copy measured slower here (0.45 against 0.42 ms for the benchmark's 4096 rows).
fn rows(gammas: &[f32], k: usize, d2: &[f32], out: &mut [MaybeUninit<f32>]) {
    #[cfg(target_arch = "x86_64")]
    {
        if crate::simd::avx2() {
            // SAFETY: the CPU has AVX2 and POPCNT (checked just above).
            unsafe { rows_avx2(gammas, k, d2, out) };
            return;
        }
    }
    rows_kernel(gammas, k, d2, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,popcnt")]
fn rows_avx2(gammas: &[f32], k: usize, d2: &[f32], out: &mut [MaybeUninit<f32>]) {
    rows_kernel(gammas, k, d2, out)
}

#[inline(always)]
fn rows_kernel(gammas: &[f32], k: usize, d2: &[f32], out: &mut [MaybeUninit<f32>]) {
    for (orow, drow) in out.chunks_exact_mut(gammas.len() * k).zip(d2.chunks_exact(k)) {
        for (g, oj) in gammas.iter().zip(orow.chunks_exact_mut(k)) {
            for (v, &x) in oj.iter_mut().zip(drow) {
                v.write(exp_f32(-g * x));
            }
        }
    }
}

/// e^x in f32, branch-free so that loops over it vectorise; within 2 ulp for -87.3 <= x <= 88, 0 below.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let xc = x.clamp(-87.33654, 88.0);
    let n = (xc * LOG2E + ROUND) - ROUND;
    let r = xc - n * LN2_HI - n * LN2_LO;
    let r2 = r * r;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 1.666_666_5e-1)
        * r
        + 0.5;
    let e = p * r2 + r + 1.0;
    // SAFETY: n is a whole number within -126..=127 (xc is clamped). Not `as i32`: its saturating
    // rules cost fifteen vector instructions a step, twice the rest of the exponential.
    let scale = f32::from_bits(((unsafe { n.to_int_unchecked::<i32>() } + 127) as u32) << 23);
    let v = e * scale;
    if x < -87.33654 { 0.0 } else { v }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_within_two_ulp_of_the_true_value() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 10.0 {
            let got = exp_f32(x) as f64;
            let want = (x as f64).exp();
            worst = worst.max((got - want).abs() / want);
            x += 0.000_73;
        }
        assert!(worst < 2.5e-7, "relative error {worst}");
        assert_eq!(exp_f32(-100.0), 0.0);
        assert_eq!(exp_f32(0.0), 1.0);
    }

    #[test]
    fn features_equal_the_direct_formula_in_the_reference_layout() {
        let pim = PointIdentity::default();
        assert_eq!(pim.gammas, vec![400.0, 100.0, 25.0, 6.25]);
        let k = 16;
        let d2: Vec<f32> = (0..3 * k).map(|i| (i as f32 * 0.0053).powi(2)).collect();
        let f = pim.features(&d2, k);
        assert_eq!(f.len(), 3 * 4 * k);
        for i in 0..3 {
            for j in 0..4 {
                for kk in 0..k {
                    let want = ((-pim.gammas[j] * d2[i * k + kk]) as f64).exp();
                    let got = f[i * 4 * k + j * k + kk] as f64;
                    assert!((got - want).abs() <= 1e-6 * want + 1e-30, "row {i} kernel {j} slot {kk}: {got} vs {want}");
                }
            }
        }
    }
}
