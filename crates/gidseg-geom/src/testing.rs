//! Helpers shared by the crate's unit tests.

/// Deterministic uniform numbers in [0, 1) from `seed` (a 64-bit LCG's top 24 bits).
pub(crate) fn uniform(seed: u64) -> impl FnMut() -> f32 {
    let mut s = seed;
    move || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (s >> 40) as f32 / (1u64 << 24) as f32
    }
}
