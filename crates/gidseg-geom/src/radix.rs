//! Linear-time LSD radix sort of packed integer keys: the ordering engine behind [`crate::VoxelGrid`].
//!
//! Keys are sorted on a given bit range only, in as few passes of at most 14 bits as cover it, the
//! bits shared evenly among the passes (a scan's 0.1 m voxel keys, 28 bits, take two passes of 14
//! instead of three of 11: -25 % instructions, vox01 -2 to -8 %); passes whose digit is the same
//! for every element are skipped. The sort is stable, so elements with equal keys keep their input
//! order.

/// Most bits a pass: its histogram (64 KiB) stays within the L2 cache.
const MAX_DIGIT_BITS: u32 = 14;

/// Sorts `v` by `key(x)`, a key below `2^key_bits`, stably and in linear time.
/// `buf` is scratch space (resized as needed) so that repeated sorts do not allocate.
pub fn sort_by_key<T: Copy + Default>(v: &mut Vec<T>, buf: &mut Vec<T>, key_bits: u32, key: impl Fn(&T) -> u64) {
    let n = v.len();
    if n < 2 || key_bits == 0 {
        return;
    }
    let passes = key_bits.div_ceil(MAX_DIGIT_BITS);
    let digit_bits = key_bits.div_ceil(passes);
    let buckets = 1usize << digit_bits;
    let mask = (buckets - 1) as u64;
    let mut hist = vec![0u32; passes as usize * buckets];
    for x in v.iter() {
        let k = key(x);
        debug_assert!(key_bits == 64 || k >> key_bits == 0, "key beyond key_bits");
        for (p, h) in hist.chunks_exact_mut(buckets).enumerate() {
            h[((k >> (p as u32 * digit_bits)) & mask) as usize] += 1;
        }
    }
    buf.clear();
    buf.resize(n, T::default());
    for (p, h) in hist.chunks_exact_mut(buckets).enumerate() {
        if h.iter().any(|&c| c as usize == n) {
            continue; // every element has the same digit here
        }
        let mut sum = 0u32;
        for c in h.iter_mut() {
            let t = *c;
            *c = sum;
            sum += t;
        }
        let shift = p as u32 * digit_bits;
        for x in v.iter() {
            let d = ((key(x) >> shift) & mask) as usize;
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

    #[test]
    fn every_split_of_the_key_bits_into_passes_sorts() {
        // One pass, the largest single pass, two uneven and even passes, three, and the whole u64.
        for bits in [1u32, 13, 14, 15, 27, 28, 29, 40, 64] {
            let mut state = bits as u64;
            let mask = u64::MAX >> (64 - bits);
            let mut v: Vec<(u64, u32)> = (0..3000u32)
                .map(|i| {
                    state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    ((state ^ (state >> 29)) & mask, i)
                })
                .collect();
            let mut expect = v.clone();
            expect.sort_by_key(|x| x.0);
            let mut buf = Vec::new();
            sort_by_key(&mut v, &mut buf, bits, |x| x.0);
            assert_eq!(v, expect, "{bits} bits");
        }
    }
}
