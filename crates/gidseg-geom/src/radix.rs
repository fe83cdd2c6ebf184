//! Linear-time LSD radix sort of packed integer keys: the ordering engine behind [`crate::VoxelGrid`].
//!
//! Keys are sorted on a given bit range only, 11 bits a pass; passes whose digit is the same for every
//! element are skipped. The sort is stable, so elements with equal keys keep their input order.

const DIGIT_BITS: u32 = 11;
const BUCKETS: usize = 1 << DIGIT_BITS;

/// Sorts `v` by `key(x)`, of which only the bits `[0, key_bits)` matter, stably and in linear time.
/// `buf` is scratch space (resized as needed) so that repeated sorts do not allocate.
pub fn sort_by_key<T: Copy + Default>(v: &mut Vec<T>, buf: &mut Vec<T>, key_bits: u32, key: impl Fn(&T) -> u64) {
    let n = v.len();
    if n < 2 || key_bits == 0 {
        return;
    }
    let passes = key_bits.div_ceil(DIGIT_BITS) as usize;
    let mut hist = vec![[0u32; BUCKETS]; passes];
    for x in v.iter() {
        let k = key(x);
        for (p, h) in hist.iter_mut().enumerate() {
            h[((k >> (p as u32 * DIGIT_BITS)) as usize) & (BUCKETS - 1)] += 1;
        }
    }
    buf.clear();
    buf.resize(n, T::default());
    for (p, h) in hist.iter_mut().enumerate() {
        if h.iter().any(|&c| c as usize == n) {
            continue; // every element has the same digit here
        }
        let mut sum = 0u32;
        for c in h.iter_mut() {
            let t = *c;
            *c = sum;
            sum += t;
        }
        let shift = p as u32 * DIGIT_BITS;
        for x in v.iter() {
            let d = ((key(x) >> shift) as usize) & (BUCKETS - 1);
            buf[h[d] as usize] = *x;
            h[d] += 1;
        }
        std::mem::swap(v, buf);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sorts_stably_on_the_key_bits_only() {
        let mut state = 12345u64;
        let mut v: Vec<u64> = (0..5000u64)
            .map(|i| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((state >> 40) << 16) | i
            })
            .collect();
        let mut expect = v.clone();
        expect.sort_by_key(|x| x >> 16); // std's sort is stable too
        let mut buf = Vec::new();
        sort_by_key(&mut v, &mut buf, 24, |x| x >> 16);
        assert_eq!(v, expect);
    }
}
