//! Counter-based randomness: every random number is a hash of the seed and of what it decides.
//!
//! Nothing draws from a shared stream, so the output never depends on evaluation order or on the
//! number of threads, and a longer sequence keeps the scene of a shorter one (its parts draw from
//! streams named by their index, not by how many numbers came before them).

use std::f32::consts::TAU;

/// The increment of splitmix64 (2^64 divided by the golden ratio).
const GOLDEN_GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// The splitmix64 finaliser: a bijection of u64 in which every input bit flips every output bit
/// with probability about 1/2.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A hash of a sequence of words; sequences that differ in any word or in length hash apart.
#[inline]
pub fn hash_words(words: &[u64]) -> u64 {
    let mut h = mix64(words.len() as u64 ^ GOLDEN_GAMMA);
    for &w in words {
        h = mix64(h.wrapping_add(GOLDEN_GAMMA) ^ w);
    }
    h
}

/// A uniform value in [0, 1) from the top 24 bits of a hash (all that an f32 mantissa holds).
#[inline]
pub fn unit_f32(h: u64) -> f32 {
    (h >> 40) as f32 * (1.0 / 16_777_216.0)
}

/// A standard normal value from two independent hashes (Box-Muller).
#[inline]
pub fn gaussian_f32(h1: u64, h2: u64) -> f32 {
    // 1 - u lies in (0, 1], so the logarithm is finite.
    let u1 = 1.0 - unit_f32(h1);
    let u2 = unit_f32(h2);
    (-2.0 * u1.ln()).sqrt() * (TAU * u2).cos()
}

/// What a per-ray random number decides; each is an independent stream of the ray's hash.
#[derive(Debug, Clone, Copy)]
#[repr(u64)]
pub enum RayStream {
    RangeNoiseA = 1,
    RangeNoiseB,
    Dropout,
    FoliageDepth,
    IntensityNoiseA,
    IntensityNoiseB,
    /// Whether the pulse passes a lattice; one stream a surface passed.
    PassThrough,
}

/// The random numbers of one laser firing, keyed by (seed, scan, beam, azimuth step).
#[derive(Debug, Clone, Copy)]
pub struct RayDice {
    key: u64,
}

impl RayDice {
    #[inline]
    pub fn new(seed: u64, scan: u64, beam: u64, azimuth: u64) -> Self {
        RayDice { key: hash_words(&[seed, scan, beam, azimuth]) }
    }

    #[inline]
    fn word(&self, stream: RayStream) -> u64 {
        mix64(self.key ^ (stream as u64).wrapping_mul(GOLDEN_GAMMA))
    }

    /// The `k`-th number of a stream that a ray may need several of.
    #[inline]
    pub fn unit_nth(&self, stream: RayStream, k: u32) -> f32 {
        unit_f32(mix64(self.word(stream) ^ k as u64))
    }

    #[inline]
    pub fn unit(&self, stream: RayStream) -> f32 {
        unit_f32(self.word(stream))
    }

    /// A standard normal value from the streams `a` and `b`.
    #[inline]
    pub fn gaussian(&self, a: RayStream, b: RayStream) -> f32 {
        gaussian_f32(self.word(a), self.word(b))
    }
}

/// A reproducible stream of numbers for building one part of the scene.
#[derive(Debug, Clone)]
pub struct SceneRng {
    key: u64,
    counter: u64,
}

impl SceneRng {
    /// The stream named by `seed` and `name` (for example: part kind, street side, index).
    pub fn new(seed: u64, name: &[u64]) -> Self {
        let mut words = Vec::with_capacity(name.len() + 1);
        words.push(seed);
        words.extend_from_slice(name);
        SceneRng { key: hash_words(&words), counter: 0 }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.counter += 1;
        mix64(self.key ^ self.counter.wrapping_mul(GOLDEN_GAMMA))
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f32 {
        unit_f32(self.next_u64())
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }

    pub fn chance(&mut self, p: f32) -> bool {
        self.unit() < p
    }

    /// -1 or +1 with equal odds.
    pub fn sign(&mut self) -> f32 {
        if self.chance(0.5) { 1.0 } else { -1.0 }
    }

    /// Uniform in 0..n; n must be positive.
    pub fn below(&mut self, n: u32) -> u32 {
        (((self.next_u64() >> 32) * n as u64) >> 32) as u32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let mut a = SceneRng::new(7, &[1, 2]);
        let mut b = SceneRng::new(7, &[1, 2]);
        let mut c = SceneRng::new(7, &[2, 1]);
        let xs: Vec<u64> = (0..4).map(|_| a.next_u64()).collect();
        let ys: Vec<u64> = (0..4).map(|_| b.next_u64()).collect();
        let zs: Vec<u64> = (0..4).map(|_| c.next_u64()).collect();
        assert_eq!(xs, ys);
        assert_ne!(xs, zs);
        assert_ne!(hash_words(&[0]), hash_words(&[0, 0]));
    }

    #[test]
    fn uniform_and_normal_values_have_the_right_moments() {
        let n = 20_000;
        let (mut sum, mut sq, mut below_half) = (0.0f64, 0.0f64, 0);
        for i in 0..n {
            let d = RayDice::new(3, 0, i / 100, i % 100);
            let g = d.gaussian(RayStream::RangeNoiseA, RayStream::RangeNoiseB) as f64;
            sum += g;
            sq += g * g;
            let u = d.unit(RayStream::Dropout);
            assert!((0.0..1.0).contains(&u));
            below_half += (u < 0.5) as u32;
        }
        let mean = sum / n as f64;
        assert!(mean.abs() < 0.03, "{mean}");
        assert!((sq / n as f64 - 1.0).abs() < 0.05);
        assert!((below_half as f64 / n as f64 - 0.5).abs() < 0.02);
        let mut r = SceneRng::new(1, &[]);
        assert!((0..1000).all(|_| r.below(3) < 3));
    }
}
