//! Vector helpers: `widest!`, a function compiled three times (AVX-512F, AVX2, baseline) and
//! picked at run time, [`isa`], which names the copy a generic kernel is compiled for, and
//! [`LEFT_PACK`], the permutations of AVX2's branch-free compaction.
//!
//! The release build targets baseline x86-64 (SSE2), so a plain loop vectorises four lanes wide at
//! most; the same loop compiled with `#[target_feature]` takes the CPU's vectors. The macro wraps
//! a body (an `#[inline(always)]` inner function) in one copy per feature set and a dispatch on
//! `is_x86_feature_detected!`. Results are identical across copies: without fast-math the compiler
//! neither reorders nor fuses floating-point operations.

/// `widest! { $(#[attr])* vis fn name(arg: Type, ...) -> Ret { body } }` defines `name` as above;
/// `fn name / portable(...)` also defines `portable`, the baseline copy alone, for tests to
/// compare against. The body cannot use the surrounding item's generics or `Self` (it is a
/// nested function).
macro_rules! widest {
    ($(#[$meta:meta])* $vis:vis fn $name:ident / $portable:ident($($arg:ident : $ty:ty),* $(,)?) -> $ret:ty $body:block) => {
        widest! { $(#[$meta])* $vis fn $name($($arg: $ty),*) -> $ret { $portable($($arg),*) } }
        /// The baseline copy of the function above (tests compare the two).
        #[inline(always)]
        fn $portable($($arg: $ty),*) -> $ret $body
    };
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) -> $ret:ty $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) -> $ret {
            #[inline(always)]
            fn body($($arg: $ty),*) -> $ret $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn avx512($($arg: $ty),*) -> $ret {
                    body($($arg),*)
                }
                #[target_feature(enable = "avx2,popcnt")]
                fn avx2($($arg: $ty),*) -> $ret {
                    body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has AVX-512F (checked just above).
                    return unsafe { avx512($($arg),*) };
                }
                if crate::simd::avx2() {
                    // SAFETY: the CPU has AVX2 and POPCNT (checked just above).
                    return unsafe { avx2($($arg),*) };
                }
            }
            body($($arg),*)
        }
    };
}

/// Whether the CPU runs the AVX2 copies of the kernels: AVX2 and POPCNT. The copies are compiled
/// with both, because a compaction counts its kept lanes on every step and `count_ones` without
/// POPCNT (the release build's baseline has none) is a chain of five multiplies and shifts (10 %
/// of the neighbour search's samples in perf). Every AVX2 CPU has POPCNT; it is tested all the
/// same, being a feature of its own.
#[cfg(target_arch = "x86_64")]
#[inline]
pub(crate) fn avx2() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("popcnt")
}

/// The copy of the `widest!` kernels this CPU runs: "avx512", "avx2" or "baseline" (benchmarks
/// print it beside their figures).
pub fn widest_copy() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return "avx512";
        }
        if avx2() {
            return "avx2";
        }
    }
    "baseline"
}

/// For each AVX2 comparison mask of eight lanes, the permutation that packs the kept lanes to the
/// front, in order (the rest of the lanes follow as 0s and are overwritten by the next store): the
/// stand-in for AVX-512's compressing store, which AVX2 lacks.
#[cfg(target_arch = "x86_64")]
#[repr(align(32))]
pub(crate) struct LeftPack(pub(crate) [[u32; 8]; 256]);

#[cfg(target_arch = "x86_64")]
pub(crate) static LEFT_PACK: LeftPack = {
    let mut t = [[0u32; 8]; 256];
    let mut mask = 0;
    while mask < 256 {
        let (mut m, mut j) = (0, 0);
        while j < 8 {
            if mask & (1 << j) != 0 {
                t[mask][m] = j as u32;
                m += 1;
            }
            j += 1;
        }
        mask += 1;
    }
    LeftPack(t)
};

/// The permutation that packs the lanes set in `keep` (a compare's result) to the front, in order,
/// and how many are set: the step every AVX2 compaction takes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,popcnt")]
#[inline]
pub(crate) fn left_pack(keep: std::arch::x86_64::__m256) -> (std::arch::x86_64::__m256i, usize) {
    use std::arch::x86_64::*;
    let bits = _mm256_movemask_ps(keep) as usize;
    // SAFETY: the table's rows are eight u32 each, 32-byte aligned (LeftPack's repr).
    let perm = unsafe { _mm256_load_si256(LEFT_PACK.0[bits].as_ptr() as *const __m256i) };
    (perm, bits.count_ones() as usize)
}

/// The first `rest.min(8)` lanes set (all ones), the others clear: the mask of a loop's last,
/// partial step of eight.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,popcnt")]
#[inline]
pub(crate) fn first_lanes(rest: usize) -> std::arch::x86_64::__m256i {
    use std::arch::x86_64::*;
    _mm256_cmpgt_epi32(_mm256_set1_epi32(rest.min(8) as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
}

/// The instruction set a copy of a kernel is compiled for, as its const generic argument
/// (`fn kernel<const ISA: u8>`), so that it calls the intrinsics of that set and no other.
pub(crate) mod isa {
    pub(crate) const BASELINE: u8 = 0;
    pub(crate) const AVX2: u8 = 1;
    pub(crate) const AVX512: u8 = 2;
}
